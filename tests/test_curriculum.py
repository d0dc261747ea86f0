"""The density curriculum on hand-made episodes: which results gate a switch, when it switches, what it assigns."""

from __future__ import annotations

import pytest
import torch

from formation.policies.curriculum import DensityCurriculum


class CountsEnv:
    """Stands in for FormationEnv: remembers the obstacle counts the curriculum sets for each world."""

    def __init__(self) -> None:
        self.dynamic: torch.Tensor | None = None
        self.static: torch.Tensor | None = None

    def set_obstacle_counts(self, dynamic: torch.Tensor, static: torch.Tensor) -> None:
        self.dynamic, self.static = dynamic.clone(), static.clone()


def T(*flags: int) -> torch.Tensor:
    return torch.tensor(flags, dtype=torch.bool)


def test_only_episodes_played_at_the_current_stage_gate_the_switch() -> None:
    env = CountsEnv()
    cur = DensityCurriculum([(0, 0), (5, 2), (10, 3)], num_worlds=3, threshold=0.75, min_episodes=4, window=10,
                            replay=0.0)
    cur.start(env)
    assert env.dynamic.tolist() == [0, 0, 0] and cur.counts() == (0, 0)
    cur.record(T(1, 1, 0), T(1, 1, 0))
    assert not cur.maybe_advance(env)  # 2 episodes < min_episodes
    cur.record(T(1, 0, 1), T(1, 0, 0))
    assert cur.success_rate == pytest.approx(3 / 4) and cur.maybe_advance(env)  # 3 of 4 >= 0.75
    assert cur.stage == 1 and env.dynamic.tolist() == [5, 5, 5] and env.static.tolist() == [2, 2, 2]
    assert cur.results == type(cur.results)()  # the new stage starts its own count
    # the episodes still running were started at stage 0: their results do not count for stage 1
    cur.record(T(1, 1, 1), T(1, 1, 1))
    assert len(cur.results) == 0
    # the next ones were assigned stage 1 at their reset, so they count
    cur.record(T(1, 1, 0), T(0, 0, 0))
    cur.record(T(1, 1, 1), T(1, 0, 1))
    assert list(cur.results) == [0.0, 0.0, 1.0, 0.0, 1.0] and not cur.maybe_advance(env)  # 40 % < 75 %
    # a restored checkpoint keeps the stage (clamped to the list) and the results window
    again = DensityCurriculum([(0, 0), (5, 2)], num_worlds=3)
    again.load_state_dict({**cur.state_dict(), "stage": 7})
    assert again.stage == 1 and list(again.results) == list(cur.results)


def test_the_last_stage_never_advances_and_replay_draws_earlier_stages() -> None:
    env = CountsEnv()
    cur = DensityCurriculum([(0, 0), (5, 2)], num_worlds=2000, threshold=0.5, min_episodes=1, replay=0.25, seed=3)
    cur.start(env)
    cur.record(torch.ones(2000, dtype=torch.bool), torch.ones(2000, dtype=torch.bool))
    assert cur.maybe_advance(env) and cur.final
    back = (env.dynamic == 0).float().mean().item()  # worlds replaying stage 0
    assert 0.22 < back < 0.28 and set(env.dynamic.tolist()) == {0, 5}
    assert ((env.dynamic == 5) == (env.static == 2)).all()  # a world's two counts come from one stage
    cur.record(torch.ones(2000, dtype=torch.bool), torch.ones(2000, dtype=torch.bool))
    assert not cur.maybe_advance(env) and cur.stage == 1
