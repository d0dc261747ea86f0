"""Episode recordings: the plain-data ``.npz`` format the evaluation writes and the viewer replays.

The format is specified in ``docs/CONTRACTS.md`` ("Episode recordings"). Everything is a numpy array;
``meta`` is a 0-d unicode array holding JSON, so files load with ``allow_pickle=False``.

``write_recording`` validates with the same rules as ``load_recording`` before anything is written, so a
recording that was written can always be replayed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ARRAY_KEYS",
    "OUTCOMES",
    "Recording",
    "RecordingError",
    "find_recordings",
    "load_recording",
    "read_meta",
    "validate_meta",
    "write_recording",
]

OUTCOMES = ("success", "collision_agent", "collision_dynamic", "collision_static", "out_of_bounds", "timeout")
OTHER_KINDS = ("agent", "dynamic", "static")

# key -> (dtype kind: "f" float32 / "b" bool, shape spec with symbols T1 = T+1, N, M)
ARRAY_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "agent_pos": ("f", ("T1", "N", 2)),
    "agent_vel": ("f", ("T1", "N", 2)),
    "obstacle_pos": ("f", ("T1", "M", 2)),
    "obstacle_vel": ("f", ("T1", "M", 2)),
    "obstacle_static": ("b", ("M",)),
    "goals": ("f", ("N", 2)),
    "formation_error": ("f", ("T1",)),
    "min_clearance": ("f", ("T1",)),
}
ARRAY_KEYS = tuple(ARRAY_SPEC)
META_REQUIRED = (
    "method",
    "scenario",
    "seed",
    "episode",
    "dt",
    "agent_radius",
    "obstacle_radius",
    "bound",
    "field_half",
    "offsets",
    "outcome",
    "time_s",
    "collision",
)


class RecordingError(Exception):
    """A recording is missing, unreadable or does not follow the contract. ``str(err)`` is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """One validated episode. Arrays have the dtypes of the contract (float32, bool)."""

    path: Path | None
    agent_pos: np.ndarray  # [T+1, N, 2]
    agent_vel: np.ndarray  # [T+1, N, 2]
    obstacle_pos: np.ndarray  # [T+1, M, 2]
    obstacle_vel: np.ndarray  # [T+1, M, 2]
    obstacle_static: np.ndarray  # [M] bool
    goals: np.ndarray  # [N, 2]
    formation_error: np.ndarray  # [T+1]
    min_clearance: np.ndarray  # [T+1]
    meta: dict[str, Any]

    @property
    def num_steps(self) -> int:
        """T: the number of steps (the arrays hold T+1 states)."""
        return int(self.agent_pos.shape[0]) - 1

    @property
    def num_agents(self) -> int:
        return int(self.agent_pos.shape[1])

    @property
    def num_obstacles(self) -> int:
        return int(self.obstacle_pos.shape[1])

    @property
    def method(self) -> str:
        return str(self.meta["method"])

    @property
    def scenario(self) -> str:
        return str(self.meta["scenario"])

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def episode(self) -> int:
        return int(self.meta["episode"])

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    @property
    def outcome(self) -> str:
        return str(self.meta["outcome"])

    @property
    def collision(self) -> dict[str, Any] | None:
        return self.meta["collision"]

    @property
    def agent_radius(self) -> float:
        return float(self.meta["agent_radius"])

    @property
    def obstacle_radius(self) -> float:
        return float(self.meta["obstacle_radius"])

    @property
    def field_half(self) -> float:
        return float(self.meta["field_half"])

    @property
    def offsets(self) -> np.ndarray:
        return np.asarray(self.meta["offsets"], dtype=np.float32).reshape(-1, 2)

    def time_at(self, step: int) -> float:
        return float(step) * self.dt

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ARRAY_KEYS}


def _name(path: Path | str | None) -> str:
    return str(path) if path is not None else "<recording>"


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(float(x))


def validate_meta(meta: Any, where: str = "<recording>", num_agents: int | None = None) -> dict[str, Any]:
    """Check the meta dictionary of a recording; returns it (JSON-normalised) or raises RecordingError."""
    if not isinstance(meta, Mapping):
        raise RecordingError(f"{where}: meta must be a JSON object, got {type(meta).__name__}")
    meta = dict(meta)
    missing = [k for k in META_REQUIRED if k not in meta]
    if missing:
        raise RecordingError(f"{where}: meta lacks key(s) {', '.join(missing)}")
    for key in ("method", "scenario"):
        if not isinstance(meta[key], str) or not meta[key]:
            raise RecordingError(f"{where}: meta.{key} must be a non-empty string")
    for key in ("seed", "episode"):
        if not isinstance(meta[key], int) or isinstance(meta[key], bool):
            raise RecordingError(f"{where}: meta.{key} must be an integer, got {meta[key]!r}")
    for key in ("dt", "agent_radius", "obstacle_radius", "bound", "field_half"):
        if not _is_number(meta[key]) or float(meta[key]) <= 0:
            raise RecordingError(f"{where}: meta.{key} must be a positive number, got {meta[key]!r}")
    if not _is_number(meta["time_s"]) or float(meta["time_s"]) < 0:
        raise RecordingError(f"{where}: meta.time_s must be a non-negative number, got {meta['time_s']!r}")
    if meta["outcome"] not in OUTCOMES:
        raise RecordingError(f"{where}: meta.outcome {meta['outcome']!r} is not one of {', '.join(OUTCOMES)}")
    try:
        offsets = np.asarray(meta["offsets"], dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(f"{where}: meta.offsets must be a list of [x, y] pairs") from None
    if offsets.ndim != 2 or offsets.shape[1] != 2 or not np.all(np.isfinite(offsets)):
        raise RecordingError(f"{where}: meta.offsets must be a list of finite [x, y] pairs")
    if num_agents is not None and offsets.shape[0] != num_agents:
        raise RecordingError(f"{where}: meta.offsets has {offsets.shape[0]} rows for {num_agents} agents")
    col = meta["collision"]
    if col is not None:
        keys = ("step", "agent", "other_kind", "other")
        if not isinstance(col, Mapping) or any(k not in col for k in keys):
            raise RecordingError(
                f"{where}: meta.collision must be null or {{step, agent, other_kind, other}}, got {col!r}"
            )
        for key in ("step", "agent", "other"):
            if not isinstance(col[key], int) or isinstance(col[key], bool) or col[key] < 0:
                raise RecordingError(f"{where}: meta.collision.{key} must be a non-negative integer")
        if col["other_kind"] not in OTHER_KINDS:
            kinds = ", ".join(OTHER_KINDS)
            raise RecordingError(f"{where}: meta.collision.other_kind must be one of {kinds}")
        meta["collision"] = dict(col)
    return meta


def _parse_meta(raw: np.ndarray, where: str) -> dict[str, Any]:
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise RecordingError(
            f"{where}: 'meta' must be a 0-d unicode array holding JSON, got dtype {raw.dtype} shape {list(raw.shape)}"
        )
    try:
        meta = json.loads(str(raw[()]))
    except json.JSONDecodeError as err:
        raise RecordingError(f"{where}: 'meta' is not valid JSON ({err.msg} at char {err.pos})") from None
    return meta


def _check_arrays(arrays: Mapping[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise RecordingError(f"{where}: missing array(s) {', '.join(missing)}")
    dims: dict[str, int] = {}
    out: dict[str, np.ndarray] = {}
    for key, (kind, spec) in ARRAY_SPEC.items():
        arr = np.asarray(arrays[key])
        if kind == "f":
            if arr.dtype.kind not in "fiu" or arr.dtype == np.bool_:
                raise RecordingError(f"{where}: '{key}' must be float32, got dtype {arr.dtype}")
        elif arr.dtype != np.bool_:
            if arr.dtype.kind in "iu" and arr.size and np.isin(arr, (0, 1)).all():
                arr = arr.astype(np.bool_)
            elif arr.dtype.kind in "iu" and not arr.size:
                arr = arr.astype(np.bool_)
            else:
                raise RecordingError(f"{where}: '{key}' must be bool, got dtype {arr.dtype}")
        if arr.ndim != len(spec):
            shape_txt = "[" + ", ".join(str(s).replace("T1", "T+1") for s in spec) + "]"
            raise RecordingError(f"{where}: '{key}' must have shape {shape_txt}, got {list(arr.shape)}")
        for axis, sym in enumerate(spec):
            size = int(arr.shape[axis])
            if isinstance(sym, int):
                if size != sym:
                    raise RecordingError(f"{where}: '{key}' axis {axis} must have size {sym}, got {size}")
            elif sym in dims and dims[sym] != size:
                label = {"T1": "T+1 (states)", "N": "N (agents)", "M": "M (obstacles)"}[sym]
                raise RecordingError(f"{where}: '{key}' has {size} along {label}, other arrays have {dims[sym]}")
            else:
                dims[sym] = size
        out[key] = arr.astype(np.float32, copy=False) if kind == "f" else arr
    if dims["T1"] < 1:
        raise RecordingError(f"{where}: recording has no states (T+1 = 0)")
    if dims["N"] < 1:
        raise RecordingError(f"{where}: recording has no agents (N = 0)")
    for key in ("agent_pos", "agent_vel", "goals", "formation_error", "min_clearance"):
        if not np.all(np.isfinite(out[key])):
            raise RecordingError(f"{where}: '{key}' contains NaN or infinite values")
    # Obstacle arrays may hold NaN for obstacles that are not present at a step (drawn hidden).
    if np.isinf(out["obstacle_pos"]).any() or np.isinf(out["obstacle_vel"]).any():
        raise RecordingError(f"{where}: obstacle arrays contain infinite values")
    return out


def _check_collision(meta: dict[str, Any], n: int, m: int, t: int, where: str) -> None:
    col = meta["collision"]
    if col is None:
        return
    if col["step"] > t:
        raise RecordingError(f"{where}: meta.collision.step {col['step']} is past the last step {t}")
    if col["agent"] >= n:
        raise RecordingError(f"{where}: meta.collision.agent {col['agent']} is not one of {n} agents")
    limit = n if col["other_kind"] == "agent" else m
    if col["other"] >= limit:
        raise RecordingError(
            f"{where}: meta.collision.other {col['other']} is out of range for kind {col['other_kind']!r}"
        )


def _build(arrays: Mapping[str, np.ndarray], meta: Any, path: Path | None, where: str) -> Recording:
    arrs = _check_arrays(arrays, where)
    n = int(arrs["agent_pos"].shape[1])
    m = int(arrs["obstacle_pos"].shape[1])
    t = int(arrs["agent_pos"].shape[0]) - 1
    meta = validate_meta(meta, where, num_agents=n)
    _check_collision(meta, n, m, t, where)
    return Recording(path=path, meta=meta, **arrs)


def _check_magic(p: Path, where: str) -> None:
    try:
        with open(p, "rb") as fh:
            head = fh.read(6)
    except PermissionError:
        raise RecordingError(f"{where}: permission denied") from None
    except OSError as err:
        raise RecordingError(f"{where}: cannot read ({err.strerror or type(err).__name__})") from None
    if not head:
        raise RecordingError(f"{where}: empty file")
    if head.startswith(b"\x93NUMPY"):
        raise RecordingError(f"{where}: a single .npy array, not an .npz recording")
    if not head.startswith(b"PK"):
        raise RecordingError(f"{where}: not an .npz recording (no zip header)")


def _read_error(err: BaseException, where: str) -> RecordingError:
    kind = type(err).__name__
    lines = str(err).splitlines()
    detail = lines[0] if lines else kind
    if "pickle" in detail.lower():
        return RecordingError(f"{where}: holds object arrays that need pickle (refused; plain arrays only)")
    if isinstance(err, PermissionError):
        return RecordingError(f"{where}: permission denied")
    return RecordingError(f"{where}: unreadable or truncated .npz ({kind}: {detail})")


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Load and validate one ``.npz`` recording; raises RecordingError with a one-line message."""
    p = Path(path)
    where = _name(p)
    if not p.exists():
        raise RecordingError(f"{where}: no such file")
    if not p.is_file():
        raise RecordingError(f"{where}: not a file")
    _check_magic(p, where)
    try:
        with np.load(p, allow_pickle=False) as npz:
            names = set(npz.files)
            missing = [k for k in (*ARRAY_KEYS, "meta") if k not in names]
            if missing:
                raise RecordingError(f"{where}: missing array(s) {', '.join(missing)}")
            arrays = {k: npz[k] for k in ARRAY_KEYS}
            raw_meta = npz["meta"]
    except RecordingError:
        raise
    except Exception as err:  # numpy/zipfile/zlib raise many types for damaged files
        raise _read_error(err, where) from None
    meta = _parse_meta(raw_meta, where)
    return _build(arrays, meta, p, where)


def read_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check only the ``meta`` of a recording (cheap: for indexing a folder of recordings)."""
    p = Path(path)
    where = _name(p)
    if not p.is_file():
        raise RecordingError(f"{where}: no such file")
    _check_magic(p, where)
    try:
        with np.load(p, allow_pickle=False) as npz:
            if "meta" not in npz.files:
                raise RecordingError(f"{where}: missing array(s) meta")
            raw = npz["meta"]
    except RecordingError:
        raise
    except Exception as err:
        raise _read_error(err, where) from None
    return validate_meta(_parse_meta(raw, where), where)


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays in meta (e.g. a seed that is an np.int64) become plain JSON values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_recording(
    path: str | os.PathLike[str], *, meta: Mapping[str, Any], **arrays: np.ndarray | Iterable[Any]
) -> Path:
    """Validate and write one recording (compressed ``.npz``, atomically). Returns the path written.

    ``arrays`` are the contract's arrays (``agent_pos``, ``agent_vel``, ``obstacle_pos``, ``obstacle_vel``,
    ``obstacle_static``, ``goals``, ``formation_error``, ``min_clearance``); torch tensors are accepted too.
    Raises RecordingError (nothing written) when they or ``meta`` do not follow the contract.
    """
    p = Path(path)
    where = _name(p)
    extra = sorted(set(arrays) - set(ARRAY_KEYS))
    if extra:
        raise RecordingError(f"{where}: unknown array(s) {', '.join(extra)}")
    np_arrays: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        if hasattr(value, "detach"):  # torch tensor
            value = value.detach().cpu().numpy()  # type: ignore[union-attr]
        np_arrays[key] = np.asarray(value)
    try:
        meta_json = json.dumps(dict(meta), allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as err:
        raise RecordingError(f"{where}: meta is not JSON-serialisable ({err})") from None
    rec = _build(np_arrays, json.loads(meta_json), p, where)
    payload: dict[str, np.ndarray] = dict(rec.arrays())
    payload["meta"] = np.array(json.dumps(rec.meta, allow_nan=False), dtype=np.str_)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        os.fchmod(fd, shareable_mode())
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **payload)  # type: ignore[arg-type]
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def shareable_mode() -> int:
    """The mode a plain open() would give a new file (0o666 less the umask): mkstemp makes its files 0o600, which
    kept recordings and exported pages from collaborators on a shared machine."""
    try:  # Linux states it; setting and restoring the umask would race with other threads' file creation
        line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith("Umask:"))
        mask = int(line.split()[1], 8)
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0)
        os.umask(mask)
    return 0o666 & ~mask


def _recorded_none(folder: Path) -> bool:
    """Whether every run under ``folder`` says (its .hydra/config.yaml) that it recorded no episode."""
    import yaml

    configs = list(folder.rglob(".hydra/config.yaml"))
    try:
        return bool(configs) and all((yaml.safe_load(c.read_text()) or {}).get("eval", {}).get("record") == 0
                                     for c in configs)
    except (OSError, yaml.YAMLError, AttributeError):
        return False


def find_recordings(path: str | os.PathLike[str]) -> list[Path]:
    """The ``.npz`` files of a recording file, a run folder or a multirun folder (recursively), sorted."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{_name(p)}: no such file or folder")
    if p.is_file():
        return [p]
    found = sorted(q for q in p.rglob("*.npz") if q.is_file())
    if not found:
        why, has_results = "", any(p.rglob("results.json"))
        if (p / "run.log").is_file() and not has_results:
            why = " (and no results.json: a run that failed or was refused; its error was printed where it ran)"
        elif has_results and _recorded_none(p):
            why = " (its runs were made with eval.record=0: run again with eval.record=<episodes to keep>)"
        raise RecordingError(f"{_name(p)}: no recordings (*.npz) found in this folder{why}")
    return found
