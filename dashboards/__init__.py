"""Browser dashboards on viser: episode replay (``python -m dashboards.viewer``), static HTML export and
a live training view (``dashboards.live.LiveView``). Recordings are read and written by
``dashboards.recording``."""

from dashboards.recording import Recording, RecordingError, load_recording, write_recording

__all__ = ["Recording", "RecordingError", "load_recording", "write_recording"]
