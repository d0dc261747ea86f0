"""Environment throughput: steps per second for B in {1, 32, 300, 1024} with random discrete actions in the
dense scenario, and VMAS's navigation scenario (3 agents) side by side when vmas is installed.

    python benchmarks/bench_env.py [--threads 1] [--steps 200] [--scenario dense] [--compile]

One environment step = every agent of every world acts once; agent-steps = steps x 3. Auto-resets (and their
spawning) are included, as in training. Each figure is the best of 5 timed windows; the
windows of all columns take turns, so every column samples the same spells of machine load.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import torch

from formation import make_env

Window = Callable[[int], float]  # window r -> steps per second


def formation_windows(scenario: str, B: int, steps: int, resets: bool = True, compile: bool = False) -> Window:
    # Without resets (collisions do not end episodes, no time limit) the step alone is measured; with
    # random actions in dense most episodes end within a few dozen steps, so spawning weighs heavily.
    extra = {} if resets else {"terminate_on_collision": False, "max_steps": 10**9}
    env = make_env(scenario, num_envs=B, seed=0, compile=compile, **extra)
    env.reset()
    warmup = 40  # includes torch.compile's one-off compile when asked (the first resets included)
    acts = torch.randint(0, 40, (warmup + REPEATS * steps, B, env.num_agents))
    for t in range(warmup):
        env.step(acts[t])
    return lambda r: _timed(B, steps, lambda t: env.step(acts[warmup + r * steps + t]))


# Windows of every simulator alternate (formation, compiled, VMAS, formation, ...) and each keeps its best, as
# timeit does: this shared machine's load only ever slows a window down, and alternating lets every column
# sample the same spells of load, so the ratio does not hinge on which simulator ran during a slow minute.
REPEATS = 5


def _timed(B: int, steps: int, step) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    for t in range(steps):
        step(t)
    return steps * B / (time.perf_counter() - t0)


def vmas_windows(B: int, steps: int) -> Window | None:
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

    return lambda r: _timed(B, steps, lambda t: step(10 + r * steps + t))


def best_of_interleaved(windows: dict[str, Window]) -> dict[str, float]:
    best = dict.fromkeys(windows, 0.0)
    for r in range(REPEATS):
        for name, window in windows.items():
            best[name] = max(best[name], window(r))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--sizes", default="1,32,300,1024")
    ap.add_argument("--compile", action="store_true", help="also time env.compile=true (after its compile)")
    args = ap.parse_args()
    if args.steps < 1 or args.threads < 1:
        ap.error(f"--steps {args.steps} --threads {args.threads}: both must be >= 1")
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes {args.sizes}: comma-separated world counts, e.g. 1,32,300")
    if min(sizes) < 1:
        ap.error(f"--sizes {args.sizes}: every world count must be >= 1")
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), scenario {args.scenario}, {args.steps} steps")
    compiled = " | compiled steps/s | compiled agent-steps/s | compiled without resets" if args.compile else ""
    print(f"| B | formation steps/s | formation agent-steps/s | formation steps/s without resets{compiled} "
          "| VMAS navigation steps/s | best / VMAS |")
    print("| --- " * (6 + 3 * args.compile) + "|")
    try:
        import vmas  # noqa: F401
    except ImportError:
        print('note: vmas is not installed (pip install -e ".[bench]"): its columns stay empty', file=sys.stderr)
    for B in sizes:
        steps = max(20, args.steps if B > 1 else args.steps * 5)
        windows = {"eager": formation_windows(args.scenario, B, steps),
                   "eager_bare": formation_windows(args.scenario, B, steps, resets=False)}
        if args.compile:
            windows["compiled"] = formation_windows(args.scenario, B, steps, compile=True)
            windows["compiled_bare"] = formation_windows(args.scenario, B, steps, resets=False, compile=True)
        vm = vmas_windows(B, steps)
        if vm is not None:
            windows["vmas"] = vm
        got = best_of_interleaved(windows)
        row = [f"{got['eager']:,.0f}", f"{3 * got['eager']:,.0f}", f"{got['eager_bare']:,.0f}"]
        if args.compile:
            row += [f"{got['compiled']:,.0f}", f"{3 * got['compiled']:,.0f}", f"{got['compiled_bare']:,.0f}"]
        best = max(got["eager"], got.get("compiled", 0.0))
        vm = got.get("vmas")
        row += ["-" if vm is None else f"{vm:,.0f}", "-" if vm is None else f"{best / vm:.2f}x"]
        print(f"| {B} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
