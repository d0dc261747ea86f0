"""Environment throughput: steps per second for B in {1, 32, 300, 1024} with random discrete actions in the
dense scenario, and VMAS's navigation scenario (3 agents) side by side when vmas is installed.

    python benchmarks/bench_env.py [--threads 1] [--steps 200] [--scenario dense] [--compile]

One environment step = every agent of every world acts once; agent-steps = steps x 3. Auto-resets (and their
spawning) are included, as in training. Each figure is the best of 3 timed windows, for both simulators.
"""

from __future__ import annotations

import argparse
import time

import torch

from formation import make_env


def bench_formation(scenario: str, B: int, steps: int, resets: bool = True, compile: bool = False) -> float:
    # Without resets (collisions do not end episodes, no time limit) the step alone is measured; with
    # random actions in dense most episodes end within a few dozen steps, so spawning weighs heavily.
    extra = {} if resets else {"terminate_on_collision": False, "max_steps": 10**9}
    env = make_env(scenario, num_envs=B, seed=0, compile=compile, **extra)
    env.reset()
    warmup = 40  # includes torch.compile's one-off compile when asked (the first resets included)
    acts = torch.randint(0, 40, (warmup + REPEATS * steps, B, env.num_agents))
    for t in range(warmup):
        env.step(acts[t])
    return max(_timed(B, steps, lambda t, r=r: env.step(acts[warmup + r * steps + t])) for r in range(REPEATS))


REPEATS = 3  # the best of 3 windows, as timeit does: this shared machine's load only ever slows a window down


def _timed(B: int, steps: int, step) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    for t in range(steps):
        step(t)
    return steps * B / (time.perf_counter() - t0)


def bench_vmas(B: int, steps: int) -> float | None:
    try:
        import vmas
    except ImportError:
        return None
    env = vmas.make_env("navigation", num_envs=B, device="cpu", continuous_actions=True, n_agents=3, seed=0)
    env.reset()
    acts = [[torch.rand(B, 2) * 2 - 1 for _ in range(3)] for _ in range(10 + REPEATS * steps)]
    for t in range(10):
        env.step(acts[t])

    def step(t: int) -> None:
        _, _, dones, _ = env.step(acts[t])
        if dones.any():
            for i in dones.nonzero().flatten().tolist():
                env.reset_at(i)

    return max(_timed(B, steps, lambda t, r=r: step(10 + r * steps + t)) for r in range(REPEATS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--sizes", default="1,32,300,1024")
    ap.add_argument("--compile", action="store_true", help="also time env.compile=true (after its compile)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), scenario {args.scenario}, {args.steps} steps")
    compiled = " | compiled steps/s | compiled agent-steps/s | compiled without resets" if args.compile else ""
    print(f"| B | formation steps/s | formation agent-steps/s | formation steps/s without resets{compiled} "
          "| VMAS navigation steps/s | best / VMAS |")
    print("| --- " * (6 + 3 * args.compile) + "|")
    for B in (int(x) for x in args.sizes.split(",")):
        steps = max(20, args.steps if B > 1 else args.steps * 5)
        ours = bench_formation(args.scenario, B, steps)
        bare = bench_formation(args.scenario, B, steps, resets=False)
        row = [f"{ours:,.0f}", f"{3 * ours:,.0f}", f"{bare:,.0f}"]
        best = ours
        if args.compile:
            fast = bench_formation(args.scenario, B, steps, compile=True)
            fast_bare = bench_formation(args.scenario, B, steps, resets=False, compile=True)
            row += [f"{fast:,.0f}", f"{3 * fast:,.0f}", f"{fast_bare:,.0f}"]
            best = max(ours, fast)
        vm = bench_vmas(B, steps)
        row += ["-" if vm is None else f"{vm:,.0f}", "-" if vm is None else f"{best / vm:.2f}x"]
        print(f"| {B} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
