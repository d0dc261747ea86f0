"""Evaluation protocol (SPEC 10): E seeded episodes of one scenario, batched, identical for every method.

`evaluate` runs any Policy on episodes 0..E-1 of a seed and returns per-episode metrics plus recordings;
`write_results` turns them into results.json, episodes.csv, .npz recordings and a trajectory figure.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from scipy.stats import binomtest
from tqdm import tqdm

from formation.env import CAUSES, EnvConfig, FormationEnv
from formation.env.geometry import formation_error, normalized_laplacian
from formation.policies.base import Policy
from formation.report import outcome_rates

# what write_results names a recording: <method>_<scenario>_seed<s>_ep<kkkk>.npz
RECORDING_NAME = re.compile(r".+_seed\d+_ep\d{4,}\.npz")
METRIC_KEYS = ("success", "collision", "timeout", "out_of_bounds", "time_s", "formation_error",
               "distance_error_m", "path_length_m", "min_separation_m")


@dataclass
class EvalResult:
    episodes: pd.DataFrame  # one row per episode, sorted by episode id
    recordings: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    wall_time_s: float = 0.0


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's implementation)."""
    if n == 0:
        return (0.0, 1.0)
    ci = binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def evaluate(policy: Policy, env_cfg: EnvConfig, episodes: int = 100, seed: int = 0, num_envs: int = 100,
             record: int = 0, device: str = "cpu", progress: bool = True, env: FormationEnv | None = None,
             live: Any = None, label: str | None = None) -> EvalResult:
    """Run `policy` on episodes 0..episodes-1 of `seed`; each episode is counted once, whatever the batch.
    `label` names the run in the progress bar (default: the policy's name).

    `live`, a dashboards.live.LiveView, gets world 0 every step and the running success rate (never blocks)."""
    if episodes < 1:
        raise ValueError(f"eval.episodes={episodes}: must be >= 1")
    B = min(num_envs, episodes)
    env = env or FormationEnv(env_cfg, num_envs=B, seed=seed, device=device)
    obs, _ = env.reset(seed=seed, options={"episode_ids": torch.arange(B)})
    policy.reset(None)
    policy.seed(seed)  # a sampling policy's draws repeat with the episodes
    rows: dict[int, dict[str, Any]] = {}
    frames: dict[int, list[tuple[np.ndarray, ...]]] = {}

    def snap(ids: torch.Tensor, rows_idx: torch.Tensor, ap, av, op, ov) -> None:
        for r, k in zip(rows_idx.tolist(), ids.tolist(), strict=True):
            if k < record:
                frames.setdefault(k, []).append((ap[r].numpy().copy(), av[r].numpy().copy(),
                                                 op[r].numpy().copy(), ov[r].numpy().copy()))

    all_rows = torch.arange(B)
    snap(env.episode_id, all_rows, env.agent_pos, env.agent_vel, env.obs_pos, env.obs_vel)
    static = env.obs_static[0].numpy().copy()
    meta_start = {int(k): (env.goal_pos[r].numpy().copy(), env.offsets[r].numpy().copy(),
                           env.obs_active[r].numpy().copy())
                  for r, k in enumerate(env.episode_id.tolist()) if k < record}
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"eval {label or policy.name} {env_cfg.scenario}", disable=not progress,
               leave=False)
    with torch.inference_mode():
        while len(rows) < episodes:
            ids_before = env.episode_id.clone()
            actions = policy.act(obs)
            obs, _, _, _, info = env.step(actions)
            done = info["done"]
            if live is not None:
                live.push_frame(env.agent_pos[0], env.obs_pos[0], env.obs_static[0], env.goal_pos[0],
                                obstacle_active=env.obs_active[0])
            running = ~done
            if record:
                snap(ids_before[running], all_rows[running], env.agent_pos, env.agent_vel, env.obs_pos, env.obs_vel)
            if done.any():
                fs = info["final_state"]
                idx = fs["index"]
                if record:
                    snap(ids_before[idx], torch.arange(idx.numel()), fs["agent_pos"], fs["agent_vel"],
                         fs["obs_pos"], fs["obs_vel"])
                    new_ids = env.episode_id[idx]
                    snap(new_ids, idx, env.agent_pos, env.agent_vel, env.obs_pos, env.obs_vel)
                    for r, k in zip(idx.tolist(), new_ids.tolist(), strict=True):
                        if k < record:
                            meta_start[k] = (env.goal_pos[r].numpy().copy(), env.offsets[r].numpy().copy(),
                                             env.obs_active[r].numpy().copy())
                ep = info["episode"]
                for r in idx.tolist():
                    k = int(ep["episode_id"][r])
                    if k < episodes and k not in rows:
                        rows[k] = {key: ep[key][r].item() for key in METRIC_KEYS} | {
                            "cause": CAUSES[int(ep["cause"][r])]}
                        bar.update(1)
                if live is not None and rows:
                    live.push_metrics(len(rows), float("nan"), sum(r["success"] for r in rows.values()) / len(rows))
                policy.reset(done)
    bar.close()
    wall = time.perf_counter() - t0
    df = pd.DataFrame.from_dict(rows, orient="index").sort_index()
    df.index.name = "episode"
    # the flags follow the outcome, one per episode as results.json's rates count them: the env's events can name a
    # collision and leaving the field in one step (cause: the collision), which counted the episode in both columns
    df["success"] = df["cause"] == "success"
    df["collision"] = df["cause"].str.startswith("collision_")
    df["timeout"] = df["cause"] == "timeout"
    df["out_of_bounds"] = df["cause"] == "out_of_bounds"
    df.loc[~df["success"], "time_s"] = math.nan  # time to goal is defined for successes only
    recordings = {k: _assemble(frames[k], meta_start[k], static, env_cfg, rows[k]) for k in sorted(frames)
                  if k in rows}
    return EvalResult(df, recordings, wall)


def _assemble(frames, start_meta, static, cfg: EnvConfig, row: dict) -> dict[str, np.ndarray]:
    ap, av, op, ov = (np.stack(x).astype(np.float32) for x in zip(*frames, strict=True))
    goals, offsets, active = start_meta
    op, ov, static = op[:, active], ov[:, active], static[active]
    des = normalized_laplacian(torch.tensor(offsets, dtype=torch.float64))
    f = formation_error(torch.tensor(ap, dtype=torch.float64), des).numpy().astype(np.float32)
    n = ap.shape[1]
    d_aa = np.linalg.norm(ap[:, :, None] - ap[:, None], axis=-1) + np.eye(n)[None] * 1e9
    gaps = [d_aa.reshape(len(ap), -1).min(-1) - 2 * cfg.agent_radius]
    if op.shape[1]:
        d_ao = np.linalg.norm(ap[:, :, None] - op[:, None], axis=-1)
        gaps.append(d_ao.reshape(len(ap), -1).min(-1) - cfg.agent_radius - cfg.obstacle_radius)
    clearance = np.minimum.reduce(gaps).astype(np.float32)
    collision = None
    if row["collision"]:
        last = len(ap) - 1
        if (d_aa[last] < 2 * cfg.agent_radius).any():
            i, j = np.unravel_index(np.argmin(d_aa[last]), d_aa[last].shape)
            collision = {"step": last, "agent": int(i), "other_kind": "agent", "other": int(j)}
        elif op.shape[1]:
            i, j = np.unravel_index(np.argmin(d_ao[last]), d_ao[last].shape)
            collision = {"step": last, "agent": int(i), "other_kind": "static" if static[j] else "dynamic",
                         "other": int(j)}
    return {"agent_pos": ap, "agent_vel": av, "obstacle_pos": op, "obstacle_vel": ov, "obstacle_static": static,
            "goals": goals.astype(np.float32), "formation_error": f, "min_clearance": clearance,
            "offsets": offsets.astype(np.float32), "collision": collision, "outcome": row["cause"],
            "time_s": row["time_s"]}


def summarize(df: pd.DataFrame, method: str, scenario: str, seed: int) -> dict[str, Any]:
    """The results.json record of one evaluation."""
    n = len(df)
    k = int(df["success"].sum())
    counts = df["cause"].value_counts()
    causes = {c: int(counts.get(c, 0)) for c in CAUSES[1:]}
    succ = df[df["success"]]
    return {
        "method": method, "scenario": scenario, "episodes": n, "seed": seed,
        "success_rate": k / n, "success_ci95": list(wilson_interval(k, n)),
        **outcome_rates(causes, n),  # by outcome, one per episode
        "mean_time_s": float(succ["time_s"].mean()) if len(succ) else None,
        "formation_error": float(df["formation_error"].mean()),
        "distance_error_m": float(df["distance_error_m"].mean()),
        "path_length_m": float(df["path_length_m"].mean()),
        "min_separation_m": float(df["min_separation_m"].min()),
        "failure_causes": causes,
    }


def validation_score(policy: Policy, env_cfg: EnvConfig, episodes: int, seed: int) -> dict[str, Any]:
    """One flat row of :func:`summarize`'s main metrics for ``policy`` on ``episodes`` of ``seed`` (the
    benchmarks' checkpoint and setting sweeps); the env gets the policy's own K (methods.env_for_method)."""
    from formation.methods import env_for_method

    df = evaluate(policy, env_for_method(policy, env_cfg), episodes=episodes, seed=seed, progress=False).episodes
    s = summarize(df, getattr(policy, "name", "policy"), env_cfg.scenario, seed)
    lo, hi = s["success_ci95"]
    return {"success": s["success_rate"], "ci_low": lo, "ci_high": hi, "collision": s["collision_rate"],
            "timeout": s["timeout_rate"], "out_of_bounds": s["out_of_bounds_rate"], "time_s": s["mean_time_s"],
            "formation_error": s["formation_error"]}


def write_results(result: EvalResult, out_dir: Path, method: str, scenario: str, seed: int, cfg: EnvConfig,
                  figure: bool = True, checkpoint: str | None = None,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """results.json, episodes.csv, episodes/*.npz and trajectory.png into out_dir; returns the summary.

    ``method`` is the run's name in the tables (run.py passes eval.label when given); ``extra`` is
    provenance stored as given (run.py: the method config's own name and the command-line overrides)."""
    from dashboards.recording import write_recording
    from formation.policies.checkpoint import write_atomically

    out_dir.mkdir(parents=True, exist_ok=True)
    # finished_at orders two runs of one cell in the report; a copy (cp, git) keeps it, unlike the file's time
    summary = summarize(result.episodes, method, scenario, seed) | {
        "wall_time_s": round(result.wall_time_s, 3),
        "finished_at": datetime.now(UTC).isoformat(timespec="microseconds")}
    if checkpoint:
        summary["checkpoint"] = checkpoint
    summary |= extra or {}
    # results.json goes last (and atomically): a run into a folder that holds an earlier one first drops that
    # one's results.json, so a write that stops halfway leaves no results.json beside a mix of old and new files
    (out_dir / "results.json").unlink(missing_ok=True)
    write_atomically(out_dir / "episodes.csv", lambda tmp: result.episodes.to_csv(tmp))
    # an earlier run's recordings and figure in this folder are not this run's episodes (the viewer would show them)
    rec_dir = out_dir / "episodes"
    for old in rec_dir.glob("*.npz"):
        if RECORDING_NAME.fullmatch(old.name):
            old.unlink()
    (out_dir / "trajectory.png").unlink(missing_ok=True)
    for k, rec in result.recordings.items():
        meta = {"method": method, "scenario": scenario, "seed": seed, "episode": k, "dt": cfg.dt,
                "agent_radius": cfg.agent_radius, "obstacle_radius": cfg.obstacle_radius, "bound": cfg.bound,
                "field_half": cfg.field_half, "offsets": rec["offsets"].tolist(), "outcome": rec["outcome"],
                "time_s": rec["time_s"], "collision": rec["collision"]}
        arrays = {key: rec[key] for key in ("agent_pos", "agent_vel", "obstacle_pos", "obstacle_vel",
                                            "obstacle_static", "goals", "formation_error", "min_clearance")}
        write_recording(rec_dir / f"{method}_{scenario}_seed{seed}_ep{k:04d}.npz", meta=meta, **arrays)
    if figure and result.recordings:
        from formation.figures import trajectory_figure

        k = min(result.recordings)
        trajectory_figure(result.recordings[k], cfg, out_dir / "trajectory.png",
                          title=f"{method} on {scenario}, episode {k}: {result.recordings[k]['outcome']}")
    write_atomically(out_dir / "results.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    return summary
