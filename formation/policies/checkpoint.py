"""Checkpoints: atomic writes, ``weights_only`` loads, and a clear network-size check."""

from __future__ import annotations

import hashlib
import io
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

FORMAT = "formation-mappo-v1"
SIZE_KEYS = (
    "encoder",
    "encoder_hidden",
    "hidden_dims",
    "critic_hidden_dims",
    "num_agents",
    "max_entities",
    "frame",
    "relative_velocity",
    "approach_features",
    "shared_actor",
)
# The sizes that a policy can grow in without changing what it computes (models.widen_actor_state).
WIDTH_KEYS = ("encoder_hidden", "hidden_dims")
# Keys added after checkpoints were shipped: a checkpoint without one was trained with this value.
SIZE_DEFAULTS = {"approach_features": False, "shared_actor": True}


class Interrupted(Exception):
    """A run that SIGTERM stopped after checkpointing its step: not finished, so run.py exits 143 (128 + SIGTERM)
    and ``train && evaluate`` chains stop; ``path`` holds the step, ``resume`` is the override that continues."""

    def __init__(self, path: Path, resume: str) -> None:
        super().__init__(f"stopped by SIGTERM; {path} holds the last completed step: continue with {resume}")
        self.path, self.resume = path, resume


class CheckpointMismatchError(ValueError):
    """A checkpoint's network sizes differ from the configured ones."""


def write_atomically(path: str | Path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` into a temporary file in ``path``'s folder, then ``os.replace`` it onto ``path``: a kill
    leaves the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    for stale in path.parent.glob(f".{path.name}.tmp*"):  # a kill -9 mid-write skips the cleanup below
        pid = stale.name.rpartition(".tmp")[2]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            stale.unlink(missing_ok=True)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:  # a failed write (disk full, an exception in write) leaves no temporary file behind
        tmp.unlink(missing_ok=True)
        raise
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (:func:`write_atomically`)."""
    return write_atomically(path, lambda tmp: torch.save({"format": FORMAT, **payload}, tmp))


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (tensors and plain containers only)."""
    return read_checkpoint(path, map_location)[0]


def read_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[dict[str, Any], str]:
    """:func:`load_checkpoint` and the SHA-256 of the very bytes it loaded (read once: a training run that replaces
    ``last.pt`` meanwhile cannot give the digest of other weights), for results.json's provenance."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    data = path.read_bytes()
    try:
        with warnings.catch_warnings():  # torch warns before it fails on a TorchScript archive
            warnings.simplefilter("ignore")
            ckpt = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file: truncated, an export, text, another pickle
        # torch's own message suggests weights_only=False for some of these, which would run the file's code: not
        # passed on
        if "TorchScript" in str(err):
            why = "a TorchScript export (mode=export's policy.pt is for formation.runtime; give a training " \
                  "checkpoint such as <run>/last.pt)"
        else:
            why = f"truncated, not a torch file, or holding more than tensors and plain data ({type(err).__name__})"
        raise ValueError(f"{path} is not a formation training checkpoint: weights_only torch.load cannot read "
                         f"it, {why}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a formation training checkpoint (format {FORMAT})")
    return ckpt, hashlib.sha256(data).hexdigest()


def check_network(
    ckpt: dict[str, Any], spec: dict[str, Any], path: str | Path = "checkpoint", keys=SIZE_KEYS
) -> None:
    """Raise :class:`CheckpointMismatchError` with one line naming every differing size."""
    saved = {**SIZE_DEFAULTS, **ckpt.get("network", {})}
    spec = {**SIZE_DEFAULTS, **spec}
    differ = [k for k in keys if saved.get(k) != spec.get(k)]
    diff = [f"{k}={saved.get(k)!r} (config {spec.get(k)!r})" for k in differ]
    if diff:
        # the sizes come from network= (K too, network.max_entities), the team size from env.num_agents, the
        # encoder from the method (ours: lstm, mappo: nearest)
        fix = [f"env.num_agents={saved.get('num_agents')!r}"] if "num_agents" in differ else []
        fix += [f"a method with encoder {saved.get('encoder')!r} (ours and its variants: lstm; mappo: nearest)"] \
            if "encoder" in differ else []
        fix += [f"network.shared_actor={str(saved.get('shared_actor')).lower()}"] if "shared_actor" in differ else []
        fix += ["the matching network= config"] if set(differ) - {"num_agents", "encoder", "shared_actor"} else []
        raise CheckpointMismatchError(
            f"checkpoint {path} has a different network: " + ", ".join(diff) + "; use " + " and ".join(fix)
        )
