"""Self-distillation (mode=distill): the teacher's labels, the fit, and a short run end to end."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from formation import load_env_config
from formation.env import ConfigError, FormationEnv
from formation.methods import make_method
from formation.policies.checkpoint import load_checkpoint, save_checkpoint
from formation.policies.distill import (
    collect_round,
    distill,
    distill_minutes,
    fit,
    last_round_inside,
    teacher_targets,
)
from formation.policies.learned import LearnedPolicy

CONF = str(Path(__file__).resolve().parents[1] / "conf")
TINY = ["mode=distill", "method=ours", "threads=1", "distill.rounds=2", "distill.steps=15", "distill.num_envs=6",
        "distill.validate.episodes=0", "distill.epochs=2"]


def _cfg(*extra: str) -> DictConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=[*TINY, *extra])


def _teacher() -> tuple[LearnedPolicy, FormationEnv]:
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        teacher = make_method(compose("config", overrides=["method=ours_shield"]), env_cfg)
    env = FormationEnv(load_env_config("dense", max_entities=teacher.max_entities), num_envs=40, seed=5)
    env.reset(seed=5)
    return teacher, env


def test_teacher_targets_follow_the_masks() -> None:
    teacher, env = _teacher()
    obs = env.observation
    for _ in range(40):  # walk into the crowd, where the shield binds
        obs, *_ = env.step(teacher.act(obs))
    lab = teacher_targets(teacher, obs)
    logits, bad, _ = teacher.decide(obs)
    assert bad is not None and bool(bad.any())
    assert torch.equal(lab["target"] == 0, bad)  # no mass on an unavailable move, some on every other
    assert torch.allclose(lab["target"].sum(-1), torch.ones(len(bad)))
    assert torch.equal(lab["bind"], bad.gather(1, logits.argmax(-1, keepdim=True)).squeeze(1))
    assert torch.equal(lab["world"], teacher.act(obs))  # what the teacher does when it drives
    plain = LearnedPolicy(teacher.actor)
    assert torch.equal(lab["world"] != plain.act(obs), lab["bind"].view(lab["world"].shape))


def test_a_teacher_without_masks_is_refused() -> None:
    teacher, env = _teacher()
    with pytest.raises(ConfigError, match="no action masks"):
        teacher_targets(LearnedPolicy(teacher.actor, name="ours"), env.observation)


def test_fit_moves_the_student_to_the_teachers_choices() -> None:
    teacher, env = _teacher()
    student = LearnedPolicy(copy.deepcopy(teacher.actor))
    gen = torch.Generator().manual_seed(0)
    data, stats = collect_round(env, teacher, student, steps=60, beta=1.0, keep=0.3, gen=gen)
    assert 0 < stats["bind_fraction"] < 0.5 and bool(data["bind"].any())
    before = fit(copy.deepcopy(student.actor), data, epochs=1, lr=0.0, bind_weight=10.0)  # lr 0: a measurement
    after = fit(student.actor, data, epochs=12, lr=1e-3, bind_weight=10.0)
    assert before["bind_agreement"] == 0.0 and before["bind_safe"] == 0.0  # where the plain actor goes wrong
    assert after["bind_safe"] > 0.3 and after["loss"] < before["loss"]  # fitted (memorised: the held-out test
    assert after["agreement"] > 0.8  # of generalisation is the shipped policy's below); the rest stays close


def test_fit_in_bf16_measures_and_moves_the_student_as_fp32_does() -> None:
    """distill.bf16: the LSTM (lstm) or the whole forward (all) under bf16 autocast while fitting; the measured loss
    and the update are fp32's to bf16 precision, and the actor acts in fp32 again afterwards."""
    from formation.policies.distill import bf16_fit

    assert [bf16_fit(v) for v in (False, True, "off", "lstm", "all")] == ["off", "lstm", "off", "lstm", "all"]
    with pytest.raises(ConfigError, match="distill.bf16=mlp: false"):
        bf16_fit("mlp")
    teacher, env = _teacher()
    gen = torch.Generator().manual_seed(0)
    data, _ = collect_round(env, teacher, teacher, steps=20, beta=1.0, keep=0.3, gen=gen)
    fitted = {}
    for mode in ("off", "lstm", "all"):
        actor = copy.deepcopy(teacher.actor)
        fitted[mode] = (fit(actor, data, epochs=1, lr=1e-4, bind_weight=10.0, batch_size=256, bf16=mode), actor)
        assert actor.encoder.bf16 == teacher.actor.encoder.bf16  # it acts as before
    for mode in ("lstm", "all"):
        assert abs(fitted[mode][0]["loss"] - fitted["off"][0]["loss"]) < 0.02 * fitted["off"][0]["loss"]
        moved = [(a - b).abs().max() for a, b in zip(fitted[mode][1].parameters(), teacher.actor.parameters(),
                                                      strict=True)]
        assert max(moved) > 0
    with pytest.raises(ValueError, match="bf16='fp16'"):
        fit(copy.deepcopy(teacher.actor), data, epochs=1, lr=1e-4, bind_weight=10.0, bf16="fp16")


def test_distill_run_writes_resumable_checkpoints(tmp_path: Path) -> None:
    path = distill(_cfg(), tmp_path)
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and path == tmp_path / "last.pt"
    ck = load_checkpoint(path)
    assert ck["method"] == "ours" and ck["distill"]["teacher"] == "ours_shield" and ck["distill"]["round"] == 1
    assert "critic_state_dict" in ck  # mode=train train.init_from can fine-tune it
    assert ck["distill"]["settings"]["stages"][0] == [0, 0] and ck["distill"]["settings"]["rounds"] == 2
    # the result is an ordinary checkpoint of the unmasked method
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        policy = make_method(compose("config", overrides=["method=ours", f"eval.checkpoint={path}"]),
                             load_env_config("dense"))
    assert policy.edge_mask is None and policy.shield is None
    # same seed, same weights; resume continues at the next round in the same folder
    again = distill(_cfg(), tmp_path / "again")
    for k, v in load_checkpoint(again)["actor_state_dict"].items():
        assert torch.equal(v, ck["actor_state_dict"][k]), k
    distill(_cfg(f"distill.resume={path}", "distill.rounds=1"), tmp_path / "ignored")
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1, 2] and not (tmp_path / "ignored").exists()


# a window that reaches back to round 0; keep draws from the generator
RESUME = ("distill.window=3", "distill.keep=0.5")


def _same_actor(a: dict, b: dict) -> bool:
    return all(torch.equal(v, b["actor_state_dict"][k]) for k, v in a["actor_state_dict"].items())


def test_a_resume_continues_the_run_as_if_it_had_not_stopped(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """2 rounds, then 2 resumed = 4 straight, bit for bit: the resume collects rounds 0-1 again for its window
    (round 0 from the seed's generator state, round 1 from round 0's student and round 1's stored state)."""
    straight = distill(_cfg("distill.rounds=4", *RESUME), tmp_path / "straight")
    stopped = tmp_path / "stopped"
    distill(_cfg("distill.rounds=2", *RESUME), stopped)
    capsys.readouterr()
    resumed = distill(_cfg("distill.rounds=2", f"distill.resume={stopped / 'last.pt'}", *RESUME), tmp_path / "x")
    assert "re-collecting rounds 0-1 for the row window" in capsys.readouterr().out
    assert resumed == stopped / "last.pt" and load_checkpoint(resumed)["distill"]["round"] == 3
    first, last = (load_checkpoint(stopped / f"round_{r:02d}.pt")["distill"] for r in (1, 3))
    assert last["command"] == first["command"] and len(last["resume_commands"]) == 1  # the start and the resume
    for r in (2, 3):
        assert _same_actor(load_checkpoint(straight.parent / f"round_{r:02d}.pt"),
                           load_checkpoint(stopped / f"round_{r:02d}.pt")), r
    rows = {name: [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
            for name in ("straight", "stopped")}
    for a, b in zip(rows["straight"], rows["stopped"], strict=True):  # the same rows fitted to the same loss
        assert (a["round"], a["rows"], a["loss"], a["bind_fraction"]) == (b["round"], b["rows"], b["loss"],
                                                                          b["bind_fraction"])


def test_an_empty_window_resume_and_checkpoints_from_before_session_24(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    """distill.resume_window=empty: no earlier rows and the generator seeded from the round, which is also what a
    checkpoint without generator state (written before session 24) gets, with a note; a rebuild that misses a
    round file, or that would collect the rows another way, fails in one line."""
    stopped = tmp_path / "stopped"
    straight = distill(_cfg("distill.rounds=3", *RESUME), tmp_path / "straight")
    distill(_cfg("distill.rounds=2", *RESUME), stopped)
    for name in ("empty", "empty_on", "old", "gap"):
        shutil.copytree(stopped, tmp_path / name)
    empty = distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'empty/last.pt'}",
                         "distill.resume_window=empty", *RESUME), tmp_path / "x")
    # that run resumed again (rebuilt) equals it had it not stopped: its window reaches back to round 2, not 0
    distill(_cfg("distill.rounds=2", f"distill.resume={tmp_path / 'empty_on/last.pt'}",
                 "distill.resume_window=empty", *RESUME), tmp_path / "x")
    capsys.readouterr()
    distill(_cfg("distill.rounds=1", f"distill.resume={empty}", *RESUME), tmp_path / "x")
    assert "re-collecting rounds 2-2 for the row window" in capsys.readouterr().out
    assert _same_actor(load_checkpoint(tmp_path / "empty/round_03.pt"), load_checkpoint(tmp_path / "empty_on/last.pt"))
    old = load_checkpoint(tmp_path / "old/last.pt")
    for key in ("generator_start", "generator_next", "window_first"):
        del old["distill"][key]
    old.pop("format")
    save_checkpoint(tmp_path / "old/last.pt", old)
    capsys.readouterr()
    before = distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'old/last.pt'}", *RESUME), tmp_path / "x")
    assert "has no generator state, so the row window starts empty" in capsys.readouterr().out
    empty_2 = load_checkpoint(tmp_path / "empty/round_02.pt")
    assert _same_actor(empty_2, load_checkpoint(before))
    assert not _same_actor(empty_2, load_checkpoint(straight))  # a different run from round 2 on
    assert empty_2["distill"]["window_first"] == 2
    with pytest.raises(ConfigError, match=r"distill.keep=0.2: the resumed run collected its rows with 0.5"):
        distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'gap/last.pt'}", "distill.window=3",
                     "distill.keep=0.2"), tmp_path / "x")
    (tmp_path / "gap/round_00.pt").unlink()
    with pytest.raises(ConfigError, match=r"round_00.pt, which is missing \(distill.resume_window=empty"):
        distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'gap/last.pt'}", *RESUME), tmp_path / "x")


def test_a_clock_budget_ends_the_run_after_the_round_that_reaches_it(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    """distill.max_minutes: the round that reaches the budget is the last, checkpointed and scored like one; the
    run names the last round that ended inside the budget (here none)."""
    path = distill(_cfg("distill.rounds=3", "distill.max_minutes=1e-9", "distill.validate.episodes=2",
                        "distill.validate.every=2"), tmp_path)
    stop = capsys.readouterr().out.splitlines()[-2]
    assert "reached after round 0" in stop and "no round of this run ended inside it" in stop
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0] and "val_success" in rows[0]
    assert load_checkpoint(path)["distill"]["round"] == 0 and not (tmp_path / "round_01.pt").exists()
    # resuming with the budget already spent would run one more round before the clock is read: refused
    with pytest.raises(ConfigError, match=r"distill.max_minutes=1e-09 is spent; raise it"):
        distill(_cfg("distill.rounds=3", "distill.max_minutes=1e-9", f"distill.resume={path}"), tmp_path)


def test_sigterm_ends_the_run_after_its_round(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture) -> None:
    """A kill (SIGTERM) during round 1 ends the run after that round, checkpointed as any round is, so the resume
    goes on as if the run had not stopped (round 2 as a straight run's)."""
    import os
    import signal

    import formation.policies.distill as distill_module

    collect, calls = distill_module.collect_round, []

    def collect_and_kill(*args: object, **kwargs: object) -> tuple:
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return collect(*args, **kwargs)

    straight = distill(_cfg("distill.rounds=3", *RESUME), tmp_path / "straight")
    monkeypatch.setattr(distill_module, "collect_round", collect_and_kill)
    before = signal.getsignal(signal.SIGTERM)
    from formation.train import Interrupted

    with pytest.raises(Interrupted, match="stopped by SIGTERM") as stop:  # run.py exits 143: not finished
        distill(_cfg("distill.rounds=5", *RESUME), tmp_path / "stopped")
    stopped = stop.value.path
    assert stop.value.resume == f"distill.resume={stopped}" and stopped == tmp_path / "stopped/last.pt"
    assert "stopping after round 1: signal received" in capsys.readouterr().out
    assert load_checkpoint(stopped)["distill"]["round"] == 1 and not (tmp_path / "stopped/round_02.pt").exists()
    assert signal.getsignal(signal.SIGTERM) is before
    monkeypatch.setattr(distill_module, "collect_round", collect)
    resumed = distill(_cfg("distill.rounds=1", f"distill.resume={stopped}", *RESUME), tmp_path / "x")
    assert _same_actor(load_checkpoint(straight.parent / "round_02.pt"), load_checkpoint(resumed))


def test_a_resume_neither_branches_over_later_rounds_nor_repeats_metrics(tmp_path: Path) -> None:
    distill(_cfg("distill.rounds=3", *RESUME), tmp_path)
    with pytest.raises(ConfigError, match=r"last.pt is at round 2, past this checkpoint's 0.*copy it"):
        distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'round_00.pt'}", *RESUME), tmp_path / "x")
    with (tmp_path / "metrics.jsonl").open("a") as f:  # a hard kill between round 3's row and its checkpoint
        f.write(json.dumps({"round": 3}) + "\n")
    distill(_cfg("distill.rounds=1", f"distill.resume={tmp_path / 'last.pt'}", *RESUME), tmp_path / "x")
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1, 2, 3] and "loss" in rows[-1]


def test_the_last_round_inside_a_budget() -> None:
    """Session 23's run: budget 35.30 min, round 31 ended at 34.80, round 32 at 36.56 (the one that stopped it)."""
    clocks = [(30, 33.28), (31, 34.80), (32, 36.56)]
    assert last_round_inside(clocks, 35.30) == 31
    assert last_round_inside(clocks, 34.80) == 31  # ending on the budget is inside it
    assert last_round_inside(clocks, 30.0) is None and last_round_inside([], 1.0) is None


def test_the_teacher_may_be_other_weights_behind_the_masks(tmp_path: Path) -> None:
    """distill.teacher_checkpoint: the masks of distill.teacher over another checkpoint's weights (e.g. one
    trained with the masks); the student starts from those weights, and a resume must keep the same teacher."""
    other = tmp_path / "other.pt"
    ck = load_checkpoint(Path(CONF).parent / "formation/policies/shipped/ours.pt")
    ck["actor_state_dict"] = {k: v * 0.5 for k, v in ck["actor_state_dict"].items()}  # a different policy
    torch.save(ck, other)
    path = distill(_cfg("distill.rounds=1", f"distill.teacher_checkpoint={other}"), tmp_path / "run")
    meta = load_checkpoint(path)["distill"]
    assert meta["teacher"] == "ours_shield" and meta["teacher_checkpoint"] == str(other)
    with pytest.raises(ConfigError, match="was distilled from .*other.pt.*set distill.teacher_checkpoint"):
        distill(_cfg(f"distill.resume={path}"), tmp_path / "ignored")
    distill(_cfg(f"distill.resume={path}", "distill.rounds=1", f"distill.teacher_checkpoint={other}"), tmp_path / "x")
    assert load_checkpoint(path)["distill"]["round"] == 1  # the same teacher, given again: resumed


def test_a_distilled_teacher_passes_on_its_minutes_not_its_shipping_note(tmp_path: Path) -> None:
    """A student of a distilled teacher (as ours_fast's own weights behind the masks) counts the teacher's
    distillation in its clock, and does not inherit the teacher's ``shipped_from`` note."""
    first = load_checkpoint(distill(_cfg("distill.rounds=1"), tmp_path / "first"))
    first["distill"]["earlier_minutes"] = 7.0  # as if the first teacher had been distilled too
    first["shipped_from"] = "a note about the first file only"
    teacher = tmp_path / "teacher.pt"
    torch.save(first, teacher)
    second = load_checkpoint(distill(_cfg("distill.rounds=1", f"distill.teacher_checkpoint={teacher}"),
                                     tmp_path / "second"))
    assert "shipped_from" not in second and second["wall_time_s"] == first["wall_time_s"]
    assert second["distill"]["earlier_minutes"] == pytest.approx(7.0 + first["distill"]["elapsed_minutes"])
    assert distill_minutes(second) == pytest.approx(7.0 + first["distill"]["elapsed_minutes"]
                                                    + second["distill"]["elapsed_minutes"])
    assert distill_minutes({"iteration": 3}) == 0.0  # not distilled


def test_the_teachers_method_settings_may_be_changed_for_distillation(tmp_path: Path) -> None:
    """distill.teacher_method: settings of the teacher's method (here the shield's moving-obstacle horizon) for
    the teacher only; stored with the run, and a resume must give the same; unknown keys fail in one line."""
    from omegaconf import OmegaConf

    from formation.policies.distill import _load_teacher

    cfg = _cfg("+distill.teacher_method.shield_moving_horizon=1.0", "distill.rounds=1")
    dc = OmegaConf.to_container(cfg.distill)
    method = OmegaConf.to_container(cfg.method)
    teacher, _, _ = _load_teacher(cfg, dc, method, load_env_config("dense"))
    assert teacher.shield.moving_horizon == 1.0 and teacher.shield.horizon == 0.5
    plain, _, _ = _load_teacher(_cfg(), OmegaConf.to_container(_cfg().distill), method, load_env_config("dense"))
    assert plain.shield.moving_horizon is None
    path = distill(cfg, tmp_path / "run")
    assert load_checkpoint(path)["distill"]["settings"]["teacher_method"] == {"shield_moving_horizon": 1.0}
    with pytest.raises(ConfigError, match="was distilled with distill.teacher_method=.*shield_moving_horizon"):
        distill(_cfg(f"distill.resume={path}"), tmp_path / "ignored")
    with pytest.raises(ConfigError, match="distill.teacher_method.horizon: not a setting of method ours_shield"):
        distill(_cfg("+distill.teacher_method.horizon=1.0"), tmp_path / "bad")
    with pytest.raises(ConfigError, match="distill.teacher_method=5: a mapping"):
        distill(_cfg("distill.teacher_method=5"), tmp_path / "bad")
    with pytest.raises(ConfigError, match="shield_moving_horizon=0.2: must be >= shield_horizon"):
        distill(_cfg("+distill.teacher_method.shield_moving_horizon=0.2"), tmp_path / "bad")
    with pytest.raises(ConfigError, match="the teacher must be a learned method with action masks"):
        distill(_cfg("+distill.teacher_method.shield=false", "+distill.teacher_method.edge_mask=false"), tmp_path / "b")
    with pytest.raises(ConfigError, match="a teacher with method.terminal_radius is not supported"):
        distill(_cfg("+distill.teacher_method.terminal_radius=0.5"), tmp_path / "bad")
    with pytest.raises(ConfigError, match="method.terminal_radius=0.5: distillation fits the weights"):
        distill(_cfg("method.terminal_radius=0.5"), tmp_path / "bad")
    assert not (tmp_path / "bad").exists() and not (tmp_path / "b").exists()


def test_a_wider_student_grows_from_the_teachers_weights(tmp_path: Path) -> None:
    """distill.student_network=wide: the student is the teacher's policy grown into LSTM 128 / MLP 256 (the
    function is kept, test_policies), fitted and saved with its own sizes, loadable as any ours checkpoint."""
    from omegaconf import OmegaConf

    from formation.policies.distill import _load_student

    cfg = _cfg("distill.student_network=wide")
    teacher, env = _teacher()
    base = load_checkpoint(Path(CONF).parent / teacher.checkpoint)
    grown, spec, _ = _load_student(cfg, OmegaConf.to_container(cfg.distill), teacher, base)
    assert spec["encoder_hidden"] == 128 and grown.encoder.lstm.hidden_size == 128
    obs = env.observation
    rows = (obs["own"].reshape(-1, 6), obs["entities"].reshape(-1, 8, 4), obs["entity_count"].reshape(-1))
    with torch.no_grad():  # before any fit, the wide student is the teacher's unmasked policy
        assert torch.allclose(grown.logits(*rows), teacher.actor.logits(*rows), atol=1e-4)
    path = distill(_cfg("distill.student_network=wide", "distill.rounds=1"), tmp_path)
    net = load_checkpoint(path)["network"]
    assert net["encoder_hidden"] == 128 and net["hidden_dims"] == [256, 256, 256] and net["max_entities"] == 8
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        policy = make_method(compose("config", overrides=["method=ours_distill", f"eval.checkpoint={path}"]),
                             load_env_config("dense"))
    assert policy.actor.encoder.lstm.hidden_size == 128
    distill(_cfg(f"distill.resume={path}", "distill.rounds=1", "distill.student_network=wide"), tmp_path / "x")
    assert load_checkpoint(path)["distill"]["round"] == 1
    with pytest.raises(ConfigError, match="a resumed run keeps its network"):
        distill(_cfg(f"distill.resume={path}", "distill.student_network=fast"), tmp_path / "x")
    with pytest.raises(ConfigError, match="cannot grow from 128"):
        distill(_cfg(f"distill.init_from={path}", "distill.student_network=fast"), tmp_path / "y")


def test_a_student_can_grow_its_mlp_alone() -> None:
    """distill.student_network=wide_mlp keeps the teacher's LSTM 64 (its weights unchanged) and grows the MLP to
    3 x 256; before any fit it is the teacher's unmasked policy."""
    from omegaconf import OmegaConf

    from formation.policies.distill import _load_student

    cfg = _cfg("distill.student_network=wide_mlp")
    teacher, env = _teacher()
    base = load_checkpoint(Path(CONF).parent / teacher.checkpoint)
    grown, spec, _ = _load_student(cfg, OmegaConf.to_container(cfg.distill), teacher, base)
    assert spec["encoder_hidden"] == 64 and spec["hidden_dims"] == [256, 256, 256]
    for key, value in teacher.actor.encoder.lstm.state_dict().items():
        assert torch.equal(grown.encoder.lstm.state_dict()[key], value)
    obs = env.observation
    rows = (obs["own"].reshape(-1, 6), obs["entities"].reshape(-1, 8, 4), obs["entity_count"].reshape(-1))
    with torch.no_grad():
        assert torch.allclose(grown.logits(*rows), teacher.actor.logits(*rows), atol=1e-4)


def test_a_wide_student_repeats_and_stages_lighter_than_the_scenario_work(tmp_path: Path) -> None:
    """The widened student's new units start from distill.seed (they drew from torch's unseeded generator, so a
    wide run did not repeat); distill.stages lighter than the composed scenario (dense, 15 + 4) are accepted."""
    runs = [load_checkpoint(distill(_cfg("distill.student_network=wide", "distill.rounds=1"), tmp_path / name))
            for name in ("a", "b")]
    assert _same_actor(*runs)
    path = distill(_cfg("distill.rounds=1", "distill.stages=[[0,0],[5,2]]"), tmp_path / "light")
    assert load_checkpoint(path)["distill"]["round"] == 0


def test_a_resume_scores_the_rounds_a_straight_run_scores_and_notes_world_changes(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """distill.validate.every counts the run's rounds, not the resumed ones; a resume in another world says so."""
    val = ("distill.validate.episodes=2", "distill.validate.every=2")
    distill(_cfg("distill.rounds=3", *val), tmp_path / "straight")
    distill(_cfg("distill.rounds=1", *val), tmp_path / "stopped")
    capsys.readouterr()
    distill(_cfg("distill.rounds=2", *val, "env.sensing_radius=5.0",
                 f"distill.resume={tmp_path / 'stopped' / 'last.pt'}"), tmp_path / "x")
    assert "note: distill.resume: env.sensing_radius=5.0 here, 6.0 when the run was trained" in capsys.readouterr().out
    scored = {name: [json.loads(x)["round"] for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()
                     if "val_success" in json.loads(x)] for name in ("straight", "stopped")}
    # each run scores its last round (the stopped one its round 0); the resumed rounds as the straight run's
    assert scored["straight"] == [1, 2] and scored["stopped"] == [0, 1, 2]


def test_the_scoring_counts_in_the_clock_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture) -> None:
    """A round whose scoring brings the clock past distill.max_minutes is the last one (the budget was checked
    before the scoring, so the run went on); a resume names the resumed round when it is the last inside."""
    import time as clock

    import formation.evaluate as ev

    score = ev.validation_score

    def slow(*args, **kwargs):  # type: ignore[no-untyped-def]
        clock.sleep(1.2)
        return score(*args, **kwargs)

    monkeypatch.setattr(ev, "validation_score", slow)
    distill(_cfg("distill.rounds=3", "distill.max_minutes=0.015", "distill.validate.episodes=1",
                 "distill.validate.every=1"), tmp_path / "run")
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["elapsed_minutes"] >= 0.015
    monkeypatch.setattr(ev, "validation_score", score)
    stopped = load_checkpoint(distill(_cfg("distill.rounds=1"), tmp_path / "b"))
    budget = stopped["distill"]["elapsed_minutes"] + 1e-6  # the resumed round ended inside, the next will not
    capsys.readouterr()
    distill(_cfg("distill.rounds=2", f"distill.max_minutes={budget}", f"distill.resume={tmp_path / 'b' / 'last.pt'}"),
            tmp_path / "y")
    assert "the last round inside it is 0" in capsys.readouterr().out


@pytest.mark.parametrize(("override", "message"), [
    ("method=ours_shield", "acts without masks"),
    ("method=orca_f", "learned method"),
    ("method=mappo", "nearest encoder"),
    ("distill.rounds=0", "distill.rounds=0"),
    ("distill.keep=1.5", "distill.keep=1.5"),
    ("distill.resume_window=keep", "distill.resume_window=keep: one of rebuild, empty"),
    ("distill.bf16=fp16", "distill.bf16=fp16: false"),
    ("distill.max_minutes=-5", "distill.max_minutes=-5"),
    ("distill.max_minutes=soon", "distill.max_minutes='soon': not a number"),
    ("distill.keep=most", "distill.keep='most': not a number"),
    ("distill.rounds=ten", "distill.rounds='ten': not a number"),
    ("distill.validate.scenario=nowhere", "distill.validate.scenario: unknown scenario 'nowhere'"),
    ("distill.teacher=nobody", "distill.teacher='nobody': unknown method"),
    ("distill.teacher=ours", "must be a learned method with action masks"),
    ("distill.teacher=orca_f", "must be a learned method with action masks"),
    ("distill.validate.every=0", "distill.validate.every=0"),
    ("distill.epochs=0", "distill.epochs=0"),
    ("distill.student_network=nowhere", "distill.student_network='nowhere': unknown network"),
    (f"distill.resume={Path(CONF).parent / 'formation/policies/shipped/ours.pt'}", "not a distillation checkpoint"),
    ("distill.seed=null", "distill.seed=None: not a number"),
    ("distill.lr=null", "distill.lr=None: not a number"),
    ("distill.lr=0", "distill.lr=0: must be > 0"),
    ("distill.bind_weight=-1", "distill.bind_weight=-1: must be >= 0"),
    ("distill.validate.seed=null", "distill.validate.seed=None: not a number"),
    ("distill.stages=5", "distill.stages=5: a non-empty list"),
    ("distill.stages=[[5,2.5]]", r"distill.stages\[0\]\[1\]=2.5: not a whole number"),
    ("device=cuda", "device=cuda: mode=distill runs on the CPU only"),
])
def test_bad_distill_settings_fail_in_one_line(tmp_path: Path, override: str, message: str) -> None:
    cfg = _cfg(override, "distill.validate.episodes=5")
    with pytest.raises(ConfigError, match=message):
        distill(cfg, tmp_path)


def test_shipped_distilled_policy_avoids_where_the_shield_would_veto() -> None:
    """method=ours_distill: the shipped distilled weights, unmasked, and on the rows where the shield changes
    ours' choice (which ours, by definition, gets wrong every time) they mostly pick a move it allows."""
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        student = make_method(compose("config", overrides=["method=ours_distill"]), env_cfg)
    assert student.edge_mask is None and student.shield is None
    assert student.checkpoint == "formation/policies/shipped/ours_distill.pt"
    assert student.actor.encoder.lstm.hidden_size == 128  # grown into network=wide (docs/training.md, Session 8)
    meta = load_checkpoint(Path(CONF).parent / student.checkpoint)["distill"]
    assert meta["teacher"] == "ours_shield" and meta["command"]
    teacher, env = _teacher()
    data, _ = collect_round(env, teacher, LearnedPolicy(teacher.actor), steps=150, beta=1.0, keep=0.0,
                            gen=torch.Generator().manual_seed(1))
    assert bool(data["bind"].all()) and len(data["bind"]) > 50  # keep=0: the bind rows only
    with torch.no_grad():
        first = student.actor.logits(data["own"], data["entities"], data["entity_count"]).argmax(-1, keepdim=True)
    safe = float((data["target"].gather(1, first) > 0).float().mean())
    assert safe > 0.7, safe  # 0.92 on these 310 rows (session 9's file: 0.79; ours: 0, by definition of a bind row)


def test_a_distilled_checkpoint_is_fine_tuned_not_resumed(tmp_path: Path) -> None:
    """mode=train train.resume=<distilled> would need an optimiser state the distillation never had."""
    from formation.train import train

    shipped = Path(CONF).parent / "formation/policies/shipped/ours_distill.pt"
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["mode=train", "method=ours", f"train.resume={shipped}"])
    with pytest.raises(ConfigError, match="no optimiser state.*train.init_from"):
        train(cfg)


def test_shipped_mappo_fine_tune_of_the_distilled_policy() -> None:
    """method=ours_distill_ft: the distilled weights after 200 MAPPO iterations (docs/training.md, Session 16);
    its checkpoint carries the command that made it, unmasked it is not the distilled policy, and on the same
    rows it picks a move the shield allows about as often."""
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        ft = make_method(compose("config", overrides=["method=ours_distill_ft"]), env_cfg)
        start = make_method(compose("config", overrides=["method=ours_distill"]), env_cfg)
    assert ft.edge_mask is None and ft.shield is None and ft.checkpoint.endswith("ours_distill_ft.pt")
    ckpt = load_checkpoint(Path(CONF).parent / ft.checkpoint)
    assert ckpt["iteration"] == 200 and ckpt["shield_loss"] == 1.0 and ckpt["anchor_kl"] == 0.5
    assert "train.init_from=formation/policies/shipped/ours_distill.pt" in ckpt["command"]
    assert "optimizer_state_dict" not in ckpt  # shipped for use and for init_from, not for resume
    teacher, env = _teacher()
    data, _ = collect_round(env, teacher, LearnedPolicy(teacher.actor), steps=150, beta=1.0, keep=0.0,
                            gen=torch.Generator().manual_seed(1))
    with torch.no_grad():
        picks = [p.actor.logits(data["own"], data["entities"], data["entity_count"]).argmax(-1, keepdim=True)
                 for p in (ft, start)]
    assert not torch.equal(picks[0], picks[1])
    safe = [float((data["target"].gather(1, a) > 0).float().mean()) for a in picks]
    assert safe[0] > 0.7 and abs(safe[0] - safe[1]) < 0.1, safe


def test_shipped_fast_pipeline_policy() -> None:
    """method=ours_fast: masked MAPPO from scratch (its iteration-300 snapshot, 20.4 min), then those weights
    distilled out from behind the masks (docs/training.md, Session 21). Its checkpoint names both stages, it runs
    unmasked on ours' network,
    and where ours_shield's masks overrule the shipped ours (whose pick there is vetoed by definition), it
    mostly picks a move the masks allow."""
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        fast = make_method(compose("config", overrides=["method=ours_fast"]), env_cfg)
        ours = make_method(compose("config", overrides=["method=ours"]), env_cfg)
    assert fast.edge_mask is None and fast.shield is None and fast.checkpoint.endswith("ours_fast.pt")
    ckpt = load_checkpoint(Path(CONF).parent / fast.checkpoint)
    shapes = [{k: v.shape for k, v in p.actor.state_dict().items()} for p in (fast, ours)]
    assert shapes[0] == shapes[1]
    assert "mode=train method=ours_shield train.max_minutes=30" in ckpt["command"] and ckpt["iteration"] == 300
    assert ckpt["distill"]["round"] == 23 and ckpt["distill"]["teacher"] == "ours_shield"
    assert ckpt["distill"]["teacher_checkpoint"] == "outputs/train/s21_idle/it0300.pt"
    assert "optimizer_state_dict" not in ckpt
    teacher, env = _teacher()
    data, _ = collect_round(env, teacher, LearnedPolicy(teacher.actor), steps=150, beta=1.0, keep=0.0,
                            gen=torch.Generator().manual_seed(1))
    with torch.no_grad():
        picks = [p.actor.logits(data["own"], data["entities"], data["entity_count"]).argmax(-1, keepdim=True)
                 for p in (fast, ours)]
    safe = [float((data["target"].gather(1, a) > 0).float().mean()) for a in picks]
    assert safe[1] == 0.0 and safe[0] > 0.75, safe  # 0.88 of 310 rows when shipped


def test_a_resume_keeps_hydras_folder_inside_the_run(tmp_path: Path) -> None:
    """run.py mode=distill distill.resume=<run>/last.pt distilled on in <run> but left a fresh outputs/distill/...
    folder holding only .hydra/ and run.log; it now moves to <run>/resumes/<time>/, beside the run's own .hydra/."""
    import subprocess
    import sys

    run_py = Path(CONF).parent / "run.py"
    cwd, run = tmp_path / "cwd", tmp_path / "run"
    cwd.mkdir()

    def run_py_with(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(run_py), *TINY, "distill.rounds=1", *args], cwd=cwd,
                              capture_output=True, text=True, timeout=300)

    start = run_py_with(f"hydra.run.dir={run}")
    assert start.returncode == 0, start.stderr[-1500:]
    started = (run / ".hydra" / "overrides.yaml").read_text()
    resume = run_py_with(f"distill.resume={run / 'last.pt'}")
    assert resume.returncode == 0, resume.stderr[-1500:]
    assert list(cwd.iterdir()) == [] and (run / ".hydra" / "overrides.yaml").read_text() == started
    (resumed,) = (run / "resumes").iterdir()
    assert (resumed / "run.log").is_file() and f"distill.resume={run / 'last.pt'}" in (
        resumed / ".hydra" / "overrides.yaml").read_text()
    assert load_checkpoint(run / "last.pt")["distill"]["round"] == 1


def test_fit_trains_separate_actors_each_on_its_agents_rows() -> None:
    """A separate-actor student (network.shared_actor=false): the rows carry their agent, each agent's network is
    fitted to its own rows only."""
    from formation.policies.models import build_actor, separate_actor_state

    teacher, env = _teacher()
    gen = torch.Generator().manual_seed(0)
    data, _ = collect_round(env, teacher, teacher, steps=20, beta=1.0, keep=0.3, gen=gen)
    assert sorted(data["agent"].unique().tolist()) == [0, 1, 2]
    spec = {**teacher_spec(teacher), "shared_actor": False}
    student = build_actor(spec)
    student.load_state_dict(separate_actor_state(teacher.actor.state_dict(), 3))
    only = {k: v[data["agent"] == 1] for k, v in data.items()}  # agent 1's rows alone
    before = copy.deepcopy(student.state_dict())
    fit(student, only, epochs=1, lr=1e-3, bind_weight=10.0, bf16="lstm")
    after = student.state_dict()
    assert torch.equal(after["mlp.0.weight"], before["mlp.0.weight"])  # agent 0: no row, no step
    assert not torch.equal(after["peers.0.mlp.0.weight"], before["peers.0.mlp.0.weight"])  # agent 1
    assert torch.equal(after["peers.1.mlp.0.weight"], before["peers.1.mlp.0.weight"])
    assert all(core.encoder.bf16 == teacher.actor.encoder.bf16 for core in student.cores())  # acts as before


def teacher_spec(teacher: LearnedPolicy) -> dict:
    return dict(load_checkpoint(Path(__file__).resolve().parents[1] / teacher.checkpoint)["network"])
