"""Where a step of the environment goes (dense scenario, random discrete actions, 1 thread): eager, torch
calls per step and topk's share of the op time; with --compiled, env.compile=true's fused loops and graph-call
overhead per step, and spawning's cost per episode. `bench_env.py --compile` times both modes.

    python benchmarks/profile_env.py [--sizes 300,1024] [--compiled]

The numbers behind docs/environment.md's eager-mode and compiled costs (after the speed table).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.overrides import TorchFunctionMode
from torch.profiler import ProfilerActivity, profile

from formation import make_env


class _Count(TorchFunctionMode):
    calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
        _Count.calls += 1
        return func(*args, **(kwargs or {}))


def _env(B: int, resets: bool):  # noqa: ANN202
    extra = {} if resets else {"terminate_on_collision": False, "max_steps": 10**9}
    env = make_env("dense", num_envs=B, seed=0, **extra)
    env.reset()
    return env, torch.randint(0, 40, (400, B, env.num_agents))


def steps_per_second(env, acts, n: int = 150) -> float:  # noqa: ANN001
    for t in range(20):
        env.step(acts[t])
    t0 = time.perf_counter()
    for t in range(n):
        env.step(acts[20 + t])
    return n * env.num_envs / (time.perf_counter() - t0)


def compiled_split(B: int) -> None:
    """ms per step of the largest entries of a compiled step (inductor's kernels named by their ops)."""
    import torch._inductor.config as inductor_config

    inductor_config.cpp.enable_kernel_profile = True
    env = make_env("dense", num_envs=B, seed=0, compile=True)
    env.reset()
    acts = torch.randint(0, 40, (160, B, env.num_agents))
    for t in range(60):  # compiles
        env.step(acts[t])
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for t in range(100):
            env.step(acts[60 + t])
    ka = sorted(prof.key_averages(), key=lambda k: -k.self_cpu_time_total)
    total = sum(k.self_cpu_time_total for k in ka)
    print(f"B={B} compiled: {total / 100 / 1e3:.2f} ms of op time per step; largest entries (ms per step):")
    for k in ka[:5]:
        print(f"  {k.self_cpu_time_total / 100 / 1e3:6.3f}  {k.key[:90]}")


def spawn_cost(P: int = 1200) -> None:
    """us per spawned episode (dense counts) in a pool of P."""
    from formation.env.spawn import spawn

    cfg = make_env("dense", num_envs=1).cfg
    ids = torch.arange(P)
    counts = torch.full((P,), cfg.num_dynamic), torch.full((P,), cfg.num_static)
    spawn(cfg, 0, ids, *counts)
    t0 = time.perf_counter()
    for r in range(3):
        spawn(cfg, 0, ids + (r + 1) * P, *counts)
    print(f"spawning: {(time.perf_counter() - t0) / (3 * P) * 1e6:.0f} us per episode")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="300,1024")
    ap.add_argument("--compiled", action="store_true", help="also profile env.compile=true and spawning")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for B in (int(x) for x in args.sizes.split(",")):
        env, acts = _env(B, resets=True)
        steps_per_second(env, acts, 10)
        _Count.calls = 0
        with _Count():
            for t in range(20):
                env.step(acts[100 + t])
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for t in range(50):
                env.step(acts[200 + t])
        ka = prof.key_averages()
        total = sum(k.self_cpu_time_total for k in ka)
        topk = sum(k.self_cpu_time_total for k in ka if k.key == "aten::topk")
        print(f"B={B}: {_Count.calls / 20:.0f} torch calls per step, topk {100 * topk / total:.0f} % of the op time, "
              f"{total / 50 / 1e3:.2f} ms of op time per step")
    if args.compiled:
        compiled_split(300)
        spawn_cost()


if __name__ == "__main__":
    main()
