"""Browser replay viewer for episode recordings, on viser.

    python -m dashboards.viewer <recording.npz | run folder | multirun folder> [--host 127.0.0.1]
        [--port 8080] [--export out.html] [--episode N] [--method NAME] [--compare single|overlay|side]

Serves the viewer and prints its URL; with ``--export`` writes a self-contained HTML file of one episode
(viser's scene serializer and its built client) instead. Errors (missing, malformed or truncated
recordings, a port in use) print one line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import io
import logging
import math
import os
import socket
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import viser

from dashboards.recording import (
    Recording,
    RecordingError,
    find_recordings,
    load_recording,
    read_meta,
    shareable_mode,
)
from dashboards.scene import (
    AGENT_COLORS,
    LAYERS,
    LEGEND_HTML,
    EpisodeScene,
    describe_collision,
    field_camera,
)

COMPARE_MODES = ("single", "overlay", "side by side")
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "8x", "16x")
LAYER_LABELS = {
    "grid": "Grid",
    "labels": "Agent labels",
    "goals": "Goal slots",
    "paths": "Agent paths",
    "tracks": "Obstacle tracks",
    "keyframes": "Formation keyframes",
    "formation": "Formation polygon",
    "collision": "Collision highlight",
}
CAMERA_FOV = math.radians(60.0)
SIDE_GAP = 2.0  # metres between fields shown side by side
TICK_S = 1.0 / 30.0  # playback refresh (at most 30 scene updates per second)


class ViewerError(Exception):
    """A startup problem reported as one line (port in use, nothing to show, unwritable output)."""


class PortError(ViewerError):
    """The port cannot be used (taken, out of range, privileged); the host is fine, so any free port there would do."""


# -- indexing recordings --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Entry:
    """One recording file in the index (meta only; arrays are loaded when it is shown)."""

    path: Path
    meta: dict[str, Any]
    label: str  # method label, unique within its episode group

    @property
    def key(self) -> tuple[str, int, int]:
        return (str(self.meta["scenario"]), int(self.meta["episode"]), int(self.meta["seed"]))


def episode_label(key: tuple[str, int, int]) -> str:
    scenario, episode, seed = key
    return f"{scenario} | episode {episode} | seed {seed}"


def index_recordings(
    paths: Sequence[Path], warn: Callable[[str], None] | None = None
) -> OrderedDict[tuple[str, int, int], list[Entry]]:
    """Group recordings by (scenario, episode, seed); each group holds one entry per method.

    Files whose meta cannot be read are reported through ``warn`` and skipped.
    """
    raw: list[tuple[Path, dict[str, Any]]] = []
    for p in paths:
        try:
            raw.append((p, read_meta(p)))
        except RecordingError as err:
            if warn is not None:
                warn(f"skipping {err}")
    if not raw:
        raise RecordingError("no readable recordings" + (f" among {len(paths)} file(s)" if paths else ""))
    root = Path(os.path.commonpath([str(p.parent) for p, _ in raw])) if len(raw) > 1 else raw[0][0].parent
    buckets: dict[tuple[str, int, int], list[tuple[Path, dict[str, Any]]]] = {}
    for p, meta in raw:
        key = (str(meta["scenario"]), int(meta["episode"]), int(meta["seed"]))
        buckets.setdefault(key, []).append((p, meta))
    groups: OrderedDict[tuple[str, int, int], list[Entry]] = OrderedDict()
    for key in sorted(buckets):
        items = sorted(buckets[key], key=lambda pm: (str(pm[1]["method"]), str(pm[0])))
        counts: dict[str, int] = {}
        for _, meta in items:
            counts[str(meta["method"])] = counts.get(str(meta["method"]), 0) + 1
        entries = []
        for p, meta in items:
            label = str(meta["method"])
            if counts[label] > 1:
                try:
                    rel = p.relative_to(root)
                except ValueError:
                    rel = p
                label = f"{label} [{rel}]"
            entries.append(Entry(p, meta, label))
        groups[key] = entries
    return groups


# -- building the scene of a selection (shared by the server and the export) ---------------------------


def _same_obstacles(a: Recording, b: Recording) -> bool:
    if a.obstacle_pos.shape[1:] != b.obstacle_pos.shape[1:]:
        return False
    if not np.array_equal(a.obstacle_static, b.obstacle_static):
        return False
    t = min(a.num_steps, b.num_steps) + 1
    return bool(np.allclose(a.obstacle_pos[:t], b.obstacle_pos[:t], atol=1e-4, equal_nan=True))


def build_scenes(
    scene: viser.SceneApi,
    recs: Sequence[Recording],
    labels: Sequence[str],
    mode: str,
    *,
    keyframes: int = 5,
    layers: dict[str, bool] | None = None,
    prefix: str = "/episode",
) -> list[EpisodeScene]:
    """Scenes for ``recs`` (the first is the primary one) in ``mode`` (one of COMPARE_MODES)."""
    if mode not in COMPARE_MODES:
        raise ValueError(f"unknown compare mode {mode!r}")
    if mode == "single":
        recs, labels = recs[:1], labels[:1]
    scenes: list[EpisodeScene] = []
    for k, (rec, label) in enumerate(zip(recs, labels, strict=True)):
        name = f"{prefix}/m{k}"
        if mode == "side by side":
            step_x = 2 * rec.field_half + SIDE_GAP
            sc = EpisodeScene(
                scene,
                rec,
                name,
                origin=(k * step_x, 0.0),
                title=episode_title(rec, label),
                keyframes=keyframes,
                visible_layers=layers,
            )
        elif mode == "overlay" and len(recs) > 1:
            sc = EpisodeScene(
                scene,
                rec,
                name,
                color=AGENT_COLORS[k % len(AGENT_COLORS)],
                opacity=None if k == 0 else 0.6,
                label_prefix=f"{label}:",
                draw_field=k == 0,
                draw_obstacles=k == 0 or not _same_obstacles(recs[0], rec),
                keyframes=keyframes,
                visible_layers=layers,
            )
        else:
            sc = EpisodeScene(scene, rec, name, title=episode_title(rec, label), keyframes=keyframes,
                              visible_layers=layers)
        scenes.append(sc)
    return scenes


def episode_title(rec: Recording, label: str) -> str:
    """What a field's title says: whose episode it is and how it ended (the static export has no panel)."""
    return (f"{label} · {rec.scenario} episode {rec.episode} (seed {rec.seed}) · {rec.outcome} at "
            f"{float(rec.meta['time_s']):.1f} s")


def scene_centers(scenes: Sequence[EpisodeScene]) -> list[tuple[float, float]]:
    return sorted({(float(s.origin[0]), float(s.origin[1])) for s in scenes})


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence viser's start-up banner (it prints to stdout through rich)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def check_port_free(host: str, port: int, option: str = "--port") -> None:
    """Raise ViewerError if ``host:port`` cannot be listened on (viser itself would silently move on); the
    message names ``option``, the setting that chose the port (run.py's is viewer.port)."""
    if not 0 <= port <= 65535:
        given = f"{option}{port}" if option.endswith("=") else f"{option} {port}"
        raise PortError(f"{given}: a port is a number from 0 (any free port) to 65535")
    # port 0 too: viser retries a host it cannot bind a thousand times and then waits forever
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise ViewerError(f"cannot listen on host {host!r}: {err.strerror}") from None
    family, socktype, proto, _, addr = infos[0]
    with socket.socket(family, socktype, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise PortError(f"port {port} on {host} is already in use (choose another with {option})") from None
            if err.errno == errno.EACCES:
                raise PortError(f"no permission to listen on port {port} (use a port above 1023)") from None
            raise ViewerError(f"cannot listen on {host}:{port}: {err.strerror}") from None


class _NoHandshakeNoise(logging.Filter):
    """A connection that is not a browser's websocket (a port probe, a page closed while it loads) made the
    websockets library log ~30 lines of traceback; the server goes on, so it is not news for the user."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "opening handshake failed" not in record.getMessage()


def make_server(host: str, port: int, option: str = "--port") -> viser.ViserServer:
    """A viser server on exactly ``host:port`` (port 0: any free port); ViewerError if it is taken."""
    handshake_log = logging.getLogger("websockets.server")
    if not any(isinstance(f, _NoHandshakeNoise) for f in handshake_log.filters):
        handshake_log.addFilter(_NoHandshakeNoise())
    check_port_free(host, port, option)
    with _quiet_stdout():
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:  # lost a race for the port
        server.stop()
        raise PortError(f"port {port} on {host} is already in use (choose another with {option})")
    setup_scene(server)
    return server


def setup_scene(server: viser.ViserServer) -> None:
    """z-up, flat colours: no environment map (it washes the colours out and costs seconds of shader and
    texture work in software rendering) and no shadows (pointless in a top-down 2-D view)."""
    server.scene.set_up_direction("+z")
    server.scene.configure_environment_map(None)
    server.scene.configure_default_lights(enabled=True, cast_shadow=False)
    server.initial_camera.fov = CAMERA_FOV


def stop_server(server: viser.ViserServer, wait: float = 1.0) -> None:
    """Stop a server without hanging the caller: with a browser connected, viser's own stop() can wait
    about 5 s (the page reconnects while the server winds down), so it runs in a daemon thread that is
    given ``wait`` seconds."""

    def stop() -> None:
        try:
            with _quiet_stdout():
                server.stop()
        except Exception:
            pass

    t = threading.Thread(target=stop, name="viser-stop", daemon=True)
    t.start()
    t.join(timeout=wait)


PANEL = 0.25  # the share of a browser window's width that the served viewer's control panel covers


def _set_initial_camera(server: viser.ViserServer, scenes: Sequence[EpisodeScene], panel: float = 0.0) -> None:
    if not scenes:
        return
    pos, look = field_camera(scene_centers(scenes), scenes[0].rec.field_half, CAMERA_FOV, panel=panel)
    server.initial_camera.look_at = look
    server.initial_camera.position = pos
    server.initial_camera.up = (0.0, 0.0, 1.0)


# -- static export --------------------------------------------------------------------------------------


def export_html(
    recs: Sequence[Recording],
    out: str | os.PathLike[str],
    *,
    labels: Sequence[str] | None = None,
    mode: str = "single",
    keyframes: int = 5,
) -> Path:
    """Write a self-contained HTML replay of one episode (opens from disk, no server needed).

    The scene is built once, then each step's updates are recorded with the step's duration, so the
    file plays in real time with viser's playback bar (play/pause, scrub, speed).
    """
    if not recs:
        raise ViewerError("nothing to export")
    labels = list(labels) if labels is not None else [r.method for r in recs]
    out_path = Path(out)
    server = make_server("127.0.0.1", 0)
    try:
        scenes = build_scenes(server.scene, recs, labels, mode, keyframes=keyframes)
        _set_initial_camera(server, scenes)
        serializer = server.get_scene_serializer()
        dt = scenes[0].rec.dt
        for t in range(1, max(s.rec.num_steps for s in scenes) + 1):
            serializer.insert_sleep(dt)
            for s in scenes:
                s.set_step(t)
        serializer.insert_sleep(max(1.0, 10 * dt))  # hold the final state before looping
        html = serializer.as_html()
    finally:
        with _quiet_stdout():
            server.stop()
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=out_path.name + ".", suffix=".tmp", dir=out_path.parent)
        os.fchmod(fd, shareable_mode())
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(html)
        os.replace(tmp, out_path)
    except OSError as err:
        raise ViewerError(f"cannot write {out_path}: {err.strerror or err}") from None
    return out_path


# -- the interactive viewer -----------------------------------------------------------------------------


class ReplayViewer:
    """Replay GUI on a viser server: shared by every connected browser tab (one state for all)."""

    def __init__(
        self,
        server: viser.ViserServer,
        groups: OrderedDict[tuple[str, int, int], list[Entry]],
        *,
        keyframes: int = 5,
        initial_key: tuple[str, int, int] | None = None,
        initial_method: str | None = None,
        initial_mode: str = "single",
        warn: Callable[[str], None] | None = None,
    ) -> None:
        if not groups:
            raise ViewerError("no recordings to show")
        self.server = server
        self.groups = groups
        self._warn = warn or (lambda msg: print(f"viewer: {msg}", file=sys.stderr))
        self._lock = threading.RLock()
        self._cache: OrderedDict[Path, Recording] = OrderedDict()
        self._key_from_label = {episode_label(k): k for k in groups}
        self.scenes: list[EpisodeScene] = []
        self.layers = {name: True for name in LAYERS}
        self._centers: list[tuple[float, float]] = []
        self._playing = False
        self._anchor_step = 0
        self._anchor_wall = 0.0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._suspend_selection = False
        self._shown: tuple[Any, ...] | None = None

        key = initial_key if initial_key in groups else next(iter(groups))
        gui = server.gui
        gui.configure_theme(control_width="large")
        with gui.add_folder("Episode"):
            self.episode_dd = gui.add_dropdown(
                "Episode", [episode_label(k) for k in groups], initial_value=episode_label(key)
            )
            methods = [e.label for e in groups[key]]
            self.method_dd = gui.add_dropdown(
                "Method", methods, initial_value=initial_method if initial_method in methods else methods[0]
            )
            self.compare_dd = gui.add_dropdown(
                "Compare",
                COMPARE_MODES,
                initial_value=initial_mode if initial_mode in COMPARE_MODES else "single",
            )
            self.file_md = gui.add_markdown("")
        with gui.add_folder("Playback"):
            self.step_slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed_dd = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.loop_cb = gui.add_checkbox("Loop", initial_value=True)
            self.keyframes_slider = gui.add_slider("Keyframes", min=0, max=max(12, keyframes), step=1,
                                                   initial_value=keyframes)
        with gui.add_folder("Layers"):
            self.layer_cbs = {name: gui.add_checkbox(LAYER_LABELS[name], initial_value=True) for name in LAYERS}
        with gui.add_folder("Status"):
            self.time_txt = gui.add_text("Time", "", disabled=True)
            self.state_txt = gui.add_text("State", "", disabled=True)
            self.outcome_txt = gui.add_text("Outcome", "", disabled=True)
            self.ferr_txt = gui.add_text("Formation error", "", disabled=True)
            self.clear_txt = gui.add_text("Min clearance", "", disabled=True)
            self.collision_txt = gui.add_text("Collision", "", disabled=True)
            self.compare_md = gui.add_markdown("")
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_html(LEGEND_HTML)

        self.episode_dd.on_update(lambda _: self._on_episode())
        self.method_dd.on_update(lambda _: self._on_selection())
        self.compare_dd.on_update(lambda _: self._on_selection())
        self.step_slider.on_update(self._on_step)
        self.play_button.on_click(lambda _: self.toggle_play())
        self.speed_dd.on_update(lambda _: self._reanchor())
        self.keyframes_slider.on_update(lambda _: self._on_keyframes())
        for name, cb in self.layer_cbs.items():
            cb.on_update(lambda ev, name=name: self.set_layer(name, bool(ev.target.value)))

        self._show_selection()
        self._thread = threading.Thread(target=self._play_loop, name="viewer-playback", daemon=True)
        self._thread.start()

    # -- selection ----------------------------------------------------------------------------------------

    def load(self, entry: Entry) -> Recording:
        with self._lock:
            rec = self._cache.get(entry.path)
            if rec is None:
                rec = load_recording(entry.path)
                self._cache[entry.path] = rec
                while len(self._cache) > 32:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(entry.path)
            return rec

    @property
    def current_key(self) -> tuple[str, int, int]:
        return self._key_from_label[self.episode_dd.value]

    def select(
        self, key: tuple[str, int, int] | None = None, method: str | None = None, mode: str | None = None
    ) -> None:
        """Programmatic selection (same as using the pickers)."""
        with self._lock:
            self._suspend_selection = True
            try:
                if key is not None:
                    self.episode_dd.value = episode_label(key)
                    self._refresh_methods()
                if method is not None:
                    self.method_dd.value = method
                if mode is not None:
                    self.compare_dd.value = mode
            finally:
                self._suspend_selection = False
            self._show_selection()

    def add_groups(self, groups: OrderedDict[tuple[str, int, int], list[Entry]]) -> None:
        """Add (or replace) episode groups, e.g. recordings written while the viewer runs."""
        with self._lock:
            for key, entries in groups.items():
                self.groups[key] = entries
                self._key_from_label[episode_label(key)] = key
            self.episode_dd.options = [episode_label(k) for k in self.groups]
            self._refresh_methods()

    def _refresh_methods(self) -> None:
        methods = [e.label for e in self.groups[self.current_key]]
        current = self.method_dd.value
        self.method_dd.options = methods
        if current not in methods:
            self.method_dd.value = methods[0]

    def _on_episode(self) -> None:
        if self._suspend_selection:
            return
        with self._lock:
            self._suspend_selection = True
            try:
                self._refresh_methods()
            finally:
                self._suspend_selection = False
            self._show_selection()

    def _on_selection(self) -> None:
        if not self._suspend_selection:
            self._show_selection()

    def _show_selection(self) -> None:
        with self._lock:
            entries = self.groups[self.current_key]
            primary = next((e for e in entries if e.label == self.method_dd.value), entries[0])
            ordered = [primary] + [e for e in entries if e is not primary]
            recs: list[Recording] = []
            labels: list[str] = []
            for e in ordered:
                try:
                    recs.append(self.load(e))
                    labels.append(e.label)
                except RecordingError as err:
                    self._warn(str(err))
                    if e is primary:  # the last episode stayed drawn (and played) under this one's name
                        self._clear_stage()
                        self.file_md.content = f"**Cannot show this recording:** {err}"
                        return
            signature = (tuple(e.path for e in ordered), self.compare_dd.value)
            if signature == self._shown and self.scenes:
                return
            self._shown = signature
            self.pause()
            for s in self.scenes:
                s.remove()
            self.scenes = build_scenes(
                self.server.scene,
                recs,
                labels,
                self.compare_dd.value,
                keyframes=int(self.keyframes_slider.value),
                layers=self.layers,
            )
            shown = "  \n".join(f"`{s.rec.path.name if s.rec.path else '?'}`" for s in self.scenes)
            self.file_md.content = shown
            centers = scene_centers(self.scenes)
            if centers != self._centers:
                self._centers = centers
                self._frame_cameras()
            tmax = max(s.rec.num_steps for s in self.scenes)
            self.step_slider.max = max(tmax, 1)
            if self.step_slider.value != 0:
                self.step_slider.value = 0  # triggers _on_step
            else:
                self._render(0)

    def _clear_stage(self) -> None:
        """No episode drawn: scenes removed, status empty, playback stopped at step 0."""
        self.pause()
        for s in self.scenes:
            s.remove()
        self.scenes, self._shown = [], None
        for txt in (self.time_txt, self.state_txt, self.outcome_txt, self.ferr_txt, self.clear_txt, self.collision_txt):
            txt.value = ""
        self.compare_md.content = ""
        self.step_slider.max = 1
        self.step_slider.value = 0

    def _frame_cameras(self) -> None:
        _set_initial_camera(self.server, self.scenes, PANEL)
        pos, look = field_camera(self._centers, self.scenes[0].rec.field_half, CAMERA_FOV, panel=PANEL)
        for client in self.server.get_clients().values():
            try:  # position first: viser's position setter moves look_at by the same offset
                client.camera.position = pos
                client.camera.look_at = look
            except Exception:  # a client that is going away
                pass

    # -- stepping -----------------------------------------------------------------------------------------

    @property
    def step(self) -> int:
        return int(self.step_slider.value)

    @property
    def num_steps(self) -> int:
        return max((s.rec.num_steps for s in self.scenes), default=0)

    def set_step(self, step: int) -> None:
        """Show recorded state ``step`` (as if the slider was moved there)."""
        self.step_slider.value = int(min(max(step, 0), self.num_steps))

    def _on_step(self, event: viser.GuiEvent) -> None:
        if event.client is not None:  # a user scrubbed: playback continues from there
            self._reanchor()
        self._render(self.step)

    def _render(self, step: int) -> None:
        with self._lock:
            for s in self.scenes:
                s.set_step(step)
            self._update_status(step)

    def _update_status(self, step: int) -> None:
        if not self.scenes:
            return
        s0 = self.scenes[0]
        rec = s0.rec
        t = min(step, rec.num_steps)
        # with several recordings the slider runs to the longest: show its step, not the first one's end
        longest = max(self.scenes, key=lambda sc: sc.rec.num_steps).rec
        shown = min(step, longest.num_steps)
        end = longest.time_at(longest.num_steps)
        self.time_txt.value = f"{longest.time_at(shown):.2f} s / {end:.2f} s (step {shown})"
        if s0.collision_active(t):
            state = "COLLISION"
        elif t >= rec.num_steps:
            state = f"ended: {rec.outcome}"
        else:
            state = "running"
        # with several recordings these rows are the primary one's (the table below has every method's): say so
        labels = self._labels() if len(self.scenes) > 1 else []
        who = f"{labels[0]}: " if labels else ""
        self.state_txt.value = who + state
        self.outcome_txt.value = f"{who}{rec.outcome} at t={float(rec.meta['time_s']):.2f} s"
        self.ferr_txt.value = f"{who}{float(rec.formation_error[t]):.3f}"
        self.clear_txt.value = f"{who}{float(rec.min_clearance[t]):.3f} m"
        self.collision_txt.value = who + describe_collision(rec)
        if len(self.scenes) > 1:
            rows = ["| method | outcome | form. err | min clear. |", "|---|---|---|---|"]
            for sc, lbl in zip(self.scenes, labels, strict=False):
                r = sc.rec
                tt = min(step, r.num_steps)
                flag = " (collided)" if sc.collision_active(tt) else ""
                # overlaid, a method is known only by its colour: viser draws a chip beside `#rrggbb` code
                chip = "`#{:02x}{:02x}{:02x}` ".format(*sc.color) if sc.color is not None else ""
                rows.append(
                    f"| {chip}{lbl} | {r.outcome}{flag} | {r.formation_error[tt]:.3f} | {r.min_clearance[tt]:.3f} m |"
                )
            self.compare_md.content = "\n".join(rows)
        else:
            self.compare_md.content = ""

    def _labels(self) -> list[str]:
        entries = self.groups[self.current_key]
        by_path = {e.path: e.label for e in entries}
        return [by_path.get(s.rec.path, s.rec.method) if s.rec.path else s.rec.method for s in self.scenes]

    # -- playback -----------------------------------------------------------------------------------------

    @property
    def playing(self) -> bool:
        return self._playing

    @property
    def speed(self) -> float:
        return float(self.speed_dd.value.rstrip("x"))

    def _reanchor(self) -> None:
        self._anchor_step = self.step
        self._anchor_wall = time.monotonic()

    def play(self) -> None:
        with self._lock:
            if self.step >= self.num_steps:
                self.step_slider.value = 0
            self._reanchor()
            self._playing = True
            self.play_button.label = "Pause"
            self.play_button.icon = viser.Icon.PLAYER_PAUSE
        self._wake.set()

    def pause(self) -> None:
        with self._lock:
            self._playing = False
            self.play_button.label = "Play"
            self.play_button.icon = viser.Icon.PLAYER_PLAY

    def toggle_play(self) -> None:
        if self._playing:
            self.pause()
        else:
            self.play()

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self._playing:
                self._wake.wait(0.25)
                self._wake.clear()
                continue
            try:
                self._tick()
            except Exception as err:  # never let the playback thread die silently
                self._warn(f"playback error: {type(err).__name__}: {err}")
                self._playing = False
            time.sleep(TICK_S)

    def _tick(self) -> None:
        with self._lock:
            if not self._playing or not self.scenes:
                return
            dt = self.scenes[0].rec.dt
            elapsed = (time.monotonic() - self._anchor_wall) * self.speed
            step = self._anchor_step + int(elapsed / dt)
            if step > self.num_steps:
                if self.loop_cb.value:
                    self._anchor_step, self._anchor_wall = 0, time.monotonic()
                    step = 0
                else:
                    step = self.num_steps
                    self.pause()
            if step != self.step:
                self.step_slider.value = step

    # -- layers, keyframes ------------------------------------------------------------------------------

    def set_layer(self, name: str, visible: bool) -> None:
        with self._lock:
            self.layers[name] = visible
            if self.layer_cbs[name].value != visible:
                self.layer_cbs[name].value = visible  # triggers this again, harmlessly
            for s in self.scenes:
                s.set_layer_visible(name, visible)

    def _on_keyframes(self) -> None:
        with self._lock:
            for s in self.scenes:
                s.set_keyframes(int(self.keyframes_slider.value))

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)


# -- command line ---------------------------------------------------------------------------------------


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m dashboards.viewer",
        description="Replay episode recordings in the browser (viser), or export one as a static HTML file.",
    )
    ap.add_argument("path", help="a recording (.npz), a run folder or a multirun folder of recordings")
    ap.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free port)")
    ap.add_argument("--export", metavar="OUT.html", help="write a self-contained HTML replay and exit")
    ap.add_argument("--scenario", help="scenario of the episode to show first (meta.scenario), in a multirun folder")
    ap.add_argument("--episode", type=int, help="episode id to show first (meta.episode)")
    ap.add_argument("--seed", type=int, help="seed of the episode to show first (meta.seed)")
    ap.add_argument("--method", help="method to show first (meta.method)")
    ap.add_argument("--compare", choices=("single", "overlay", "side"), default="single")
    ap.add_argument("--keyframes", type=int, default=5, help="number of formation keyframes (default 5)")
    return ap.parse_args(argv)


def _pick(
    groups: OrderedDict[tuple[str, int, int], list[Entry]], episode: int | None, seed: int | None,
    scenario: str | None = None,
) -> tuple[str, int, int]:
    for key in groups:
        if ((scenario is None or key[0] == scenario) and (episode is None or key[1] == episode)
                and (seed is None or key[2] == seed)):
            return key
    want = ", ".join(f"{k}={v}" for k, v in (("scenario", scenario), ("episode", episode), ("seed", seed))
                     if v is not None)
    have = ", ".join(sorted({k[0] for k in groups}))
    here = [k for k in groups if scenario is None or k[0] == scenario]
    if not here:
        raise ViewerError(f"no recording with {want} (scenarios here: {have})")

    def first(values: set[int]) -> str:  # what there is to ask for instead, the first 20
        shown = sorted(values)
        return ", ".join(map(str, shown[:20])) + (", ..." if len(shown) > 20 else "")

    raise ViewerError(f"no recording with {want} (scenarios here: {have}; episodes: {first({k[1] for k in here})}; "
                      f"seeds: {first({k[2] for k in here})})")


def _method_label(entries: list[Entry], method: str | None) -> str | None:
    if method is None:
        return None
    for e in entries:
        if e.label == method or e.meta["method"] == method:
            return e.label
    raise ViewerError(f"no recording of method {method!r} for this episode ({', '.join(e.label for e in entries)})")


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    warn: Callable[[str], None] = lambda msg: print(f"viewer: {msg}", file=sys.stderr)  # noqa: E731
    mode = "side by side" if args.compare == "side" else args.compare
    server: viser.ViserServer | None = None
    try:
        src = Path(args.path)
        paths = find_recordings(src)
        if src.is_file():
            rec = load_recording(src)  # a single file: validate it completely up front
            groups = index_recordings(paths)
        else:
            groups = index_recordings(paths, warn=warn)
        key = _pick(groups, args.episode, args.seed, args.scenario)
        method = _method_label(groups[key], args.method)
        entries = groups[key]
        primary = next((e for e in entries if e.label == method), entries[0])
        ordered = [primary] + [e for e in entries if e is not primary]
        # Validate what is shown first, so a broken file fails here with one line, not in the browser.
        recs = [load_recording(e.path) for e in (ordered if mode != "single" else ordered[:1])]
        if src.is_file():
            recs = [rec]
        if args.keyframes < 0:
            raise ViewerError("--keyframes must be >= 0")
        if args.export:
            out = export_html(
                recs,
                args.export,
                labels=[e.label for e in ordered][: len(recs)],
                mode=mode,
                keyframes=args.keyframes,
            )
            shown = ", ".join(episode_title(r, lbl) for r, lbl in zip(recs, [e.label for e in ordered], strict=False))
            print(f"viewer: wrote {out} ({out.stat().st_size / 1e6:.1f} MB; {shown}); open it in a browser, no server "
                  "needed")
            return 0
        if not 0 <= args.port <= 65535:
            raise ViewerError(f"invalid port {args.port}")
        server = make_server(args.host, args.port)
        viewer = ReplayViewer(
            server,
            groups,
            keyframes=args.keyframes,
            initial_key=key,
            initial_method=primary.label,
            initial_mode=mode,
            warn=warn,
        )
    except (RecordingError, ViewerError) as err:
        if server is not None:
            with _quiet_stdout():
                server.stop()
        print(f"viewer: error: {err}", file=sys.stderr)
        return 2
    host = args.host if args.host not in ("0.0.0.0", "::") else socket.gethostname()
    n = sum(len(v) for v in groups.values())
    print(
        f"viewer: serving {n} recording(s), {len(groups)} episode(s) at http://{host}:{server.get_port()}/"
        " (Ctrl+C to stop)",
        flush=True,
    )
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
        stop_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
