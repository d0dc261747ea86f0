"""benchmarks/wall_time_curve.py: the minutes it puts on each checkpoint, and a short run end to end."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pandas as pd
import pytest
from _benchmarks import load_benchmark

from formation.policies.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "formation" / "policies" / "shipped"


def _module():
    return load_benchmark("wall_time_curve")


def test_a_distilled_checkpoint_counts_its_teachers_run_and_its_distillation() -> None:
    curve = _module()
    ours = curve.training_clock(load_checkpoint(SHIPPED / "ours.pt"))
    assert "round" not in ours and ours["iteration"] == 4615 and math.isclose(ours["minutes"], 299.8, abs_tol=0.1)
    fast_ckpt = load_checkpoint(SHIPPED / "ours_fast.pt")
    fast = curve.training_clock(fast_ckpt)
    teacher, distilled = fast_ckpt["wall_time_s"] / 60, fast_ckpt["distill"]["elapsed_minutes"]
    assert math.isclose(teacher, 20.40, abs_tol=0.005) and math.isclose(distilled, 33.21, abs_tol=0.005)
    assert fast["round"] == 23 and fast["iteration"] == 300 and math.isclose(fast["minutes"], teacher + distilled)
    # a student of a distilled teacher: the first run, the teacher's distillation, then its own
    chained = {"iteration": 246, "wall_time_s": 600.0, "distill": {"round": 3, "elapsed_minutes": 5.0,
                                                                    "earlier_minutes": 20.0}}
    assert math.isclose(curve.training_clock(chained)["minutes"], 35.0)


def test_a_short_curve_beside_an_earlier_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    curve = _module()
    earlier = tmp_path / "earlier.csv"
    pd.DataFrame([{"checkpoint": "a.pt", "iteration": 1, "world_steps": 0, "minutes": 10.0, "method": "ours",
                   "mask": "plain", "success": 0.5, "ci_low": 0.4, "ci_high": 0.6}]).to_csv(earlier, index=False)
    out = tmp_path / "curve.png"
    monkeypatch.setattr(sys, "argv", ["wall_time_curve.py", str(SHIPPED / "ours_fast.pt"), "--out", str(out),
                                      "--episodes", "3", "--compare", str(earlier), "--compare-label", "recipe",
                                      "--label", "fast"])
    curve.main()
    table = pd.read_csv(out.with_suffix(".csv"))
    assert out.stat().st_size > 0 and len(table) == 1 and table["round"].tolist() == [23]
    assert math.isclose(table["minutes"][0], curve.training_clock(load_checkpoint(SHIPPED / "ours_fast.pt"))["minutes"])
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    monkeypatch.setattr(sys, "argv", ["wall_time_curve.py", "x.pt", "--out", str(out), "--compare", str(bad)])
    with pytest.raises(SystemExit):
        curve.main()
