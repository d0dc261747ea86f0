"""Training: a short run learns the empty scenario; resume, mismatch and NaN handling."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from formation.env import ConfigError
from formation.policies.checkpoint import CheckpointMismatchError, load_checkpoint
from formation.policies.learned import load_learned_policy
from formation.policies.ppo import NonFiniteLossError
from formation.train import train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
# A small, quick world: goals 3 m away, 8 s episodes, a small network and batch.
SMALL = [
    "mode=train",
    "scenario=empty",
    "threads=1",
    "env.goal_distance=3.0",
    "env.max_steps=80",
    "network.num_envs=64",
    "network.num_steps=32",
    "network.num_learning_epochs=4",
    "network.num_mini_batches=2",
    "network.encoder_hidden=32",
    "train.progress=false",
    "train.save_interval=1",
    "train.bc.enabled=false",
]


def _cfg(out: Path, *extra: str, method: str = "ours") -> DictConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=[f"method={method}", *SMALL, f"train.out_dir={out}", *extra])


def _metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_short_training_learns_empty_scenario(tmp_path: Path) -> None:
    torch.manual_seed(0)
    path = train(_cfg(tmp_path, "train.iterations=36", "train.save_interval=100"))
    rows = _metrics(tmp_path)
    assert [r["iteration"] for r in rows] == list(range(1, 37))
    first = [r for r in rows[:8] if r["Episode/success_rate"] is not None]
    last = rows[-4:]
    first_succ = sum(r["Episode/success_rate"] for r in first) / max(len(first), 1)
    last_succ = sum(r["Episode/success_rate"] or 0.0 for r in last) / len(last)
    assert last_succ > max(0.3, first_succ + 0.25), (first_succ, last_succ)
    assert rows[-1]["Train/mean_step_reward"] > rows[0]["Train/mean_step_reward"]
    # the policy loss term is bounded and the value loss fell from its start
    assert sum(r["Loss/value"] for r in rows[-4:]) < sum(r["Loss/value"] for r in rows[:4])
    for key in ("Reward/avoid", "Reward/nav", "Reward/goal", "Reward/formation", "Perf/world_steps_per_s"):
        assert key in rows[-1]
    assert (tmp_path / "train_config.json").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in tmp_path.iterdir())
    ckpt = load_checkpoint(path)
    assert ckpt["iteration"] == 36 and ckpt["network"]["encoder_hidden"] == 32
    policy = load_learned_policy(path)
    assert policy.act(
        {
            "own": torch.zeros(2, 3, 6),
            "entities": torch.zeros(2, 3, 16, 4),
            "entity_count": torch.zeros(2, 3).long(),
        }
    ).shape == (2, 3)


def test_resume_continues_iteration_and_state(tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = train(_cfg(run, "train.iterations=2"))
    snapshot = tmp_path / "killed.pt"
    shutil.copy(first, snapshot)
    before = load_checkpoint(snapshot)
    # resuming to the same count trains nothing: weights, optimiser and iteration are restored as saved
    again = load_checkpoint(train(_cfg(run, "train.iterations=2", f"train.resume={first}")))
    assert again["iteration"] == 2
    for key in ("actor_state_dict", "critic_state_dict"):
        for name, t in before[key].items():
            assert torch.equal(t, again[key][name]), name
    saved, restored = before["optimizer_state_dict"], again["optimizer_state_dict"]
    assert saved["state"].keys() == restored["state"].keys() and saved["param_groups"] == restored["param_groups"]
    for index, moments in saved["state"].items():  # Adam's step and both moments of every parameter
        for name, t in moments.items():
            assert torch.equal(torch.as_tensor(t), torch.as_tensor(restored["state"][index][name])), (index, name)
    assert again["curriculum"] == before["curriculum"]
    assert torch.equal(again["rng_state"], before["rng_state"])  # torch's generator is the one the run saved
    # and resuming further continues the count in the same folder
    third = load_checkpoint(train(_cfg(run, "train.iterations=3", f"train.resume={run / 'last.pt'}")))
    assert third["iteration"] == 3
    assert [r["iteration"] for r in _metrics(run)] == [1, 2, 3]
    steps = third["optimizer_state_dict"]["state"][0]["step"]
    assert steps == before["optimizer_state_dict"]["state"][0]["step"] * 3 / 2


def test_the_same_seed_trains_the_same_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two runs of the same config in one process give the same weights and the same logged rewards: the second
    drew other numbers when the bf16 probe had run in the first (it builds an nn.LSTM from torch's generator)."""
    from formation.policies import encoder

    monkeypatch.setattr(encoder, "_BF16_LSTM", {})  # as in a fresh process, whatever ran before this test
    a = load_checkpoint(train(_cfg(tmp_path / "a", "train.iterations=2")))
    assert encoder._BF16_LSTM  # the first run probed
    b = load_checkpoint(train(_cfg(tmp_path / "b", "train.iterations=2")))
    for key in ("actor_state_dict", "critic_state_dict"):
        for name, t in a[key].items():
            assert torch.equal(t, b[key][name]), name
    assert [r["Train/mean_step_reward"] for r in _metrics(tmp_path / "a")] == \
        [r["Train/mean_step_reward"] for r in _metrics(tmp_path / "b")]
    other = load_checkpoint(train(_cfg(tmp_path / "c", "train.iterations=2", "train.seed=1")))
    assert not torch.equal(a["actor_state_dict"]["mlp.0.weight"], other["actor_state_dict"]["mlp.0.weight"])


def test_the_training_log_counts_each_episode_by_its_outcome() -> None:
    """An episode that collided and left the field in one step is a collision in the log's rates, as in the
    evaluation's (it counted in both), so success + collision + timeout + out of bounds = 1."""
    from formation.env import CAUSES
    from formation.train import _EpisodeStats

    stats = _EpisodeStats(3)
    code = {c: i for i, c in enumerate(CAUSES)}
    done = torch.tensor([True, True, True])
    episode = {"cause": torch.tensor([code["collision_dynamic"], code["success"], code["timeout"]]),
               "success": torch.tensor([False, True, False]), "collision": torch.tensor([True, False, False]),
               "out_of_bounds": torch.tensor([True, False, False]), "timeout": torch.tensor([False, False, True]),
               "time_s": torch.tensor([3.0, 5.0, 60.0])}
    stats.add(torch.zeros(3), {"done": done, "episode": episode})
    row = stats.summary()
    rates = [row[f"Episode/{k}_rate"] for k in ("success", "collision", "timeout", "out_of_bounds")]
    assert rates == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.0])


def test_init_from_starts_a_new_run_from_the_weights(tmp_path: Path) -> None:
    source = load_checkpoint(train(_cfg(tmp_path / "source", "train.iterations=2")))
    # zero iterations: the new run's first checkpoint holds exactly the source's weights, at iteration 0
    fresh = load_checkpoint(train(_cfg(tmp_path / "tuned", "train.iterations=0",
                                       f"train.init_from={tmp_path / 'source' / 'last.pt'}")))
    assert fresh["iteration"] == 0
    for key in ("actor_state_dict", "critic_state_dict"):
        for name, t in source[key].items():
            assert torch.equal(t, fresh[key][name]), name
    with pytest.raises(Exception, match="exclusive"):
        train(_cfg(tmp_path / "x", f"train.init_from={tmp_path / 'source' / 'last.pt'}",
                   f"train.resume={tmp_path / 'source' / 'last.pt'}"))


def test_critic_warmup_keeps_the_initial_actor(tmp_path: Path) -> None:
    source = load_checkpoint(train(_cfg(tmp_path / "source", "train.iterations=1")))
    init = f"train.init_from={tmp_path / 'source' / 'last.pt'}"
    warm = load_checkpoint(train(_cfg(tmp_path / "tuned", "train.iterations=2", "train.critic_warmup=2", init)))
    assert warm["iteration"] == 2
    for name, t in source["actor_state_dict"].items():
        assert torch.equal(t, warm["actor_state_dict"][name]), name
    assert any(not torch.equal(t, warm["critic_state_dict"][k]) for k, t in source["critic_state_dict"].items())
    # resumed inside the warm-up (the same override given again), the actor stays
    short = load_checkpoint(train(_cfg(tmp_path / "short", "train.iterations=1", "train.critic_warmup=3", init)))
    short = load_checkpoint(train(_cfg(tmp_path / "short", "train.iterations=2", "train.critic_warmup=3",
                                       f"train.resume={tmp_path / 'short' / 'last.pt'}")))
    assert short["iteration"] == 2
    for name, t in source["actor_state_dict"].items():
        assert torch.equal(t, short["actor_state_dict"][name]), name
    # resumed past the warm-up, PPO moves the actor again
    moved = load_checkpoint(train(_cfg(tmp_path / "tuned", "train.iterations=3", "train.critic_warmup=2",
                                       f"train.resume={tmp_path / 'tuned' / 'last.pt'}")))
    assert any(not torch.equal(t, moved["actor_state_dict"][k]) for k, t in source["actor_state_dict"].items())
    # and the warm-up left no trace in Adam: the actor's parameters (first in rsl-rl's optimiser) had no state
    # while frozen, and after the one real iteration their step count is a third of the critic's
    for ckpt in (warm, short):
        opt = ckpt["optimizer_state_dict"]
        frozen = set(range(len(opt["param_groups"][0]["params"]))) - set(opt["state"])
        assert frozen and frozen == set(range(len(frozen)))
    steps = {int(s["step"]) for s in moved["optimizer_state_dict"]["state"].values()}
    assert len(steps) == 2 and 3 * min(steps) == max(steps)
    with pytest.raises(ConfigError, match="train.critic_warmup=-1"):
        train(_cfg(tmp_path / "bad", "train.iterations=1", "train.critic_warmup=-1"))
    # the checkpoint keeps the warm-up: a resume that forgets it is refused in one line
    with pytest.raises(ConfigError, match="trained with train.critic_warmup=3, the config gives 0"):
        train(_cfg(tmp_path / "short", "train.iterations=3", f"train.resume={tmp_path / 'short' / 'last.pt'}"))


def test_kl_anchor_keeps_a_fine_tune_near_its_start(tmp_path: Path) -> None:
    train(_cfg(tmp_path / "source", "train.iterations=1"))
    init = f"train.init_from={tmp_path / 'source' / 'last.pt'}"
    fast = "train.ppo.learning_rate=3e-3"  # big steps, so that drift shows within three iterations
    # a vanishing coefficient only measures KL(start || actor); a large one must hold it down
    for name, coef in (("free", "1e-9"), ("held", "10")):
        torch.manual_seed(0)
        train(_cfg(tmp_path / name, "train.iterations=3", init, fast, f"train.anchor_kl={coef}"))
    free, held = _metrics(tmp_path / "free"), _metrics(tmp_path / "held")
    assert free[0]["Loss/anchor_kl"] < free[-1]["Loss/anchor_kl"]  # drift grows from the reference itself
    assert free[-1]["Loss/anchor_kl"] > 0.01, free[-1]["Loss/anchor_kl"]
    assert held[-1]["Loss/anchor_kl"] < 0.5 * free[-1]["Loss/anchor_kl"], (held[-1], free[-1])
    assert "Loss/symmetry" not in held[-1]
    # the checkpoint carries the reference: a resume anchors to the same weights, with the same coefficient
    saved = load_checkpoint(tmp_path / "held" / "last.pt")
    source = load_checkpoint(tmp_path / "source" / "last.pt")
    assert saved["anchor_kl"] == 10.0
    for k, t in source["actor_state_dict"].items():
        assert torch.equal(t, saved["anchor_actor_state_dict"][k]), k
    resumed = load_checkpoint(train(_cfg(tmp_path / "held", "train.iterations=4", "train.anchor_kl=10",
                                         f"train.resume={tmp_path / 'held' / 'last.pt'}")))
    assert resumed["iteration"] == 4
    for k, t in source["actor_state_dict"].items():
        assert torch.equal(t, resumed["anchor_actor_state_dict"][k]), k
    with pytest.raises(ConfigError, match=r"trained with train.anchor_kl=10, the config gives 0"):
        train(_cfg(tmp_path / "held", "train.iterations=5", f"train.resume={tmp_path / 'held' / 'last.pt'}"))
    with pytest.raises(ConfigError, match="train.anchor_kl=-1"):
        train(_cfg(tmp_path / "bad", "train.anchor_kl=-1", init))
    with pytest.raises(ConfigError, match="needs a policy to stay near"):
        train(_cfg(tmp_path / "bad", "train.anchor_kl=1"))
    # an anchor checkpoint with the anchor off would be ignored: refused instead
    with pytest.raises(ConfigError, match=r"train.anchor_checkpoint=\S+ is given but train.anchor_kl=0"):
        train(_cfg(tmp_path / "bad", init, f"train.anchor_checkpoint={tmp_path / 'source' / 'last.pt'}"))
    # an explicit anchor checkpoint from another network is refused in one line
    with pytest.raises(CheckpointMismatchError, match="encoder_hidden=32"):
        train(_cfg(tmp_path / "bad", "train.anchor_kl=1", "network.encoder_hidden=16",
                   f"train.anchor_checkpoint={tmp_path / 'source' / 'last.pt'}"))
    assert not (tmp_path / "bad").exists()  # every refusal comes before the run folder is made


def test_shield_loss_teaches_the_unmasked_actor_to_leave_vetoed_moves(tmp_path: Path) -> None:
    # obstacles in every world, so that the shield vetoes moves; a near-uniform start puts mass on them
    world = ["train.curriculum.stages=[[4,2]]", "train.curriculum.threshold=0.0", "train.iterations=3",
             "train.ppo.learning_rate=3e-3"]
    for name, coef in (("free", "1e-9"), ("held", "20")):
        torch.manual_seed(0)
        train(_cfg(tmp_path / name, *world, f"train.shield_loss={coef}", "train.shield_loss_from=ours_shield"))
    free, held = _metrics(tmp_path / "free"), _metrics(tmp_path / "held")
    assert free[0]["Loss/vetoed_mass"] > 0.02, free[0]  # the moves ours_shield's masks remove, unmasked
    assert held[-1]["Loss/vetoed_mass"] < 0.5 * free[-1]["Loss/vetoed_mass"], (held[-1], free[-1])
    assert held[-1]["Loss/shield"] < held[0]["Loss/shield"] and "Loss/symmetry" not in held[-1]
    saved = load_checkpoint(tmp_path / "held" / "last.pt")
    assert saved["shield_loss"] == 20.0 and saved["shield_loss_from"] == "ours_shield"
    # a resume must give the same coefficient and masks
    with pytest.raises(ConfigError, match=r"trained with train.shield_loss=20 train.shield_loss_from=ours_shield, "
                                          r"the config gives train.shield_loss=0"):
        train(_cfg(tmp_path / "held", *world, f"train.resume={tmp_path / 'held' / 'last.pt'}"))
    with pytest.raises(ConfigError, match="train.shield_loss_from='ours_shield_x': unknown method"):
        train(_cfg(tmp_path / "bad", "train.shield_loss=1", "train.shield_loss_from=ours_shield_x"))
    with pytest.raises(ConfigError, match="train.shield_loss_from=orca_f: that method has no action masks"):
        train(_cfg(tmp_path / "bad", "train.shield_loss=1", "train.shield_loss_from=orca_f"))
    with pytest.raises(ConfigError, match="train.shield_loss=-2"):
        train(_cfg(tmp_path / "bad", "train.shield_loss=-2"))
    assert not (tmp_path / "bad").exists()


def test_shield_loss_behind_the_masks_teaches_the_logits_before_them(tmp_path: Path) -> None:
    """A masked method (PPO's available actions) with the shield loss of its own masks: the policy acts behind
    them, and the term pushes down the probability that the logits before the masks put on the masked moves
    (which PPO's loss cannot reach), so that the policy can later run without them."""
    world = ["train.curriculum.stages=[[4,2]]", "train.curriculum.threshold=0.0", "train.iterations=3",
             "train.ppo.learning_rate=3e-3", "train.shield_loss_from=ours_shield"]
    for name, coef in (("free", "1e-9"), ("held", "20")):
        torch.manual_seed(0)
        train(_cfg(tmp_path / name, *world, f"train.shield_loss={coef}", method="ours_shield"))
    free, held = _metrics(tmp_path / "free"), _metrics(tmp_path / "held")
    assert free[0]["Loss/vetoed_mass"] > 0.005, free[0]  # before the masks, the start puts mass on masked moves
    assert held[-1]["Loss/vetoed_mass"] < 0.5 * free[-1]["Loss/vetoed_mass"], (held[-1], free[-1])
    assert held[-1]["Loss/shield"] < held[0]["Loss/shield"]
    saved = load_checkpoint(tmp_path / "held" / "last.pt")
    assert saved["method"] == "ours_shield" and saved["shield_loss_from"] == "ours_shield"


def test_keep_every_writes_snapshots_to_validate_along_the_run(tmp_path: Path) -> None:
    train(_cfg(tmp_path / "run", "train.iterations=4", "train.keep_every=2"))
    kept = sorted(p.name for p in (tmp_path / "run").glob("it*.pt"))
    assert kept == ["it0002.pt", "it0004.pt"]
    assert [load_checkpoint(tmp_path / "run" / k)["iteration"] for k in kept] == [2, 4]
    for bad in ("-1", "true", "2.5"):
        with pytest.raises(ConfigError, match=r"train.keep_every=\S+: must be a whole number"):
            train(_cfg(tmp_path / "bad", f"train.keep_every={bad}"))
    assert not (tmp_path / "bad").exists()  # refused before the run folder is made


def test_the_terminal_approach_is_refused_in_training(tmp_path: Path) -> None:
    """method.terminal_radius replaces the policy's moves near the slots; PPO's ratios would be of moves the
    policy did not choose, so training refuses it (it applies at evaluation and in the runtime)."""
    with pytest.raises(ConfigError, match="method.terminal_radius=0.5: the terminal approach replaces"):
        train(_cfg(tmp_path / "bad", "method.terminal_radius=0.5", method="ours_shield"))
    assert not (tmp_path / "bad").exists()


def test_network_mismatch_is_one_clear_line(tmp_path: Path) -> None:
    path = train(_cfg(tmp_path, "train.iterations=1"))
    with pytest.raises(CheckpointMismatchError) as err:
        train(_cfg(tmp_path, "train.iterations=2", "network.encoder_hidden=64", f"train.resume={path}"))
    msg = str(err.value)
    assert "\n" not in msg and "encoder_hidden=32" in msg and "64" in msg
    with pytest.raises(CheckpointMismatchError, match="approach_features=False"):
        train(_cfg(tmp_path, "train.iterations=2", "network.approach_features=true", f"train.resume={path}"))
    # but a policy without the features may start one with them (their input columns at zero)
    widened = load_checkpoint(train(_cfg(tmp_path / "wide", "train.iterations=0", "network.approach_features=true",
                                         f"train.init_from={path}")))
    assert widened["network"]["approach_features"] is True
    w = widened["actor_state_dict"]["encoder.lstm.weight_ih_l0"]
    assert w.shape[1] == 6 and torch.equal(w[:, 4:], torch.zeros_like(w[:, 4:]))
    # a resume with another curriculum would pick up the saved stage index in another list: refused
    with pytest.raises(ConfigError, match=r"curriculum stages \[\[0, 0\]\]"):
        train(_cfg(tmp_path, "train.iterations=2", "train.curriculum.stages=[[1,0]]", "scenario=sparse",
                   f"train.resume={path}"))
    with pytest.raises(CheckpointMismatchError):  # an ours checkpoint is not a mappo policy
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            cfg = compose("config", overrides=["method=mappo", f"eval.checkpoint={path}"])
        load_learned_policy(cfg)


def test_nan_loss_stops_training(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from formation.policies.rsl_env import RslFormationEnv

    def nan_rewards(self: RslFormationEnv, actions: torch.Tensor) -> tuple:
        self.reward_scale = float("nan")  # (train.reward_scale=nan is refused before training starts)
        return step(self, actions)

    step = RslFormationEnv.step
    monkeypatch.setattr(RslFormationEnv, "step", nan_rewards)
    with pytest.raises(NonFiniteLossError, match="PPO loss became non-finite"):
        train(_cfg(tmp_path, "train.iterations=3"))
    assert not (tmp_path / "last.pt").exists()  # no garbage checkpoint


def test_a_non_finite_weight_after_an_update_stops_training(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Finite losses but an inf weight after the step (an optimiser blow-up): stopped too, naming the weight."""
    from rsl_rl.algorithms import PPO

    def blow_up(self: PPO) -> dict:
        losses = update(self)
        with torch.no_grad():
            self.critic.mlp[0].weight[0, 0] = float("inf")
        return losses

    update = PPO.update
    monkeypatch.setattr(PPO, "update", blow_up)
    with pytest.raises(NonFiniteLossError, match="parameter 'mlp.0.weight' became non-finite after the update"):
        train(_cfg(tmp_path, "train.iterations=3"))
    assert not (tmp_path / "last.pt").exists()


def test_mappo_ablation_trains(tmp_path: Path) -> None:
    path = train(_cfg(tmp_path, "train.iterations=1", method="mappo"))
    ckpt = load_checkpoint(path)
    assert ckpt["network"]["encoder"] == "nearest" and ckpt["method"] == "mappo"


def test_warm_start_from_orca_demonstrations(tmp_path: Path) -> None:
    pytest.importorskip("formation.baselines.orca_f")
    path = train(
        _cfg(
            tmp_path,
            "train.iterations=2",
            "train.bc.enabled=true",
            "train.bc.num_envs=16",
            "train.bc.steps=40",
            "train.bc.epochs=3",
            "train.bc.critic_warmup=1",
        )
    )
    metrics = json.loads((tmp_path / "bc_metrics.json").read_text())
    assert metrics["bc_accuracy"] > 0.15 and metrics["bc_rows"] == 16 * 40 * 3  # chance is 1/40
    bc = load_checkpoint(tmp_path / "bc.pt")
    last = load_checkpoint(path)
    assert bc["iteration"] == 0 and last["iteration"] == 2
    # iteration 1 was critic warm-up (actor kept), iteration 2 changed the actor
    changed = any(not torch.equal(t, last["actor_state_dict"][k]) for k, t in bc["actor_state_dict"].items())
    assert changed


def test_the_warm_starts_expert_is_any_method_file(tmp_path: Path) -> None:
    """train.bc.expert goes through make_method: straight (not a baseline of the old list) clones too."""
    train(_cfg(tmp_path, "train.iterations=1", "train.bc.enabled=true", "train.bc.expert=straight",
               "train.bc.num_envs=8", "train.bc.steps=10", "train.bc.epochs=1", "train.bc.critic_warmup=0"))
    assert json.loads((tmp_path / "bc_metrics.json").read_text())["bc_rows"] == 8 * 10 * 3


def test_resume_inside_a_warm_start_keeps_its_critic_warmup(tmp_path: Path) -> None:
    """bc.critic_warmup is not train.critic_warmup: the checkpoint keeps the length in force for a resume."""
    pytest.importorskip("formation.baselines.orca_f")
    bc_args = ("train.bc.enabled=true", "train.bc.num_envs=16", "train.bc.steps=40", "train.bc.epochs=1",
               "train.bc.critic_warmup=3")
    first = load_checkpoint(train(_cfg(tmp_path, "train.iterations=1", *bc_args)))
    assert first["actor_frozen_until"] == 3 and first["critic_warmup"] == 0
    resumed = load_checkpoint(train(_cfg(tmp_path, "train.iterations=2", *bc_args,
                                         f"train.resume={tmp_path / 'last.pt'}")))
    cloned = load_checkpoint(tmp_path / "bc.pt")["actor_state_dict"]
    for k, t in cloned.items():  # iteration 2 is still warm-up: the cloned actor stays
        assert torch.equal(t, resumed["actor_state_dict"][k]), k


def test_training_with_live_view_and_no_browser(tmp_path):
    """viewer.live=true must not crash or block training when nobody is watching."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = train(_cfg(tmp_path, "train.iterations=2", "viewer.live=true", f"viewer.port={port}"))
    assert load_checkpoint(path)["iteration"] == 2


def test_training_never_plays_evaluation_episodes(tmp_path: Path) -> None:
    from formation.env import FormationEnv
    from formation.train import TRAIN_EPISODE_SEEDS, setup

    cfg = _cfg(tmp_path, "train.iterations=1")
    st = setup(cfg)
    env = st["vec"].env
    assert env.seed == TRAIN_EPISODE_SEEDS + cfg.seed
    # the first training worlds are not evaluation episodes 0..B-1 of the same seed
    ev = FormationEnv(st["env_cfg"], num_envs=env.num_envs, seed=int(cfg.seed))
    ev.reset(seed=int(cfg.seed))
    assert not torch.isclose(env.agent_pos, ev.agent_pos, atol=1e-3).all(-1).all(-1).any()


def test_masked_method_trains_with_its_masks_as_available_actions(tmp_path: Path) -> None:
    """method=ours_shield trains ours' network with MAPPO's available actions: the adapter's observations carry
    the masks (in the policy's local action order), the actor never samples a masked move, log-probabilities
    and entropy stay finite, and evaluating the result with the same method applies the same masks."""
    from formation.env.masks import unavailable_moves
    from formation.policies.models import goal_octant, to_local_mask
    from formation.train import setup

    cfg = _cfg(tmp_path, "train.iterations=2", "scenario=sparse", "train.curriculum.stages=[[3,0]]",
               method="ours_shield")
    st = setup(cfg)
    vec, runner = st["vec"], st["runner"]
    assert vec.edge is not None and vec.shield is not None
    obs = vec.get_observations()
    bad = obs["unavailable"]
    assert bad.dtype == torch.bool and bad.shape == (vec.num_envs, 40) and bad.any()
    raw = vec.env._observe()
    b, n = vec.num_worlds, vec.num_agents
    world = unavailable_moves(raw["entities"].reshape(b * n, -1, 4), raw["entity_kind"].reshape(b * n, -1),
                              vec.edge, vec.shield)
    assert torch.equal(bad, to_local_mask(world, goal_octant(obs["own"])))
    actor = runner.alg._raw_actor
    for _ in range(20):
        a = actor(obs, stochastic_output=True).long().view(-1)
        assert not bad.gather(1, a.view(-1, 1)).any()
    assert torch.isfinite(actor.distribution.entropy).all() and torch.isfinite(actor.distribution.log_prob(a)).all()
    path = train(cfg)
    ckpt = load_checkpoint(path)
    assert ckpt["iteration"] == 2 and ckpt["method"] == "ours_shield"
    losses = [v for r in _metrics(tmp_path) for k, v in r.items() if k.startswith("Loss/")]
    assert losses and all(math.isfinite(v) for v in losses)


@pytest.mark.parametrize("override", ["train.iterations=ten", "train.max_minutes=soon", "train.save_interval=often",
                                      "train.num_envs=many"])
def test_a_mistyped_number_fails_in_one_line_naming_it(tmp_path: Path, override: str) -> None:
    key, value = override.split("=")
    with pytest.raises(ConfigError, match=f"{key}='{value}': not a number"):
        train(_cfg(tmp_path, override))


@pytest.mark.parametrize(("override", "message"), [
    ("train.save_interval=0", "train.save_interval=0: must be >= 1"),  # was a ZeroDivisionError after iteration 1
    ("train.iterations=-2", "train.iterations=-2: must be >= 0"),  # wrote an untrained last.pt and exited 0
    ("train.num_steps=0", "train.num_steps=0: must be >= 1"),  # rsl-rl's message named num_mini_batches
    ("train.iterations=2.5", "train.iterations=2.5: not a whole number"),
    ("train.reward_scale=0", "train.reward_scale=0: must be > 0"),  # every reward would be zero
    ("train.reward_scale=nan", "train.reward_scale=nan: must be > 0"),
    ("train.curriculum.threshold=2", "train.curriculum.threshold=2: must be <= 1"),  # would never advance
    ("train.curriculum.replay=-0.1", "train.curriculum.replay=-0.1: must be >= 0"),
    ("train.ppo.num_mini_batches=0", "train.ppo.num_mini_batches=0: must be >= 1"),
])
def test_an_impossible_training_setting_fails_before_anything_runs(tmp_path: Path, override: str,
                                                                   message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        train(_cfg(tmp_path, override))
    assert not (tmp_path / "last.pt").exists()


@pytest.mark.parametrize("method", ["orca_f", "apf_f", "straight"])
def test_a_baseline_is_not_trained(tmp_path: Path, method: str) -> None:
    """mode=train method=orca_f trained an LSTM policy and saved it as orca_f, whose evaluation then ignored it."""
    with pytest.raises(ConfigError, match=f"method={method}: mode=train trains a learned method"):
        train(_cfg(tmp_path, method=method))


def test_the_cost_recipe_comes_from_the_network_group_unless_train_sets_a_number() -> None:
    from formation.train import resolve_settings

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        plain = resolve_settings(compose("config", overrides=["mode=train", "network=fast"]))["train"]
        mine = resolve_settings(compose("config", overrides=["mode=train", "network=fast", "train.num_envs=40",
                                                             "train.ppo.num_learning_epochs=2"]))["train"]
        neither = compose("config", overrides=["mode=train", "network.num_steps=null"])
    assert (plain["num_envs"], plain["num_steps"], plain["ppo"]["num_learning_epochs"]) == (300, 32, 5)
    assert (mine["num_envs"], mine["num_steps"], mine["ppo"]["num_learning_epochs"]) == (40, 32, 2)
    with pytest.raises(ConfigError, match="train.num_steps and network.num_steps are both null"):
        resolve_settings(neither)


def test_a_resume_whose_time_budget_is_spent_is_refused(tmp_path: Path) -> None:
    first = train(_cfg(tmp_path, "train.iterations=1"))
    with pytest.raises(ConfigError, match=r"train.max_minutes=1e-09 is spent; raise it"):
        train(_cfg(tmp_path, "train.iterations=5", "train.max_minutes=1e-9", f"train.resume={first}"))
    assert load_checkpoint(first)["iteration"] == 1


def test_sigterm_stops_after_the_iteration_with_a_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture) -> None:
    """A kill (SIGTERM, as a scheduler sends) during iteration 2 ends the run after it, checkpointed; the handler
    is the old one again afterwards, and the run resumes from it."""
    import os
    import signal

    from formation.policies.curriculum import DensityCurriculum

    record, calls = DensityCurriculum.record, []

    def record_and_kill(self: DensityCurriculum, *args: object) -> None:
        calls.append(1)
        if len(calls) == 40:  # inside iteration 2 (32 steps per iteration)
            os.kill(os.getpid(), signal.SIGTERM)
        record(self, *args)

    monkeypatch.setattr(DensityCurriculum, "record", record_and_kill)
    before = signal.getsignal(signal.SIGTERM)
    from formation.train import Interrupted

    with pytest.raises(Interrupted, match="stopped by SIGTERM") as stop:  # run.py exits 143: not finished
        train(_cfg(tmp_path, "train.iterations=6", "train.save_interval=100"))
    path = stop.value.path
    assert stop.value.resume == f"train.resume={path}"
    assert "stopping after iteration 2: signal received" in capsys.readouterr().out
    assert load_checkpoint(path)["iteration"] == 2 and [r["iteration"] for r in _metrics(tmp_path)] == [1, 2]
    assert signal.getsignal(signal.SIGTERM) is before
    monkeypatch.setattr(DensityCurriculum, "record", record)
    assert load_checkpoint(train(_cfg(tmp_path, "train.iterations=3", f"train.resume={path}")))["iteration"] == 3


def test_a_run_killed_with_sigkill_resumes_from_its_last_checkpoint(tmp_path: Path) -> None:
    """A real kill -9 (no handler runs, as with the out-of-memory killer) while run.py trains: last.pt is whole
    (atomic writes), no temporary file is left once the resume writes, and the resume continues the iteration
    count with one metrics row per iteration."""
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    args = [sys.executable, "run.py", *SMALL, "method=ours", "train.iterations=400", f"hydra.run.dir={run}"]
    proc = subprocess.Popen(args, cwd=Path(CONF).parent, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if (run / "last.pt").is_file() and load_checkpoint(run / "last.pt")["iteration"] >= 3:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode()[-800:] if proc.stderr else ""
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed = load_checkpoint(run / "last.pt")  # whole, whichever write the kill met
    k = int(killed["iteration"])
    assert 3 <= k < 400
    resumed = load_checkpoint(train(_cfg(run, f"train.iterations={k + 2}", f"train.resume={run / 'last.pt'}")))
    assert resumed["iteration"] == k + 2
    assert [r["iteration"] for r in _metrics(run)] == list(range(1, k + 3))
    assert not list(run.glob(".last.pt.tmp*"))


def test_a_resume_neither_branches_over_later_checkpoints_nor_repeats_metrics(tmp_path: Path) -> None:
    """From a snapshot older than its folder's last.pt, a resume overwrote the later checkpoints and interleaved
    metrics.jsonl: refused. After a hard kill, rows past the checkpoint were written twice: dropped."""
    train(_cfg(tmp_path, "train.iterations=4", "train.keep_every=2", "train.save_interval=100"))
    with pytest.raises(ConfigError, match=r"last.pt is at iteration 4, past this checkpoint's 2.*copy it"):
        train(_cfg(tmp_path, "train.iterations=5", f"train.resume={tmp_path / 'it0002.pt'}"))
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 4
    with (tmp_path / "metrics.jsonl").open("a") as f:  # what a SIGKILL after iteration 5's row leaves
        f.write(json.dumps({"iteration": 5, "Loss/value": 0.0}) + "\n")
    train(_cfg(tmp_path, "train.iterations=5", f"train.resume={tmp_path / 'last.pt'}"))
    rows = _metrics(tmp_path)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5] and "Train/mean_step_reward" in rows[-1]


def test_a_resume_with_another_fixed_learning_rate_trains_with_it(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    """The optimiser state holds the run's rate: loading it silently overrode train.ppo.learning_rate of the resume
    (the log and the checkpoint kept 5e-4). With the fixed schedule the resume trains with the rate it is given."""
    first = train(_cfg(tmp_path, "train.iterations=1"))
    capsys.readouterr()
    again = load_checkpoint(train(_cfg(tmp_path, "train.iterations=2", "train.ppo.learning_rate=1e-4",
                                       f"train.resume={first}")))
    assert "train.ppo.learning_rate=0.0001 here, 0.0005 when the run was trained" in capsys.readouterr().out
    assert again["optimizer_state_dict"]["param_groups"][0]["lr"] == pytest.approx(1e-4)
    assert _metrics(tmp_path)[-1]["Loss/learning_rate"] == pytest.approx(1e-4)


def test_the_reward_scale_is_one_from_scratch_and_the_checkpoints_on_a_continuation(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """train.reward_scale=null (the default): 1.0 from scratch; a resume or init_from keeps the scale its critic's
    value statistics are in (0.01 for a checkpoint written before session 32, which has no reward_scale); an
    explicit scale wins, and a resume says when it differs."""
    from formation.policies.checkpoint import save_checkpoint

    first = train(_cfg(tmp_path / "a", "train.iterations=1"))
    assert load_checkpoint(first)["reward_scale"] == 1.0
    capsys.readouterr()
    assert load_checkpoint(train(_cfg(tmp_path / "a", "train.iterations=2",
                                      f"train.resume={first}")))["reward_scale"] == 1.0
    assert "note: train.resume: train.reward_scale" not in capsys.readouterr().out
    old = {k: v for k, v in load_checkpoint(first).items() if k not in ("format", "reward_scale")}
    save_checkpoint(tmp_path / "old" / "last.pt", old)  # as written before session 32
    assert load_checkpoint(train(_cfg(tmp_path / "old", "train.iterations=3",
                                      f"train.resume={tmp_path / 'old' / 'last.pt'}")))["reward_scale"] == 0.01
    assert "note: train.resume: train.reward_scale" not in capsys.readouterr().out  # it kept its own
    fine = train(_cfg(tmp_path / "ft", "train.iterations=0", f"train.init_from={tmp_path / 'old' / 'last.pt'}"))
    assert load_checkpoint(fine)["reward_scale"] == 0.01
    train(_cfg(tmp_path / "a", "train.iterations=3", "train.reward_scale=0.5",
               f"train.resume={tmp_path / 'a' / 'last.pt'}"))
    assert "train.reward_scale=0.5 here, 1 when the run was trained" in capsys.readouterr().out


def test_a_checkpoint_without_its_scale_takes_the_one_its_commands_passed() -> None:
    """Session 32's own runs passed train.reward_scale=1.0 before checkpoints recorded the scale: resuming one at
    0.01 trained on in the wrong units (found in session 33). The last scale its commands passed wins; none: 0.01."""
    from formation.train import saved_reward_scale

    cmd = "run.py mode=train method=ours train.seed=31 train.reward_scale=1.0 hydra.run.dir=outputs/s32/x"
    assert saved_reward_scale({"command": cmd}) == 1.0
    assert saved_reward_scale({"command": "run.py mode=train method=ours"}) == 0.01
    assert saved_reward_scale({"command": cmd, "resume_commands": ["run.py ++train.reward_scale=0.1"]}) == 0.1
    assert saved_reward_scale({"command": "run.py train.reward_scale=null"}) == 0.01
    assert saved_reward_scale({"command": cmd, "reward_scale": 0.5}) == 0.5  # a record wins


def test_a_resume_says_which_world_settings_it_changes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The checkpoint keeps the env/scenario/reward/robot settings; a resume with others trains on with them (the
    docs change the reward on purpose) but says so; the first command is kept beside the resumes'."""
    first = load_checkpoint(train(_cfg(tmp_path, "train.iterations=1", "reward.avoid_weight=25")))
    assert first["world"]["reward"]["avoid_weight"] == 25 and first["resume_commands"] == []
    capsys.readouterr()
    again = load_checkpoint(train(_cfg(tmp_path, "train.iterations=2", f"train.resume={tmp_path / 'last.pt'}")))
    out = capsys.readouterr().out
    assert "note: train.resume: reward.avoid_weight=50.0 here, 25 when the run was trained" in out
    assert out.count("note: train.resume:") == 1  # nothing else changed
    assert again["command"] == first["command"] and len(again["resume_commands"]) == 1


def test_the_summary_line_counts_the_episodes_since_the_last_one() -> None:
    """train.progress=false: the line every log_every iterations gave the last iteration's rates alone (mostly
    'success nan' in small runs, where one iteration ends no episode)."""
    from formation.train import window_rates

    nan = float("nan")
    rows = [{"Episode/count": 0.0, "Episode/success_rate": nan, "Episode/collision_rate": nan,
             "Episode/timeout_rate": nan, "Train/mean_episode_reward": nan},
            {"Episode/count": 3.0, "Episode/success_rate": 1 / 3, "Episode/collision_rate": 2 / 3,
             "Episode/timeout_rate": 0.0, "Train/mean_episode_reward": 10.0},
            {"Episode/count": 1.0, "Episode/success_rate": 1.0, "Episode/collision_rate": 0.0,
             "Episode/timeout_rate": 0.0, "Train/mean_episode_reward": 30.0}]
    w = window_rates(rows)
    assert w == {"episodes": 4, "success": pytest.approx(0.5), "collision": pytest.approx(0.5), "timeout": 0.0,
                 "reward": pytest.approx(15.0)}
    assert math.isnan(window_rates(rows[:1])["success"])


def test_trimming_metrics_drops_a_half_written_line_and_keeps_blank_ones_out(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    from formation.train import trim_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"iteration": 1}\n\n{"iteration": 2}\n[3]\n{"iteration": 3}\n{"itera')
    trim_metrics(path, "iteration", 2)
    assert path.read_text() == '{"iteration": 1}\n{"iteration": 2}\n'
    assert "dropped 1 rows past iteration 2 (written after the checkpoint" in capsys.readouterr().out
    trim_metrics(path, "iteration", 2)  # nothing to drop: untouched, no note
    assert capsys.readouterr().out == ""


def test_sigterm_in_the_last_iteration_ends_a_finished_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import signal

    from formation.policies.curriculum import DensityCurriculum

    record, calls = DensityCurriculum.record, []

    def record_and_kill(self: DensityCurriculum, *args: object) -> None:
        calls.append(1)
        if len(calls) == 40:  # inside iteration 2 of 2
            os.kill(os.getpid(), signal.SIGTERM)
        record(self, *args)

    monkeypatch.setattr(DensityCurriculum, "record", record_and_kill)
    assert load_checkpoint(train(_cfg(tmp_path, "train.iterations=2")))["iteration"] == 2  # returns: not Interrupted


def test_a_sweep_jobs_checkpoint_names_its_own_command(tmp_path: Path) -> None:
    """Each job of a -m training sweep records run.py with its own overrides (sys.argv named the whole sweep, so
    results.json's checkpoint_made_by lost the job's reward weight)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "run.py", "-m", "mode=train", "method=ours", "train.iterations=1",
                          "train.num_envs=8", "train.progress=false", "reward.avoid_weight=10,20",
                          f"hydra.sweep.dir={tmp_path}"], cwd=root, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-1500:]
    for job, weight in ((0, 10), (1, 20)):
        command = load_checkpoint(next(tmp_path.glob(f"{job}_*")) / "last.pt")["command"]
        assert command.startswith("run.py mode=train method=ours") and f"reward.avoid_weight={weight}" in command
        assert f"  # job {job} of: " in command and "hydra.run.dir" not in command.split("#")[0]


def test_a_resume_keeps_hydras_folder_inside_the_run(tmp_path: Path) -> None:
    """run.py mode=train train.resume=<run>/last.pt trained on in <run> but left a fresh outputs/train/... folder
    holding only .hydra/ and run.log; that folder now moves to <run>/resumes/<time>/, the run's own .hydra/ (the
    command that started it) is kept, and a hydra.run.dir the user gives still wins."""
    import subprocess
    import sys

    run_py = Path(__file__).resolve().parents[1] / "run.py"
    cwd, run = tmp_path / "cwd", tmp_path / "run"
    cwd.mkdir()

    def run_py_with(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(run_py), "mode=train", "method=ours", "train.num_envs=8",
                               "train.progress=false", *args], cwd=cwd, capture_output=True, text=True, timeout=300)

    start = run_py_with("train.iterations=1", f"hydra.run.dir={run}")
    assert start.returncode == 0, start.stderr[-1500:]
    started = (run / ".hydra" / "overrides.yaml").read_text()
    resume = run_py_with("train.iterations=2", f"train.resume={run / 'last.pt'}")
    assert resume.returncode == 0, resume.stderr[-1500:]
    assert f"resumed {run / 'last.pt'} at iteration 1" in resume.stdout
    assert list(cwd.iterdir()) == []  # no outputs/ folder beside the run
    assert (run / ".hydra" / "overrides.yaml").read_text() == started
    (resumed,) = (run / "resumes").iterdir()
    assert (resumed / "run.log").is_file() and f"train.resume={run / 'last.pt'}" in (
        resumed / ".hydra" / "overrides.yaml").read_text()
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["iteration"] == 2 and ckpt["resume_commands"][0].endswith(f"train.resume={run / 'last.pt'}")
    assert [r["iteration"] for r in _metrics(run)][-2:] == [1, 2]
    # a hydra.run.dir given with the resume is Hydra's folder, as for any run
    elsewhere = tmp_path / "elsewhere"
    given = run_py_with("train.iterations=3", f"train.resume={run / 'last.pt'}", f"hydra.run.dir={elsewhere}")
    assert given.returncode == 0, given.stderr[-1500:]
    assert (elsewhere / ".hydra").is_dir() and len(list((run / "resumes").iterdir())) == 1
    assert load_checkpoint(run / "last.pt")["iteration"] == 3
    # a resume of no checkpoint is the one-line error it was
    missing = run_py_with(f"train.resume={tmp_path / 'nowhere' / 'last.pt'}")
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.strip().splitlines()[-1] == f"error: checkpoint not found: {tmp_path / 'nowhere' / 'last.pt'}"


def test_separate_actors_train_resume_and_evaluate(tmp_path: Path) -> None:
    """network.shared_actor=false (SPEC 7's option): every agent trains an actor of its own inside the one PPO;
    the checkpoint says so, a resume needs the same setting, and evaluation routes each agent to its weights."""
    from formation import load_env_config
    from formation.methods import sensed_env

    run = tmp_path / "run"
    path = train(_cfg(run, "train.iterations=2", "network.shared_actor=false"))
    ckpt = load_checkpoint(path)
    assert ckpt["network"]["shared_actor"] is False
    state = ckpt["actor_state_dict"]
    assert {k.split(".")[1] for k in state if k.startswith("peers.")} == {"0", "1"}
    for key in ("mlp.0.weight", "encoder.lstm.weight_hh_l0"):  # three networks, trained apart
        assert not torch.equal(state[key], state[f"peers.0.{key}"])
        assert not torch.equal(state[f"peers.0.{key}"], state[f"peers.1.{key}"])
    for n in ("1", "2"):  # every agent's normaliser saw its own rows
        assert float(state[f"peers.{int(n) - 1}.obs_normalizer.count"]) == float(state["obs_normalizer.count"]) > 0
    with pytest.raises(CheckpointMismatchError, match=r"shared_actor=False \(config True\); use network.shared_actor="
                                                      r"false$"):
        train(_cfg(run, "train.iterations=3", f"train.resume={path}"))
    third = load_checkpoint(train(_cfg(run, "train.iterations=3", "network.shared_actor=false",
                                       f"train.resume={path}")))
    assert third["iteration"] == 3
    policy = load_learned_policy(path)
    assert not policy.actor.shared
    env_cfg = load_env_config("empty")
    obs = {"own": torch.randn(2, 3, 6), "entities": torch.zeros(2, 3, 16, 4),
           "entity_count": torch.zeros(2, 3).long()}
    assert policy.act(obs).shape == (2, 3)
    with pytest.raises(ConfigError, match="env.num_agents=4: .* separate actors for 3 agents"):
        sensed_env(policy, load_env_config("empty", num_agents=4))
    sensed_env(policy, env_cfg)  # the trained team size plays
    from formation.policies.distill import distill  # and a distillation with it as the teacher, before any round

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        dcfg = compose("config", overrides=["mode=distill", "method=ours", "threads=1", "env.num_agents=2",
                                            f"distill.teacher_checkpoint={path}", "distill.rounds=1"])
    with pytest.raises(ConfigError, match="separate actors for 3 agents"):
        distill(dcfg, tmp_path / "distilled")
    assert not (tmp_path / "distilled" / "last.pt").exists()


def test_a_shared_actor_starts_separate_ones(tmp_path: Path) -> None:
    """train.init_from a shared checkpoint with network.shared_actor=false: every agent's actor starts as a copy of
    the shared one (the same policy), which training then lets each agent specialise."""
    source = train(_cfg(tmp_path / "source", "train.iterations=2"))
    fresh = load_checkpoint(train(_cfg(tmp_path / "split", "train.iterations=0", "network.shared_actor=false",
                                       f"train.init_from={source}")))
    shared = load_checkpoint(source)["actor_state_dict"]
    for key, t in shared.items():
        assert torch.equal(fresh["actor_state_dict"][key], t), key
        if not key.startswith("distribution"):
            for k in (0, 1):
                assert torch.equal(fresh["actor_state_dict"][f"peers.{k}.{key}"], t), key
    # a shared anchor for the separate actors: every agent is kept near the same policy
    anchored = load_checkpoint(train(_cfg(tmp_path / "anchored", "train.iterations=0", "network.shared_actor=false",
                                          f"train.init_from={source}", "train.anchor_kl=0.1",
                                          f"train.anchor_checkpoint={source}")))
    for key, t in shared.items():
        if not key.startswith("distribution"):
            assert torch.equal(anchored["anchor_actor_state_dict"][f"peers.1.{key}"], t), key
    # and back is refused in one line: separate actors cannot become one without choosing an agent
    with pytest.raises(CheckpointMismatchError, match="shared_actor=False"):
        train(_cfg(tmp_path / "back", "train.iterations=0", f"train.init_from={tmp_path / 'split' / 'last.pt'}"))


def test_the_shared_actor_sweep_trains_both_kinds(tmp_path: Path) -> None:
    """sweeps/sweep/shared_actor.yaml: one folder per (shared_actor, seed), each checkpoint of its kind."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "run.py", "-m", "+sweep=shared_actor", "train.iterations=1",
                           "network.num_envs=16", "network.num_steps=8", "train.seed=31",
                           f"hydra.sweep.dir={tmp_path}"], cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-800:]
    kinds = {p.parent.name: load_checkpoint(p)["network"]["shared_actor"] for p in tmp_path.glob("*/last.pt")}
    assert kinds == {"0_sharedTrue_seed31": True, "1_sharedFalse_seed31": False}, kinds


def test_the_seeds_sweep_and_its_comparison_run_end_to_end(tmp_path: Path) -> None:
    """sweeps/sweep/seeds.yaml's own comment: a folder per training seed, an evaluation sweep that names each
    checkpoint by recipe and seed through interpolation, and report --paired 'cand_*,base_*' across the runs."""
    import subprocess
    import sys

    import pandas as pd

    root = Path(__file__).resolve().parents[1]

    def run(*args: str) -> None:
        proc = subprocess.run([sys.executable, *args], cwd=root, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-800:]

    for recipe, extra in (("cand", ["reward.formation_weight=2"]), ("base", [])):
        run("run.py", "-m", "+sweep=seeds", "method=ours", "train.seed=31", "train.iterations=1",
            "network.num_envs=16", "network.num_steps=8", *extra, f"hydra.sweep.dir={tmp_path / recipe}")
        assert (tmp_path / recipe / "31" / "last.pt").is_file()
        run("run.py", "-m", "mode=eval", "method=ours", "scenario=empty", "train.seed=31", "eval.episodes=4",
            "eval.record=0", "eval.figure=false", f"eval.checkpoint={tmp_path / recipe}/${{train.seed}}/last.pt",
            f"eval.label={recipe}_${{train.seed}}", f"hydra.sweep.dir={tmp_path / 'compare'}",
            "hydra.sweep.subdir=${eval.label}")
    run("-m", "formation.report", str(tmp_path / "compare"), "--paired", "cand_*,base_*")
    runs = pd.read_csv(tmp_path / "compare" / "paired_runs.csv")
    assert list(runs["runs_a"]) == ["cand_31"] and list(runs["runs_b"]) == ["base_31"]
    ckpt = load_checkpoint(tmp_path / "cand" / "31" / "last.pt")
    assert ckpt["world"]["reward"]["formation_weight"] == 2 and ckpt["seed"] == 31


def test_training_with_the_wheel_model_takes_the_robot_group(tmp_path: Path) -> None:
    """mode=train env.dynamics=mecanum robot.K_p=0.05 trained with the built-in K_p (0.025): the training world
    was built without cfg.robot."""
    from formation.train import setup

    st = setup(_cfg(tmp_path, "scenario=empty", "env.dynamics=mecanum", "robot.K_p=0.05"))
    assert st["env"].dynamics is not None and st["env"].dynamics.K_p == 0.05


def test_a_metrics_row_names_the_stage_its_episodes_were_played_on(tmp_path: Path) -> None:
    """The iteration that switched stages logged the new stage and its counts beside the old stage's rates."""
    train(_cfg(tmp_path, "scenario=sparse", "train.curriculum.stages=[[0,0],[1,0]]", "train.curriculum.threshold=0.0",
               "train.curriculum.min_episodes=1", "train.curriculum.window=1", "train.iterations=3"))
    rows = _metrics(tmp_path)
    switched = next(r["iteration"] for r in rows if r["Curriculum/num_dynamic"] == 1)  # first row played on stage 1
    assert switched > 1 and (tmp_path / "stage_01.pt").is_file()
    assert load_checkpoint(tmp_path / "stage_01.pt")["iteration"] == switched - 1  # written when the switch happened
    assert [r["Curriculum/stage"] for r in rows[:switched - 1]] == [0] * (switched - 1)

