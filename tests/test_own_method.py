"""A method of the user's own: a baseline variant with its own name, and a Python controller (kind: python),
both as docs/CONTRACTS.md shows them, from the command line to the report."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

from formation import load_env_config
from formation.env import ConfigError
from formation.env.config import CONF_DIR
from formation.methods import make_method

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = (ROOT / "docs" / "CONTRACTS.md").read_text()


def _block(lang: str, first_line: str) -> str:
    """The fenced block of docs/CONTRACTS.md whose first line starts with ``first_line`` (indent removed)."""
    for body in re.findall(rf"```{lang}\n(.*?)```", CONTRACTS, flags=re.S):
        lines = body.splitlines()
        indent = len(lines[0]) - len(lines[0].lstrip())
        text = "\n".join(line[indent:] for line in lines) + "\n"
        if text.startswith(first_line):
            return text
    raise AssertionError(f"docs/CONTRACTS.md has no {lang} block starting {first_line!r}")


@pytest.fixture
def own(tmp_path: Path) -> Path:
    """The docs' files: conf/method/{apf_f_hi,brake}.yaml and mine/brake.py under tmp_path."""
    (tmp_path / "conf" / "method").mkdir(parents=True)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "__init__.py").write_text("")
    (tmp_path / "mine" / "brake.py").write_text(_block("python", "# mine/brake.py"))
    for name in ("apf_f_hi", "brake"):
        (tmp_path / "conf" / "method" / f"{name}.yaml").write_text(_block("yaml", f"# conf/method/{name}.yaml"))
    return tmp_path


def test_a_variant_and_a_controller_of_ones_own_run_sweep_and_report(own: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(own), str(ROOT)])}
    sweep = own / "sweep"
    run = subprocess.run([sys.executable, str(ROOT / "run.py"), "-m", "--config-dir", str(own / "conf"),
                          "method=apf_f,apf_f_hi,brake", "scenario=sparse", "eval.episodes=4", "eval.record=1",
                          "eval.figure=false", f"hydra.sweep.dir={sweep}"],
                         capture_output=True, text=True, timeout=300, cwd=own, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    results = {json.loads(p.read_text())["method"]: p.parent for p in sweep.glob("*/results.json")}
    assert set(results) == {"apf_f", "apf_f_hi", "brake"}  # each under its own name, none taken for another
    assert {p.name.split("_", 1)[1] for p in results.values()} == {"apf_f_sparse", "apf_f_hi_sparse", "brake_sparse"}
    meta = json.loads(str(__import__("numpy").load(next(results["brake"].glob("episodes/*.npz")))["meta"]))
    assert meta["method"] == "brake"
    report = subprocess.run([sys.executable, "-m", "formation.report", str(sweep), "--paired", "apf_f_hi,brake"],
                            capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert report.returncode == 0, report.stderr[-2000:]
    table = report.stdout.split("\n\n")[0]  # the results table (the paired comparison follows it)
    shown = [line.split("|")[2].strip() for line in table.splitlines() if line.startswith("| sparse")]
    assert sorted(shown) == ["APF-F", "apf_f_hi", "brake"]
    assert "apf_f_hi" in report.stdout.split("\n\n")[1]  # paired by their own names
    assert "duplicate" not in report.stderr


def _cfg(**method: object):
    """apf_f's config with ``method`` changed; a kind: python one holds only ``method`` (a file of its own)."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["method=apf_f", "scenario=sparse"])
    with open_dict(cfg):
        if method.get("kind") == "python":
            cfg.method = OmegaConf.create({"name": "brake", **method})
        for k, v in method.items():
            cfg.method[k] = v
    return cfg


def test_the_variants_gains_are_its_own_and_the_controller_is_the_parents() -> None:
    env_cfg = load_env_config("sparse")
    policy = make_method(_cfg(name="apf_f_hi", dynamic_gain=0.2), env_cfg)
    assert policy.name == "apf_f_hi" and type(policy).__name__ == "ApfFPolicy"
    assert float(policy.gain[2]) == pytest.approx(0.2)  # the variant's dynamic_gain reached the controller
    assert float(make_method(_cfg(), env_cfg).gain[2]) == pytest.approx(0.05)  # apf_f's own


def test_a_python_controller_gets_the_world_and_its_settings(own: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(own))
    env_cfg = load_env_config("sparse")
    policy = make_method(_cfg(name="brake", kind="python", _target_="mine.brake.BrakePolicy", stop_gap=0.3), env_cfg)
    assert policy.name == "brake" and policy.reach == pytest.approx(0.3 + 1.0)
    # a file that starts from a baseline's (defaults: [apf_f]) and turns python keeps its controller key: not passed
    policy = make_method(_cfg(name="brake", kind="python", _target_="mine.brake.BrakePolicy", controller="apf_f"),
                         env_cfg)
    assert policy.reach == pytest.approx(0.5 + 1.0)
    # an error inside the user's class is theirs to debug: its own exception and traceback, not a config line
    (own / "mine" / "broken.py").write_text("from formation.policies import Policy\n\nclass Broken(Policy):\n"
                                            "    def __init__(self, env_cfg):\n        len(5)\n\n"
                                            "    def act(self, obs):\n        return obs\n")
    with pytest.raises(TypeError, match="has no len"):
        make_method(_cfg(name="broken", kind="python", _target_="mine.broken.Broken"), env_cfg)


@pytest.mark.parametrize(("method", "message"), [
    ({"name": "apf_f_hi"}, "method.name (no method.controller given)='apf_f_hi': not a built-in baseline"),
    ({"controller": "apf"}, "method.controller='apf': not a built-in baseline; options: orca_f, apf_f, straight"),
    ({"kind": "magic"}, "method.kind='magic'; options: learned, baseline, python"),
    ({"kind": "python"}, "kind: python needs _target_: <module>.<Class>"),
    ({"kind": "python", "_target_": "nowhere.Brake"}, "method._target_='nowhere.Brake': cannot import nowhere"),
    ({"kind": "python", "_target_": "mine.brake.Brak"}, "method._target_='mine.brake.Brak': mine.brake has no Brak"),
    ({"kind": "python", "_target_": "Brake"}, "kind: python needs _target_: <module>.<Class>"),
    ({"goal_gian": 3}, "method.goal_gian: not a setting of the apf_f controller; its settings: goal_gain"),
    ({"kind": "python", "_target_": "collections.OrderedDict"}, "not a subclass of formation.policies.Policy"),
    ({"kind": "python", "_target_": "mine.brake.BrakePolicy", "stop_gap": 0.3, "gap": 1},
     "unexpected keyword argument 'gap'"),
])
def test_a_method_that_cannot_be_built_is_one_line(own: Path, monkeypatch: pytest.MonkeyPatch,
                                                    method: dict[str, object], message: str) -> None:
    monkeypatch.syspath_prepend(str(own))
    cfg = _cfg(**method)
    if "controller" not in method and method.get("name"):
        with open_dict(cfg):
            del cfg.method["controller"]  # a file written before method.controller: its name picks the class
    with pytest.raises(ConfigError) as err:
        make_method(cfg, load_env_config("sparse"))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_method_from_the_config_dir_is_found_where_a_method_is_named(own: Path) -> None:
    """train.shield_loss_from (and distill.teacher, eval.label) look a method up beyond conf/: a --config-dir one
    was "unknown method" there while method= ran it."""
    (own / "conf" / "method" / "ours_shield_mine.yaml").write_text(
        "defaults:\n  - ours_shield\n  - _self_\nname: ours_shield_mine\nshield_margin: 0.2\n")
    run = subprocess.run([sys.executable, str(ROOT / "run.py"), "--config-dir", str(own / "conf"), "mode=train",
                          "method=ours", "train.iterations=1", "train.num_envs=8", "train.shield_loss=1.0",
                          "train.shield_loss_from=ours_shield_mine", "train.progress=false",
                          f"hydra.run.dir={own / 'run'}"], capture_output=True, text=True, timeout=300, cwd=own,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stderr[-1500:]
    assert (own / "run" / "last.pt").is_file()
