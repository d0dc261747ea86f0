"""Decision latency of the exported policy on one CPU thread: torch eager, TorchScript, onnxruntime.

    python benchmarks/bench_latency.py [--checkpoint PATH] [--network fast paper] [--iters 2000]

For each network size (conf/network/<name>.yaml; random weights unless --checkpoint is given) the
actor is exported as in ``mode=export`` and timed for one agent's decision (batch 1) and three
agents' decisions in one call (batch 3), every entity slot valid (the LSTM's worst case: K steps).
"eager" is the live policy (LearnedPolicy's actor.logits + argmax under inference_mode); "runtime"
is formation.runtime.FormationRuntime end to end (observation from raw world state of a dense world,
ONNX policy, wheel speeds). Prints a Markdown table of the median and 99th percentile per call.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from formation import group_file, make_env
from formation.env import ConfigError
from formation.env.config import CONF_DIR
from formation.export import export_actor, onnx_session, random_actor, random_observations
from formation.policies.checkpoint import load_checkpoint
from formation.policies.models import build_actor, network_spec
from formation.runtime import FormationRuntime


def timed(fn: Callable[[], object], iters: int, warmup: int) -> tuple[float, float]:
    """Median and 99th percentile of one call, in ms."""
    for _ in range(warmup):
        fn()
    t = np.empty(iters)
    for i in range(iters):
        t0 = time.perf_counter_ns()
        fn()
        t[i] = time.perf_counter_ns() - t0
    return float(np.median(t)) / 1e6, float(np.percentile(t, 99)) / 1e6


def bench_network(name: str, checkpoint: str | None, iters: int, warmup: int, out: Path) -> list[list[str]]:
    if checkpoint:
        ckpt = load_checkpoint(checkpoint)
        spec = dict(ckpt["network"])
        actor = build_actor(spec)
        actor.load_state_dict(ckpt["actor_state_dict"])
        label = f"{Path(checkpoint).name} ({spec['encoder']} {spec['encoder_hidden']}, K={spec['max_entities']})"
    else:
        net = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "network" / f"{name}.yaml"), resolve=True)
        assert isinstance(net, dict)
        net["encoder"] = "lstm"
        k = int(net.get("max_entities") or 16)
        spec = network_spec(net, 3, k)
        actor = random_actor(spec, seed=0)
        label = f"{name} (LSTM {spec['encoder_hidden']}, K={k})"
    actor.eval()
    k = int(spec["max_entities"])
    paths = export_actor(actor, out / name, k, check=True)
    session = onnx_session(paths.onnx, threads=1)
    scripted = torch.jit.load(str(paths.torchscript)).eval()
    rows = []
    for batch in (1, 3):
        own, ent, count = random_observations(batch, k, torch.Generator().manual_seed(batch))
        count[:] = k  # every slot valid
        ent = random_observations(batch, k, torch.Generator().manual_seed(9))[1]
        ent = torch.where(ent == 0, torch.full_like(ent, 0.5), ent)
        feeds = {"own": own.numpy(), "entities": ent.numpy(), "entity_count": count.numpy()}
        agent = torch.arange(batch) % len(actor.cores())  # separate actors (network.shared_actor=false) take it
        extra = () if actor.shared else (agent,)
        if extra:
            feeds["agent"] = agent.numpy()

        def eager(own: torch.Tensor = own, ent: torch.Tensor = ent, count: torch.Tensor = count,
                  agent: torch.Tensor = agent) -> object:
            with torch.inference_mode():
                return actor.logits(own, ent, count, agent).argmax(-1)

        def script(own: torch.Tensor = own, ent: torch.Tensor = ent, count: torch.Tensor = count,
                   extra: tuple = extra) -> object:
            with torch.inference_mode():
                return scripted(own, ent, count, *extra)

        def ort(feeds: dict = feeds) -> object:
            return session.run(None, feeds)

        for backend, fn in (("torch eager", eager), ("TorchScript", script), ("onnxruntime", ort)):
            med, p99 = timed(fn, iters, warmup)
            rows.append([label, backend, str(batch), f"{med:.3f}", f"{p99:.3f}", f"{med / batch:.3f}"])
    # end to end: observation from raw world state + ONNX + wheel speeds
    env = make_env("dense", num_envs=1, seed=0, max_entities=k)
    env.reset()
    for _ in range(30):
        env.step(torch.randint(0, 40, (1, 3)))
    rt = FormationRuntime(paths.onnx, env.offsets[0], index=0, max_entities=k)
    act = env.obs_active[0]
    pos, vel, goals = env.agent_pos[0].numpy(), env.agent_vel[0].numpy(), env.goal_pos[0].numpy()
    opos, ovel = env.obs_pos[0][act].numpy(), env.obs_vel[0][act].numpy()

    def one() -> object:
        return rt.act(pos[0], vel[0], goals[0], pos[1:], vel[1:], opos, ovel, heading=0.1)

    def team() -> object:
        return rt.act_team(pos, vel, goals, opos, ovel, headings=0.1)

    for batch, fn in ((1, one), (3, team)):
        med, p99 = timed(fn, iters, warmup)
        rows.append([label, "runtime (obs + onnxruntime + wheels)", str(batch), f"{med:.3f}", f"{p99:.3f}",
                     f"{med / batch:.3f}"])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--network", nargs="+", default=["fast", "paper"], help="conf/network presets (random weights)")
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint instead of random networks")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    args = ap.parse_args()
    if args.iters < 1 or args.warmup < 0:
        ap.error(f"--iters {args.iters} --warmup {args.warmup}: at least one timed call, no negative warm-up")
    for name in [] if args.checkpoint else args.network:
        try:
            group_file("network", name)
        except ConfigError as err:
            ap.error(f"--network: {err}")
    if args.checkpoint:
        try:
            load_checkpoint(args.checkpoint)
        except (FileNotFoundError, ValueError) as err:
            ap.error(f"--checkpoint: {err}")
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    import onnxruntime

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        names = ["checkpoint"] if args.checkpoint else args.network
        for name in names:
            rows += bench_network(name, args.checkpoint, args.iters, args.warmup, Path(tmp))
    print(f"CPU: {platform.processor() or platform.machine()}, 1 thread; torch {torch.__version__}, "
          f"onnxruntime {onnxruntime.__version__}; {args.iters} calls after {args.warmup} warm-up calls\n")
    print("| network | backend | batch | median (ms) | p99 (ms) | median per decision (ms) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
