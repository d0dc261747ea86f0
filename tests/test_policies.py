"""Learned-policy building blocks: categorical distribution, encoders, actor/critic, export."""

from __future__ import annotations

import math

import pytest
import torch
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from formation.env import CAUSES
from formation.policies.encoder import LSTMEncoder, NearestEncoder
from formation.policies.learned import LearnedPolicy
from formation.policies.models import (
    ACTOR_GROUPS,
    CategoricalDistribution,
    CentralCritic,
    build_actor,
    dummy_obs,
    network_spec,
)

SPEC = network_spec(
    {"encoder": "lstm", "encoder_hidden": 16, "hidden_dims": [32, 32, 32], "critic_hidden_dims": [32, 32]},
    num_agents=3,
    max_entities=6,
)


def _entities(m: int, k: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    count = torch.randint(0, k + 1, (m,), generator=gen)
    count[0], count[1] = 0, k
    ent = torch.randn(m, k, 4, generator=gen) * 3
    ent = ent * (torch.arange(k).view(1, k, 1) < count.view(m, 1, 1))  # right padding with zeros
    return ent, count


def test_categorical_matches_torch() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(64, 40, generator=gen) * 3
    dist = CategoricalDistribution(1)
    dist.update(logits)
    ref = torch.distributions.Categorical(logits=logits)
    actions = torch.randint(0, 40, (64,), generator=gen)
    assert torch.allclose(dist.log_prob(actions.float().unsqueeze(-1)), ref.log_prob(actions), atol=1e-5)
    assert torch.allclose(dist.log_prob(actions.float()), ref.log_prob(actions), atol=1e-5)
    assert torch.allclose(dist.entropy, ref.entropy(), atol=1e-5)
    other = torch.randn(64, 40, generator=gen)
    d2 = CategoricalDistribution(1)
    d2.update(other)
    kl_ref = torch.distributions.kl_divergence(ref, torch.distributions.Categorical(logits=other))
    assert torch.allclose(dist.kl_divergence(dist.params, d2.params), kl_ref, atol=1e-5)
    # samples: one float-coded index per row, distributed like the probabilities
    torch.manual_seed(0)
    dist.update(logits[:1].expand(20000, 40))
    s = dist.sample()
    assert s.shape == (20000, 1) and s.dtype == torch.float32
    freq = torch.bincount(s.long().squeeze(-1), minlength=40).float() / 20000
    assert (freq - ref.probs[0]).abs().max() < 0.02
    assert torch.equal(dist.deterministic_output(logits).squeeze(-1).long(), logits.argmax(-1))


def test_storage_keeps_one_index_per_row() -> None:
    """rsl-rl's storage has width env.num_actions = 1: stored actions equal the sampled ones."""
    obs = dummy_obs(3, 6, rows=5)
    actor = build_actor(SPEC)
    storage = RolloutStorage("rl", 5, 2, obs, [1])
    for _ in range(2):
        t = RolloutStorage.Transition()
        t.observations = obs
        t.actions = actor(obs, stochastic_output=True)
        t.values = torch.zeros(5, 1)
        t.actions_log_prob = actor.get_output_log_prob(t.actions)
        t.distribution_params = actor.output_distribution_params
        t.rewards, t.dones = torch.zeros(5), torch.zeros(5)
        storage.add_transition(t)
        assert torch.equal(storage.actions[storage.step - 1], t.actions)
    assert storage.actions.shape == (2, 5, 1)
    assert t.actions_log_prob.shape == (5,)


def test_lstm_encoder_padding_invariance() -> None:
    gen = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    enc = LSTMEncoder(hidden_size=16)
    ent, count = _entities(50, 6, gen)
    base = enc(ent, count)
    # more zero padding (another K) does not change anything
    wider = torch.cat([ent, torch.zeros(50, 5, 4)], dim=1)
    assert torch.allclose(enc(wider, count), base, atol=1e-6)
    # nor does garbage after the last valid entry, nor disabling the trim
    junk = ent + torch.randn(50, 6, 4, generator=gen) * (torch.arange(6).view(1, 6, 1) >= count.view(50, 1, 1))
    assert torch.allclose(enc(junk, count), base, atol=1e-6)
    enc.trim_padding = False
    assert torch.allclose(enc(ent, count), base, atol=1e-6)
    # equals running the LSTM on each row's exact sequence; count 0 gives zeros
    for m in range(10):
        c = int(count[m])
        if c == 0:
            assert torch.equal(base[m], torch.zeros(16))
        else:
            _, (h, _) = enc.lstm(enc.features(ent[m : m + 1, :c], None))
            assert torch.allclose(base[m], h[0, 0], atol=1e-5)
    # bf16 autocast stays close to fp32
    enc.bf16 = True
    assert (enc(ent, count) - base).abs().max() < 0.05


def test_bf16_falls_back_to_fp32_where_the_cpu_cannot_run_it(monkeypatch) -> None:
    """network.bf16 on a CPU whose oneDNN has no bf16 LSTM (AVX2-only): the encoder runs in fp32, the same
    numbers as with bf16 off, instead of failing with "could not create a primitive descriptor"."""
    from formation.policies import encoder as encoder_module

    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    enc = LSTMEncoder(hidden_size=16)
    ent, count = _entities(30, 6, gen)
    base = enc(ent, count)
    monkeypatch.setitem(encoder_module._BF16_LSTM, "cpu", False)
    enc.bf16 = True
    assert torch.equal(enc(ent, count), base)
    monkeypatch.delitem(encoder_module._BF16_LSTM, "cpu")
    with torch.inference_mode():  # the probe itself needs autograd; it must work inside evaluation too
        supported = encoder_module.bf16_lstm_supported("cpu")
    assert (enc(ent, count) - base).abs().max() < (0.05 if supported else 1e-9)


def test_nearest_encoder() -> None:
    gen = torch.Generator().manual_seed(2)
    ent, count = _entities(20, 5, gen)
    enc = NearestEncoder(position_scale=1.0, velocity_scale=1.0)
    out = enc(ent, count)
    for m in range(20):
        c = int(count[m])
        want = torch.zeros(4) if c == 0 else ent[m, c - 1]
        assert torch.allclose(out[m], want)
    assert torch.allclose(enc(torch.cat([ent, torch.zeros(20, 3, 4)], 1), count), out)


def test_approach_features_known_answers() -> None:
    enc = NearestEncoder(position_scale=1.0, velocity_scale=1.0, relative_velocity=True, approach_features=True)
    own_v = torch.tensor([[0.5, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    ent = torch.tensor([
        [[2.0, 0.0, -0.5, 0.0]],   # head-on: closing at 1 m/s from 2 m -> meets in 2 s, miss 0
        [[3.0, 4.0, 0.0, 0.0]],    # at rest: no approach, miss = current distance 5
        [[2.0, 1.0, -1.0, 0.0]],   # passes 1 m to the side after 2 s
        [[2.0, 0.0, 1.0, 0.0]],    # receding: t* = 0, miss = 2
    ])
    out = enc(ent, torch.ones(4, dtype=torch.long), own_v)
    from formation.policies.encoder import APPROACH_HORIZON as H
    assert torch.allclose(out[:, 4] * H, torch.tensor([2.0, 0.0, 2.0, 0.0]), atol=1e-6)
    assert torch.allclose(out[:, 5], torch.tensor([0.0, 5.0, 1.0, 2.0]), atol=1e-6)
    assert torch.allclose(out[0, :4], torch.tensor([2.0, 0.0, -1.0, 0.0]))  # relative velocity as before
    far = enc(torch.tensor([[[100.0, 0.0, -1.0, 0.0]]]), torch.ones(1, dtype=torch.long), own_v[1:2])
    assert far[0, 4] == 1.0  # clipped at the horizon
    # rotation-invariant: the same scene turned by any angle gives the same two features
    gen = torch.Generator().manual_seed(5)
    ent, count = _entities(30, 5, gen)
    v = torch.randn(30, 2, generator=gen)
    c, s = torch.cos(torch.tensor(0.7)), torch.sin(torch.tensor(0.7))
    rot = torch.tensor([[c, -s], [s, c]])
    turned = torch.cat([ent[..., :2] @ rot.T, ent[..., 2:] @ rot.T], -1)
    feats = enc.features
    assert torch.allclose(feats(ent, v)[..., 4:], feats(turned, v @ rot.T)[..., 4:], atol=1e-4)


def test_lstm_with_approach_features_is_padding_invariant() -> None:
    gen = torch.Generator().manual_seed(6)
    torch.manual_seed(6)
    enc = LSTMEncoder(hidden_size=8, relative_velocity=True, approach_features=True)
    assert enc.lstm.input_size == 6
    ent, count = _entities(40, 5, gen)
    v = torch.randn(40, 2, generator=gen)
    base = enc(ent, count, v)
    junk = ent + torch.randn(40, 5, 4, generator=gen) * (torch.arange(5).view(1, 5, 1) >= count.view(40, 1, 1))
    assert torch.allclose(enc(junk, count, v), base, atol=1e-6)
    actor = build_actor({**SPEC, "approach_features": True})
    assert actor.encoder.lstm.input_size == 6


def test_widened_actor_computes_the_old_policy() -> None:
    from formation.policies.models import widen_actor_state

    gen = torch.Generator().manual_seed(7)
    for encoder in ("lstm", "nearest"):
        torch.manual_seed(7)
        old = build_actor({**SPEC, "encoder": encoder, "relative_velocity": True})
        new = build_actor({**SPEC, "encoder": encoder, "relative_velocity": True, "approach_features": True})
        new.load_state_dict(widen_actor_state(old.state_dict(), new))
        ent, count = _entities(25, 6, gen)
        own = torch.randn(25, 6, generator=gen)
        assert torch.allclose(new.logits(own, ent, count), old.logits(own, ent, count), atol=1e-5), encoder


def test_grown_actor_computes_the_old_policy_and_trains_its_new_units() -> None:
    """widen_actor_state also grows the LSTM and the MLP (distill.student_network): the same logits, and the
    new units receive gradient from the first step."""
    from formation.policies.models import widen_actor_state

    gen = torch.Generator().manual_seed(8)
    ent, count = _entities(25, 6, gen)
    own = torch.randn(25, 6, generator=gen)
    from formation.export import random_actor

    for encoder, extra in (("lstm", {"encoder_hidden": 24, "hidden_dims": [48, 40, 36]}),
                           ("nearest", {"hidden_dims": [64, 64, 64], "approach_features": True})):
        old = random_actor({**SPEC, "encoder": encoder, "relative_velocity": True}, seed=8)  # logits of order 1
        new = random_actor({**SPEC, "encoder": encoder, "relative_velocity": True, **extra}, seed=9)
        new.load_state_dict(widen_actor_state(old.state_dict(), new))
        want = old.logits(own, ent, count)
        assert want.std() > 0.1 and torch.allclose(new.logits(own, ent, count), want, atol=1e-5), encoder
        torch.nn.functional.cross_entropy(new.logits(own, ent, count), torch.zeros(25, dtype=torch.long)).backward()
        grad = new.mlp[-1].weight.grad
        assert grad[:, 32:].abs().sum() > 0, encoder  # the new units' outgoing weights move
    with pytest.raises(ValueError, match="the layers differ"):
        widen_actor_state(old.state_dict(), build_actor({**SPEC, "encoder": "nearest", "hidden_dims": [64, 64]}))


def test_actor_shapes_and_export(tmp_path) -> None:  # type: ignore[no-untyped-def]
    gen = torch.Generator().manual_seed(3)
    torch.manual_seed(3)
    actor = build_actor(SPEC)
    b, n, k = 7, 3, 6
    ent, count = _entities(b * n, k, gen)
    obs = {
        "own": torch.randn(b, n, 6, generator=gen),
        "entities": ent.view(b, n, k, 4),
        "entity_count": count.view(b, n),
    }
    policy = LearnedPolicy(actor)
    a = policy.act(obs)
    assert a.shape == (b, n) and a.dtype == torch.long and int(a.min()) >= 0 and int(a.max()) < 40
    td = TensorDict({"own": obs["own"].view(-1, 6), "entities": ent, "entity_count": count}, batch_size=[b * n])
    assert torch.equal(actor(td).view(b, n).long(), a)  # rsl-rl deterministic output = greedy policy
    path = policy.export(tmp_path / "actor.pt")
    scripted = torch.jit.load(str(path))
    assert torch.equal(scripted(obs["own"].view(-1, 6), ent, count).view(b, n), a)
    # sampled mode gives valid indices too
    sampled = LearnedPolicy(actor, greedy=False).act(obs)
    assert sampled.shape == (b, n)
    assert set(ACTOR_GROUPS) <= set(td.keys())


def test_popart_preserves_values() -> None:
    obs = dummy_obs(3, 6, rows=32)
    obs["state"] = torch.randn(32, obs["state"].shape[-1])
    critic = CentralCritic(obs, {"critic": ["state", "agent_id"]}, "critic", 1, hidden_dims=[16], value_norm=True)
    before = critic(obs)
    critic.update_value_stats(torch.randn(1000) * 30 + 100)
    assert abs(float(critic.v_mean) - 100) < 5 and abs(float(critic.v_std) - 30) < 5
    assert torch.allclose(critic(obs), before, atol=1e-4)


def test_goal_frame_is_equivariant_to_45_degree_rotations(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """frame=goal: rotating the whole world by k * 45 degrees rotates every chosen direction by k."""
    import math

    gen = torch.Generator().manual_seed(4)
    torch.manual_seed(4)
    actor = build_actor({**SPEC, "frame": "goal", "relative_velocity": True})
    policy = LearnedPolicy(actor)
    b, n, k = 6, 3, 6
    ent, count = _entities(b * n, k, gen)
    own = torch.randn(b, n, 6, generator=gen) * 3
    own[..., 2] = own[..., 2].abs()
    obs = {"own": own, "entities": ent.view(b, n, k, 4), "entity_count": count.view(b, n)}
    base = policy.act(obs)
    for r in (1, 3, 6):
        ang = r * math.pi / 4
        c, s = math.cos(ang), math.sin(ang)

        def rot(xy: torch.Tensor, c: float = c, s: float = s) -> torch.Tensor:
            return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)

        o2 = own.clone()
        o2[..., 0:2], o2[..., 4:6] = rot(own[..., 0:2]), rot(own[..., 4:6])
        o2[..., 3] = own[..., 3] + ang
        e2 = torch.cat([rot(obs["entities"][..., :2]), rot(obs["entities"][..., 2:])], -1)
        got = policy.act({"own": o2, "entities": e2, "entity_count": obs["entity_count"]})
        want = (base // 8) * 8 + (base % 8 + r) % 8
        assert torch.equal(got, want)
    scripted = torch.jit.load(str(policy.export(tmp_path / "goal.pt")))
    assert torch.equal(scripted(own.view(-1, 6), ent, count).view(b, n), base)


def test_action_frames_round_trip() -> None:
    from formation.policies.bc import nearest_action, to_local_actions
    from formation.policies.models import to_world_actions

    world = torch.arange(8, 40)  # non-zero speeds
    for q in range(8):
        qq = torch.full_like(world, q)
        assert torch.equal(to_world_actions(to_local_actions(world, qq), qq), world)
    table = torch.tensor(
        [
            [s * torch.cos(torch.tensor(d * 0.7853982)), s * torch.sin(torch.tensor(d * 0.7853982))]
            for s in (0.0, 0.25, 0.5, 0.75, 1.0)
            for d in range(8)
        ]
    )
    assert torch.equal(nearest_action(table, table)[8:], torch.arange(8, 40))
    assert int(to_local_actions(torch.tensor([3]), torch.tensor([5]))) == 0  # all zero-speed actions -> 0


def test_per_scenario_checkpoint_is_used_only_in_its_scenario(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """conf/method/ours.yaml may name a checkpoint per scenario (the arena's fine-tuned policy)."""
    import shutil
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from formation import make_env
    from formation.policies.learned import load_learned_policy

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    missing = tmp_path / "arena_policy.pt"
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=["method=ours", f"+method.per_scenario.extreme.checkpoint={missing}"])
    shipped = load_learned_policy(cfg, make_env("dense", num_envs=1).cfg)
    assert shipped.checkpoint == "formation/policies/shipped/ours.pt"  # provenance in results.json
    try:
        load_learned_policy(cfg, make_env("extreme", num_envs=1).cfg)
    except FileNotFoundError as err:
        assert str(missing) in str(err)
    else:
        raise AssertionError("the per-scenario checkpoint was not used")
    shutil.copy(Path(conf).parent / "formation/policies/shipped/ours.pt", missing)
    assert load_learned_policy(cfg, make_env("extreme", num_envs=1).cfg).checkpoint == str(missing)


def test_edge_mask_known_answers() -> None:
    """A wall 0.05 m east: a move is unavailable exactly when its eastward step (v_x dt) exceeds 0.04 m."""
    from formation.env.config import action_table
    from formation.env.masks import EdgeMask

    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    mask = EdgeMask(table, dt=0.1, margin=0.01)
    ent = torch.tensor([[[0.05, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0]]])  # wall east, an obstacle north
    bad = mask.unavailable(ent, torch.tensor([[4, 2]]))[0]
    want = (table[:, 0] * 0.1 > 0.04) & (table.norm(dim=-1) > 0)
    assert torch.equal(bad, want)
    assert not bad[8 + 0] and bad[16 + 0] and not bad[16 + 1] and bad[32 + 1]  # 0.25 / 0.5 east, 0.5 / 1.0 NE
    assert not bad[0:8].any() and not bad[[8 * s + d for s in range(5) for d in (2, 3, 4, 5, 6)]].any()
    assert not mask.unavailable(ent, torch.tensor([[2, 2]])).any()  # the same point as an obstacle: nothing
    # inside the margin (0.05 m < 0.2 m) every move with an eastward part is out, every other one stays in
    wide = EdgeMask(table, dt=0.1, margin=0.2).unavailable(ent, torch.tensor([[4, 2]]))[0]
    assert torch.equal(wide, table[:, 0] > 1e-9)
    # noise on the coordinate along the wall does not turn moves along it into moves towards it
    noisy = ent.clone()
    noisy[0, 0, 1] = 0.004
    assert torch.equal(EdgeMask(table, dt=0.1, margin=0.01).unavailable(noisy, torch.tensor([[4, 2]]))[0], want)
    # a table without standing still is never masked empty; a negative margin is refused
    moving = table[8:]
    assert not EdgeMask(moving, dt=0.1, margin=0.2).unavailable(ent, torch.tensor([[4, 4]])).all(-1).any()
    import pytest

    with pytest.raises(ValueError, match="edge_margin=-0.1"):
        EdgeMask(table, dt=0.1, margin=-0.1)
    # 1 m from the wall, a margin of 0.2 m still allows every move (the longest step is 0.1 m)
    far = ent.clone()
    far[0, 0, 0] = 1.0
    assert not EdgeMask(table, dt=0.1, margin=0.2).unavailable(far, torch.tensor([[4, 2]])).any()


def test_edge_mask_policy_never_steps_out_and_changes_nothing_inside() -> None:
    """ours_edge's policy: rows next to a wall never pick a move across it; rows without one act as before."""
    from formation.env.config import action_table
    from formation.env.masks import EdgeMask

    gen = torch.Generator().manual_seed(7)
    torch.manual_seed(7)
    actor = build_actor({**SPEC, "frame": "goal", "relative_velocity": True})
    plain = LearnedPolicy(actor)
    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8).float()
    masked = LearnedPolicy(actor, edge_mask=EdgeMask(table, 0.1, margin=0.01))
    b, n, k = 64, 3, 6
    ent, count = _entities(b * n, k, gen)
    own = torch.randn(b, n, 6, generator=gen) * 3
    kind = torch.full((b * n, k), 2) * (torch.arange(k) < count.view(-1, 1))
    obs = {"own": own, "entities": ent.view(b, n, k, 4), "entity_count": count.view(b, n),
           "entity_kind": kind.view(b, n, k)}
    assert torch.equal(masked.act(obs), plain.act(obs))  # no wall sensed: identical
    # the nearest entity of every row becomes a wall 0 to 0.1 m away, east, north, west or south
    last = (count - 1).clamp(min=0)
    rows = torch.arange(b * n)[count > 0]
    ang = torch.randint(0, 4, (len(rows),), generator=gen) * (math.pi / 2)  # walls are axis-aligned
    gap = torch.rand(len(rows), generator=gen) * 0.1
    ent2, kind2 = ent.clone(), kind.clone()
    ent2[rows, last[rows]] = torch.stack([gap * ang.cos(), gap * ang.sin(), 0 * gap, 0 * gap], -1)
    kind2[rows, last[rows]] = 4
    obs2 = {**obs, "entities": ent2.view(b, n, k, 4), "entity_kind": kind2.view(b, n, k)}
    step = table[masked.act(obs2).view(-1)[rows]] * 0.1
    wall = ent2[rows, last[rows], :2]
    outward = (step * wall).sum(-1) / wall.norm(dim=-1)
    assert (outward <= (gap - 0.01).clamp_min(0) + 1e-6).all()
    assert not torch.equal(plain.act(obs2).view(-1)[rows], masked.act(obs2).view(-1)[rows])  # it did bite
    # sampling draws only available moves too
    sampler = LearnedPolicy(actor, greedy=False, generator=torch.Generator().manual_seed(1),
                            edge_mask=EdgeMask(table, 0.1, margin=0.01))
    for _ in range(5):
        step = table[sampler.act(obs2).view(-1)[rows]] * 0.1
        assert ((step * wall).sum(-1) / wall.norm(dim=-1) <= (gap - 0.01).clamp_min(0) + 1e-6).all()


def test_collision_shield_known_answers() -> None:
    """Hand-computed cases, then the closed-form closest approach against a brute-force time grid."""
    import pytest

    from formation.env.config import action_table
    from formation.env.masks import CollisionShield

    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    shield = CollisionShield(table, agent_contact=1.0, obstacle_contact=1.0, horizon=0.5, margin=0.1)
    # an obstacle 1.8 m east coming west at 1 m/s: moving east at v, the gap after 0.5 s is
    # (1.8 - 0.5 (1 + v)) - 1.0 = 0.3 - 0.5 v, unsafe (< 0.1) for v > 0.4: east at 0.5, 0.75 and 1.0 m/s
    ent = torch.tensor([[[1.8, 0.0, -1.0, 0.0]]])
    bad = shield.unavailable(ent, torch.tensor([[2]]))[0]
    assert bad[[0, 8, 16, 24, 32]].tolist() == [False, False, True, True, True]  # standing, then east
    assert not bad[[8 * s + d for s in range(5) for d in (2, 3, 4, 5, 6)]].any()  # north, west, south: safe
    # north-east at 0.75 m/s: (1.8 - 0.5 (1 + 0.53), -0.5 * 0.53) is 1.068 m away, gap 0.068 < 0.1
    assert bad[24 + 1] and bad[24 + 7]
    assert shield.clearance(ent, torch.tensor([[2]]))[0, 0].item() == pytest.approx(0.3)  # standing still
    # the same point as a wall or as padding is not a body: nothing masked
    for kind in (0, 4):
        assert not shield.unavailable(ent, torch.tensor([[kind]])).any()
    # agents use their own contact distance (2 agent radii)
    wide = CollisionShield(table, agent_contact=1.5, obstacle_contact=1.0, horizon=0.5, margin=0.1)
    assert wide.unavailable(ent, torch.tensor([[1]]))[0].sum() > bad.sum()
    # surrounded by obstacles closing in from all sides: every move is unsafe, the least bad ones stay
    ring = torch.stack([torch.tensor([1.3 * math.cos(a), 1.3 * math.sin(a), -math.cos(a), -math.sin(a)])
                        for a in torch.arange(8) * math.pi / 4 + 0.1]).unsqueeze(0)
    kinds = torch.full((1, 8), 2)
    clear = shield.clearance(ring, kinds)[0]
    assert (clear < 0.1).all()
    left = ~shield.unavailable(ring, kinds)[0]
    assert left.any() and torch.equal(left, clear == clear.max())
    # with another mask's moves excluded, the fallback picks among the rest
    also = torch.zeros(1, 40, dtype=torch.bool)
    also[0, left.nonzero().view(-1)] = True
    left2 = ~shield.unavailable(ring, kinds, also=also)[0]
    assert left2.any() and not (left2 & left).any()
    # brute force: min over a fine grid of t in [0, horizon] of |p + (u - v) t| - contact
    gen = torch.Generator().manual_seed(3)
    ent = torch.cat([torch.rand(200, 6, 2, generator=gen) * 6 - 3, torch.rand(200, 6, 2, generator=gen) * 2 - 1], -1)
    kind = torch.randint(0, 5, (200, 6), generator=gen)
    t = torch.linspace(0, 0.5, 2001).view(-1, 1, 1, 1, 1)
    rel = ent[None, :, None, :, :2] + (ent[None, :, None, :, 2:] - table.float()[None, None, :, None]) * t
    gap = rel.norm(dim=-1).amin(0) - 1.0  # [200, 40, 6]
    body = ((kind >= 1) & (kind <= 3)).unsqueeze(1)
    want = torch.where(body, gap, torch.inf).amin(-1)
    got = shield.clearance(ent, kind)
    assert torch.allclose(torch.where(want.isinf(), 0, got - want), torch.zeros(()), atol=1e-4)
    assert torch.equal(got.isinf(), want.isinf())
    with pytest.raises(ValueError, match="shield_horizon=0"):
        CollisionShield(table, 1.0, 1.0, horizon=0.0)
    with pytest.raises(ValueError, match="shield_margin=-0.5"):
        CollisionShield(table, 1.0, 1.0, margin=-0.5)


def test_moving_horizon_looks_further_at_moving_obstacles_only() -> None:
    """shield_moving_horizon: moves unsafe within it against a dynamic obstacle go first, unless that leaves
    nothing; agents and static bodies keep the short horizon. Hand-computed, then against a time grid."""
    import pytest

    from formation.env.config import action_table
    from formation.env.masks import CollisionShield

    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    short = CollisionShield(table, agent_contact=1.0, obstacle_contact=1.0, horizon=0.5, margin=0.1)
    tiered = CollisionShield(table, agent_contact=1.0, obstacle_contact=1.0, horizon=0.5, margin=0.1,
                             moving_horizon=1.0)
    # 2.3 m east, coming west at 1 m/s; moving east at v the gap is 0.8 - 0.5 v after 0.5 s (always safe),
    # 0.3 - v after 1 s: unsafe (< 0.1) from 0.25 m/s on
    ent = torch.tensor([[[2.3, 0.0, -1.0, 0.0]]])
    east = [0, 8, 16, 24, 32]
    assert not short.unavailable(ent, torch.tensor([[2]]))[0].any()
    assert tiered.unavailable(ent, torch.tensor([[2]]))[0][east].tolist() == [False, True, True, True, True]
    assert tiered.clearance(ent, torch.tensor([[2]]), 1.0)[0, 0].item() == pytest.approx(0.3)  # standing
    # where the other mask leaves only moves the longer look removes, the short rule decides among them
    also = torch.ones(1, 40, dtype=torch.bool)
    also[0, east[1:]] = False
    got = tiered.unavailable(ent, torch.tensor([[2]]), also=also)
    assert torch.equal(got, short.unavailable(ent, torch.tensor([[2]]), also=also)) and not got[0, east[1:]].any()
    # nothing sensed (K = 0): nothing removed
    assert not tiered.unavailable(torch.zeros(2, 0, 4), torch.zeros(2, 0, dtype=torch.long)).any()
    # the same body as an agent: the short horizon only
    assert torch.equal(tiered.unavailable(ent, torch.tensor([[1]])), short.unavailable(ent, torch.tensor([[1]])))
    # closing in from all sides at 2 m: every move unsafe within 1 s, standing still safe within 0.5 s, so the
    # short rule decides
    ring = torch.stack([torch.tensor([2.0 * math.cos(a), 2.0 * math.sin(a), -math.cos(a), -math.sin(a)])
                        for a in torch.arange(8) * math.pi / 4 + 0.1]).unsqueeze(0)
    kinds = torch.full((1, 8), 2)
    assert (tiered.clearance(ring, kinds, 1.0) < 0.1).all() and not short.unavailable(ring, kinds)[0, 0]
    assert torch.equal(tiered.unavailable(ring, kinds), short.unavailable(ring, kinds))
    # brute force: dynamic bodies over [0, 1] s, the others over [0, 0.5] s
    gen = torch.Generator().manual_seed(4)
    ent = torch.cat([torch.rand(200, 6, 2, generator=gen) * 6 - 3, torch.rand(200, 6, 2, generator=gen) * 2 - 1], -1)
    kind = torch.randint(0, 5, (200, 6), generator=gen)
    t = torch.linspace(0, 1.0, 4001).view(-1, 1, 1, 1, 1)
    rel = ent[None, :, None, :, :2] + (ent[None, :, None, :, 2:] - table.float()[None, None, :, None]) * t
    gap = rel.norm(dim=-1) - 1.0  # [T, 200, 40, 6]
    within = (t.view(-1, 1, 1, 1) <= torch.where(kind == 2, 1.0, 0.5).unsqueeze(1)[None] + 1e-9)
    gap = torch.where(within, gap, torch.inf).amin(0)
    body = ((kind >= 1) & (kind <= 3)).unsqueeze(1)
    want = torch.where(body, gap, torch.inf).amin(-1)
    got = tiered.clearance(ent, kind, 1.0)
    assert torch.allclose(torch.where(want.isinf(), 0, got - want), torch.zeros(()), atol=1e-4)
    assert torch.equal(got.isinf(), want.isinf())
    with pytest.raises(ValueError, match="shield_moving_horizon=0.2: must be >= shield_horizon=0.5"):
        CollisionShield(table, 1.0, 1.0, horizon=0.5, moving_horizon=0.2)
    from formation import load_env_config
    from formation.policies.learned import masks_for_method

    method = {"name": "ours_shield", "edge_mask": True, "shield": True, "shield_moving_horizon": 1.0}
    assert masks_for_method(method, load_env_config("dense"))[1].moving_horizon == 1.0
    assert masks_for_method(method, load_env_config("dense"))[1].moving_min_speed is None
    method["shield_moving_min_speed"] = 0.25
    assert masks_for_method(method, load_env_config("dense"))[1].moving_min_speed == 0.25
    # a setting that is not a number is one line naming it
    for key, bad in (("edge_margin", "wide"), ("shield_margin", "wide"), ("shield_horizon", True),
                     ("shield_moving_horizon", "soon"), ("shield_moving_min_speed", "fast")):
        with pytest.raises(ValueError, match=f"{key}="):
            masks_for_method({**method, key: bad}, load_env_config("dense"))


def test_moving_min_speed_looks_at_slow_movers_like_static_bodies() -> None:
    """shield_moving_min_speed: a dynamic obstacle slower than it gets the short horizon, a faster one the
    moving horizon; agents and static bodies the short one whatever their speed. Hand-computed."""
    import pytest

    from formation.env.config import action_table
    from formation.env.masks import CollisionShield

    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    kw = dict(agent_contact=1.0, obstacle_contact=1.0, horizon=0.5, margin=0.1, moving_horizon=2.0)
    tiered = CollisionShield(table, **kw)
    by_speed = CollisionShield(table, **kw, moving_min_speed=0.25)
    # 2.0 m east, drifting west at 0.1 m/s; standing still the gap after t s is 1.0 - 0.1 t: 0.95 at 0.5 s, 0.8 at
    # 2 s; moving east at 1 m/s it is 1.0 - 1.1 t: 0.45 at 0.5 s (safe), closed long before 2 s
    slow = torch.tensor([[[2.0, 0.0, -0.1, 0.0]]])
    assert by_speed.clearance(slow, torch.tensor([[2]]), 2.0)[0, 0].item() == pytest.approx(0.95)
    assert tiered.clearance(slow, torch.tensor([[2]]), 2.0)[0, 0].item() == pytest.approx(0.8)
    assert by_speed.clearance(slow, torch.tensor([[2]]), 2.0)[0, 32].item() == pytest.approx(0.45)
    kind = torch.tensor([[2]])
    assert tiered.unavailable(slow, kind)[0, 32] and not by_speed.unavailable(slow, kind)[0, 32]
    # the same body as a static obstacle: the short horizon for both shields
    assert torch.equal(by_speed.unavailable(slow, torch.tensor([[3]])), tiered.unavailable(slow, torch.tensor([[3]])))
    # fast enough (0.3 m/s): the moving horizon again, as without the option
    fast = torch.tensor([[[2.0, 0.0, -0.3, 0.0]]])
    assert torch.equal(by_speed.unavailable(fast, torch.tensor([[2]])), tiered.unavailable(fast, torch.tensor([[2]])))
    assert by_speed.clearance(fast, torch.tensor([[2]]), 2.0)[0, 0].item() == pytest.approx(0.4)
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ValueError, match="shield_moving_min_speed="):
            CollisionShield(table, **kw, moving_min_speed=bad)
    with pytest.raises(ValueError, match="shield_moving_min_speed=0.25: needs shield_moving_horizon"):
        CollisionShield(table, 1.0, 1.0, moving_min_speed=0.25)


def test_shielded_policy_picks_a_safe_move_whenever_there_is_one() -> None:
    """ours_shield's policy: every row keeps the actor's choice unless it is unsafe, and then takes its best
    safe move (greedy) or samples among the safe ones; rows with nothing near act exactly as before."""
    from formation.env.config import action_table
    from formation.env.masks import CollisionShield

    gen = torch.Generator().manual_seed(11)
    torch.manual_seed(11)
    actor = build_actor({**SPEC, "frame": "goal", "relative_velocity": True})
    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8).float()
    shield = CollisionShield(table, 1.0, 1.0)
    plain, shielded = LearnedPolicy(actor), LearnedPolicy(actor, shield=shield)
    b, n, k = 64, 3, 6
    ent, count = _entities(b * n, k, gen)
    own = torch.randn(b, n, 6, generator=gen) * 3
    kind = torch.full((b * n, k), 2) * (torch.arange(k) < count.view(-1, 1))
    far = ent.clone()
    far[..., :2] = far[..., :2] / far[..., :2].norm(dim=-1, keepdim=True).clamp_min(1e-6) * 5.5
    far[..., 2:] = 0
    obs = {"own": own, "entities": far.view(b, n, k, 4), "entity_count": count.view(b, n),
           "entity_kind": kind.view(b, n, k)}
    assert torch.equal(shielded.act(obs), plain.act(obs))  # everything 5.5 m away and still: identical
    near = ent.clone()
    near[..., :2] = near[..., :2].clamp(-2.0, 2.0)
    obs = {**obs, "entities": near.view(b, n, k, 4)}
    clear = shield.clearance(near, kind)
    safe_exists = (clear >= 0.1).any(-1)
    for policy in (shielded, LearnedPolicy(actor, greedy=False, generator=torch.Generator().manual_seed(2),
                                           shield=shield)):
        a = policy.act(obs).view(-1)
        chosen = clear.gather(1, a.view(-1, 1)).view(-1)
        assert (chosen[safe_exists] >= 0.1).all()
        assert torch.equal(chosen[~safe_exists], clear[~safe_exists].amax(-1))
    a_plain = plain.act(obs).view(-1)
    assert (clear.gather(1, a_plain.view(-1, 1)).view(-1)[safe_exists] < 0.1).any()  # it did bite
    keep = clear.gather(1, a_plain.view(-1, 1)).view(-1) >= 0.1
    assert torch.equal(shielded.act(obs).view(-1)[keep], a_plain[keep])  # safe choices are left alone


@pytest.mark.parametrize("method", ["ours", "ours_edge", "ours_shield", "ours_distill", "ours_distill_ft",
                                    "ours_distill_shield", "ours_fast", "mappo", "mappo_shield"])
def test_shipped_policy_finishes_every_empty_world_episode(method: str) -> None:
    """The easy case a user tries first: with no obstacle, every shipped learned policy brings the formation to
    its goal in all of 100 episodes (a policy distilled on crowded worlds only once dithered at the goal)."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from formation import load_env_config
    from formation.evaluate import evaluate
    from formation.methods import make_method

    env_cfg = load_env_config("empty")
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        policy = make_method(compose("config", overrides=[f"method={method}", "scenario=empty"]), env_cfg)
    episodes = evaluate(policy, env_cfg, episodes=100, seed=0, progress=False).episodes
    assert int(episodes["success"].sum()) == 100, episodes.loc[~episodes["success"], "cause"].value_counts().to_dict()


def test_shield_loss_known_answers_and_gradient() -> None:
    """-log(1 - P(vetoed)) by hand; a row with every move vetoed counts zero; the gradient lowers the vetoed moves."""
    from formation.policies.ppo import shield_loss

    probs = torch.tensor([[0.5, 0.25, 0.125, 0.125], [0.25, 0.25, 0.25, 0.25]])
    vetoed = torch.tensor([[False, True, True, False], [True, True, True, True]])
    loss, mass = shield_loss(probs.log(), vetoed)
    assert math.isclose(float(loss), -math.log(0.625) / 2, rel_tol=1e-6)  # row 2 has nothing allowed: 0
    assert math.isclose(float(mass), (0.375 + 1.0) / 2, rel_tol=1e-6)
    none, zero = shield_loss(probs.log(), torch.zeros_like(vetoed))
    assert float(none) == 0.0 and float(zero) == 0.0
    # finite when almost all the mass is vetoed (logsumexp, not log(1 - p))
    tiny = torch.log_softmax(torch.tensor([[-60.0, 0.0, 0.0, 0.0]]), dim=-1)
    far, _ = shield_loss(tiny, torch.tensor([[False, True, True, True]]))
    assert math.isfinite(float(far)) and float(far) > 50
    logits = torch.zeros(1, 4, requires_grad=True)
    shield_loss(torch.log_softmax(logits, dim=-1), vetoed[:1])[0].backward()
    g = logits.grad[0]
    assert (g[1:3] > 0).all() and (g[[0, 3]] < 0).all()  # descent raises the allowed logits, lowers the vetoed


def test_adapter_advises_vetoed_moves_without_applying_them() -> None:
    """With ``advise`` the masks' moves go into ``vetoed`` (local order), and nothing masks the actor's logits."""
    from formation import make_env
    from formation.env.masks import CollisionShield, EdgeMask, unavailable_moves
    from formation.policies.models import goal_octant, to_local_mask
    from formation.policies.rsl_env import RslFormationEnv

    env = make_env("dense", num_envs=4, seed=3)
    masks = (EdgeMask.for_env(env.cfg, 0.2), CollisionShield.for_env(env.cfg, 0.5, 0.1, 1.0))
    vec = RslFormationEnv(env, seed=3, frame="goal", advise=masks)
    assert "unavailable" not in vec.get_observations().keys()
    for _ in range(40):  # the raw env, so that its entity kinds are at hand
        raw, *_ = env.step(torch.full((4, env.num_agents), 7, dtype=torch.long))
    rows = vec.convert_obs(raw)
    m = 4 * env.num_agents
    ent, kind = raw["entities"].reshape(m, -1, 4).float(), raw["entity_kind"].reshape(m, -1)
    want = to_local_mask(unavailable_moves(ent, kind, *masks), goal_octant(raw["own"].reshape(m, -1).float()))
    assert want.any() and torch.equal(rows["vetoed"], want)
    assert "unavailable" not in rows.keys()  # the actor applies only "unavailable": it acts unmasked
    assert "vetoed" not in RslFormationEnv(make_env("dense", num_envs=2, seed=3), seed=3).get_observations().keys()


def test_masked_logits_keep_the_logits_before_the_mask_and_copies_drop_them() -> None:
    """The shield loss of a masked method reads ``raw_logits`` (the logits before the mask); a deepcopy (the KL
    anchor's reference) must work after a forward pass with gradients and must not carry its graph."""
    import copy

    actor = build_actor(SPEC)
    obs = dummy_obs(3, 6, rows=4)
    unavailable = torch.zeros(4, 40, dtype=torch.bool)
    unavailable[:, :5] = True
    obs["unavailable"] = unavailable
    masked = actor.masked_logits(obs)
    assert torch.equal(actor.raw_logits[:, 5:], masked[:, 5:]) and (masked[:, :5] < -1e8).all()
    assert (actor.raw_logits[:, :5] > -1e8).all() and actor.raw_logits.requires_grad
    clone = copy.deepcopy(actor)
    assert clone.raw_logits is None and actor.raw_logits is not None


def test_sampled_actions_follow_the_softmax_unmasked_and_masked() -> None:
    """eval.greedy=false draws from the actor's categorical distribution: over 20,000 draws of one observation the
    world-action frequencies match the softmax mapped through the goal frame, and behind a mask they match the
    softmax renormalised over the available moves (a sampler that ignored the logits only kept availability)."""
    from formation.env.config import action_table
    from formation.env.masks import EdgeMask
    from formation.policies.models import to_world_actions

    torch.manual_seed(3)
    actor = build_actor({**SPEC, "frame": "goal", "relative_velocity": True})
    last = [m for m in actor.mlp if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():  # logits far from uniform (at initialisation they are nearly flat), so the test can tell
        last.weight.mul_(0.1)
        last.bias.copy_(torch.linspace(-3.0, 3.0, 40)[torch.randperm(40)])
    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8).float()
    draws = 20_000
    own = torch.tensor([[3.0, -1.0, 0.4, 0.2, 0.1, -0.3]]).expand(draws, 1, 6)
    ent = torch.zeros(draws, 1, 6, 4)
    ent[:, 0, 0] = torch.tensor([0.05, 0.0, 0.0, 0.0])  # a wall 0.05 m east (masked case)
    ent[:, 0, 1] = torch.tensor([1.5, 0.8, -0.5, 0.0])
    obs = {"own": own, "entities": ent, "entity_count": torch.full((draws, 1), 2),
           "entity_kind": torch.tensor([4, 2, 0, 0, 0, 0]).expand(draws, 1, 6)}
    for edge in (None, EdgeMask(table, 0.1, margin=0.01)):
        policy = LearnedPolicy(actor, greedy=False, generator=torch.Generator().manual_seed(5), edge_mask=edge)
        logits, local_bad, q = policy.decide(obs)
        logits = logits[0] if local_bad is None else logits[0].masked_fill(local_bad[0], -torch.inf)
        want = torch.zeros(40).index_add_(0, to_world_actions(torch.arange(40), q[0].expand(40)),
                                          torch.softmax(logits, -1))
        got = torch.bincount(policy.act(obs).view(-1), minlength=40).float() / draws
        assert want.max() > 0.1  # not near uniform, so the comparison can tell
        assert (got - want).abs().max() < 0.012, (got - want).abs().max()
        if edge is not None:
            assert local_bad[0].any() and (got[want == 0] == 0).all()


def test_the_rsl_adapter_gives_each_agent_row_its_world_reward_done_and_time_out() -> None:
    """Row b * N + i is agent i of world b: world 0 collides (terminated, no bootstrap), world 1 reaches its
    time limit (a time-out, bootstrapped); each row gets its own world's scaled team reward and state."""
    from formation import make_env
    from formation.env.spawn import FAR
    from formation.policies.rsl_env import RslFormationEnv

    env = make_env("dense", num_envs=2, seed=0)
    vec = RslFormationEnv(env, reward_scale=0.5)
    env.obs_pos[:] = FAR  # no obstacle anywhere
    env.obs_active[:] = False
    env.agent_pos[0] = torch.tensor([[-5.0, 0.0], [-5.0, 0.5], [-6.0, -1.0]])  # agents 0 and 1 overlap
    env.agent_pos[1] = torch.tensor([[3.0, 0.0], [2.0, 1.0], [2.0, -1.0]])
    env.goal_pos[1] = env.agent_pos[1] + torch.tensor([6.0, 0.0])  # far from its goal: no success
    env._prev_goal_dist = (env.goal_pos - env.agent_pos).norm(dim=-1)
    env.step_count[1] = env.cfg.max_steps - 1
    _, rewards, dones, extras = vec.step(torch.zeros(6, 1))  # action 0: stand still
    team = vec.last_reward
    assert team[0] != team[1]  # so a row given the other world's reward would show
    assert torch.equal(rewards, (team * 0.5).repeat_interleave(3))
    assert dones.tolist() == [1, 1, 1, 1, 1, 1]
    assert extras["time_outs"].tolist() == [False, False, False, True, True, True]
    cause = vec.last_info["episode"]["cause"]
    assert [CAUSES[int(c)] for c in cause] == ["collision_agent", "timeout"]
    obs = vec.get_observations()
    assert torch.equal(obs["agent_id"], torch.eye(3).repeat(2, 1))
    assert torch.equal(obs["state"][0], obs["state"][2]) and not torch.equal(obs["state"][0], obs["state"][3])


def test_the_bf16_fallback_warning_shows_in_every_run_that_probes(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a CPU whose oneDNN has no bf16 LSTM, each run (a sweep's later jobs too) says the LSTM runs in fp32;
    Python's once-per-place warning filter kept it to the first run of the process."""
    import warnings

    from formation.policies import encoder

    class NoBf16(torch.nn.LSTM):
        def forward(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            raise RuntimeError("could not create a primitive descriptor")

    monkeypatch.setattr(encoder, "_BF16_LSTM", {})
    monkeypatch.setattr(encoder.nn, "LSTM", NoBf16)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")  # Python's own rule: once per place
        for _ in range(2):  # two runs of one process
            encoder.reprobe_bf16_lstm()
            assert encoder.bf16_lstm_supported("cpu") is False
    assert sum("runs in fp32" in str(w.message) for w in caught) == 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("ignore")  # a user's own filter wins over the rule that repeats it
        encoder.reprobe_bf16_lstm()
        assert encoder.bf16_lstm_supported("cpu") is False
    assert not caught
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        encoder.reprobe_bf16_lstm()
        with pytest.raises(UserWarning, match="runs in fp32"):
            encoder.bf16_lstm_supported("cpu")



def test_a_learned_policy_knows_the_commands_that_made_its_weights(tmp_path) -> None:
    """results.json's checkpoint_made_by: a training run's command and its resumes, a distillation's own command
    (not its teacher's, which the checkpoint's top level carries)."""
    from formation.policies.checkpoint import load_checkpoint, save_checkpoint
    from formation.policies.learned import REPO_ROOT, load_learned_policy

    shipped = REPO_ROOT / "formation/policies/shipped"
    fast = load_checkpoint(shipped / "ours_fast.pt")
    assert load_learned_policy(shipped / "ours_fast.pt").made_by == fast["distill"]["command"] != fast["command"]
    ckpt = load_checkpoint(shipped / "ours.pt")
    ckpt.pop("format")
    save_checkpoint(tmp_path / "resumed.pt", {**ckpt, "command": "run.py mode=train reward.avoid_weight=25",
                                              "resume_commands": ["run.py mode=train train.resume=last.pt"]})
    assert load_learned_policy(tmp_path / "resumed.pt").made_by == (
        "run.py mode=train reward.avoid_weight=25 ; then run.py mode=train train.resume=last.pt")


# -- separate actors per agent (network.shared_actor=false, SPEC 7's option) ---------------------------------
SEPARATE = {**SPEC, "shared_actor": False, "frame": "goal", "relative_velocity": True}


def _rows(m: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    ent, count = _entities(m, 6, gen)
    return torch.randn(m, 6, generator=gen) * 3, ent, count, torch.arange(m) % 3


def test_separate_actors_route_each_row_to_its_agents_weights() -> None:
    from formation.policies.models import ActorCore

    torch.manual_seed(0)
    actor = build_actor(SEPARATE)
    assert not actor.shared and len(actor.cores()) == 3 and all(isinstance(p, ActorCore) for p in actor.peers)
    own, ent, count, agent = _rows(30)
    logits = actor.logits(own, ent, count, agent)
    for k, core in enumerate(actor.cores()):  # each row is its agent's own network, computed alone
        i = agent == k
        alone = core.mlp(actor.latent_from_tensors(own[i], ent[i], count[i], core=core))
        assert torch.allclose(logits[i], alone, atol=1e-6)
    # the agents' networks start different, and a change to one agent's weights moves its rows only
    assert not torch.allclose(logits[agent == 0], actor.cores()[1].mlp(
        actor.latent_from_tensors(own[agent == 0], ent[agent == 0], count[agent == 0], core=actor.cores()[1])))
    with torch.no_grad():
        actor.peers[0].mlp[-1].bias += 1.0 + torch.arange(40.0)
    moved = (actor.logits(own, ent, count, agent) - logits).abs().amax(-1) > 1e-3
    assert torch.equal(moved, agent == 1)
    # shuffled rows (PPO's minibatches) give the same logits, shuffled
    perm = torch.randperm(30, generator=torch.Generator().manual_seed(1))
    logits = actor.logits(own, ent, count, agent)
    assert torch.allclose(actor.logits(own[perm], ent[perm], count[perm], agent[perm]), logits[perm], atol=1e-6)
    # and the rsl-rl path reads the identity from the observation's agent_id group
    obs = TensorDict({"own": own, "entities": ent, "entity_count": count,
                      "agent_id": torch.nn.functional.one_hot(agent, 3).float()}, batch_size=[30])
    assert torch.allclose(actor.masked_logits(obs), logits, atol=1e-6)


def test_separate_actors_refuse_rows_without_their_agent() -> None:
    actor = build_actor(SEPARATE)
    own, ent, count, agent = _rows(6)
    with pytest.raises(ValueError, match="need each row's agent index"):
        actor.logits(own, ent, count)
    with pytest.raises(ValueError, match=r"in 0\.\.2, got 6 for 6 rows with values \[0, 1, 3\]"):
        actor.logits(own, ent, count, agent + (agent == 2).long())
    with pytest.raises(ValueError, match="shared_actor='no'"):
        network_spec({**SPEC, "shared_actor": "no"}, num_agents=3, max_entities=6)
    # the shared actor is unchanged by the option: the same layers, and the agent index is ignored
    shared = build_actor(SPEC)
    assert shared.shared and not any(k.startswith("peers.") for k in shared.state_dict())
    assert torch.equal(shared.logits(own, ent, count), shared.logits(own, ent, count, agent))


def test_a_shared_actor_copied_into_separate_ones_is_the_same_policy_for_every_agent() -> None:
    from formation.policies.models import separate_actor_state

    shared = build_actor({**SEPARATE, "shared_actor": True})
    norm = shared.obs_normalizer
    norm.update(torch.randn(500, 6) * 4 + 1)  # non-trivial statistics travel too
    separate = build_actor(SEPARATE)
    separate.load_state_dict(separate_actor_state(shared.state_dict(), 3))
    own, ent, count, agent = _rows(24, seed=3)
    assert torch.allclose(separate.logits(own, ent, count, agent), shared.logits(own, ent, count), atol=1e-6)
    # copies, not the same tensors: training one agent leaves the others
    assert separate.peers[0].mlp[0].weight.data_ptr() != separate.mlp[0].weight.data_ptr()


def test_each_agents_normaliser_moves_with_its_own_rows() -> None:
    actor = build_actor(SEPARATE)
    own, _, _, agent = _rows(300)
    own[agent == 2, 0] += 50.0  # agent 2's goal offsets are far larger
    actor.train()
    actor.normalize_rows(own, agent)
    means = [float(core.obs_normalizer._mean[0, 0]) for core in actor.cores()]
    assert means[2] > means[0] + 10 and means[2] > means[1] + 10
    with pytest.raises(ValueError, match="agent index"):
        actor.normalize_rows(own)


def test_separate_actors_grow_wider_with_the_same_policy() -> None:
    from formation.policies.models import widen_actor_state

    torch.manual_seed(0)
    old = build_actor(SEPARATE)
    new = build_actor({**SEPARATE, "encoder_hidden": 24, "hidden_dims": [48, 48, 48]})
    new.load_state_dict(widen_actor_state(old.state_dict(), new))
    own, ent, count, agent = _rows(40, seed=2)
    assert torch.allclose(new.logits(own, ent, count, agent), old.logits(own, ent, count, agent), atol=1e-5)


def test_the_exported_separate_actors_act_as_the_live_ones() -> None:
    """ExportedActor runs every agent's network on every row and keeps the row's own (a static graph)."""
    from formation.policies.models import ExportedActor

    actor = build_actor(SEPARATE).eval()
    own, ent, count, _ = _rows(30, seed=4)
    team = {"own": own.view(10, 3, 6), "entities": ent.view(10, 3, 6, 4), "entity_count": count.view(10, 3)}
    want = LearnedPolicy(actor).act(team).reshape(30)
    with torch.no_grad():
        got = ExportedActor(actor)(own, ent, count, torch.arange(30) % 3)
    assert torch.equal(got, want)
