"""Bad input fails in one line naming the bad value, and settings are not silently replaced (the checks a user
audit found missing in session 26)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
import torch

from formation.policies.checkpoint import load_checkpoint

SHIPPED = Path(__file__).resolve().parents[1] / "formation/policies/shipped/ours.pt"


def test_an_unreadable_checkpoint_is_one_line_without_torchs_unsafe_advice(tmp_path: Path) -> None:
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(SHIPPED.read_bytes()[:10000])
    text = tmp_path / "notes.pt"
    text.write_text("hello\n")
    script = tmp_path / "policy.pt"  # what mode=export writes beside the ONNX file
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), script)
    other = tmp_path / "other.pt"  # a torch file holding more than tensors and plain data
    torch.save({"format": "formation-mappo-v1", "x": torch.nn.Linear(2, 2)}, other)
    for path, why in ((truncated, "truncated"), (text, "truncated"), (other, "plain data"),
                      (script, "a TorchScript export")):
        with pytest.raises(ValueError, match="is not a formation training checkpoint") as err:
            load_checkpoint(path)
        message = str(err.value)
        assert str(path) in message and why in message and "\n" not in message
        assert "weights_only` set to `False`" not in message  # torch's advice would run the file's code


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("overrides", "message"), [
    (["threads=0"], "error: threads=0: must be >= 1"),  # was torch's traceback
    (["eval.episodes=2.5"], "error: eval.episodes=2.5: not a whole number"),  # ran 2 episodes
    (["eval.episodes=abc"], "error: eval.episodes='abc': not a number"),
    (["eval.record=-1"], "error: eval.record=-1: must be >= 0"),
    # a baseline has no weights: its numbers passed for the checkpoint's
    (["eval.checkpoint=outputs/x/last.pt"], "error: eval.checkpoint=outputs/x/last.pt: method=orca_f has no weights"),
    (["method.time_horizon=0"], "error: method.time_horizon=0: must be > 0"),  # was a ZeroDivisionError
    (["method.time_horizon=-5"], "error: method.time_horizon=-5: must be > 0"),  # ran on
    (["method=apf_f", "method.static_gain=-1"], "error: method.static_gain=-1: must be >= 0"),
    (["method=straight", "method.goal_gain=x"], "error: method.goal_gain='x': not a number"),
    # checked against the config files: a string was true, a + key nobody read, a preset that sweeps only with -m
    (["eval.greedy=maybe"], "error: eval.greedy='maybe': must be true or false"),
    (["viewer.live=maybe"], "error: viewer.live='maybe': must be true or false"),
    (["+eval.episode=3"], "error: eval.episode: not a setting; eval has episodes, seed"),
    (["+foo=1"], "error: foo: not a setting; the top level has"),
    (["seed=abc"], "error: seed='abc': not a number"),
    (["eval.seed=-1"], "error: eval.seed=-1: must be >= 0"),  # "seed=-1", from the env, did not name the key
    (["eval.seed=4294967296"], "error: eval.seed=4294967296: must be <= 4294967295"),
    (["+sweep=reward_weights"],
     "error: hydra.sweeper.params (reward.avoid_weight, reward.formation_weight) only sweep with -m"),
    (["device=cuda"] if not torch.cuda.is_available() else ["device=cuda:99"],
     "error: device=cuda" if not torch.cuda.is_available() else "error: device=cuda:99: this machine has"),
    (["device=nope"], "error: device='nope': not a torch device"),
    (["+method.goal_gian=3"], "error: method.goal_gian: not a setting of the orca_f controller"),
])
def test_bad_run_settings_are_one_line(tmp_path: Path, overrides: list[str], message: str) -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "run.py", "method=orca_f", "scenario=sparse", "eval.episodes=1",
                           *overrides, f"hydra.run.dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2 and message in out and "Traceback" not in out, out[-500:]
    assert not (tmp_path / "results.json").exists()


def test_combining_bad_robustness_folders_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """python -m formation.robustness: each of these was a traceback (or an empty table, then a matplotlib error)."""
    import pandas as pd

    from formation.robustness import COMBINED_COLUMNS, main

    good = tmp_path / "good"
    good.mkdir()
    row = {c: 0.0 for c in COMBINED_COLUMNS} | {"method": "orca_f", "scenario": "dense", "dynamics": "ideal"}
    pd.DataFrame([row]).to_csv(good / "robustness.csv", index=False)
    (tmp_path / "file.txt").write_text("x")
    empty, cut = tmp_path / "empty", tmp_path / "cut"
    header, line = (good / "robustness.csv").read_text().splitlines()
    head, midrow, word = tmp_path / "head", tmp_path / "midrow", tmp_path / "word"
    for folder, text in ((empty, ""), (cut, header[:60] + "\n"), (head, header + "\n"),
                         (midrow, header + "\n" + line[:len(line) // 2] + "\n"),
                         (word, None)):
        folder.mkdir()
        if text is None:
            pd.DataFrame([row | {"success_rate": "high"}]).to_csv(folder / "robustness.csv", index=False)
        else:
            (folder / "robustness.csv").write_text(text)
    cases = [([str(tmp_path / "nowhere")], "no such folder"),
             ([str(tmp_path / "file.txt")], "not a folder"),
             ([str(empty)], "robustness.csv: not a robustness table (EmptyDataError"),
             ([str(cut)], "robustness.csv: missing columns"),
             ([str(head)], "robustness.csv: no cells (a header only)"),
             ([str(midrow)], "robustness.csv: row 1 has"),
             ([str(word)], "row 1 has success_rate='high', not a number"),
             ([str(good), "--methods", "foo"], "--methods foo: none of them is in 1 robustness.csv (they hold orca_f)"),
             ([str(good), "--out", str(tmp_path / "file.txt")], "a file, not a folder")]
    for argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count("\n") == 1, (argv, err)
    main([str(good), "--no-figure"])  # and the good folder combines
    assert (good / "robustness_combined.csv").is_file()


def test_a_mistyped_export_option_is_refused() -> None:
    """export.* is declared in conf/config.yaml: with '+export.<typo>' the typo was accepted and ignored."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        assert compose("config", overrides=["mode=export", "export.random_init=true"]).export.random_init is True
        with pytest.raises(ConfigCompositionException, match="export.random_nit"):
            compose("config", overrides=["mode=export", "export.random_nit=true"])


def test_an_explicit_env_max_entities_is_honoured_for_a_learned_method(tmp_path: Path) -> None:
    """env.max_entities=4 on the command line was replaced by the checkpoint's K (8) without a word, while
    results.json listed the override; now the policy sees 4, says so, and results.json records the K it saw."""
    import json
    import subprocess
    import sys

    said, seen = {}, {}
    for name, extra in (("asked", ["env.max_entities=4"]), ("default", [])):
        proc = subprocess.run([sys.executable, "run.py", "method=ours", "scenario=dense", "eval.episodes=4",
                               "eval.record=0", "eval.figure=false", *extra, f"hydra.run.dir={tmp_path / name}"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-500:]
        said[name] = proc.stderr
        seen[name] = json.loads((tmp_path / name / "results.json").read_text())["max_entities"]
    assert seen == {"asked": 4, "default": 8}
    made_by = json.loads((tmp_path / "default" / "results.json").read_text())["checkpoint_made_by"]
    assert made_by == torch.load(SHIPPED, weights_only=True)["command"]  # the weights' provenance travels along
    written = json.loads((tmp_path / "default" / "results.json").read_text())
    assert written["checkpoint_sha256"] == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()  # which bytes, too
    assert written["checkpoint_iteration"] == torch.load(SHIPPED, weights_only=True)["iteration"]
    assert "note: env.max_entities=4: ours was trained on the 8 nearest entities and sees 4 here" in said["asked"]
    assert "note:" not in said["default"]
    # every job of a -m sweep says it (one process runs them all; the second job said nothing)
    proc = subprocess.run([sys.executable, "run.py", "-m", "method=ours", "scenario=dense", "eval.episodes=1",
                           "eval.record=0", "eval.figure=false", "env.max_entities=4", "eval.seed=1,0",
                           f"hydra.sweep.dir={tmp_path / 'sweep'}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert proc.stderr.count("note: env.max_entities=4: ours was trained on the 8 nearest") == 2
    # and in the robustness suite alike (it replaced the K silently there), recorded per cell
    import pandas as pd

    proc = subprocess.run([sys.executable, "run.py", "mode=robustness", "method=ours", "scenario=sparse",
                           "env.max_entities=4", "robustness.episodes=2", "robustness.scenarios=[sparse]",
                           "robustness.obs_noise=[0.0]", "robustness.action_delay=[0]", "robustness.dynamics=[ideal]",
                           "robustness.figure=false", f"hydra.run.dir={tmp_path / 'rb'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert proc.stderr.count("note: env.max_entities=4") == 1
    assert pd.read_csv(tmp_path / "rb" / "robustness.csv")["max_entities"].tolist() == [4]


def test_a_sweep_may_give_its_learned_jobs_a_checkpoint(tmp_path: Path) -> None:
    """eval.checkpoint across a sweep with baselines (docs/evaluation.md: command-line values win over the sweep's):
    a single baseline run refuses it, but in a sweep it is meant for the learned jobs, and the baselines run."""
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "run.py", "-m", "method=ours,straight", "scenario=empty",
                           "eval.episodes=1", "eval.record=0", "eval.figure=false",
                           "eval.checkpoint=formation/policies/shipped/ours.pt", f"hydra.sweep.dir={tmp_path}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert "note: method=straight has no weights: eval.checkpoint is for the sweep's learned jobs" in proc.stderr
    cells = {json.loads(p.read_text())["method"]: json.loads(p.read_text()) for p in tmp_path.rglob("results.json")}
    assert cells["ours"]["checkpoint"].endswith("ours.pt") and "checkpoint" not in cells["straight"]


def test_a_whole_number_setting_refuses_any_fraction() -> None:
    """numpy's float32 is no float subclass: int() of it truncated 2.5 to 2 silently."""
    import numpy as np

    from formation.env.config import ConfigError, config_number

    for value in (2.5, np.float32(2.5), np.float64(2.5)):
        with pytest.raises(ConfigError, match=r"eval.episodes=.*2\.5.*: not a whole number"):
            config_number("eval.episodes", value, int)
    assert config_number("eval.episodes", np.float32(3.0), int) == 3
    assert config_number("eval.episodes", np.int64(4), int) == 4
    assert config_number("eval.episodes", "5", int) == 5


def test_a_checkpoint_relative_to_another_folder_is_kept_absolute(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """`mode=export eval.checkpoint=last.pt` run outside the repository kept 'last.pt', which the export then
    looked for at the repository's root."""
    import shutil

    from formation.policies.learned import REPO_ROOT, load_learned_policy

    shutil.copy(REPO_ROOT / "formation/policies/shipped/ours_fast.pt", tmp_path / "last.pt")
    monkeypatch.chdir(tmp_path)
    policy = load_learned_policy(Path("last.pt"))
    assert policy.checkpoint == str((tmp_path / "last.pt").resolve())
    inside = load_learned_policy(REPO_ROOT / "formation/policies/shipped/ours_fast.pt")
    assert inside.checkpoint == "formation/policies/shipped/ours_fast.pt"  # inside the repository: relative


def test_a_failed_checkpoint_write_keeps_the_old_file_and_no_temporary(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """save_checkpoint writes a temporary file and replaces the old one only when the write is complete: a write
    that dies half-way (a kill, a full disk) leaves the previous checkpoint loadable, and no temporary file."""
    import torch

    from formation.policies import checkpoint

    path = checkpoint.save_checkpoint(tmp_path / "last.pt", {"iteration": 1})
    save = torch.save

    def half_then_fail(obj: object, f: object) -> None:
        save(obj, f)
        Path(str(f)).write_bytes(Path(str(f)).read_bytes()[:20])
        raise OSError("No space left on device")

    monkeypatch.setattr(torch, "save", half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        checkpoint.save_checkpoint(path, {"iteration": 2})
    assert checkpoint.load_checkpoint(path)["iteration"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_a_kill_9_mid_write_leaves_no_temporary_for_good(tmp_path: Path) -> None:
    """A kill -9 skips write_atomically's cleanup: its temporary (named by the dead pid) goes at the next write
    of that file; a live writer's temporary stays."""
    import subprocess
    import sys

    from formation.policies import checkpoint

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".last.pt.tmp{int(dead.stdout)}"
    stale.write_bytes(b"half a checkpoint")
    live = tmp_path / f".last.pt.tmp{os.getppid()}"  # the process that started pytest is alive
    live.write_bytes(b"being written")
    checkpoint.save_checkpoint(tmp_path / "last.pt", {"iteration": 3})
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["last.pt", live.name])
    assert checkpoint.load_checkpoint(tmp_path / "last.pt")["iteration"] == 3


def test_every_size_key_of_another_network_is_refused_naming_it() -> None:
    """frame, max_entities or relative_velocity leave every weight's shape as it is, so check_network is all that
    stops a checkpoint of another network from loading silently: each size key is checked and named."""
    from formation.policies.checkpoint import SIZE_KEYS, CheckpointMismatchError, check_network

    spec = {"encoder": "lstm", "encoder_hidden": 64, "hidden_dims": [128, 128, 128], "critic_hidden_dims": [128, 128],
            "num_agents": 3, "max_entities": 8, "frame": "goal", "relative_velocity": True, "approach_features": False,
            "shared_actor": True}
    assert set(spec) == set(SIZE_KEYS)
    check_network({"network": spec}, spec)
    other = {"encoder": "nearest", "encoder_hidden": 32, "hidden_dims": [64], "critic_hidden_dims": [64],
             "num_agents": 5, "max_entities": 16, "frame": "world", "relative_velocity": False,
             "approach_features": True, "shared_actor": False}
    for key in SIZE_KEYS:
        with pytest.raises(CheckpointMismatchError, match=f"has a different network: {key}="):
            check_network({"network": {**spec, key: other[key]}}, spec)


@pytest.mark.parametrize(("script", "argv", "message"), [
    ("bench_latency", ["--network", "nope"], "--network: unknown network 'nope'; options: fast"),
    ("bench_latency", ["--checkpoint", "/nope.pt"], "--checkpoint: checkpoint not found: /nope.pt"),
    ("bench_latency", ["--iters", "0"], "--iters 0"),
    ("bench_distill_fit", ["--rows", "0"], "--rows 0: must be >= 1"),
    ("bench_distill_fit", ["--batch-sizes", "4096", "0"], "--batch-sizes 4096 0: must be >= 1"),
    ("terminal_rule", ["--seeds", "1000,x"], "--seeds 1000,x: comma-separated integers"),
    ("terminal_rule", ["--episodes", "0"], "--episodes 0: must be >= 1"),
    ("shield_controls", ["--methods", "orca_f,nope"], "--methods: unknown method 'nope'; options: apf_f"),
    ("shield_controls", ["--horizons", "0.5,x"], "--horizons 0.5,x / --margins 0,0.05,0.2: comma-separated"),
    ("shield_controls", ["--episodes", "0"], "--episodes 0: must be >= 1"),
    ("shield_controls", ["--scenario", "nope"], "--scenario: unknown scenario 'nope'"),
    ("wall_time_curve", ["/nope.pt", "--out", "x.png"], "checkpoint not found: /nope.pt"),
    ("wall_time_curve", ["formation/policies/shipped/ours.pt", "--out", "x.png", "--reference", "nope"],
     "--reference: unknown method 'nope'; options: apf_f"),
    ("wall_time_curve", ["formation/policies/shipped/ours.pt", "--out", "x.png", "--scenario", "nope"],
     "--scenario: unknown scenario 'nope'"),
])
def test_a_benchmarks_bad_argument_is_one_line(script: str, argv: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Each script refuses a bad argument before it starts, naming it (they traced back from deep inside)."""
    import sys

    from tests._benchmarks import BENCHMARKS, load_benchmark

    monkeypatch.chdir(BENCHMARKS.parent)
    monkeypatch.setattr(sys, "argv", [f"{script}.py", *argv])
    module = load_benchmark(script)
    with pytest.raises(SystemExit) as exit_:
        module.main()
    said = exit_.value.code if isinstance(exit_.value.code, str) else capsys.readouterr().err.strip().splitlines()[-1]
    assert message in said


def test_a_sweep_runs_its_other_jobs_past_one_with_bad_input(tmp_path: Path) -> None:
    """A job's one-line error used to sys.exit the whole -m sweep there; now the others run and the sweep ends
    with a line naming the failed job (exit 1)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "run.py", "-m", "method=straight", "scenario=sparse", "eval.episodes=1",
                           "eval.figure=false", "eval.seed=-1,0", f"hydra.sweep.dir={tmp_path}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "error: eval.seed=-1: must be >= 0" in proc.stderr
    assert "error: job 0 of the sweep failed, the first that did" in proc.stderr
    assert (tmp_path / "1_straight_sparse" / "results.json").is_file()
    assert "Traceback" not in proc.stderr


def test_check_settings_against_the_files() -> None:
    from formation.env.config import ConfigError, check_settings

    base = {"eval": {"episodes": 100, "greedy": True, "label": None}, "distill": {"bf16": False}}
    check_settings({"eval": {"episodes": 5.0, "greedy": False, "label": "x"}, "distill": {"bf16": "all"}}, base,
                   free=("distill.bf16",))
    check_settings({"distill": {"bf16": False, "teacher_method": {"a": 1}}}, base,
                   optional=("distill.teacher_method",))
    for given, message in (({"eval": {"episodes": "x"}}, "eval.episodes='x': not a number"),
                           ({"eval": {"episodes": float("inf")}}, "eval.episodes=inf: must be a finite number"),
                           ({"eval": {"episodes": True}}, "eval.episodes=True: must be a finite number"),
                           ({"eval": 3}, "eval=3: a group of settings (episodes, greedy, label)"),
                           ({"distill": {"bf16": "all"}}, "distill.bf16='all': must be true or false")):
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            check_settings(given, base)


def test_a_sweep_preset_runs_alone_when_the_command_line_pins_what_it_sweeps(tmp_path: Path) -> None:
    """A sweep job's recorded command (+sweep=... with every swept key given) runs without -m."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "run.py", "+sweep=table2", "method=orca_f", "scenario=sparse",
                           "eval.episodes=1", "eval.figure=false", f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-800:]
    assert (tmp_path / "results.json").is_file()


def _compose(*overrides: str):  # noqa: ANN202
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize("override", [{"num_directions": 16}, {"speed_levels": [0.0, 0.5, 1.0]}])
def test_a_learned_policy_refuses_another_action_space(override: dict) -> None:
    """env.num_directions=16 ran the shipped policy on the first 40 of 80 moves (other moves than it learned, no
    word said); env.speed_levels=[0,0.5,1] failed mid-episode with "action indices must lie in 0..23"."""
    import formation
    from formation.env import ConfigError
    from formation.policies.learned import load_learned_policy

    env_cfg = formation.load_env_config("dense", **override)
    with pytest.raises(ConfigError, match=r"^env\.num_directions=.*: ours .* has 40 actions, 5 speed levels x 8"):
        load_learned_policy(_compose("method=ours"), env_cfg)


def test_training_and_export_refuse_another_action_space_before_they_start(tmp_path: Path) -> None:
    """Training with 16 directions trained a 40-logit actor on 80 moves; the export's policy.json said 16 directions
    beside logits decoded as speed * 8 + direction."""
    from formation.env import ConfigError, build_env_config
    from formation.export import load_actor
    from formation.train import train

    cfg = _compose("mode=train", "method=ours", "env.num_directions=16", f"train.out_dir={tmp_path}",
                   "train.iterations=1", "train.num_envs=8")
    with pytest.raises(ConfigError, match=r"^env\.num_directions=16.*40 actions"):
        train(cfg)
    assert not (tmp_path / "last.pt").exists()
    cfg = _compose("mode=export", "method=ours", "env.num_directions=16")
    with pytest.raises(ConfigError, match=r"^env\.num_directions=16.*40 actions"):
        load_actor(cfg, build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot))


def test_settings_a_mode_does_not_read_are_named_in_a_note(tmp_path: Path) -> None:
    """reward.avoid_weight=25 on an evaluation (the README's own example once) changed nothing, unsaid."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "run.py", "method=straight", "scenario=sparse", "eval.episodes=1",
                           "eval.record=0", "eval.figure=false", "reward.avoid_weight=25", "network.encoder_hidden=8",
                           f"hydra.run.dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    notes = [line for line in proc.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and notes[0].startswith("note: network.encoder_hidden, reward.avoid_weight: mode=eval "
                                                   "does not read"), proc.stderr


def test_a_shorter_time_step_says_the_step_limit_is_a_shorter_time(tmp_path: Path) -> None:
    """env.dt=0.05 halved the episodes' time limit (600 steps: 30 s), unsaid: ORCA-F timed out 8 times in 10."""
    import subprocess
    import sys

    base = [sys.executable, "run.py", "method=straight", "scenario=sparse", "eval.episodes=1", "eval.record=0",
            "eval.figure=false", "env.dt=0.05"]
    proc = subprocess.run([*base, f"hydra.run.dir={tmp_path / 'a'}"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert ("note: env.dt=0.05: episodes still end after env.max_steps=600 steps, now 30 s (60 s at env.dt=0.1); "
            "env.max_steps=1200 keeps the time limit") in proc.stderr
    proc = subprocess.run([*base, "env.max_steps=1200", f"hydra.run.dir={tmp_path / 'b'}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "note:" not in proc.stderr, proc.stderr[-500:]

