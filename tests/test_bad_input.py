"""Bad input fails in one line naming the bad value (the checks a user audit found missing in session 26)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from formation.policies.checkpoint import load_checkpoint

SHIPPED = Path(__file__).resolve().parents[1] / "formation/policies/shipped/ours.pt"


def test_an_unreadable_checkpoint_is_one_line_without_torchs_unsafe_advice(tmp_path: Path) -> None:
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(SHIPPED.read_bytes()[:10000])
    text = tmp_path / "notes.pt"
    text.write_text("hello\n")
    script = tmp_path / "policy.pt"  # what mode=export writes beside the ONNX file
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), script)
    other = tmp_path / "other.pt"  # a torch file holding more than tensors and plain data
    torch.save({"format": "formation-mappo-v1", "x": torch.nn.Linear(2, 2)}, other)
    for path, why in ((truncated, "truncated"), (text, "truncated"), (other, "plain data"),
                      (script, "a TorchScript export")):
        with pytest.raises(ValueError, match="is not a formation training checkpoint") as err:
            load_checkpoint(path)
        message = str(err.value)
        assert str(path) in message and why in message and "\n" not in message
        assert "weights_only` set to `False`" not in message  # torch's advice would run the file's code
