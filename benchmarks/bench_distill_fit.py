"""What a distillation round's fit costs per row at several minibatch sizes (docs/training.md "Session 23").

At the full row window (8 rounds, 2.16 M rows, 2 passes) the fit is about 85 % of a round of `mode=distill`; this
times one pass of `formation.policies.distill.fit` over random rows of the real shapes for the shipped ours_fast
student (same network, loss, optimiser and conf/distill settings; one pass), so the minibatch size can be chosen
by measurement. Run it with the allocator setting of docs/training.md (MALLOC_*), as the distillation runs.

    python benchmarks/bench_distill_fit.py [--rows 270000] [--batch-sizes 2048 4096 8192 16384] [--threads 2]
        [--bf16 [all]] [--student-network wide] [--profile]

``--bf16`` fits with the LSTM under bf16 autocast (``distill.bf16=true``); ``--bf16 all`` puts the whole actor's
forward under it (the MLP's matmuls too; ``distill.bf16=all``);
``--student-network`` grows the student into a conf/network's widths first (``distill.student_network``);
``--profile`` prints where each pass's time goes (torch.profiler, by operator).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import load_env_config  # noqa: E402
from formation.env.config import ConfigError  # noqa: E402
from formation.env.observation import ENTITY_DIM, OWN_DIM  # noqa: E402
from formation.methods import make_method  # noqa: E402
from formation.policies.checkpoint import load_checkpoint  # noqa: E402
from formation.policies.distill import _student_spec, fit  # noqa: E402
from formation.policies.models import build_actor, widen_actor_state  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def random_rows(n: int, max_entities: int, num_actions: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Rows shaped like `collect_round`'s: own features, K entity slots, counts, teacher targets, bind flags."""
    g = torch.Generator().manual_seed(seed)
    return {"own": torch.randn(n, OWN_DIM, generator=g),
            "entities": torch.randn(n, max_entities, ENTITY_DIM, generator=g),
            "entity_count": torch.randint(0, max_entities + 1, (n,), generator=g),
            "agent": (torch.arange(n) % 3).to(torch.int8),  # teams of 3, as collect_round's rows
            "target": torch.softmax(torch.randn(n, num_actions, generator=g), -1),
            "bind": torch.rand(n, generator=g) < 0.1}


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=270_000, help="rows per timed pass (one round collects 270,000)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[2048, 4096, 8192, 16384])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bf16", nargs="?", const="lstm", choices=("lstm", "all"), default=None,
                        help="the LSTM under bf16 autocast (distill.bf16=true); all: the whole forward (=all)")
    parser.add_argument("--student-network", default=None, help="grow the student into this conf/network's widths")
    parser.add_argument("--profile", action="store_true", help="print torch.profiler's top operators of each pass")
    args = parser.parse_args(argv)
    for name, values in (("--rows", [args.rows]), ("--batch-sizes", args.batch_sizes), ("--threads", [args.threads])):
        if min(values) < 1:
            parser.error(f"{name} {' '.join(map(str, values))}: must be >= 1")
    torch.set_num_threads(args.threads)
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["method=ours_fast"])
    student = make_method(cfg, env_cfg)
    start = student.actor
    if args.student_network:  # grown as distill.student_network grows it: the same policy in wider layers
        ckpt = load_checkpoint(Path(CONF).parent / student.checkpoint)
        spec, _ = _student_spec({"student_network": args.student_network}, cfg, ckpt, ckpt["network"],
                                student.checkpoint)
        start = build_actor(spec)
        start.load_state_dict(widen_actor_state(ckpt["actor_state_dict"], start))
    data = random_rows(args.rows, student.max_entities, env_cfg.num_actions)
    results = []
    for batch in args.batch_sizes:
        actor = copy.deepcopy(start)  # every size starts from the same weights
        profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) if args.profile \
            else contextlib.nullcontext()
        t0 = time.perf_counter()
        with profiler:
            fit(actor, data, epochs=1, lr=float(cfg.distill.lr), bind_weight=float(cfg.distill.bind_weight),
                batch_size=batch, bf16=args.bf16 or "off")
        seconds = time.perf_counter() - t0
        if args.profile:  # where a pass's time goes (the profiler slows it, so this pass's time is not comparable)
            print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=8))
        results.append({"batch_size": batch, "seconds": seconds, "rows_per_s": args.rows / seconds})
        print(f"minibatch {batch:>6}: {seconds:6.2f} s per pass over {args.rows} rows, "
              f"{args.rows / seconds / 1000:.1f} k rows/s", flush=True)
    return results


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:  # e.g. --student-network with no conf/network file of that name
        raise SystemExit(f"bench_distill_fit: {err}") from None
