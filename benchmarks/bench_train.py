"""Where a PPO iteration's time goes, per network/recipe choice (docs/training.md).

    MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000 MALLOC_TOP_PAD_=1073741824 \\
        python benchmarks/bench_train.py --config hidden=64,K=8,bf16=1,mb=8192 --config paper

Each --config is a comma list of key=value (hidden, K, bf16, mb (rows per minibatch), worlds, steps,
epochs, minibatches, method, threads, shared (0: one actor per agent)), with or without one of the words
``paper``/``fast``/``wide`` (the conf/network presets; ``fast`` when none is named). The rollout is
timed on the dense scenario (every world at 15 + 4 obstacles, the most expensive stage), split into
the environment's step and the actor/critic forward; the update is timed as one epoch of
minibatches of the requested size and projected to the recipe's epochs x minibatches (update time
is linear in their product: docs/training.md "Where the time goes"). Prints one JSON line per config;
``lstm_bf16`` says whether the LSTM really ran in bf16 (CPUs without AVX-512 run it in fp32 whatever
``bf16`` asks).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from formation.policies.encoder import bf16_lstm_supported
from formation.train import ALLOCATOR_ENV, setup

CONF = str(Path(__file__).resolve().parents[1] / "conf")


PRESETS = ("paper", "fast", "wide")  # conf/network
KEYS = ("hidden", "K", "bf16", "mb", "worlds", "steps", "epochs", "minibatches", "method", "threads", "shared")


def parse(spec: str) -> dict:
    """``hidden=64,K=8`` or a preset word, alone or with overrides: ``wide,threads=1``."""
    out: dict = {}
    for item in spec.split(","):
        if item in PRESETS:
            if "preset" in out:
                raise SystemExit(f"--config {spec!r}: two presets ({out['preset']}, {item}); name one")
            out["preset"] = item
            continue
        k, eq, v = item.partition("=")
        if not eq or not v or k not in KEYS:
            raise SystemExit(f"--config {spec!r}: {item!r} is neither one of {', '.join(PRESETS)} nor key=value "
                             f"with a key of {', '.join(KEYS)}")
        out[k] = v
    return out


def run(spec: dict, repeat: int, threads: int) -> dict:
    preset = spec.get("preset", "fast")
    ov = [
        f"network={preset}",
        "mode=train",
        "scenario=dense",
        "train.curriculum.enabled=false",
        f"method={spec.get('method', 'ours')}",
        f"threads={spec.get('threads', threads)}",
        f"train.out_dir={tempfile.mkdtemp(prefix='bench_train_')}",
        "train.progress=false",
    ]
    names = {
        "hidden": "network.encoder_hidden",
        "K": "network.max_entities",
        "bf16": "network.bf16",
        "worlds": "network.num_envs",
        "steps": "network.num_steps",
        "epochs": "network.num_learning_epochs",
        "minibatches": "network.num_mini_batches",
        "shared": "network.shared_actor",
    }
    for k, v in spec.items():
        if k in ("bf16", "shared"):
            v = "true" if v in ("1", "true") else "false"
        if k in names:
            ov.append(f"{names[k]}={v}")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=ov)
    st = setup(cfg)
    runner, vec, tc = st["runner"], st["vec"], st["tc"]
    alg = runner.alg
    steps = int(tc["num_steps"])
    rows = vec.num_envs * steps
    mb = int(spec.get("mb", rows // int(tc["ppo"]["num_mini_batches"])))
    epochs, nmb_recipe = int(tc["ppo"]["num_learning_epochs"]), int(tc["ppo"]["num_mini_batches"])
    if mb < 1:
        raise SystemExit(f"bench_train: mb={mb}: rows per minibatch must be >= 1")
    if "mb" in spec:  # rsl-rl splits the rows into this many minibatches of rows // count rows each
        nmb_recipe = max(1, rows // mb)
    obs = vec.get_observations()
    # warm up: fill the env with running episodes (entity counts of a running dense world)
    with torch.inference_mode():
        for _ in range(10):
            obs, *_ = vec.step(alg.act(obs))
        alg.storage.clear()
        alg.transition.clear()
    env_t, act_t, upd_t = [], [], []
    for _ in range(repeat):
        te = ta = 0.0
        with torch.inference_mode():
            for _ in range(steps):
                t0 = time.perf_counter()
                actions = alg.act(obs)
                t1 = time.perf_counter()
                obs, rew, dones, extras = vec.step(actions)
                t2 = time.perf_counter()
                alg.process_env_step(obs, rew, dones, extras)
                t3 = time.perf_counter()
                ta += (t1 - t0) + (t3 - t2)
                te += t2 - t1
            alg.compute_returns(obs)
        alg.num_learning_epochs, alg.num_mini_batches = 1, max(1, rows // mb)
        t0 = time.perf_counter()
        alg.update()
        upd_t.append((time.perf_counter() - t0) / alg.num_mini_batches)
        env_t.append(te)
        act_t.append(ta)
    med = statistics.median
    collect = med(env_t) + med(act_t)
    update = med(upd_t) * epochs * nmb_recipe
    it_s = collect + update
    return {
        "config": spec,
        "encoder": st["spec"]["encoder"],
        "hidden": st["spec"]["encoder_hidden"],
        "K": st["spec"]["max_entities"],
        "bf16": bool(st["net"].get("bf16")),
        "lstm_bf16": st["spec"]["encoder"] == "lstm" and bool(st["net"].get("bf16"))
        and bf16_lstm_supported(torch.device(tc["device"]).type),
        "threads": torch.get_num_threads(),
        "worlds": vec.num_worlds,
        "steps": steps,
        "rows_per_iter": rows,
        "minibatch_rows": rows // max(1, rows // mb),  # the size the timing used (mb when it divides the rows)
        "epochs": epochs,
        "minibatches": nmb_recipe,
        "env_step_s": round(med(env_t), 3),
        "policy_rollout_s": round(med(act_t), 3),
        "minibatch_update_s": round(med(upd_t), 4),
        "update_s": round(update, 2),
        "iteration_s": round(it_s, 2),
        "world_steps_per_s": round(vec.num_worlds * steps / it_s, 1),
        "mean_entity_count": round(float(obs["entity_count"].float().mean()), 2),
        "allocator_setting": all(os.environ.get(k) == v for k, v in ALLOCATOR_ENV.items()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", action="append", default=[],
                    help="key=value,... with or without one of paper/fast/wide")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=str, default=None, help="append JSON lines here too")
    args = ap.parse_args()
    if args.repeat < 1 or args.threads < 1:
        ap.error(f"--repeat {args.repeat} --threads {args.threads}: both must be >= 1")
    for spec in args.config or ["fast"]:
        res = run(parse(spec), args.repeat, args.threads)
        line = json.dumps(res)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
