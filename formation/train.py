"""MAPPO training of the learned policies (method=ours: LSTM encoder; method=mappo: nearest entity).

``python run.py mode=train method=ours`` calls :func:`train`. rsl-rl-lib 5.5.2's OnPolicyRunner and
PPO do the learning (rollout storage, GAE, clipped surrogate); this module adds what the project
needs around them: the multi-agent adapter, a density curriculum, TensorBoard logs of the
project's metrics, a progress bar, atomic resumable checkpoints and a wall-clock budget.
See docs/training.md for the choices and their measurements.

Run training processes with the allocator setting of PERF-NOTES.md (it must be in the process's
environment at start, which run.py cannot do for itself):
``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000 MALLOC_TOP_PAD_=1073741824``.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from rsl_rl.runners import OnPolicyRunner
from tqdm import tqdm

from formation.env import CAUSES, ConfigError, FormationEnv, build_env_config, config_number
from formation.env.config import run_command
from formation.env.masks import TERMINAL_SETTINGS
from formation.methods import compose_with, move_hydra_folder_into, scenario_params
from formation.policies.checkpoint import (
    Interrupted,
    check_network,
    load_checkpoint,
    save_checkpoint,
    write_atomically,
)
from formation.policies.curriculum import DensityCurriculum
from formation.policies.encoder import reprobe_bf16_lstm
from formation.policies.learned import masks_for_method
from formation.policies.models import (
    CRITIC_GROUPS,
    actor_cfg,
    actor_groups,
    check_action_space,
    critic_cfg,
    network_spec,
    separate_actor_state,
    widen_actor_state,
)
from formation.policies.rsl_env import RslFormationEnv

# Training episodes come from seeds 2^31 + train.seed. Episode k of seed s is a pure function of (s, k) and
# evaluation uses episodes 0..E-1 of eval.seed (0, and 1000+ for validation), so without the offset a run
# trained with seed 0 would replay evaluation episodes (with its stage's obstacle counts) at every start
# and resume. Seeds enter the episode hash modulo 2^32, so the two ranges never meet below 2^31.
TRAIN_EPISODE_SEEDS = 2**31


def training_episode_seed(seed: int) -> int:
    """The environment seed of training (and demonstration) episodes for ``train.seed``."""
    return TRAIN_EPISODE_SEEDS + int(seed)


ALLOCATOR_ENV = {
    "MALLOC_MMAP_MAX_": "0",
    "MALLOC_TRIM_THRESHOLD_": "100000000000",
    "MALLOC_TOP_PAD_": "1073741824",
}


def _plain(node: Any) -> Any:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    return copy.deepcopy(node)


def _get(d: dict, key: str, default: Any = None) -> Any:
    v = d.get(key, default)
    return default if v is None else v


def resolve_settings(cfg: DictConfig) -> dict[str, Any]:
    """One plain dict of everything training uses: the cost recipe (worlds, rollout length, epochs, minibatches)
    from the network group unless train sets a number (train.num_envs, train.ppo.num_learning_epochs, ...)."""
    tc = _plain(cfg.train)
    net = _plain(cfg.network)
    method = _plain(cfg.method)
    net["encoder"] = _get(method, "encoder", _get(net, "encoder", "lstm"))
    ppo = dict(tc.get("ppo", {}))
    for where, key in ((tc, "num_envs"), (tc, "num_steps"), (ppo, "num_learning_epochs"), (ppo, "num_mini_batches")):
        if where.get(key) is None:
            where[key] = net.get(key)
        if where[key] is None:
            name = f"train.{'ppo.' if where is ppo else ''}{key}"
            raise ConfigError(f"{name} and network.{key} are both null: set one of them")
    tc["ppo"] = ppo
    tc["threads"] = int(_get(tc, "threads", cfg.get("threads", 1)))
    # training episodes are seeds 2**31 + seed (never an evaluation seed), which must stay below 2**32
    tc["seed"] = config_number("train.seed", _get(tc, "seed", cfg.get("seed", 0)), int, at_least=0,
                               at_most=2**31 - 2)  # (a warm start's demonstrations use seed + 1)
    tc["device"] = str(_get(tc, "device", cfg.get("device", "cpu")))
    return {"train": tc, "network": net, "method": method}


def _stages(tc: dict, scenario: Any) -> list[tuple[int, int]]:
    final = (int(scenario.num_dynamic), int(scenario.num_static))
    cur = tc.get("curriculum", {}) or {}
    if not cur.get("enabled", False):
        return [final]
    stages = [(int(a), int(b)) for a, b in cur["stages"] if a <= final[0] and b <= final[1]]
    if not stages or stages[-1] != final:
        stages.append(final)
    return stages


def _out_dir(cfg: DictConfig, tc: dict, resume: str | None) -> Path:
    if resume:
        return Path(resume).resolve().parent
    if tc.get("out_dir"):
        return Path(tc["out_dir"])
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except Exception:  # not under Hydra (tests, notebooks)
        return Path("outputs/train") / f"{cfg.method.name}_{time.strftime('%Y-%m-%d_%H-%M-%S')}"


def _freeze_actor(alg: Any) -> tuple[dict[str, torch.Tensor], dict[torch.nn.Parameter, Any]]:
    """The actor's weights and its optimiser state, to be put back after a critic-only update."""
    state = alg.optimizer.state
    return (copy.deepcopy(alg._raw_actor.state_dict()),
            {p: copy.deepcopy(state[p]) for p in alg._raw_actor.parameters() if p in state})


def _thaw_actor(alg: Any, frozen: tuple[dict[str, torch.Tensor], dict[torch.nn.Parameter, Any]]) -> None:
    """Undo an update's actor step, Adam's moments and step count included: the warm-up's actor gradients
    came from a critic not yet fitted, so they must not shape the first real steps either."""
    weights, moments = frozen
    alg._raw_actor.load_state_dict(weights)
    for p in alg._raw_actor.parameters():
        if p in moments:
            alg.optimizer.state[p] = moments[p]
        else:
            alg.optimizer.state.pop(p, None)


def window_rates(rows: list[dict[str, float]]) -> dict[str, float]:
    """Episode-weighted success, collision and timeout rates and mean episode reward over several iterations'
    metrics rows (NaN where no episode ended), and the episode count."""
    n = sum(int(r["Episode/count"]) for r in rows)
    out: dict[str, float] = {"episodes": n}
    for key, col in (("success", "Episode/success_rate"), ("collision", "Episode/collision_rate"),
                     ("timeout", "Episode/timeout_rate"), ("reward", "Train/mean_episode_reward")):
        out[key] = sum(r[col] * r["Episode/count"] for r in rows if r["Episode/count"]) / n if n else math.nan
    return out


class _EpisodeStats:
    """Per-iteration aggregates of finished episodes and per-step reward terms (unscaled)."""

    KEYS = ("success", "collision", "timeout", "out_of_bounds")

    def __init__(self, num_worlds: int) -> None:
        self.ret = torch.zeros(num_worlds)
        self.clear()

    def clear(self) -> None:
        self.episodes = 0
        self.counts = dict.fromkeys(self.KEYS, 0.0)
        self.time_sum = 0.0
        self.success_time_sum = 0.0
        self.return_sum = 0.0
        self.terms: dict[str, float] = {}
        self.steps = 0
        self.reward_sum = 0.0

    def add(self, reward: torch.Tensor, info: dict) -> tuple[torch.Tensor, torch.Tensor]:
        b = reward.shape[0]
        self.steps += b
        self.reward_sum += float(reward.sum())
        for k, v in info.get("reward_terms", {}).items():
            self.terms[k] = self.terms.get(k, 0.0) + float(v.sum())
        self.ret += reward.float()
        done = info.get("done")
        if done is None or not bool(done.any()):
            return torch.zeros(b, dtype=torch.bool), torch.zeros(b, dtype=torch.bool)
        ep = info["episode"]
        self.episodes += int(done.sum())
        cause = ep["cause"][done]  # one outcome per episode, as the evaluation's rates count them
        collided = (cause >= CAUSES.index("collision_agent")) & (cause <= CAUSES.index("collision_static"))
        for k, ended in (("success", cause == CAUSES.index("success")), ("collision", collided),
                         ("timeout", cause == CAUSES.index("timeout")),
                         ("out_of_bounds", cause == CAUSES.index("out_of_bounds"))):
            self.counts[k] += float(ended.sum())
        self.time_sum += float(ep["time_s"][done].sum())
        self.success_time_sum += float(ep["time_s"][done & ep["success"]].sum())
        self.return_sum += float(self.ret[done].sum())
        self.ret[done] = 0.0
        return done, ep["success"] & done

    def summary(self) -> dict[str, float]:
        n = max(self.episodes, 1)
        out = {f"Episode/{k}_rate": self.counts[k] / n if self.episodes else math.nan for k in self.KEYS}
        out["Episode/count"] = float(self.episodes)
        out["Episode/mean_time_s"] = self.time_sum / n if self.episodes else math.nan
        succ = self.counts["success"]
        out["Episode/mean_success_time_s"] = self.success_time_sum / succ if succ else math.nan
        out["Train/mean_episode_reward"] = self.return_sum / n if self.episodes else math.nan
        steps = max(self.steps, 1)
        out["Train/mean_step_reward"] = self.reward_sum / steps
        for k, v in self.terms.items():
            out[f"Reward/{k}"] = v / steps
        return out


class FormationRunner(OnPolicyRunner):
    """rsl-rl's OnPolicyRunner with the project's loop around the same act/step/update calls."""

    env: RslFormationEnv

    def train_loop(
        self,
        total_iterations: int,
        curriculum: DensityCurriculum,
        save: Callable[[int, str], Path],
        writer: Any,
        metrics_path: Path,
        max_seconds: float = 0.0,
        save_interval: int = 10,
        keep_every: int = 0,
        progress: bool = True,
        log_every: int = 10,
        desc: str = "train",
        stop_flag: list[bool] | None = None,
        elapsed_before: float = 0.0,
        actor_frozen_until: int = 0,
        live: Any = None,
    ) -> int:
        """Run iterations ``current_learning_iteration .. total_iterations - 1``; returns the count done.

        ``live`` (a dashboards.live.LiveView) gets world 0 every step and reward/success every iteration;
        its calls never block (frames are dropped when no browser keeps up)."""
        env, alg = self.env, self.alg
        stats = _EpisodeStats(env.num_worlds)
        obs = env.get_observations().to(self.device)
        alg.train_mode()
        start_it = self.current_learning_iteration
        t_start = time.time()
        bar = tqdm(
            total=total_iterations,
            initial=start_it,
            desc=desc,
            disable=not progress,
            dynamic_ncols=True,
            file=sys.stderr,
            mininterval=1.0,
        )
        it = start_it
        since_log: list[dict[str, float]] = []  # the rows since the last summary line (train.progress=false)
        try:
            for it in range(start_it, total_iterations):
                t0 = time.time()
                with torch.inference_mode():
                    for _ in range(self.cfg["num_steps_per_env"]):
                        actions = alg.act(obs)
                        obs, rewards, dones, extras = env.step(actions)
                        alg.process_env_step(obs, rewards, dones, extras)
                        done, success = stats.add(env.last_reward, env.last_info)
                        curriculum.record(done, success)
                        if live is not None:
                            w = env.env
                            live.push_frame(w.agent_pos[0], w.obs_pos[0], w.obs_static[0], w.goal_pos[0],
                                            obstacle_active=w.obs_active[0])
                    t1 = time.time()
                    alg.compute_returns(obs)
                frozen = _freeze_actor(alg) if it < actor_frozen_until else None
                losses = alg.update()  # raises NonFiniteLossError on NaN/inf
                if frozen is not None:  # critic warm-up: keep the initial actor
                    _thaw_actor(alg, frozen)
                t2 = time.time()
                self.current_learning_iteration = it + 1
                # the row describes the iteration's own episodes: the stage they were played on, before a switch
                played = {"Curriculum/stage": curriculum.stage,
                          "Curriculum/stage_success_rate": curriculum.success_rate}
                played["Curriculum/num_dynamic"], played["Curriculum/num_static"] = curriculum.counts()
                advanced = curriculum.maybe_advance(env.env)

                # ---- logging
                world_steps = env.num_worlds * self.cfg["num_steps_per_env"]
                row: dict[str, float] = stats.summary()
                row.update({f"Loss/{k}": v for k, v in losses.items()})
                row["Loss/learning_rate"] = alg.learning_rate
                row.update(played)
                row["Perf/collect_s"] = t1 - t0
                row["Perf/update_s"] = t2 - t1
                row["Perf/iteration_s"] = t2 - t0
                row["Perf/world_steps_per_s"] = world_steps / (t2 - t0)
                row["Perf/agent_steps_per_s"] = world_steps * env.num_agents / (t2 - t0)
                if hasattr(alg._raw_critic, "v_std"):
                    row["Value/return_mean"] = float(alg._raw_critic.v_mean)  # type: ignore[attr-defined]
                    row["Value/return_std"] = float(alg._raw_critic.v_std)  # type: ignore[attr-defined]
                wall = elapsed_before + time.time() - t_start
                row["Perf/wall_s"] = wall
                for k, v in row.items():
                    if not (isinstance(v, float) and math.isnan(v)):
                        writer.add_scalar(k, v, it + 1)
                with open(metrics_path, "a") as f:
                    f.write(
                        json.dumps(
                            {
                                "iteration": it + 1,
                                **{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()},
                            }
                        )
                        + "\n"
                    )
                stats.clear()
                sr = row["Episode/success_rate"]
                if live is not None:
                    live.push_metrics(it + 1, row["Train/mean_episode_reward"], sr)
                bar.set_postfix_str(
                    f"stage {curriculum.stage}/{len(curriculum.stages) - 1} {curriculum.counts()} "
                    f"succ {sr:.2f} stage-succ {curriculum.success_rate:.2f} "
                    f"{row['Perf/world_steps_per_s']:.0f} st/s"
                )
                bar.update(1)
                if advanced:
                    tqdm.write(f"[it {it + 1}] curriculum -> stage {curriculum.stage} {curriculum.counts()}")
                    save(it + 1, f"stage_{curriculum.stage:02d}.pt")
                if not progress:
                    since_log.append(row)
                if not progress and (it + 1) % log_every == 0:
                    # over the episodes of the iterations since the last line (one iteration's may be none)
                    w = window_rates(since_log)
                    since_log.clear()
                    print(
                        f"it {it + 1}/{total_iterations} stage {curriculum.stage} {curriculum.counts()} "
                        f"success {w['success']:.3f} (stage {curriculum.success_rate:.3f}) "
                        f"collision {w['collision']:.3f} timeout {w['timeout']:.3f} "
                        f"reward {w['reward']:.1f} over {w['episodes']} episodes, "
                        f"{row['Perf/iteration_s']:.2f} s/it wall {wall / 60:.1f} min",
                        flush=True,
                    )
                last = it + 1 == total_iterations
                out_of_time = max_seconds > 0 and wall >= max_seconds
                stopping = bool(stop_flag and stop_flag[0])
                if (it + 1) % save_interval == 0 or last or out_of_time or stopping:
                    save(it + 1, "last.pt")
                if keep_every and (it + 1) % keep_every == 0:  # snapshots to validate along the run
                    save(it + 1, f"it{it + 1:04d}.pt")
                if out_of_time or stopping:
                    tqdm.write(
                        f"stopping after iteration {it + 1}: "
                        + ("time budget reached" if out_of_time else "signal received")
                    )
                    break
        finally:
            bar.close()
            writer.flush()
        return self.current_learning_iteration - start_it


def setup(cfg: DictConfig) -> dict[str, Any]:
    """Build env, curriculum, adapter and runner from the config (shared by train and the benchmark)."""
    s = resolve_settings(cfg)
    tc, net, method = s["train"], s["network"], s["method"]
    # before anything is built: a bad number would fail deep in rsl-rl (or not at all: reward_scale=0 zeroes every
    # reward, curriculum.threshold > 1 never advances)
    # (iterations=0 is allowed: with train.init_from it writes the starting weights as iteration 0)
    for key, kind, bounds in (("iterations", int, {"at_least": 0}), ("num_envs", int, {"at_least": 1}),
                              ("num_steps", int, {"at_least": 1}), ("save_interval", int, {"at_least": 1}),
                              ("log_every", int, {"at_least": 1}), ("max_minutes", float, {"at_least": 0})):
        config_number(f"train.{key}", _get(tc, key, 0), kind, **bounds)
    if tc.get("reward_scale") is not None:  # null: chosen below, once the starting checkpoint is known
        config_number("train.reward_scale", tc["reward_scale"], float, above=0)
    for key in ("num_learning_epochs", "num_mini_batches"):
        config_number(f"train.ppo.{key}", tc["ppo"][key], int, at_least=1)
    cur = tc.get("curriculum") or {}
    if cur.get("enabled", True):
        config_number("train.curriculum.threshold", cur.get("threshold", 0.8), float, at_least=0, at_most=1)
        config_number("train.curriculum.min_episodes", cur.get("min_episodes", 1), int, at_least=1)
        config_number("train.curriculum.window", cur.get("window", 1), int, at_least=1)
        config_number("train.curriculum.replay", cur.get("replay", 0.0), float, at_least=0, at_most=1)
    if method.get("kind") != "learned":
        raise ConfigError(f"method={method.get('name')}: mode=train trains a learned method (ours, mappo, ...); "
                          f"{method.get('name')} is a {method.get('kind', 'non-learned')} method with no weights")
    for key in TERMINAL_SETTINGS:
        if method.get(key) is not None:
            raise ConfigError(f"method.{key}={method[key]}: the terminal approach replaces the policy's moves, which "
                              "PPO cannot learn from; train without it (it applies at evaluation and in the runtime)")
    torch.set_num_threads(tc["threads"])
    torch.manual_seed(tc["seed"])
    reprobe_bf16_lstm()  # the probe draws from the generator just seeded, as in a fresh process
    if any(os.environ.get(k) != v for k, v in ALLOCATOR_ENV.items()):
        print(
            "note: the glibc allocator setting of docs/training.md is not set; updates run 1.2-1.9x slower",
            file=sys.stderr,
        )
    resume = tc.get("resume")
    ckpt = load_checkpoint(resume) if resume else None
    if ckpt is not None and "optimizer_state_dict" not in ckpt:
        raise ConfigError(f"train.resume={resume}: this checkpoint has no optimiser state (a distilled or shipped "
                          "policy?); start a new run from its weights with train.init_from instead")
    if ckpt is not None:
        refuse_a_branch(Path(resume), ckpt, "train.resume")
    budget = float(_get(tc, "max_minutes", 0))
    if ckpt is not None and budget > 0 and float(ckpt.get("wall_time_s", 0.0)) >= 60 * budget:
        # the loop checks the clock after an iteration, so it would run one more before stopping
        raise ConfigError(f"train.resume={resume}: the run has trained {float(ckpt['wall_time_s']) / 60:.1f} min, "
                          f"so train.max_minutes={budget:g} is spent; raise it (0 = no budget) to continue")
    init_from = tc.get("init_from")
    if init_from and resume:
        raise ConfigError("train.init_from and train.resume are exclusive: resume continues a run, init_from "
                          "starts a new one from another run's weights")
    init = load_checkpoint(init_from) if init_from else None
    if tc.get("reward_scale") is None:
        # 1.0 from scratch (session 32: unscaled learned the first obstacle stage faster than 0.01); a continuation
        # keeps the scale its critic's value statistics are in (saved_reward_scale: also for older checkpoints)
        start = ckpt if ckpt is not None else init
        tc["reward_scale"] = 1.0 if start is None else saved_reward_scale(start)
    keep_every = _get(tc, "keep_every", 0) or 0
    if not isinstance(keep_every, int) or isinstance(keep_every, bool) or keep_every < 0:
        raise ConfigError(f"train.keep_every={keep_every!r}: must be a whole number of iterations >= 0 (0 = none)")
    warmup = int(_get(tc, "critic_warmup", 0) or 0)
    if warmup < 0:
        raise ConfigError(f"train.critic_warmup={tc['critic_warmup']}: must be >= 0 iterations")
    if ckpt is not None and "critic_warmup" in ckpt and int(ckpt["critic_warmup"]) != warmup:
        # the warm-up counts from the run's iteration 0: another value would freeze or free the actor mid-run
        raise ConfigError(f"checkpoint {resume} was trained with train.critic_warmup={int(ckpt['critic_warmup'])}, "
                          f"the config gives {warmup}: pass train.critic_warmup={int(ckpt['critic_warmup'])} to "
                          "resume it")

    stages = _stages(tc, cfg.scenario)
    overrides: dict[str, Any] = {
        "num_dynamic": stages[0][0],
        "num_static": stages[0][1],
        "max_dynamic": max(a for a, _ in stages),
        "max_static": max(b for _, b in stages),
    }
    if net.get("max_entities"):
        overrides["max_entities"] = int(net["max_entities"])
    # cfg.robot: with env.dynamics=mecanum the wheel model of conf/robot (robot.* overrides included), not the
    # built-in defaults
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot, **overrides)
    check_action_space(env_cfg, f"method={cfg.method.name}'s actor")
    spec = network_spec(net, env_cfg.num_agents, env_cfg.max_entities)
    if ckpt is not None:
        check_network(ckpt, spec, resume)  # one-line error before any work
        saved_stages = ckpt.get("stages")
        if saved_stages is not None and [list(x) for x in stages] != [list(x) for x in saved_stages]:
            # the checkpoint keeps the stage index only: another list would resume at another density
            raise ConfigError(f"checkpoint {resume} was trained with curriculum stages {saved_stages}, the config "
                              f"gives {[list(x) for x in stages]}: pass its train.curriculum.stages (and scenario) "
                              "to resume, or train.init_from to start a new run from its weights")
    widen = separate = False
    if init is not None:
        # A policy trained without the closest-approach features may start one that has them (zero columns),
        # a shared actor may start separate ones (each agent its copy)
        widen = spec["approach_features"] and not init.get("network", {}).get("approach_features", False)
        separate = not spec["shared_actor"] and init.get("network", {}).get("shared_actor", True)
        check_network(init, {**spec, **({"approach_features": False} if widen else {}),
                             **({"shared_actor": True} if separate else {})}, init_from)
    anchor_kl, anchor_state = _check_anchor(tc, ckpt, resume, init, spec)
    shield_coef, advise, shield_from, shield_cfg = _check_shield_loss(cfg, tc, ckpt, resume, env_cfg)

    out_dir = _out_dir(cfg, tc, resume)
    out_dir.mkdir(parents=True, exist_ok=True)
    if resume:
        move_hydra_folder_into(out_dir)
    episode_seed = training_episode_seed(tc["seed"])
    env = FormationEnv(env_cfg, num_envs=int(tc["num_envs"]), seed=episode_seed, device=tc["device"])
    cur_cfg = tc.get("curriculum", {}) or {}
    curriculum = DensityCurriculum(
        stages,
        env.num_envs,
        threshold=float(_get(cur_cfg, "threshold", 0.8)),
        min_episodes=int(_get(cur_cfg, "min_episodes", 200)),
        window=int(_get(cur_cfg, "window", 400)),
        replay=float(_get(cur_cfg, "replay", 0.2)),
        seed=tc["seed"],
    )
    if ckpt is not None:
        curriculum.load_state_dict(ckpt["curriculum"])
    curriculum.start(env)
    edge, shield = masks_for_method(method, env_cfg)  # ours_shield: trained with its masks (available actions)
    if advise is not None and _mask_settings(method) == _mask_settings(shield_cfg):
        advise = (edge, shield)  # a masked method's shield loss learning its own masks: the same objects, made once
    vec = RslFormationEnv(
        env, reward_scale=float(tc["reward_scale"]), seed=episode_seed, frame=str(net.get("frame", "world")),
        edge=edge, shield=shield, advise=advise,
    )

    ppo = dict(tc["ppo"])
    value_norm = bool(ppo.pop("value_norm", False))
    runner_cfg = {
        "num_steps_per_env": int(tc["num_steps"]),
        "save_interval": int(tc["save_interval"]),
        "obs_groups": {"actor": actor_groups(net), "critic": list(CRITIC_GROUPS)},
        "algorithm": {"class_name": "formation.policies.ppo:FormationPPO", **ppo},
        "actor": actor_cfg(net, num_agents=env_cfg.num_agents),
        "critic": critic_cfg(net, value_norm),
        "check_for_nan": True,
        "logger": "tensorboard",
    }
    saved_cfg = copy.deepcopy(runner_cfg)  # rsl-rl mutates the dict it gets
    runner = FormationRunner(vec, runner_cfg, log_dir=None, device=tc["device"])
    return {
        "settings": s,
        "tc": tc,
        "net": net,
        "method": method,
        "ckpt": ckpt,
        "init": init,
        "resume": resume,
        "stages": stages,
        "env_cfg": env_cfg,
        "widen": widen,
        "separate": separate,
        "spec": spec,
        "out_dir": out_dir,
        "env": env,
        "curriculum": curriculum,
        "vec": vec,
        "runner": runner,
        "saved_cfg": saved_cfg,
        "critic_warmup": warmup,
        "keep_every": keep_every,
        "anchor_kl": anchor_kl,
        "anchor_state": anchor_state,
        "shield_loss": shield_coef,
        "shield_loss_from": shield_from,
    }


def train(cfg: DictConfig) -> Path:
    """Train the method's policy; returns the path of the last checkpoint (``<run dir>/last.pt``)."""
    st = setup(cfg)
    tc, method, ckpt, resume, stages = st["tc"], st["method"], st["ckpt"], st["resume"], st["stages"]
    spec, out_dir, curriculum, vec, runner, saved_cfg = (
        st["spec"],
        st["out_dir"],
        st["curriculum"],
        st["vec"],
        st["runner"],
        st["saved_cfg"],
    )
    alg = runner.alg
    elapsed_before = 0.0
    if ckpt is not None:
        alg._raw_actor.load_state_dict(ckpt["actor_state_dict"])
        alg._raw_critic.load_state_dict(ckpt["critic_state_dict"])
        configured_lr = float(alg.learning_rate)  # train.ppo.learning_rate of this command
        alg.optimizer.load_state_dict(ckpt["optimizer_state_dict"])
        saved_lr = float(alg.optimizer.param_groups[0]["lr"])
        if alg.schedule != "adaptive" and configured_lr != saved_lr:
            # the optimiser state carries the run's rate; with a fixed schedule the config's rate is the one asked
            # for (an adaptive schedule's saved rate is its own adapted value, which the resume keeps)
            print(f"note: train.resume: train.ppo.learning_rate={configured_lr:g} here, {saved_lr:g} when the run was "
                  f"trained (the resume trains with {configured_lr:g})")
            for group in alg.optimizer.param_groups:
                group["lr"] = configured_lr
        alg.learning_rate = alg.optimizer.param_groups[0]["lr"]
        if "rng_state" in ckpt:
            torch.set_rng_state(ckpt["rng_state"])
        runner.current_learning_iteration = int(ckpt["iteration"])
        elapsed_before = float(ckpt.get("wall_time_s", 0.0))
        print(
            f"resumed {resume} at iteration {runner.current_learning_iteration}, "
            f"curriculum stage {curriculum.stage} {curriculum.counts()}"
        )
    elif st["init"] is not None:
        # Fine-tuning (e.g. the field policy for the arena): the weights, value normalisation included, carry
        # over; optimiser, iteration count, curriculum and wall clock start fresh.
        actor_state = st["init"]["actor_state_dict"]
        if st["separate"]:
            actor_state = separate_actor_state(actor_state, spec["num_agents"])
        if st["widen"]:  # every agent's copy, peers included
            actor_state = widen_actor_state(actor_state, alg._raw_actor)
        alg._raw_actor.load_state_dict(actor_state)
        alg._raw_critic.load_state_dict(st["init"]["critic_state_dict"])
        print(f"initialised from {tc['init_from']} (its iteration {int(st['init']['iteration'])})")
    anchor_kl, anchor_state = _anchor(st)
    reference = None
    if anchor_state is not None:
        reference = copy.deepcopy(alg._raw_actor)
        reference.load_state_dict(anchor_state)
    if reference is not None or st["shield_loss"] > 0:
        alg.set_aux_loss(reference, anchor_kl if reference is not None else 0.0, st["shield_loss"])

    meta = {
        "method": str(method.get("name", "learned")),
        "network": spec,
        "rsl_rl_cfg": saved_cfg,
        "train": {k: v for k, v in tc.items() if k != "resume"},
        "init_from": str(tc.get("init_from") or ""),
        "stages": [list(x) for x in stages],
        "scenario": str(cfg.scenario.name),
    }
    (out_dir / "train_config.json").write_text(json.dumps(meta, indent=2, default=str))
    wall0 = time.time()

    # A fine-tune's critic was fitted to another policy's returns: its first advantages would be noise that
    # PPO turns into actor steps. Warm-up iterations fit the critic to the new policy first (counted from the
    # run's iteration 0, so a resume inside the warm-up keeps the actor frozen for the rest of it; the
    # checkpoint keeps the length in force, which a behaviour-cloning warm start may have raised).
    frozen = {"until": st["critic_warmup"]}
    if ckpt is not None:
        frozen["until"] = int(ckpt.get("actor_frozen_until", frozen["until"]))
    world = {k: _plain(cfg[k]) for k in WORLD_GROUPS}
    if ckpt is not None and "world" in ckpt:
        for note in world_changes(ckpt["world"], world):
            print(f"note: train.resume: {note}")
    if ckpt is not None:  # the critic's value statistics are in the saved scale's units
        saved_scale = saved_reward_scale(ckpt)
        if saved_scale != float(tc["reward_scale"]):
            print(f"note: train.resume: train.reward_scale={float(tc['reward_scale']):g} here, {saved_scale:g} when "
                  "the run was trained (its critic's value statistics are in those units)")
    command = run_command()  # the command that started the run, and those that resumed it (each trains on)
    history = {"command": command, "resume_commands": []} if ckpt is None else {
        "command": ckpt.get("command", ""), "resume_commands": [*ckpt.get("resume_commands", []), command]}

    def save(iteration: int, name: str) -> Path:
        return save_checkpoint(
            out_dir / name,
            {
                "method": meta["method"],
                "network": spec,
                "iteration": iteration,
                "actor_state_dict": alg._raw_actor.state_dict(),
                "critic_state_dict": alg._raw_critic.state_dict(),
                "optimizer_state_dict": alg.optimizer.state_dict(),
                "curriculum": curriculum.state_dict(),
                "rng_state": torch.get_rng_state(),
                "wall_time_s": elapsed_before + time.time() - wall0,
                "world_steps": iteration * vec.num_worlds * int(tc["num_steps"]),
                "seed": tc["seed"],
                "stages": [list(x) for x in stages],
                "reward_scale": float(tc["reward_scale"]),
                **history,
                "world": world,  # the env, scenario, reward and robot settings it was trained in
                "critic_warmup": st["critic_warmup"],
                "actor_frozen_until": frozen["until"],
                **({"anchor_kl": anchor_kl, "anchor_actor_state_dict": anchor_state} if anchor_state else {}),
                **({"shield_loss": st["shield_loss"], "shield_loss_from": st["shield_loss_from"]}
                   if st["shield_loss"] > 0 else {}),
            },
        )

    from torch.utils.tensorboard import SummaryWriter

    start = int(ckpt["iteration"]) if ckpt is not None else None
    if start is not None:
        trim_metrics(out_dir / "metrics.jsonl", "iteration", start)
    # on a resume, TensorBoard drops the events past the checkpoint's iteration (a hard kill may have left some)
    writer = SummaryWriter(log_dir=str(out_dir), flush_secs=30, purge_step=None if start is None else start + 1)
    bc = tc.get("bc") or {}
    if bc.get("enabled") and ckpt is None:
        t_bc = time.time()
        frozen["until"] = max(frozen["until"], int(_get(bc, "critic_warmup", 10)))  # before bc.pt is written
        _warm_start(cfg, st, bc, writer, save)
        elapsed_before += time.time() - t_bc  # wall-clock figures include the warm start
        wall0 += time.time() - t_bc
    total = int(tc["iterations"])
    live = None
    if OmegaConf.select(cfg, "viewer.live", default=False):
        from dashboards.live import live_view_for_run

        live = live_view_for_run(cfg, st["env_cfg"], title="Live training")
    try:
        with stop_on_sigterm() as stop_flag:
            if runner.current_learning_iteration >= total:
                print(f"already at iteration {runner.current_learning_iteration} >= train.iterations={total}")
            runner.train_loop(
                total,
                curriculum,
                save,
                writer,
                out_dir / "metrics.jsonl",
                max_seconds=float(_get(tc, "max_minutes", 0)) * 60.0,
                save_interval=int(tc["save_interval"]),
                keep_every=st["keep_every"],
                progress=bool(_get(tc, "progress", True)),
                log_every=int(_get(tc, "log_every", 10)),
                desc=meta["method"],
                stop_flag=stop_flag,
                elapsed_before=elapsed_before,
                actor_frozen_until=frozen["until"],
                live=live,
            )
    finally:
        writer.close()
        if live is not None:
            live.close()
    path = out_dir / "last.pt"
    if not path.exists() or runner.current_learning_iteration == int(ckpt["iteration"] if ckpt else -1):
        path = save(runner.current_learning_iteration, "last.pt")
    print(f"checkpoint: {path} (iteration {runner.current_learning_iteration})")
    if stop_flag[0] and runner.current_learning_iteration < total:  # a signal in the last iteration: finished
        raise Interrupted(path, f"train.resume={path}")
    return path


def _coefficient(tc: Any, key: str, zero_means: str) -> float:
    """train.<key> as a number >= 0, or a one-line error naming the bad value."""
    raw = _get(tc, key, 0.0)
    try:
        coef = float(raw)
    except (TypeError, ValueError):
        coef = math.nan
    if not (math.isfinite(coef) and coef >= 0):
        raise ConfigError(f"train.{key}={raw}: must be a number >= 0 (0 = {zero_means})")
    return coef


def _check_anchor(tc: Any, ckpt: dict | None, resume: str | None, init: dict | None,
                  spec: dict[str, Any]) -> tuple[float, dict[str, torch.Tensor] | None]:
    """The KL anchor's coefficient and, when it names one, the reference actor's weights; every check in one
    line, before the env is built. The reference is then the checkpoint's own on a resume, else
    train.anchor_checkpoint's, else init_from's actor as loaded (:func:`_anchor`)."""
    coef = _coefficient(tc, "anchor_kl", "no anchor")
    saved = float(ckpt.get("anchor_kl", 0.0)) if ckpt is not None else None
    if saved is not None and saved != coef:
        raise ConfigError(f"checkpoint {resume} was trained with train.anchor_kl={saved:g}, the config gives "
                          f"{coef:g}: pass train.anchor_kl={saved:g} to resume it")
    path = tc.get("anchor_checkpoint")
    if path and coef == 0:
        raise ConfigError(f"train.anchor_checkpoint={path} is given but train.anchor_kl=0 turns the anchor off: "
                          "set train.anchor_kl > 0, or drop the checkpoint")
    if coef == 0 or ckpt is not None:  # a resume anchors to the run's own reference, whatever the path says now
        return coef, None
    if path:
        anchor = load_checkpoint(path)
        split = not spec["shared_actor"] and anchor.get("network", {}).get("shared_actor", True)
        check_network(anchor, {**spec, "shared_actor": True} if split else spec, path)
        state = anchor["actor_state_dict"]
        return coef, separate_actor_state(state, spec["num_agents"]) if split else state
    if init is None:
        raise ConfigError(f"train.anchor_kl={coef:g} needs a policy to stay near: give train.init_from or "
                          "train.anchor_checkpoint")
    return coef, None


MASK_SETTINGS = ("edge_mask", "edge_margin", "shield", "shield_horizon", "shield_margin", "shield_moving_horizon",
                 "shield_moving_min_speed")


def _mask_settings(method: dict) -> tuple:
    return tuple(method.get(k) for k in MASK_SETTINGS)


def _check_shield_loss(cfg: DictConfig, tc: Any, ckpt: dict | None, resume: str | None,
                       env_cfg: Any) -> tuple[float, tuple[Any, Any] | None, str | None, dict]:
    """train.shield_loss's coefficient, the masks of train.shield_loss_from that define the vetoed moves, that
    method's name and config; every check in one line, before the env is built (a resume must give the same).
    A method with masks of its own acts behind them, and the term then teaches its logits before the masks."""
    coef = _coefficient(tc, "shield_loss", "off")
    source = str(_get(tc, "shield_loss_from", "ours_distill_shield"))
    if ckpt is not None:
        saved, saved_from = float(ckpt.get("shield_loss", 0.0)), ckpt.get("shield_loss_from")
        if saved != coef or (coef > 0 and saved_from != source):
            was = f"train.shield_loss={saved:g}" + (f" train.shield_loss_from={saved_from}" if saved > 0 else "")
            raise ConfigError(f"checkpoint {resume} was trained with {was}, the config gives "
                              f"train.shield_loss={coef:g}" + (f" train.shield_loss_from={source}" if coef > 0 else "")
                              + f": pass {was} to resume it")
    if coef == 0:
        return 0.0, None, None, {}
    masks_cfg = scenario_params(_plain(compose_with(cfg, "method", source, "train.shield_loss_from").method),
                                str(cfg.scenario.name))
    try:
        edge, shield = masks_for_method(masks_cfg, env_cfg)
    except ValueError as err:
        raise ConfigError(f"train.shield_loss_from={source}: {err}") from None
    if edge is None and shield is None:
        raise ConfigError(f"train.shield_loss_from={source}: that method has no action masks (edge_mask, shield) "
                          "to learn from; name one that has, e.g. ours_shield or ours_distill_shield")
    return coef, (edge, shield), source, masks_cfg


def _anchor(st: dict[str, Any]) -> tuple[float, dict[str, torch.Tensor] | None]:
    """The checked anchor coefficient and the reference actor's weights (None when off)."""
    coef, ckpt = st["anchor_kl"], st["ckpt"]
    if coef == 0:
        return 0.0, None
    if ckpt is not None:
        return coef, ckpt["anchor_actor_state_dict"]
    if st["anchor_state"] is not None:
        return coef, st["anchor_state"]
    return coef, copy.deepcopy(st["runner"].alg._raw_actor.state_dict())  # init_from's actor, as loaded


def _warm_start(cfg: DictConfig, st: dict[str, Any], bc: dict[str, Any], writer: Any,
                save: Callable[[int, str], Path]) -> None:
    """Behaviour-clone the actor on expert demonstrations (bc.py) and write bc.pt."""
    from formation.methods import make_method
    from formation.policies.bc import behaviour_clone, collect_demonstrations

    tc, net, alg = st["tc"], st["net"], st["runner"].alg
    name = str(_get(bc, "expert", "orca_f"))
    # any method file (a baseline, a variant, a controller of one's own) with its own settings, not the run's
    expert = make_method(compose_with(cfg, "method", name, "train.bc.expert"), st["env_cfg"], given=())
    demo_env = FormationEnv(st["env_cfg"], num_envs=int(_get(bc, "num_envs", 300)),
                            seed=training_episode_seed(tc["seed"] + 1))
    t0 = time.time()
    data = collect_demonstrations(
        demo_env, expert, int(_get(bc, "steps", 200)), st["stages"], str(net.get("frame", "world")), tc["seed"]
    )
    t1 = time.time()
    metrics = behaviour_clone(
        alg._raw_actor,
        data,
        epochs=int(_get(bc, "epochs", 8)),
        batch_size=int(_get(bc, "batch_size", 4096)),
        lr=float(_get(bc, "lr", 1e-3)),
        seed=tc["seed"],
    )
    metrics["bc_collect_seconds"] = t1 - t0
    metrics["expert_success"] = float(data["expert_success"])
    for k, v in metrics.items():
        writer.add_scalar(f"BC/{k}", v, 0)
    print(
        f"warm start: {name} demonstrations, {int(metrics['bc_rows'])} rows in {t1 - t0:.0f} s "
        f"(expert training-mix success {metrics['expert_success']:.2f}); behaviour cloning "
        f"accuracy {metrics['bc_accuracy']:.3f}, loss {metrics['bc_loss']:.3f} in {metrics['bc_seconds']:.0f} s",
        flush=True,
    )
    (st["out_dir"] / "bc_metrics.json").write_text(json.dumps(metrics, indent=2))
    save(0, "bc.pt")


WORLD_GROUPS = ("env", "scenario", "reward", "robot")  # the config groups that define what a run trains on


def saved_reward_scale(ckpt: dict) -> float:
    """The reward scale a checkpoint was trained with: its own record; for a checkpoint written before session 32,
    when checkpoints began to record it, the last ``train.reward_scale=`` its recorded commands passed (session 32's
    own runs passed 1.0), else 0.01, the default until then."""
    if "reward_scale" in ckpt:
        return float(ckpt["reward_scale"])
    scale = 0.01
    for command in [ckpt.get("command", ""), *ckpt.get("resume_commands", [])]:
        for token in str(command).split():
            key, _, value = token.lstrip("+").partition("=")
            if key == "train.reward_scale":
                try:
                    scale = float(value)
                except ValueError:  # null: that run's default, which was 0.01 before the record began
                    pass
    return scale


def world_changes(saved: dict, now: dict, prefix: str = "") -> list[str]:
    """``key=now (was saved)`` for every setting of the world groups that differs: a resume may change the reward
    on purpose (docs/training.md does), but it should say so."""
    notes = []
    for key in sorted(set(saved) | set(now)):
        a, b = saved.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            notes += world_changes(a, b, f"{prefix}{key}.")
        elif a != b:
            notes.append(f"{prefix}{key}={b} here, {a} when the run was trained (the resume trains with {b})")
    return notes


def _progress(ckpt: dict) -> tuple[str, int]:
    """How far a checkpoint's run got: its distillation round, or its training iteration."""
    return ("round", int(ckpt["distill"]["round"])) if "distill" in ckpt else ("iteration", int(ckpt["iteration"]))


def refuse_a_branch(resume: Path, ckpt: dict, key: str) -> None:
    """A resume continues in the checkpoint's folder: from a snapshot (``ckpt``, loaded from ``resume``) older than
    the folder's last.pt it would overwrite the later checkpoints and interleave metrics.jsonl, so it fails,
    saying how to branch instead."""
    last = resume.resolve().parent / "last.pt"
    if last.is_file() and last != resume.resolve():
        unit, at = _progress(ckpt)
        reached = _progress(load_checkpoint(last))[1]
        if reached > at:
            raise ConfigError(f"{key}={resume}: its folder's last.pt is at {unit} {reached}, past this checkpoint's "
                              f"{at}, and a resume writes into that folder; to branch from {resume.name}, copy it "
                              f"into a new folder as last.pt and resume that copy")


def trim_metrics(path: Path, key: str, last: int) -> None:
    """Drop the rows of metrics.jsonl past ``last`` (``key``: iteration or round): a hard kill (SIGKILL, out of
    memory) can leave rows the checkpoint does not hold, which the resume would otherwise write again."""
    if not path.is_file():
        return
    kept, past, debris = [], 0, 0
    for line in path.read_text(errors="replace").splitlines(keepends=True):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        if not isinstance(row, dict):  # a half-written last line (the kill) or garbage: not a row
            debris += 1
        elif row.get(key, last) > last:
            past += 1
        else:
            kept.append(line if line.endswith("\n") else line + "\n")
    if past or debris:
        write_atomically(path, lambda tmp: tmp.write_text("".join(kept)))
        print(f"note: {path}: dropped {past} rows past {key} {last} (written after the checkpoint the resume "
              f"starts from)" + (f" and {debris} unreadable lines" if debris else ""))


@contextlib.contextmanager
def stop_on_sigterm() -> Iterator[list[bool]]:
    """A flag that SIGTERM sets while the block runs, so a loop can stop after its step and checkpoint it (a
    kill, e.g. a scheduler's, then loses nothing); the old handler comes back after. Outside the main thread,
    where Python cannot install handlers, the flag is never set."""
    import threading

    flag = [False]

    def _on_signal(signum: int, frame: Any) -> None:
        flag[0] = True

    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _on_signal) if main else None
    try:
        yield flag
    finally:
        if main:  # (None: a handler installed from C, which Python cannot put back; the default then)
            signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)
