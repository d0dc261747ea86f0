"""Self-distillation: teach the plain actor what its masked version does (DAgger, Ross et al. 2011).

``python run.py mode=distill method=ours`` (conf/distill/default.yaml). The teacher is a learned method with
action masks (``distill.teacher``, by default ours_shield: the shipped ours weights behind the edge mask and
the collision shield). Its decisions use only the agent's own observation, so an unmasked actor of the same
network (or one grown wider, ``student_network``) can in principle compute them; this module fits one to
them, so that it no longer needs the masks.

Each round runs ``num_envs`` worlds for ``steps`` steps at random curriculum densities. A world is driven
by the teacher with probability ``0.5 ** round`` and by the student otherwise (round 0: teacher only), so
later rounds visit the states the student's own mistakes lead to. Every visited agent row is labelled with
the teacher's masked action distribution (softmax over the moves the masks leave). Rows where the masks
changed the teacher's choice ("bind" rows, about 3 % in dense) carry the avoidance the student lacks: all
of them are kept and weighted ``1 + bind_weight``, the other rows are subsampled to ``keep``. The student
is then fitted by cross-entropy on the rows of the last ``window`` rounds (all of them in DAgger proper; the
window bounds the cost of a round), and scored on validation episodes every few rounds. Checkpoints are
training checkpoints (the critic carried over from the teacher's checkpoint), so
``mode=train train.init_from=<distilled>`` can fine-tune the result with MAPPO.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from formation.env import ConfigError, FormationEnv, build_env_config, config_number
from formation.env.config import run_command
from formation.env.masks import TERMINAL_SETTINGS
from formation.methods import check_team_size, compose_with, env_for_method, move_hydra_folder_into
from formation.policies.checkpoint import (
    SIZE_KEYS,
    WIDTH_KEYS,
    Interrupted,
    check_network,
    load_checkpoint,
    save_checkpoint,
)
from formation.policies.learned import REPO_ROOT, LearnedPolicy, agent_index, agent_rows, load_learned_policy
from formation.policies.models import EntityActor, build_actor, to_world_actions, widen_actor_state
from formation.train import (
    WORLD_GROUPS,
    _plain,
    refuse_a_branch,
    stop_on_sigterm,
    training_episode_seed,
    trim_metrics,
    world_changes,
)

ROW_KEYS = ("own", "entities", "entity_count", "agent", "target", "bind")
# what a resume does with the row window: re-collect the earlier rounds' rows (as if the run had not stopped), or
# start without them and with a generator seeded from the round (before session 24 the only way)
RESUME_WINDOWS = ("rebuild", "empty")
# distill.bf16: what of the student's forward runs under bf16 autocast while it is fitted (false = off, true = lstm)
BF16_FITS = ("off", "lstm", "all")
ROUND_SETTINGS = ("seed", "steps", "num_envs", "stages", "keep")  # what a round's rows depend on, besides the weights


@torch.no_grad()
def teacher_targets(teacher: LearnedPolicy, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The teacher's labels for every agent row ``[B*N]`` of ``obs``.

    ``target``: its masked action distribution over the local action order (zero on unavailable moves);
    ``bind``: whether the masks removed the move its unmasked logits rank first; ``world``: its greedy world
    action ``[B, N]`` (what it does when it drives).
    """
    b, n = obs["own"].shape[:2]
    logits, bad, q = teacher.decide(obs)
    if bad is None:
        raise ConfigError(f"distill.teacher={teacher.name}: the teacher has no action masks, so there is nothing to "
                          "distil (use a method with edge_mask or shield, e.g. ours_shield)")
    bind = bad.gather(1, logits.argmax(-1, keepdim=True)).squeeze(1)
    masked = logits.masked_fill(bad, -torch.inf)
    own, entities, count = agent_rows(obs)
    return {
        "own": own,
        "entities": entities,
        "entity_count": count,
        "agent": agent_index(obs).to(torch.int8),  # separate actors fit each agent's rows to its own weights
        "target": torch.softmax(masked, -1),
        "bind": bind,
        "world": to_world_actions(masked.argmax(-1), q).view(b, n),
    }


@torch.no_grad()
def collect_round(env: FormationEnv, teacher: LearnedPolicy, student: LearnedPolicy, steps: int, beta: float,
                  keep: float, gen: torch.Generator) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """One DAgger round of ``steps`` steps (the env already reset); returns the kept rows and rollout stats."""
    teacher_drives = torch.rand(env.num_envs, generator=gen) < beta
    all_teacher = bool(teacher_drives.all())  # round 0: the student's actions would not be used
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in ROW_KEYS}
    episodes = successes = 0
    seen = bound = 0
    obs = env.observation
    for _ in range(steps):
        lab = teacher_targets(teacher, obs)
        kept = lab["bind"] | (torch.rand(lab["bind"].shape, generator=gen) < keep)
        for k in ROW_KEYS:
            rows[k].append(lab[k][kept])
        seen += kept.numel()
        bound += int(lab["bind"].sum())
        action = lab["world"] if all_teacher else torch.where(teacher_drives[:, None], lab["world"], student.act(obs))
        obs, _, _, _, info = env.step(action)
        done = info["done"]
        if bool(done.any()):
            episodes += int(done.sum())
            successes += int(info["episode"]["success"][done].sum())
    stats = {"rollout_success": successes / max(episodes, 1), "rollout_episodes": float(episodes),
             "bind_fraction": bound / max(seen, 1)}
    return {k: torch.cat(v) for k, v in rows.items()}, stats


def fit(actor: EntityActor, data: dict[str, torch.Tensor], epochs: int, lr: float, bind_weight: float,
        batch_size: int = 4096, seed: int = 0, bf16: str = "off") -> dict[str, float]:
    """Cross-entropy of the actor's logits against the teacher's distributions, bind rows weighted up.

    ``bf16`` (one of BF16_FITS): ``lstm``, the LSTM under bf16 autocast while fitting (as MAPPO trains it);
    ``all``, the whole forward (the MLP's matmuls too); the logits and the loss stay fp32, and the actor acts
    as before afterwards. Returns the last epoch's loss, how often the actor's first choice is the
    teacher's (``agreement``) and is a move the masks leave (``safe``), on all rows and on bind rows.
    """
    gen = torch.Generator().manual_seed(seed)
    n = data["bind"].shape[0]
    if n == 0:
        raise ConfigError("distill: the row window holds no row to fit (its rounds had no bind row, and "
                          "distill.keep kept none of the others); raise distill.keep")
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    acts_in = getattr(actor.encoder, "bf16", None)  # None: the nearest-entity encoder of method=mappo, no LSTM
    if bf16 not in BF16_FITS:
        raise ValueError(f"bf16={bf16!r}: one of {', '.join(BF16_FITS)}")
    if acts_in is not None:
        for core in actor.cores():  # separate actors: every agent's encoder
            core.encoder.bf16 = bf16 != "off"
    actor.train()
    t0 = time.time()
    sums: dict[str, float] = {}
    for _ in range(epochs):
        sums = dict.fromkeys(("loss", "agree", "safe", "bind_agree", "bind_safe"), 0.0)
        for idx in torch.randperm(n, generator=gen).split(batch_size):
            with torch.autocast(device_type=idx.device.type, dtype=torch.bfloat16, enabled=bf16 == "all"):
                logits = actor.logits(data["own"][idx], data["entities"][idx], data["entity_count"][idx],
                                      data["agent"][idx])
            target, bind = data["target"][idx], data["bind"][idx]
            w = 1.0 + bind_weight * bind.float()
            loss = (-(target * F.log_softmax(logits, -1)).sum(-1) * w).sum() / w.sum()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            opt.step()
            with torch.no_grad():
                first = logits.argmax(-1, keepdim=True)
                agree = (first == target.argmax(-1, keepdim=True)).squeeze(1)
                safe = target.gather(1, first).squeeze(1) > 0
                sums["loss"] += float(loss) * float(w.sum())
                sums["agree"] += float(agree.sum())
                sums["safe"] += float(safe.sum())
                sums["bind_agree"] += float(agree[bind].sum())
                sums["bind_safe"] += float(safe[bind].sum())
    actor.eval()
    if acts_in is not None:
        for core in actor.cores():
            core.encoder.bf16 = acts_in
    nb = max(int(data["bind"].sum()), 1)
    weight = n + bind_weight * int(data["bind"].sum())  # the loss is a weighted mean over rows
    return {"loss": sums["loss"] / weight, "agreement": sums["agree"] / n, "safe": sums["safe"] / n,
            "bind_agreement": sums["bind_agree"] / nb, "bind_safe": sums["bind_safe"] / nb, "rows": float(n),
            "fit_seconds": time.time() - t0}


def _student_spec(dc: dict, cfg: DictConfig, init: dict, teacher_spec: dict, source: str) -> tuple[dict, bool]:
    """The student's network spec and whether it grows from ``init``'s widths (``distill.student_network``)."""
    spec = dict(init["network"])
    # what the observation and its encoding depend on must be the teacher's; the widths may differ
    check_network(init, teacher_spec, source, keys=tuple(k for k in SIZE_KEYS if k not in WIDTH_KEYS))
    name = dc.get("student_network")
    if not name:
        return spec, False
    net = compose_with(cfg, "network", str(name), "distill.student_network").network
    wanted = {"encoder_hidden": int(net.encoder_hidden), "hidden_dims": [int(h) for h in net.hidden_dims]}
    if all(spec[k] == v for k, v in wanted.items()):
        return spec, False
    if dc.get("resume"):
        raise ConfigError(f"distill.resume={dc['resume']} has encoder_hidden={spec['encoder_hidden']}, hidden_dims="
                          f"{spec['hidden_dims']}: a resumed run keeps its network (drop distill.student_network)")
    if len(wanted["hidden_dims"]) != len(spec["hidden_dims"]) or wanted["encoder_hidden"] < spec["encoder_hidden"] \
            or any(w < h for w, h in zip(wanted["hidden_dims"], spec["hidden_dims"], strict=True)):
        raise ConfigError(f"distill.student_network={name}: encoder_hidden={wanted['encoder_hidden']}, hidden_dims="
                          f"{wanted['hidden_dims']} cannot grow from {spec['encoder_hidden']}, {spec['hidden_dims']} "
                          "(as wide or wider, the same number of layers)")
    return {**spec, **wanted}, True


def _checked_counts(dc: dict, method: dict) -> tuple[dict[str, int], float]:
    """The student method, the counts of ``distill`` and its ``max_minutes``, checked (one-line ConfigErrors)."""
    if method.get("kind") != "learned":
        raise ConfigError(f"method={method.get('name')}: distillation trains a learned method's actor")
    if method.get("edge_mask") or method.get("shield"):
        raise ConfigError(f"method={method.get('name')}: the student acts without masks (that is the point); "
                          "use the unmasked method, e.g. method=ours")
    for key in TERMINAL_SETTINGS:
        if method.get(key) is not None:
            raise ConfigError(f"method.{key}={method[key]}: distillation fits the weights; the terminal approach is "
                              "a rule on top of them, so distil without it")
    counts = {k: config_number(f"distill.{k}", dc[k], int)
              for k in ("rounds", "steps", "num_envs", "window", "epochs", "batch_size")}
    counts["validate.every"] = config_number("distill.validate.every", (dc.get("validate") or {}).get("every", 1), int)
    max_minutes = config_number("distill.max_minutes", dc.get("max_minutes") or 0.0)
    if max_minutes < 0:
        raise ConfigError(f"distill.max_minutes={dc['max_minutes']}: minutes >= 0 (0 = no budget)")
    bad = [f"distill.{k}={v}" for k, v in counts.items() if v < 1]
    if bad:
        raise ConfigError(f"{', '.join(bad)}: must be >= 1")
    if dc.get("resume") and dc.get("init_from"):
        raise ConfigError("distill.resume and distill.init_from are exclusive: resume continues a run, init_from "
                          "starts a new one from a checkpoint's weights")
    if not 0.0 <= config_number("distill.keep", dc["keep"]) <= 1.0:
        raise ConfigError(f"distill.keep={dc['keep']}: a fraction in [0, 1]")
    # the numbers a round reads after its collection: a bad one fails here, not after a round of work
    config_number("distill.seed", dc.get("seed"), int)
    config_number("distill.lr", dc.get("lr"), float, above=0)
    config_number("distill.bind_weight", dc.get("bind_weight"), float, at_least=0)
    val = dc.get("validate") or {}
    if config_number("distill.validate.episodes", val.get("episodes") or 0, int, at_least=0):
        config_number("distill.validate.seed", val.get("seed"), int)
    stages = dc.get("stages")
    if not (isinstance(stages, list) and stages and all(isinstance(st, list) and len(st) == 2 for st in stages)):
        raise ConfigError(f"distill.stages={stages!r}: a non-empty list of [num_dynamic, num_static] pairs")
    for i, pair in enumerate(stages):
        for j, count in enumerate(pair):
            config_number(f"distill.stages[{i}][{j}]", count, int, at_least=0)
    if dc.get("resume_window", "rebuild") not in RESUME_WINDOWS:
        raise ConfigError(f"distill.resume_window={dc['resume_window']}: one of {', '.join(RESUME_WINDOWS)}")
    return counts, float(max_minutes)


def bf16_fit(value: object) -> str:
    """``distill.bf16`` as one of BF16_FITS: false/off, true/lstm (what true meant in session 24) or all."""
    named = {False: "off", True: "lstm"}[value] if isinstance(value, bool) else value
    if named not in BF16_FITS:
        raise ConfigError(f"distill.bf16={value}: false (off), true (lstm: the LSTM) or all (the whole forward)")
    return str(named)


def _load_teacher(cfg: DictConfig, dc: dict, method: dict, env_cfg: Any) -> tuple[LearnedPolicy, Any, dict]:
    """The masked teacher, the env config with its K entity slots, and its checkpoint."""
    teacher_cfg = compose_with(cfg, "method", str(dc["teacher"]), "distill.teacher")
    changes = dc.get("teacher_method")
    changes = {} if changes is None else changes
    if not isinstance(changes, dict):
        raise ConfigError(f"distill.teacher_method={changes!r}: a mapping of the teacher method's settings, e.g. "
                          "+distill.teacher_method.shield_moving_horizon=1.0")
    for key, value in changes.items():  # e.g. the shield's settings; applied before the teacher is checked
        if key not in teacher_cfg.method or key in ("name", "kind"):
            raise ConfigError(f"distill.teacher_method.{key}: not a setting of method {dc['teacher']} "
                              f"(it has {', '.join(k for k in teacher_cfg.method if k not in ('name', 'kind'))})")
        teacher_cfg.method[key] = value
    if teacher_cfg.method.get("kind") != "learned" or not (teacher_cfg.method.get("edge_mask")
                                                           or teacher_cfg.method.get("shield")):
        raise ConfigError(f"distill.teacher={dc['teacher']}: the teacher must be a learned method with action masks "
                          "(edge_mask or shield), e.g. ours_shield")
    if teacher_cfg.method.get("terminal_radius") is not None:  # its labels are the masked logits, without the rule
        raise ConfigError(f"distill.teacher={dc['teacher']}: a teacher with method.terminal_radius is not supported "
                          "(its labels are its masked action distribution, which the rule does not change)")
    if dc.get("teacher_checkpoint"):  # e.g. a policy trained with the masks (mode=train method=ours_shield)
        teacher_cfg.eval.checkpoint = str(dc["teacher_checkpoint"])
    try:
        teacher = load_learned_policy(teacher_cfg, env_cfg, given=set(changes))  # the command line's are the student's
    except (TypeError, ValueError) as err:
        if not changes:
            raise
        raise ConfigError(f"distill.teacher_method={changes}: {err}") from None
    check_team_size(teacher, env_cfg)  # separate actors play their trained team size only (one line, before a round)
    base = load_checkpoint(REPO_ROOT / teacher.checkpoint)  # absolute paths stay as they are
    if method.get("encoder") and method["encoder"] != base["network"]["encoder"]:
        raise ConfigError(f"method={method['name']} has the {method['encoder']} encoder, distill.teacher="
                          f"{dc['teacher']}'s network the {base['network']['encoder']} one: the student is the "
                          "teacher's network")
    return teacher, env_for_method(teacher, env_cfg), base


def _load_student(cfg: DictConfig, dc: dict, teacher: LearnedPolicy, base: dict) -> tuple[EntityActor, dict, dict]:
    """The student's actor (its first weights, grown if asked), its network spec, and the resumed run's
    distillation metadata (empty for a new run)."""
    resume = dc.get("resume")
    source = resume or dc.get("init_from")  # the student starts from the teacher's weights unless told otherwise
    init = load_checkpoint(source) if source else base
    if resume and "distill" not in init:
        raise ConfigError(f"distill.resume={resume}: not a distillation checkpoint (use distill.init_from to start "
                          "from its weights)")
    if resume:  # the same teacher method, and the same weights behind its masks
        if init["distill"]["teacher"] != teacher.name:
            raise ConfigError(f"distill.resume={resume} was distilled from {init['distill']['teacher']}, the config "
                              f"names distill.teacher={teacher.name}")
        saved = init["distill"].get("teacher_checkpoint", teacher.checkpoint)
        if (REPO_ROOT / saved).resolve() != (REPO_ROOT / teacher.checkpoint).resolve():
            raise ConfigError(f"distill.resume={resume} was distilled from {saved}, the config's teacher is "
                              f"{teacher.checkpoint} (set distill.teacher_checkpoint)")
        was, now = init["distill"].get("settings", {}).get("teacher_method") or {}, dc.get("teacher_method") or {}
        if was != now:
            raise ConfigError(f"distill.resume={resume} was distilled with distill.teacher_method={was}, the config "
                              f"gives {now}")
    spec, grow = _student_spec(dc, cfg, init, base["network"], source or teacher.checkpoint)
    with torch.random.fork_rng():  # a widened student's new units start from distill.seed, not the process's
        torch.manual_seed(int(dc["seed"]))  # unseeded generator (a wide student's run did not repeat before)
        actor = build_actor(spec)
    state = init["actor_state_dict"]
    actor.load_state_dict(widen_actor_state(state, actor) if grow else state)
    return actor, spec, init["distill"] if resume else {}


def _rebuilt_window(out_dir: Path, resume: str, start: int, window: int, window_first: int, student: LearnedPolicy,
                    gen: torch.Generator, collect: Callable[[int, LearnedPolicy], tuple[dict, dict]],
                    ) -> Iterator[dict[str, torch.Tensor]]:
    """The rows of rounds ``max(window_first, start - window + 1) .. start - 1`` collected again, as the stopped run
    had them in its window: round k from its own generator state (``round_k.pt``) with round k-1's student
    driving (in round 0 the teacher drives every world, so ``student`` is not used)."""
    first = max(window_first, start - window + 1)
    if first < start:
        print(f"distill.resume={resume}: re-collecting rounds {first}-{start - 1} for the row window")
    before = load_round(out_dir, first - 1, resume) if 0 < first < start else None  # round k-1's checkpoint
    for k in range(first, start):
        here = load_round(out_dir, k, resume)
        gen.set_state(here["distill"]["generator_start"])
        driver = student
        if before is not None:
            driver = copy.copy(student)  # the same policy settings and network, round k-1's weights
            driver.actor = copy.deepcopy(student.actor)
            driver.actor.load_state_dict(before["actor_state_dict"])
        yield collect(k, driver)[0]
        before = here


def load_round(out_dir: Path, k: int, resume: str) -> dict:
    """``round_k.pt`` of a distillation run, with the generator state a resume re-collects it from."""
    path = out_dir / f"round_{k:02d}.pt"
    if not path.exists():
        raise ConfigError(f"distill.resume={resume}: its row window is rebuilt from {path}, which is missing "
                          "(distill.resume_window=empty continues without the earlier rounds' rows)")
    ckpt = load_checkpoint(path)
    meta = ckpt.get("distill") or {}
    if meta.get("round") != k or "generator_start" not in meta:
        raise ConfigError(f"distill.resume={resume}: {path} is not round {k} of this run with its generator state "
                          "(distill.resume_window=empty continues without the earlier rounds' rows)")
    return ckpt


def last_round_inside(clocks: list[tuple[int, float]], max_minutes: float) -> int | None:
    """The last round whose clock (``elapsed_minutes``) ended inside ``max_minutes``; None if none did. A budget
    stops the run after the round that crosses it, so that round is past the budget and this is the one that is not."""
    inside = [r for r, minutes in clocks if minutes <= max_minutes]
    return inside[-1] if inside else None


def distill_minutes(ckpt: dict) -> float:
    """Minutes of distillation a checkpoint carries: its own run's and those of the distilled teachers before it
    (its top-level ``wall_time_s`` is the first teacher's training run alone)."""
    meta = ckpt.get("distill")
    return float(meta.get("earlier_minutes", 0.0)) + float(meta["elapsed_minutes"]) if meta else 0.0


def distill(cfg: DictConfig, out_dir: Path) -> Path:
    """Run the rounds of ``cfg.distill`` for the student ``cfg.method``; returns the last checkpoint's path."""
    dc = OmegaConf.to_container(cfg.distill, resolve=True)
    method = OmegaConf.to_container(cfg.method, resolve=True)
    if str(OmegaConf.select(cfg, "device", default="cpu")) != "cpu":
        raise ConfigError(f"device={cfg.device}: mode=distill runs on the CPU only (its collection and fit were "
                          "never run on a GPU here); leave device=cpu")
    counts, max_minutes = _checked_counts(dc, method)
    bf16 = bf16_fit(dc.get("bf16", False))
    rounds, steps, num_envs, window = (counts[k] for k in ("rounds", "steps", "num_envs", "window"))
    stages = [(int(a), int(b)) for a, b in dc["stages"]]
    # the stages set every world's counts; the scenario's own are capped to them, so stages lighter than it work
    top_dynamic, top_static = max(a for a, _ in stages), max(b for _, b in stages)
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot, max_dynamic=top_dynamic,
                               max_static=top_static,
                               num_dynamic=min(config_number("scenario.num_dynamic", cfg.scenario.num_dynamic, int,
                                                             at_least=0), top_dynamic),
                               num_static=min(config_number("scenario.num_static", cfg.scenario.num_static, int,
                                                            at_least=0), top_static))
    teacher, env_cfg, base = _load_teacher(cfg, dc, method, env_cfg)
    student_actor, student_spec, resumed = _load_student(cfg, dc, teacher, base)
    resume = dc.get("resume")
    start = int(resumed["round"]) + 1 if resumed else 0
    commands = {"command": resumed.get("command", ""),  # (a checkpoint before the list: its last command)
                "resume_commands": [*resumed.get("resume_commands", []), run_command()]} if resumed else \
        {"command": run_command(), "resume_commands": []}
    minutes_before = float(resumed.get("elapsed_minutes", 0.0))
    if resumed and 0 < max_minutes <= minutes_before:  # the clock is read after a round: it would run one more
        raise ConfigError(f"distill.resume={resume}: the run has distilled {minutes_before:.1f} min, so "
                          f"distill.max_minutes={max_minutes:g} is spent; raise it (0 = no budget) to continue")
    world = {k: _plain(cfg[k]) for k in WORLD_GROUPS}  # the env, scenario, reward and robot it collects in
    if resume:
        out_dir = Path(resume).resolve().parent
        refuse_a_branch(Path(resume), {"distill": resumed}, "distill.resume")
        for note in world_changes(resumed["world"], world) if "world" in resumed else []:
            print(f"note: distill.resume: {note}")  # the rebuilt window is collected in the new world
        trim_metrics(out_dir / "metrics.jsonl", "round", int(resumed["round"]))
        move_hydra_folder_into(out_dir)
    student = LearnedPolicy(student_actor, name=str(method["name"]))
    student.max_entities = teacher.max_entities
    out_dir.mkdir(parents=True, exist_ok=True)

    val = dc.get("validate") or {}
    val_cfg = None
    if val.get("episodes"):
        from formation.robustness import scenario_node

        scenario = scenario_node(cfg, str(val.get("scenario", "dense")), "distill.validate.scenario")
        val_cfg = build_env_config(cfg.env, scenario, cfg.reward, cfg.robot, max_entities=teacher.max_entities)
    env = FormationEnv(env_cfg, num_envs=num_envs, seed=training_episode_seed(int(dc["seed"])))
    gen = torch.Generator()
    table = torch.tensor(stages)
    data: dict[str, list[torch.Tensor]] = {k: [] for k in ROW_KEYS}

    def collect(r: int, driver: LearnedPolicy) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """Round r's rows: its densities and episodes, the teacher or ``driver`` in each world (``gen`` at the
        round's start state)."""
        pick = torch.randint(0, len(stages), (num_envs,), generator=gen)
        env.set_obstacle_counts(table[pick, 0], table[pick, 1])
        env.reset(seed=training_episode_seed(int(dc["seed"]) + 1000 * r))
        return collect_round(env, teacher, driver, steps, 0.5**r, float(dc["keep"]), gen)
    # the teacher's training record travels with the student; its own provenance note does not describe the student
    carried = {k: v for k, v in base.items()
               if k not in ("format", "actor_state_dict", "optimizer_state_dict", "shipped_from")}
    earlier = distill_minutes(base)  # a teacher that is itself distilled: its distillation is part of the clock
    t_all = time.time()

    def clock() -> float:  # the run's minutes, a resumed run's earlier ones included
        return minutes_before + (time.time() - t_all) / 60

    with stop_on_sigterm() as stopping:  # a kill (SIGTERM) ends the run after its round, checkpointed
        # the round the window may reach back to: 0, or the round an `empty` resume started with no rows
        window_first = start
        rebuild = bool(resumed) and dc.get("resume_window", "rebuild") == "rebuild"
        if rebuild and "generator_next" in resumed:
            was = resumed.get("settings", {})
            for key in ROUND_SETTINGS:  # the window's rows are collected again, so they must be collected the same way
                if was.get(key) != dc.get(key):
                    raise ConfigError(f"distill.{key}={dc.get(key)}: the resumed run collected its rows with "
                                      f"{was.get(key)}, and a resume collects its window again (keep it, or "
                                      "distill.resume_window=empty to go on without those rows)")
            window_first = int(resumed["window_first"])
            for rows in _rebuilt_window(out_dir, resume, start, window, window_first, student, gen, collect):
                for key in ROW_KEYS:
                    data[key].append(rows[key])
            gen.set_state(resumed["generator_next"])
        else:
            if rebuild:  # a checkpoint written before session 24
                print(f"distill.resume={resume}: the checkpoint has no generator state, so the row window starts empty "
                      "(as distill.resume_window=empty)")
            gen.manual_seed(int(dc["seed"]) + start)

        log_path = out_dir / "metrics.jsonl"
        bar = tqdm(range(start, start + rounds), desc=f"distil {teacher.name} -> {method['name']}", unit="round")
        path = out_dir / "last.pt"
        # (round, elapsed_minutes) of the run's rounds, the resumed one included: it may be the last inside a budget
        clocks: list[tuple[int, float]] = [(start - 1, minutes_before)] if resumed else []
        for r in bar:
            t0 = time.time()
            generator_start = gen.get_state()
            rows, row = collect(r, student)
            for k in ROW_KEYS:
                data[k] = [*data[k], rows[k]][-window:]
            row = {"round": r, **row, "collect_seconds": time.time() - t0}
            row |= fit(student_actor, {k: torch.cat(v) for k, v in data.items()}, int(dc["epochs"]), float(dc["lr"]),
                       float(dc["bind_weight"]), int(dc["batch_size"]), seed=int(dc["seed"]) + r,
                       bf16=bf16)
            # a clock budget ends the run after the round that reaches it (scored, like the last round)
            out_of_time = max_minutes > 0 and clock() >= max_minutes
            last = r == start + rounds - 1 or out_of_time
            if val_cfg is not None and ((r + 1) % int(val.get("every", 1)) == 0 or last):  # the run's own rounds
                from formation.evaluate import validation_score

                score = validation_score(student, val_cfg, int(val["episodes"]), int(val["seed"]))
                row |= {f"val_{k}": v for k, v in score.items()}
                bar.set_postfix(val=f"{100 * score['success']:.1f}%", safe=f"{row['bind_safe']:.2f}")
            row["elapsed_minutes"] = clock()
            # the scoring counts too: a round it brings to the budget is the last (scored on schedule only)
            out_of_time = max_minutes > 0 and row["elapsed_minutes"] >= max_minutes
            clocks.append((r, row["elapsed_minutes"]))
            with log_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            payload = carried | {"method": str(method["name"]), "network": student_spec,
                                 "actor_state_dict": student_actor.state_dict(),
                                 "distill": {"teacher": teacher.name, "teacher_checkpoint": teacher.checkpoint, **row,
                                             "earlier_minutes": earlier,
                                             # what a resume needs to re-collect this round and to go on after it
                                             "generator_start": generator_start, "generator_next": gen.get_state(),
                                             "window_first": window_first, "world": world,
                                             # the command that started the run and those that resumed it
                                             **commands, "resumed_from": str(resume or ""),
                                             "settings": dc}}  # the full distill config: defaults change
            path = save_checkpoint(out_dir / "last.pt", payload)
            save_checkpoint(out_dir / f"round_{r:02d}.pt", payload)
            if out_of_time:
                inside = last_round_inside(clocks, max_minutes)
                within = ("no round of this run ended inside it" if inside is None else
                          f"the last round inside it is {inside} ({out_dir / f'round_{inside:02d}.pt'})")
                print(f"distill.max_minutes={max_minutes:g} reached after round {r} "
                      f"({row['elapsed_minutes']:.1f} min); " + within)
                break
            if stopping[0]:
                print(f"stopping after round {r}: signal received")
                break
    print(f"checkpoint: {path} (round {r})")
    if stopping[0] and not last:  # a signal in the last round: finished
        raise Interrupted(path, f"distill.resume={path}")
    return path

