"""Evaluation-time wrapper of a trained actor (a :class:`formation.policies.Policy`)."""

from __future__ import annotations

import warnings
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from formation.env.masks import TERMINAL_SETTINGS, CollisionShield, EdgeMask, TerminalApproach, unavailable_moves
from formation.policies.base import Policy
from formation.policies.checkpoint import check_network, read_checkpoint
from formation.policies.models import (
    EntityActor,
    ExportedActor,
    build_actor,
    canonical_own,
    check_action_space,
    to_local_mask,
    to_world_actions,
)


def agent_rows(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The actor's inputs, one row per agent (``[B*N, ...]``, views): own features, entities, entity count."""
    b, n = obs["own"].shape[:2]
    ent = obs["entities"]
    return (obs["own"].reshape(b * n, -1).float(), ent.reshape(b * n, ent.shape[-2], 4).float(),
            obs["entity_count"].reshape(b * n).long())


def agent_index(obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Each row's agent index ``[B*N]`` in :func:`agent_rows`' order (``b * N + i`` is agent ``i``)."""
    b, n = obs["own"].shape[:2]
    return torch.arange(n, device=obs["own"].device).repeat(b)


class LearnedPolicy(Policy):
    """Decentralised learned policy: every agent runs the actor on its own observation (the shared one, or with
    ``network.shared_actor=false`` its own, picked by its index in the team).

    ``act`` returns a LongTensor ``[B, N]`` of action indices: the argmax of the logits by default
    (``greedy=True``), or a sample from the categorical distribution. With ``edge_mask`` the moves that
    would leave the field are removed first (:class:`EdgeMask`), with ``shield`` those that would run into a
    sensed agent or obstacle within its horizon (:class:`CollisionShield`). With ``terminal``, an agent
    within its radius of the slot takes the available move that ends nearest the slot instead
    (:class:`TerminalApproach`; greedy or not).
    """

    def __init__(
        self,
        actor: EntityActor,
        greedy: bool = True,
        name: str = "learned",
        generator: torch.Generator | None = None,
        edge_mask: EdgeMask | None = None,
        shield: CollisionShield | None = None,
        terminal: TerminalApproach | None = None,
    ) -> None:
        self.actor = actor.eval()
        self.greedy = greedy
        self.name = name
        self.generator = generator
        self.edge_mask = edge_mask
        self.shield = shield
        self.terminal = terminal

    def _decide(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """:meth:`decide` with the mask in world action order."""
        b, n = obs["own"].shape[:2]
        own_rows, ent_rows, count_rows = agent_rows(obs)
        logits = self.actor.logits(own_rows, ent_rows, count_rows, agent_index(obs))
        _, q = canonical_own(own_rows, self.actor.frame)
        if self.edge_mask is None and self.shield is None:
            return logits, None, q
        if "entity_kind" not in obs:
            raise KeyError("the action masks need the observation's entity_kind (which sensed entities are what)")
        world_bad = unavailable_moves(ent_rows, obs["entity_kind"].reshape(b * n, -1), self.edge_mask, self.shield)
        return logits, world_bad, q

    @torch.inference_mode()
    def decide(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Per agent row (``[B*N]``): the actor's logits in its local action order, the local mask of the
        unavailable moves (None without masks), and the goal octant that maps local to world (or None)."""
        logits, world_bad, q = self._decide(obs)
        return logits, None if world_bad is None else to_local_mask(world_bad, q), q

    @torch.inference_mode()
    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        b, n = obs["own"].shape[:2]
        logits, world_bad, q = self._decide(obs)
        if world_bad is not None:
            logits = logits.masked_fill(to_local_mask(world_bad, q), -torch.inf)
        if self.greedy:
            a = logits.argmax(dim=-1)
        else:
            a = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.generator).squeeze(-1)
        a = to_world_actions(a, q)
        if self.terminal is not None:  # own: slot - position, speed, heading, consensus velocity (world axes)
            own = obs["own"].reshape(b * n, -1)
            a = self.terminal.choose(a, own[:, :2], world_bad, own[:, 4:6])
        return a.view(b, n)

    def seed(self, seed: int) -> None:
        """Sampled actions (``greedy=False``) come from a generator seeded here, so a sampled evaluation repeats
        (for the same batch of worlds: the draws follow the rows of the batch); greedy ones draw nothing."""
        if not self.greedy:
            device = next(self.actor.parameters()).device
            self.generator = torch.Generator(device=device).manual_seed(seed)

    def reset(self, done_mask: torch.Tensor | None = None) -> None:
        """The actor is memoryless across steps: nothing to reset."""

    def export(self, path: str | Path) -> Path:
        """TorchScript file of the full greedy actor (encoder included): ``(own, entities, count) -> [M]``
        (separate actors: ``(own, entities, count, agent)``)."""
        k = 4
        example: tuple[torch.Tensor, ...] = (torch.zeros(2, 6), torch.zeros(2, k, 4), torch.tensor([0, 2]))
        if not self.actor.shared:
            example = (*example, torch.tensor([0, 1]))
        with warnings.catch_warnings():  # nn.LSTM's shape checks warn under tracing; shapes stay dynamic
            warnings.simplefilter("ignore")
            module = torch.jit.trace(ExportedActor(self.actor).eval(), example)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        module.save(str(path))
        return path


REPO_ROOT = Path(__file__).resolve().parents[2]


def terminal_for_method(method: Mapping[str, Any], env_cfg: Any) -> TerminalApproach | None:
    """The terminal approach a learned method's config asks for (``terminal_radius``, and
    ``terminal_consensus_max``; null or absent: off)."""
    radius, consensus = (method.get(k) for k in TERMINAL_SETTINGS)
    if radius is None:  # off: only the waiting is checked (refused without a radius), no environment needed
        return TerminalApproach.from_settings(None, 0.0, 0.0, None, consensus, "method.")
    if env_cfg is None:
        raise ValueError(f"method {method.get('name')}: the terminal approach needs the environment config (action "
                         "table, dt)")
    return TerminalApproach.from_settings(env_cfg.action_table(), env_cfg.dt, env_cfg.max_speed, radius, consensus,
                                          "method.")


def masks_for_method(method: Mapping[str, Any], env_cfg: Any) -> tuple[EdgeMask | None, CollisionShield | None]:
    """The action masks a learned method's config asks for (``edge_mask``, ``shield`` and their settings)."""
    edge = shield = None
    if not (method.get("edge_mask") or method.get("shield")):
        return None, None
    if env_cfg is None:
        raise ValueError(f"method {method.get('name')}: the action masks need the environment config (action table, "
                         "dt, radii)")
    if method.get("edge_mask") and not env_cfg.sense_walls:
        raise ValueError("method.edge_mask=true needs env.sense_walls=true: the mask finds the edge "
                         "through the sensed wall entities")
    try:  # the masks check their own settings; the config's keys are method.<key>
        if method.get("edge_mask"):
            edge = EdgeMask.for_env(env_cfg, method.get("edge_margin", EdgeMask.DEFAULT_MARGIN))
        if method.get("shield"):
            shield = CollisionShield.for_env(env_cfg, method.get("shield_horizon", CollisionShield.DEFAULT_HORIZON),
                                             method.get("shield_margin", CollisionShield.DEFAULT_MARGIN),
                                             method.get("shield_moving_horizon"), method.get("shield_moving_min_speed"))
    except ValueError as err:
        raise ValueError(f"method.{err}") from None
    return edge, shield


def load_learned_policy(
    source: str | Path | DictConfig,
    env_cfg: Any = None,
    greedy: bool | None = None,
    device: str = "cpu",
    given: Collection[str] | None = None,
) -> LearnedPolicy:
    """Load a trained actor from a checkpoint path, or from the Hydra config of a learned method.

    With a config: ``eval.checkpoint`` if set, else the method's checkpoint for env_cfg's scenario
    (``method.per_scenario.<scenario>.checkpoint``, e.g. a policy fine-tuned for the arena), else its shipped
    ``method.checkpoint`` (relative paths are taken from the repository root); ``eval.greedy`` picks argmax or sampling;
    the checkpoint's encoder must match ``method.encoder``. ``given``: the method keys the user set for this
    config, which win over its per-scenario values (None: the run's command line, for the run's own method).
    """
    expect: dict[str, Any] = {}
    name = None
    edge_mask = shield = terminal = None
    if isinstance(source, DictConfig):
        cfg = source
        from formation.methods import method_keys_given, scenario_params

        method = scenario_params(OmegaConf.to_container(cfg.method, resolve=True), getattr(env_cfg, "scenario", ""),
                                 method_keys_given() if given is None else given)
        path = OmegaConf.select(cfg, "eval.checkpoint") or method.get("checkpoint")
        if not path:
            raise FileNotFoundError(
                f"method {cfg.method.name} has no checkpoint: train one (python run.py mode=train "
                f"method={cfg.method.name}) or pass eval.checkpoint=<path>"
            )
        path = Path(str(path))
        if not path.is_absolute() and not path.exists():
            path = REPO_ROOT / path
        if greedy is None:
            greedy = bool(OmegaConf.select(cfg, "eval.greedy", default=True))
        edge_mask, shield = masks_for_method(method, env_cfg)
        terminal = terminal_for_method(method, env_cfg)
        enc = OmegaConf.select(cfg, "method.encoder")
        if enc is not None:
            expect["encoder"] = str(enc)
        name = str(cfg.method.name)
    else:
        path = Path(source)
    if env_cfg is not None:  # before the checkpoint is read: its 40 logits fit no other action space
        check_action_space(env_cfg, f"{name or 'a learned policy'} ({path})")
    ckpt, digest = read_checkpoint(path, map_location=device)
    spec = dict(ckpt["network"])
    if expect:
        check_network(ckpt, {**spec, **expect}, path, keys=tuple(expect))
    actor = build_actor(spec)
    actor.load_state_dict(ckpt["actor_state_dict"])
    actor.to(device)
    policy = LearnedPolicy(
        actor, greedy=True if greedy is None else greedy, name=name or str(ckpt.get("method")),
        edge_mask=edge_mask, shield=shield, terminal=terminal,
    )
    policy.max_entities = int(spec["max_entities"])  # evaluation gives the policy the K it was trained with
    policy.trained_agents = int(spec.get("num_agents", 3))  # the N of its training worlds (3: before it was kept)
    # the commands that made these weights (a distillation's own, not its teacher's; a training run's first and
    # its resumes), for results.json: a run's reward or env overrides live in them, not in the evaluation's
    made = ckpt.get("distill") if (ckpt.get("distill") or {}).get("command") else ckpt
    made_by = [c for c in (made.get("command"), *made.get("resume_commands", [])) if c]
    policy.made_by = " ; then ".join(map(str, made_by)) or None
    # which weights these are: last.pt is rewritten while a run trains on, and a resume after a hard kill replays
    # iterations, so the path alone does not name them
    policy.checkpoint_sha256 = digest
    policy.network = spec  # the checkpoint's own network block (mode=export's policy.json)
    policy.checkpoint_iteration = int(ckpt["iteration"]) if isinstance(ckpt.get("iteration"), int) else None
    try:  # provenance for results.json and the robustness tables
        policy.checkpoint = str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:  # outside the repository: absolute, since a relative path would be read from its root
        policy.checkpoint = str(Path(path).resolve())
    return policy
