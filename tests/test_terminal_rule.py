"""benchmarks/terminal_rule.py: near its slot an agent takes the allowed move that ends nearest it; elsewhere,
and where every move is masked, the policy decides."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from formation.env.config import action_table

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("terminal_rule", ROOT / "benchmarks" / "terminal_rule.py")
terminal_rule = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(terminal_rule)


class Stub:
    name, max_entities, edge_mask, shield = "stub", 8, None, None

    def act(self, obs):
        return torch.full(obs["own"].shape[:2], 39)  # the policy's own choice: full speed, 315 degrees

    def reset(self, done_mask=None):
        pass


def _obs(*worlds):
    """Observations of len(worlds) worlds, each a list of the agents' (slot - position)."""
    b, n = len(worlds), len(worlds[0])
    own = torch.zeros(b, n, 6)
    own[..., :2] = torch.tensor(worlds)
    return {"own": own, "entities": torch.zeros(b, n, 8, 4), "entity_count": torch.zeros(b, n, dtype=torch.long),
            "entity_kind": torch.zeros(b, n, 8, dtype=torch.long)}


def test_near_the_slot_the_move_that_ends_on_it(monkeypatch: pytest.MonkeyPatch):
    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    rule = terminal_rule.TerminalRule(Stub(), table, dt=0.1, radius=0.5)
    # 5 cm east of the slot: 0.5 m/s east (speed 2 of 5, direction 0) ends on it; at the slot: standing
    # (speed 0, the first of its 8 equal entries); 0.5 m away (the radius counts): 1 m/s towards it; 2 m away:
    # the policy's move. Two worlds: rows stay with their agents.
    a = rule.act(_obs([[0.05, 0.0], [0.0, 0.0], [2.0, 0.0]], [[0.0, 0.5], [0.0, -2.0], [-0.05, 0.0]]))
    assert a.tolist() == [[2 * 8 + 0, 0, 39], [4 * 8 + 2, 39, 2 * 8 + 4]]
    # the masks count: with 0.5 and 0.75 m/s east unavailable, the nearest allowed end is 0.25 m/s east
    # (0.025 m left; the diagonals leave 0.037 m, standing 0.05 m); with every move unavailable, the policy's
    stub = Stub()
    stub.shield = object()
    bad = torch.zeros(2, 40, dtype=torch.bool)
    bad[0, [16, 24]] = True
    bad[1] = True

    def unavailable(entities, kinds, edge, shield):
        assert entities.shape == (2, 8, 4) and kinds.shape == (2, 8) and shield is stub.shield
        return bad

    monkeypatch.setattr(terminal_rule, "unavailable_moves", unavailable)
    a = terminal_rule.TerminalRule(stub, table, dt=0.1, radius=0.5).act(_obs([[0.05, 0.0], [0.05, 0.0]]))
    assert a.tolist() == [[1 * 8 + 0, 39]]


def test_the_evaluation_seed_is_refused(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000,0"])
    with pytest.raises(SystemExit, match="0 is the evaluation seed"):
        terminal_rule.main()
