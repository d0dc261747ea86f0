"""Export the learned actor (obstacle encoder included) as ONNX and TorchScript for deployment (issue 7).

``python run.py mode=export method=ours`` writes into the Hydra run folder:

* ``policy.onnx``: opset 18, inputs ``own`` f32 ``[B, 6]``, ``entities`` f32 ``[B, K, 4]``,
  ``entity_count`` i64 ``[B]`` (separate actors, ``network.shared_actor=false``: also ``agent`` i64 ``[B]``, each
  row's formation index); outputs ``logits`` f32 ``[B, 40]`` and ``action`` i64 ``[B]`` (the
  greedy action, argmax of the logits). B and K are dynamic.
* ``policy.pt``: the same module as TorchScript (``torch.jit.load``), same inputs and outputs.
* ``policy.json``: what a robot program needs besides the weights: the observation's parameters
  (sensing radius, K, bound of the walls, consensus gain, action table), the network spec, the
  checkpoint it came from, and the export check's measured differences. :mod:`formation.runtime`
  reads it.

Observations are the raw ones of docs/CONTRACTS.md (heading and speed, unscaled entities): the
exported graph contains the feature transform, the observation normaliser, the LSTM (or the nearest-
entity encoder of method=mappo) and the MLP, so nothing has to be re-implemented on the robot.

Without a trained checkpoint the export fails with a one-line error; ``export.random_init=true``
exports a randomly initialised network instead (to test the deployment chain before training ends).
Every export is checked before it is written off as done: onnxruntime's and TorchScript's outputs
must equal the live policy's (:class:`formation.policies.learned.LearnedPolicy`) on random
observations that include rows with no entity and rows with all K slots valid.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
from omegaconf import DictConfig, OmegaConf

from formation.env import ConfigError, EnvConfig
from formation.env.masks import CollisionShield, EdgeMask
from formation.policies.models import (
    NUM_ACTIONS,
    EntityActor,
    ExportedActor,
    build_actor,
    canonical_own,
    check_action_space,
    network_spec,
    to_world_actions,
)

FORMAT = "formation-policy-v1"
INPUT_NAMES = ("own", "entities", "entity_count")
AGENT_INPUT = "agent"  # separate actors (network.shared_actor=false): i64 [B], the row's agent index
OUTPUT_NAMES = ("logits", "action")
ONNX_OPSET = 18
# Export checks: logits agree to float32 rounding of a different kernel order; actions must be equal.
LOGIT_ATOL = 1e-4
LOGIT_RTOL = 1e-4


class PolicyModule(nn.Module):
    """``(own [B,6], entities [B,K,4], entity_count [B]) -> (logits [B,40], action [B])``, world actions.

    Reuses :class:`~formation.policies.models.ExportedActor`'s self-contained copy of the actor
    (normaliser, encoder with padding trimming and bf16 off, MLP, frame) and returns the logits as
    well as the greedy action, which ExportedActor alone does not. With ``network.frame=goal`` the
    network's logits are in the goal-aligned frame; here they are permuted into the env's world
    action order, so ``logits[b, a]`` always scores world action ``a`` and ``action`` equals
    ExportedActor's (and :class:`~formation.policies.learned.LearnedPolicy`'s greedy) action.
    """

    def __init__(self, actor: EntityActor) -> None:
        super().__init__()
        self.core = ExportedActor(actor)
        self.frame = actor.frame if hasattr(actor, "frame") else "world"
        self.register_buffer("action_ids", torch.arange(NUM_ACTIONS), persistent=False)

    def forward(
        self, own: torch.Tensor, entities: torch.Tensor, entity_count: torch.Tensor, agent: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        local, q = self.core.local_logits(own, entities, entity_count, agent)
        action = to_world_actions(local.argmax(dim=-1), q)
        if q is None:
            return local, action
        return world_logits(local, q, self.action_ids), action


def world_logits(local: torch.Tensor, q: torch.Tensor, action_ids: torch.Tensor | None = None,
                 num_directions: int = 8) -> torch.Tensor:
    """Goal-frame logits ``[B, A]`` -> world order: world action ``s*8 + d`` is local ``s*8 + (d - q) % 8``."""
    w = torch.arange(local.shape[-1], device=local.device) if action_ids is None else action_ids
    w = w.unsqueeze(0)
    src = (w // num_directions) * num_directions + (w % num_directions - q.reshape(-1, 1)) % num_directions
    return local.gather(-1, src.expand(local.shape[0], -1))


@dataclass
class ExportPaths:
    onnx: Path
    torchscript: Path
    meta: Path


# --------------------------------------------------------------------------------------
# Building the actor to export
# --------------------------------------------------------------------------------------
def spec_from_config(cfg: DictConfig, env_cfg: EnvConfig) -> dict[str, Any]:
    """The network spec training would use for ``cfg`` (network group + method.encoder)."""
    net = OmegaConf.to_container(cfg.network, resolve=True)
    assert isinstance(net, dict)
    net["encoder"] = str(cfg.method.encoder)
    k = int(net.get("max_entities") or env_cfg.max_entities)
    return network_spec(net, env_cfg.num_agents, k)


def random_actor(spec: dict[str, Any], seed: int = 0) -> EntityActor:
    """A randomly initialised actor whose every part matters to the output.

    A fresh actor's normaliser is the identity and its last layer is tiny (gain 0.01, a near-uniform
    policy), so comparing two implementations on it would hardly test anything: here the normaliser
    gets random statistics and the last layer gain 1.
    """
    with torch.random.fork_rng():  # the same draws as seeding torch itself, without moving the caller's generator
        torch.manual_seed(seed)
        actor = build_actor(spec).eval()
    gen = torch.Generator().manual_seed(seed)
    for core in actor.cores():  # separate actors: every agent's network
        norm = core.obs_normalizer
        if hasattr(norm, "_mean"):
            with torch.no_grad():
                norm._mean.copy_(torch.randn(norm._mean.shape, generator=gen))
                norm._std.copy_(torch.rand(norm._std.shape, generator=gen) * 2 + 0.2)
                norm._var.copy_(norm._std.square())
        last = [m for m in core.mlp.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.copy_(torch.randn(last.weight.shape, generator=gen) / last.weight.shape[1] ** 0.5)
    return actor


def load_actor(cfg: DictConfig, env_cfg: EnvConfig) -> tuple[EntityActor, dict[str, Any]]:
    """The method's trained actor (eval.checkpoint, else the shipped method.checkpoint) and its spec.

    ``export.random_init=true`` gives a random network.
    """
    if str(OmegaConf.select(cfg, "method.kind", default="")) != "learned":
        raise ConfigError(f"mode=export applies to learned methods (ours, mappo), not method={cfg.method.name}")
    if bool(OmegaConf.select(cfg, "export.random_init", default=False)):
        check_action_space(env_cfg, f"method={cfg.method.name}'s actor")  # (load_learned_policy checks a checkpoint)
        spec = spec_from_config(cfg, env_cfg)
        seed = int(OmegaConf.select(cfg, "seed", default=0))
        return random_actor(spec, seed), {"checkpoint": None, "random_init": True, "network": spec}
    from formation.policies.learned import REPO_ROOT, load_learned_policy

    try:
        policy = load_learned_policy(cfg, env_cfg)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{err}; or pass export.random_init=true to export an untrained network") from err
    from formation.methods import check_team_size

    check_team_size(policy, env_cfg)  # policy.json's env block is this run's world, its network block the training's
    path = Path(policy.checkpoint)  # the file load_learned_policy chose (eval, per-scenario or shipped)
    if not path.is_absolute():
        path = REPO_ROOT / path
    return policy.actor, {"checkpoint": str(path), "checkpoint_sha256": policy.checkpoint_sha256,
                          "random_init": False, "network": dict(policy.network)}


# --------------------------------------------------------------------------------------
# Observations for the checks
# --------------------------------------------------------------------------------------
def random_observations(
    rows: int, k: int, gen: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random raw observations ``own [rows,6]``, ``entities [rows,k,4]``, ``entity_count [rows]``.

    Row 0 has no entity and row 1 all k; counts are uniform otherwise. Entities are right-padded with
    zeros (as the env delivers them); values have the env's scales (metres within the sensing radius,
    speeds up to 1 m/s, headings in [-pi, pi]).
    """
    gen = gen or torch.Generator().manual_seed(0)
    count = torch.randint(0, k + 1, (rows,), generator=gen)
    count[0] = 0
    if rows > 1:
        count[1] = k
    own = torch.cat(
        [
            (torch.rand(rows, 2, generator=gen) * 2 - 1) * 12,  # goal offset, m
            torch.rand(rows, 1, generator=gen),  # speed
            (torch.rand(rows, 1, generator=gen) * 2 - 1) * torch.pi,  # heading
            (torch.rand(rows, 2, generator=gen) * 2 - 1),  # consensus velocity
        ],
        dim=-1,
    )
    ent = torch.cat(
        [(torch.rand(rows, k, 2, generator=gen) * 2 - 1) * 6, torch.rand(rows, k, 2, generator=gen) * 2 - 1], -1
    )
    ent = ent * (torch.arange(k).view(1, k, 1) < count.view(rows, 1, 1))
    return own, ent, count


# --------------------------------------------------------------------------------------
# Writing and loading
# --------------------------------------------------------------------------------------
def input_names(module: PolicyModule) -> tuple[str, ...]:
    """The graph's inputs: separate actors also take each row's agent index."""
    return INPUT_NAMES if module.core.shared else (*INPUT_NAMES, AGENT_INPUT)


def _example(module: PolicyModule, k: int) -> tuple[torch.Tensor, ...]:
    rows = random_observations(4, k)
    return rows if module.core.shared else (*rows, torch.arange(4) % (len(module.core.peers) + 1))


def export_onnx(module: PolicyModule, path: Path, k: int) -> Path:
    """torch.export-based ONNX export with dynamic batch and entity-slot dimensions."""
    example = _example(module, k)
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    slots = torch.export.Dim("slots", min=1, max=1024)
    shapes = {"own": {0: batch}, "entities": {0: batch, 1: slots}, "entity_count": {0: batch}}
    if not module.core.shared:
        shapes[AGENT_INPUT] = {0: batch}
    path.parent.mkdir(parents=True, exist_ok=True)
    # torch 2.13 workaround: the exporter swaps in a while_loop LSTM decomposition (dynamic sequence
    # length) only while it runs, but aten.lstm's dispatch cache keeps the kernel resolved by an earlier
    # export, so a second export in the same process unrolls the LSTM and fixes K. Clearing the cache
    # makes every export take the while_loop path (check_export verifies a dynamic K).
    for op in (torch.ops.aten.lstm.input, torch.ops.aten.gru.input):
        cache = getattr(op, "_dispatch_cache", None)
        if isinstance(cache, dict):
            cache.clear()
    quiet = [logging.getLogger(n) for n in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export")]
    levels = [lg.level for lg in quiet]
    try:
        for lg in quiet:
            lg.setLevel(logging.ERROR)
        # the exporter prints its progress to stdout and warns about torchvision; keep the run quiet
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            prog = torch.onnx.export(
                module, example, dynamo=True, opset_version=ONNX_OPSET, input_names=list(input_names(module)),
                output_names=list(OUTPUT_NAMES), dynamic_shapes=shapes, verbose=False,
            )
    finally:
        for lg, level in zip(quiet, levels, strict=True):
            lg.setLevel(level)
    assert prog is not None
    prog.save(str(path))
    return path


def export_torchscript(module: PolicyModule, path: Path, k: int) -> Path:
    """Traced TorchScript (tracing keeps B and K dynamic: the encoder has no data-dependent branch)."""
    example = _example(module, k)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # nn.LSTM's shape checks warn under tracing; shapes stay dynamic
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(module, example, check_trace=False)
    traced.save(str(path))
    return path


def onnx_session(path: str | Path, threads: int = 1) -> Any:
    """onnxruntime CPU session with ``threads`` intra-op threads and sequential execution."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def run_onnx(session: Any, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor,
             agent: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    feeds = {"own": own.numpy().astype(np.float32), "entities": entities.numpy().astype(np.float32),
             "entity_count": count.numpy().astype(np.int64)}
    if agent is not None:
        feeds[AGENT_INPUT] = agent.numpy().astype(np.int64)
    logits, action = session.run(list(OUTPUT_NAMES), feeds)
    return logits, action


def onnx_ops(path: str | Path) -> set[str]:
    """The op types of an ONNX graph (the tests check that an LSTM is among them for method=ours)."""
    import onnx

    return {n.op_type for n in onnx.load(str(path)).graph.node}


def live_logits(actor: EntityActor, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor,
                agent: torch.Tensor | None = None) -> torch.Tensor:
    """The live actor's logits ``[B, 40]`` in world action order (what :class:`PolicyModule` returns)."""
    logits = actor.logits(own, entities, count, agent)
    if getattr(actor, "frame", "world") == "world":
        return logits
    _, q = canonical_own(own, actor.frame)
    assert q is not None
    return world_logits(logits, q)


def check_export(actor: EntityActor, paths: ExportPaths, k: int, rows: int = 256, seed: int = 0
                 ) -> dict[str, float]:
    """Compare onnxruntime and TorchScript with the live policy on random observations; raise on mismatch.

    Checked for K slots (the exported size) and for 2K (B and K are dynamic). Returns the largest
    absolute logit differences.
    """
    from formation.policies.learned import LearnedPolicy

    live = LearnedPolicy(actor)
    session = onnx_session(paths.onnx)
    with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; the format is still wanted
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.load(str(paths.torchscript))
    gen = torch.Generator().manual_seed(seed)
    worst = {"onnx_max_abs_logit_diff": 0.0, "torchscript_max_abs_logit_diff": 0.0}
    n = len(actor.cores())  # separate actors: rows in teams of n, agents 0..n-1, as the evaluation's
    for kk, b in ((k, rows), (2 * k, 7), (k, 1)):
        b = -(-b // n) * n
        own, ent, count = random_observations(b, kk, gen)
        agent = None if actor.shared else torch.arange(b) % n
        extra = () if agent is None else (agent,)
        with torch.inference_mode():
            ref = live_logits(actor, own, ent, count, agent)
            team = {"own": own.view(b // n, n, 6), "entities": ent.view(b // n, n, kk, 4),
                    "entity_count": count.view(b // n, n)}
            ref_a = live.act(team).reshape(b)
            ts_logits, ts_a = scripted(own, ent, count, *extra)
        ox_logits, ox_a = run_onnx(session, own, ent, count, agent)
        for name, lg, a in (("onnx", torch.from_numpy(ox_logits), torch.from_numpy(ox_a)),
                            ("torchscript", ts_logits, ts_a)):
            diff = float((lg - ref).abs().max())
            worst[f"{name}_max_abs_logit_diff"] = max(worst[f"{name}_max_abs_logit_diff"], diff)
            if not torch.allclose(lg, ref, atol=LOGIT_ATOL, rtol=LOGIT_RTOL):
                raise RuntimeError(f"export check: {name} logits differ from the live policy by {diff:.3g}")
            if not torch.equal(a.long(), ref_a):
                raise RuntimeError(f"export check: {name} greedy actions differ from the live policy's "
                                   f"in {int((a.long() != ref_a).sum())} of {b} rows")
    return worst


def export_actor(actor: EntityActor, out_dir: str | Path, k: int, meta: dict[str, Any] | None = None,
                 name: str = "policy", check: bool = True) -> ExportPaths:
    """Write ``<name>.onnx``, ``<name>.pt`` (TorchScript) and ``<name>.json`` into ``out_dir``."""
    out_dir = Path(out_dir)
    actor = actor.eval()
    module = PolicyModule(actor).eval()
    paths = ExportPaths(out_dir / f"{name}.onnx", out_dir / f"{name}.pt", out_dir / f"{name}.json")
    export_onnx(module, paths.onnx, k)
    export_torchscript(module, paths.torchscript, k)
    info: dict[str, Any] = {
        "format": FORMAT,
        "inputs": {"own": "f32 [B, 6] g_x, g_y (goal slot minus position, m), speed (m/s), heading (rad: atan2 of "
                          "the measured velocity, not the yaw), v_fx, v_fy (consensus velocity, m/s); world frame",
                   "entities": "f32 [B, K, 4] rel_x, rel_y (entity minus robot, m), v_x, v_y (the entity's own "
                               "velocity, m/s, not relative; 0 for walls); world frame; far to near, zero "
                               "right-padded",
                   "entity_count": "i64 [B] valid entities per row",
                   **({} if actor.shared else {AGENT_INPUT: "i64 [B] the row's agent index (separate actors)"})},
        "outputs": {"logits": "f32 [B, 40] scores of the env's world action indices (speed_idx * 8 + dir_idx)",
                    "action": "i64 [B] greedy world action index"},
        "max_entities": int(k),
        "encoder": actor.encoder_kind,
        # separate actors take the row's agent index; formation.runtime feeds its robot's
        "shared_actor": actor.shared,
        **({} if actor.shared else {"actor_agents": len(actor.cores())}),
        "onnx_opset": ONNX_OPSET,
        "torch": torch.__version__,
        **(meta or {}),
    }
    from formation.runtime import file_sha256

    # the runtime refuses a model that is not the one this JSON describes (a policy.json of another export)
    info["files"] = {"onnx": file_sha256(paths.onnx), "torchscript": file_sha256(paths.torchscript)}
    if check:
        info["check"] = check_export(actor, paths, k)
    paths.meta.write_text(json.dumps(info, indent=2))
    return paths


def env_meta(env_cfg: EnvConfig) -> dict[str, Any]:
    """The observation and action parameters of the world the policy is deployed in."""
    return {
        "scenario": env_cfg.scenario,
        "num_agents": env_cfg.num_agents,
        "offsets_canonical": [list(o) for o in env_cfg.offsets],
        "sensing_radius": env_cfg.sensing_radius,
        "env_max_entities": env_cfg.max_entities,
        "sense_walls": env_cfg.sense_walls,
        "bound": env_cfg.bound,
        "consensus_gain": env_cfg.consensus_gain,
        "max_speed": env_cfg.max_speed,
        "speed_levels": list(env_cfg.speed_levels),
        "num_directions": env_cfg.num_directions,
        "dt": env_cfg.dt,
        "agent_radius": env_cfg.agent_radius,
        "obstacle_radius": env_cfg.obstacle_radius,
    }


def _run_time_settings(cfg: DictConfig, env_cfg: EnvConfig) -> dict[str, Any]:
    """What FormationRuntime applies around the network, for env_cfg's scenario (``per_scenario`` applied, as
    the evaluated policy has it): the masks' settings and the terminal approach, checked (also for
    ``export.random_init=true``, which loads no policy)."""
    from formation.methods import method_keys_given, scenario_params
    from formation.policies.learned import masks_for_method, terminal_for_method

    method = scenario_params(OmegaConf.to_container(cfg.method, resolve=True), env_cfg.scenario,  # type: ignore[arg-type]
                             method_keys_given())
    edge, shield = masks_for_method(method, env_cfg)  # the masks the policy gets, so the same checks
    rule = terminal_for_method(method, env_cfg)
    return {"edge_mask": edge is not None,
            "edge_margin": EdgeMask.DEFAULT_MARGIN if edge is None else edge.margin,
            "shield": shield is not None,
            "shield_horizon": CollisionShield.DEFAULT_HORIZON if shield is None else shield.horizon,
            "shield_margin": CollisionShield.DEFAULT_MARGIN if shield is None else shield.margin,
            "shield_moving_horizon": None if shield is None else shield.moving_horizon,
            "shield_moving_min_speed": None if shield is None else shield.moving_min_speed,
            "terminal_radius": None if rule is None else rule.radius,
            "terminal_consensus_max": None if rule is None else rule.consensus_max}


def export(cfg: DictConfig, env_cfg: EnvConfig, out_dir: Path) -> ExportPaths:
    """``mode=export``: the method's actor to ONNX + TorchScript + JSON in ``out_dir``, checked."""
    actor, info = load_actor(cfg, env_cfg)
    k = int(info["network"]["max_entities"])
    meta = {"method": str(cfg.method.name), **info, "env": env_meta(env_cfg),
            **_run_time_settings(cfg, env_cfg)}  # FormationRuntime applies them
    paths = export_actor(actor, out_dir, k, meta)
    chk = json.loads(paths.meta.read_text())["check"]
    src = "random initialisation" if info["random_init"] else info["checkpoint"]
    print(f"exported {cfg.method.name} ({actor.encoder_kind} encoder, K={k}, from {src}):")
    for p in (paths.onnx, paths.torchscript, paths.meta):
        print(f"  {p}")
    print(f"check against the live policy: max |logit diff| onnxruntime {chk['onnx_max_abs_logit_diff']:.2e}, "
          f"TorchScript {chk['torchscript_max_abs_logit_diff']:.2e}; greedy actions equal")
    return paths
