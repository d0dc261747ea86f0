"""mode=export: the ONNX and TorchScript files reproduce the live policy, LSTM included (issue 7)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from formation import make_env
from formation.env import ConfigError, build_env_config
from formation.env.config import CONF_DIR
from formation.export import export, live_logits, load_actor, onnx_ops, onnx_session, random_observations, run_onnx
from formation.policies.learned import REPO_ROOT, LearnedPolicy

torch.set_num_threads(1)
# TorchScript is deprecated in torch 2.13 but still the second export format the issue asks for
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")


def _cfg(method: str, *extra: str) -> DictConfig:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"method={method}", "mode=export", *extra])
    shipped = cfg.method.checkpoint
    if not (shipped and ((REPO_ROOT / str(shipped)).is_file() or Path(str(shipped)).is_file())):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=[f"method={method}", "mode=export", "export.random_init=true", *extra])
    return cfg


@pytest.fixture(scope="module", params=["ours", "mappo"])
def exported(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """Run mode=export for the method (the shipped checkpoint if there is one, else a random network)."""
    cfg = _cfg(request.param)
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    out = tmp_path_factory.mktemp(f"export_{request.param}")
    paths = export(cfg, env_cfg, out)
    actor, info = load_actor(cfg, env_cfg)  # the same network again (seeded when random)
    return request.param, paths, actor, info


def test_files_and_lstm(exported) -> None:  # type: ignore[no-untyped-def]
    method, paths, actor, info = exported
    for p in (paths.onnx, paths.torchscript, paths.meta):
        assert p.is_file() and p.stat().st_size > 0
    meta = json.loads(paths.meta.read_text())
    assert meta["method"] == method and meta["max_entities"] == info["network"]["max_entities"]
    # float32 rounding between onnxruntime's LSTM and torch's: the trained policy's logits reach ~350 on the
    # random observations of the check, so 1e-3 is ~3e-6 of them (the export itself checks 1e-4 + 1e-4 |logit|)
    assert meta["check"]["onnx_max_abs_logit_diff"] < 1e-3
    ops = onnx_ops(paths.onnx)
    graph = str(torch.jit.load(str(paths.torchscript)).inlined_graph)
    if method == "ours":
        hidden = info["network"]["encoder_hidden"]
        assert "LSTM" in ops and "aten::lstm" in graph
        # the LSTM's weights are in the file: the ONNX LSTM node's hidden_size is the network's
        import onnx

        node = next(n for n in onnx.load(str(paths.onnx)).graph.node if n.op_type == "LSTM")
        assert next(a.i for a in node.attribute if a.name == "hidden_size") == hidden
    else:
        assert "LSTM" not in ops and "aten::lstm" not in graph


@pytest.mark.parametrize("rows,k_factor", [(1, 1), (3, 1), (200, 1), (9, 2)])
def test_outputs_equal_live_policy(exported, rows: int, k_factor: int) -> None:  # type: ignore[no-untyped-def]
    """Random observations incl. a row with no entity and a row with all K slots (row 0 and 1)."""
    _, paths, actor, info = exported
    k = info["network"]["max_entities"] * k_factor
    own, ent, count = random_observations(rows, k, torch.Generator().manual_seed(rows))
    if rows >= 2:
        assert int(count[0]) == 0 and int(count[1]) == k
    live = LearnedPolicy(actor)
    with torch.inference_mode():
        want_logits = live_logits(actor, own, ent, count)
        want = live.act({"own": own[:, None], "entities": ent[:, None], "entity_count": count[:, None]})[:, 0]
        ts_logits, ts_action = torch.jit.load(str(paths.torchscript))(own, ent, count)
    ox_logits, ox_action = run_onnx(onnx_session(paths.onnx), own, ent, count)
    assert ox_logits.shape == (rows, 40) and ox_action.shape == (rows,) and ox_action.dtype == np.int64
    assert torch.allclose(torch.from_numpy(ox_logits), want_logits, atol=1e-4, rtol=1e-5)
    assert torch.allclose(ts_logits, want_logits, atol=1e-6, rtol=1e-6)
    assert torch.equal(torch.from_numpy(ox_action), want) and torch.equal(ts_action, want)
    # the exported logits are in world action order, so their argmax is the exported action itself
    assert torch.equal(torch.from_numpy(ox_logits).argmax(-1), want) and torch.equal(ts_logits.argmax(-1), want)


def test_equal_on_env_observations(exported) -> None:  # type: ignore[no-untyped-def]
    """Observations of real worlds (agents, obstacles and walls in range) give the env policy's actions."""
    _, paths, actor, info = exported
    k = info["network"]["max_entities"]
    env = make_env("dense", num_envs=8, seed=5, max_entities=k)
    obs, _ = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        obs, *_ = env.step(torch.randint(0, 40, (8, 3), generator=gen))
    want = LearnedPolicy(actor).act(obs).reshape(-1)
    own, ent, count = obs["own"].reshape(-1, 6), obs["entities"].reshape(-1, k, 4), obs["entity_count"].reshape(-1)
    _, ox_action = run_onnx(onnx_session(paths.onnx), own, ent, count)
    assert torch.equal(torch.from_numpy(ox_action), want)


def test_export_refuses_baselines_and_missing_checkpoint() -> None:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["method=straight", "mode=export"])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    with pytest.raises(ConfigError):
        load_actor(cfg, env_cfg)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["method=ours", "mode=export", "eval.checkpoint=/nonexistent/x.pt"])
    with pytest.raises(FileNotFoundError, match="random_init"):
        load_actor(cfg, env_cfg)


@pytest.mark.parametrize("method", ["ours_edge", "ours_shield"])
def test_masked_export_carries_the_masks_to_the_runtime(tmp_path: Path, method: str) -> None:
    """mode=export method=ours_edge|ours_shield: ours' network, and policy.json tells FormationRuntime which
    masks to apply (the edge mask for both, the collision shield with its horizon and margin for ours_shield)."""
    import json

    from formation.runtime import FormationRuntime

    cfg = _cfg(method)
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    paths = export(cfg, env_cfg, tmp_path)
    meta = json.loads(paths.meta.read_text())
    shielded = method == "ours_shield"
    assert meta["method"] == method and meta["edge_mask"] is True and meta["shield"] is shielded
    offsets = torch.tensor(env_cfg.offsets, dtype=torch.float32)
    rt = FormationRuntime(paths.onnx, offsets)
    assert rt.edge_mask and rt.shield is shielded
    if shielded:
        assert (rt._shield.horizon, rt._shield.margin) == (cfg.method.shield_horizon, cfg.method.shield_margin)
        assert rt._shield.obstacle_contact == env_cfg.agent_radius + env_cfg.obstacle_radius
        assert rt._shield.agent_contact == 2 * env_cfg.agent_radius
        # the arena's 0.15 m robots: the contact distances come from policy.json, not the field's defaults
        arena = _cfg(method, "scenario=arena")
        arena_env = build_env_config(arena.env, arena.scenario, arena.reward, arena.robot)
        small = FormationRuntime(export(arena, arena_env, tmp_path / "arena").onnx,
                                 torch.tensor(arena_env.offsets, dtype=torch.float32))
        assert small._shield.agent_contact == pytest.approx(2 * arena_env.agent_radius)
        assert small._shield.agent_contact < rt._shield.agent_contact
        assert small._shield.obstacle_contact == pytest.approx(arena_env.agent_radius + arena_env.obstacle_radius)
        assert meta["shield_moving_horizon"] is None and rt._shield.moving_horizon is None  # off unless set
        assert meta["shield_moving_min_speed"] is None and rt._shield.moving_min_speed is None
        looking = FormationRuntime(export(_cfg(method, "method.shield_moving_horizon=1.0",
                                               "method.shield_moving_min_speed=0.25"), env_cfg,
                                          tmp_path / "moving").onnx, offsets)
        assert looking._shield.moving_horizon == 1.0 and looking._shield.horizon == rt._shield.horizon
        assert looking._shield.moving_min_speed == 0.25
        blind = FormationRuntime(looking.model_path, offsets, shield_moving_horizon=False)._shield
        assert blind.moving_horizon is None and blind.moving_min_speed is None  # the minimum goes with the horizon
        every = FormationRuntime(looking.model_path, offsets, shield_moving_min_speed=False)._shield
        assert every.moving_horizon == 1.0 and every.moving_min_speed is None
        with pytest.raises(ValueError, match="shield_moving_min_speed=0.5: needs shield_moving_horizon"):
            FormationRuntime(looking.model_path, offsets, shield_moving_horizon=False, shield_moving_min_speed=0.5)
        for key, bad in (("edge_margin", "wide"), ("shield_margin", "wide"), ("shield_horizon", True)):
            with pytest.raises(ValueError, match=f"{key}="):  # the runtime's settings are checked by the masks too
                FormationRuntime(looking.model_path, offsets, **{key: bad})
    assert not FormationRuntime(paths.onnx, offsets, edge_mask=False).edge_mask
    assert not FormationRuntime(paths.onnx, offsets, shield=False).shield
    assert meta["terminal_radius"] is None and rt.terminal_radius is None  # the terminal approach: off unless set
    assert meta["terminal_consensus_max"] is None
    if shielded:  # one export with the rule (its mask settings are ours_shield's); each export takes ~15 s
        ruled = export(_cfg(method, "method.terminal_radius=0.5", "method.terminal_consensus_max=0.5"), env_cfg,
                       tmp_path / "terminal")
        ruled_meta = json.loads(ruled.meta.read_text())
        assert (ruled_meta["terminal_radius"], ruled_meta["terminal_consensus_max"]) == (0.5, 0.5)
        rule_rt = FormationRuntime(ruled.onnx, offsets)
        assert (rule_rt.terminal_radius, rule_rt._terminal.consensus_max) == (0.5, 0.5)
        assert FormationRuntime(ruled.onnx, offsets, terminal_radius=1.0)._terminal.radius == 1.0
        assert FormationRuntime(ruled.onnx, offsets, terminal_radius=False)._terminal is None  # False: off
    with pytest.raises(ValueError, match="method.terminal_radius=-0.5: must be a finite distance"):
        export(_cfg(method, "method.terminal_radius=-0.5", "export.random_init=true"), env_cfg, tmp_path / "bad")


def test_policy_json_takes_the_scenario_s_mask_settings() -> None:
    """A method's per_scenario mask settings reach policy.json as they reach the evaluated policy (the export
    read the method's top-level values only)."""
    from formation.export import _run_time_settings
    from formation.methods import make_method

    for scenario, margin in (("dense", 0.35), ("sparse", 0.4), ("arena", 0.2)):
        cfg = _cfg("ours_distill_shield", f"scenario={scenario}", "+method.per_scenario.dense.edge_margin=0.35",
                   "+method.per_scenario.dense.shield_margin=0.05")
        env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
        got = _run_time_settings(cfg, env_cfg)
        policy = make_method(cfg, env_cfg)
        assert got["edge_margin"] == policy.edge_mask.margin == margin
        assert got["shield_margin"] == policy.shield.margin == (0.05 if scenario == "dense" else 0.1)
        assert got["shield_moving_horizon"] == policy.shield.moving_horizon == 1.0
        assert (got["terminal_radius"], got["terminal_consensus_max"]) == (0.5, 0.75)
    # the export checks the masks' settings as the policy does, also with random weights (no policy loaded)
    for bad, match in (("method.edge_margin=wide", "method.edge_margin='wide'"),
                       ("method.shield_moving_min_speed=true", "shield_moving_min_speed=True"),
                       ("method.shield_moving_horizon=null", "needs shield_moving_horizon")):
        cfg = _cfg("ours_distill_shield", "export.random_init=true", bad,
                   *(["method.shield_moving_min_speed=0.25"] if "horizon=null" in bad else []))
        env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
        with pytest.raises(ValueError, match=match):
            _run_time_settings(cfg, env_cfg)
    off = _cfg("ours", "export.random_init=true")  # no mask: the defaults, marked off
    got = _run_time_settings(off, build_env_config(off.env, off.scenario, off.reward, off.robot))
    assert (got["edge_mask"], got["shield"], got["shield_moving_horizon"], got["terminal_radius"]) == (False, False,
                                                                                                      None, None)


def test_a_random_actor_leaves_the_callers_generator_alone() -> None:
    """export.random_init seeds a forked generator: the actor is the same for a seed, and torch's own generator
    is where the caller left it (a later draw in the same process is unchanged)."""
    from formation.export import random_actor
    from formation.policies.checkpoint import load_checkpoint

    spec = load_checkpoint(REPO_ROOT / "formation/policies/shipped/ours.pt")["network"]
    torch.manual_seed(3)
    before = torch.get_rng_state()
    a = random_actor(spec, seed=1)
    assert torch.equal(torch.get_rng_state(), before)
    b = random_actor(spec, seed=1)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))

