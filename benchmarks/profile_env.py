"""Where an eager step of the environment goes: torch calls per step and topk's share of the op time
(dense scenario, random discrete actions, 1 thread). `bench_env.py --compile` times env.compile=true.

    python benchmarks/profile_env.py [--sizes 300,1024]

The numbers behind README's "The environment" paragraph after the speed table.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="300,1024")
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


if __name__ == "__main__":
    main()
