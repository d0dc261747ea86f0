"""rsl-rl model classes: categorical distribution, entity-encoder actor, centralised critic.

Multi-agent layout (see ``rsl_env.py``): worlds x agents are flattened into rsl-rl's batch, so one
actor is shared by all agents (parameter sharing) and every row is one agent. With
``network.shared_actor=false`` (SPEC 7's option) every agent has an actor of its own: the rows are routed
by their ``agent_id`` to their agent's weights, so PPO's shuffled minibatches need no ordering.

Action width: rollout storage keeps actions as ``[T, B, env.num_actions]``. The adapter reports
``num_actions = 1`` and the distribution samples one float-coded index per row (``[B, 1]``), so
the stored action is exactly the sampled one (a ``[B, 1]`` index copied into a 40-wide buffer
would broadcast silently). The 40 logits come from ``num_categories``, not from ``output_dim``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn as nn
from rsl_rl.models import MLPModel
from rsl_rl.modules import HiddenState
from rsl_rl.modules.distribution import Distribution
from rsl_rl.utils import unpad_trajectories
from tensordict import TensorDict

from formation.env.config import ConfigError, EnvConfig
from formation.policies.encoder import entity_feature_dim, make_encoder

NUM_ACTIONS = 40


def check_action_space(env_cfg: EnvConfig, who: str) -> None:
    """A one-line ConfigError unless ``env_cfg`` has the learned policies' 40 actions (5 speed levels x 8
    directions): the actor's 40 logits are fixed, and its goal frame rotates by multiples of 45 degrees. With
    more actions the policy ran silently on the first 40 of them (other moves than it learned); with fewer it
    failed mid-episode with "action indices must lie in 0..23", naming no setting."""
    levels, dirs = len(env_cfg.speed_levels), int(env_cfg.num_directions)
    if dirs != 8 or levels * dirs != NUM_ACTIONS:
        raise ConfigError(f"env.num_directions={dirs}, env.speed_levels={list(env_cfg.speed_levels)}: {who} has "
                          f"{NUM_ACTIONS} actions, 5 speed levels x 8 directions; this world has {levels} x {dirs} = "
                          f"{levels * dirs} (a baseline acts by velocity and takes any)")


class _ArgmaxOutput(nn.Module):
    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return logits.argmax(dim=-1, keepdim=True).to(logits.dtype)


class CategoricalDistribution(Distribution):
    """Categorical distribution over ``num_categories`` discrete actions, one per row.

    Samples, means and deterministic outputs are ``[B, 1]`` float tensors holding the action index
    (exact in float32); ``log_prob`` accepts ``[B, 1]`` or ``[B]`` and returns ``[B]``; ``entropy``
    is ``[B]``. Computations are in fp32 even when the model runs under bf16 autocast.
    """

    def __init__(self, output_dim: int, num_categories: int = NUM_ACTIONS, init_gain: float = 0.01) -> None:
        super().__init__(output_dim)
        if output_dim != 1:
            raise ValueError(
                f"CategoricalDistribution stores one index per row: the env must report num_actions=1, "
                f"got {output_dim}"
            )
        self.num_categories = num_categories
        self.init_gain = init_gain
        self._log_p: torch.Tensor | None = None

    def update(self, mlp_output: torch.Tensor) -> None:
        self._log_p = torch.log_softmax(mlp_output.float(), dim=-1)

    def sample(self) -> torch.Tensor:
        assert self._log_p is not None
        # Gumbel-max: argmax(log p + Gumbel noise) ~ Categorical(p)
        u = torch.rand_like(self._log_p).clamp_(1e-12, 1.0 - 1e-7)
        return (self._log_p - torch.log(-torch.log(u))).argmax(dim=-1, keepdim=True).float()

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return mlp_output.argmax(dim=-1, keepdim=True).float()

    def as_deterministic_output_module(self) -> nn.Module:
        return _ArgmaxOutput()

    @property
    def input_dim(self) -> int:
        return self.num_categories

    @property
    def mean(self) -> torch.Tensor:
        """The most likely action (a categorical has no meaningful mean)."""
        assert self._log_p is not None
        return self._log_p.argmax(dim=-1, keepdim=True).float()

    @property
    def std(self) -> torch.Tensor:
        """Stands in for rsl-rl's 'action std' log line: the entropy, ``[B, 1]``."""
        return self.entropy.unsqueeze(-1)

    @property
    def probs(self) -> torch.Tensor:
        assert self._log_p is not None
        return self._log_p.exp()

    @property
    def entropy(self) -> torch.Tensor:
        assert self._log_p is not None
        return -(self._log_p.exp() * self._log_p).sum(dim=-1)

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        assert self._log_p is not None
        return (self._log_p,)

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        assert self._log_p is not None
        idx = outputs.long()
        if idx.dim() == self._log_p.dim() - 1:
            idx = idx.unsqueeze(-1)
        return self._log_p.gather(-1, idx[..., :1]).squeeze(-1)

    def kl_divergence(
        self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        old, new = old_params[0], new_params[0]
        return (old.exp() * (old - new)).sum(dim=-1)

    def init_mlp_weights(self, mlp: nn.Module) -> None:
        # small last layer: near-uniform initial policy (standard for PPO policy heads)
        last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.orthogonal_(last.weight, gain=self.init_gain)
        nn.init.zeros_(last.bias)


def own_features(own: torch.Tensor) -> torch.Tensor:
    """``[g_x, g_y, speed, heading, v_fx, v_fy]`` -> ``[g_x, g_y, v_x, v_y, v_fx, v_fy]``.

    Speed and heading become the velocity vector, which has no wrap-around at +-pi (SPEC 3 allows
    an encoding that avoids it) and is exactly zero when the agent stands still.
    """
    speed, heading = own[..., 2:3], own[..., 3:4]
    return torch.cat(
        [own[..., :2], speed * torch.cos(heading), speed * torch.sin(heading), own[..., 4:]], dim=-1
    )


def goal_octant(own: torch.Tensor) -> torch.Tensor:
    """Index 0..7 of the 45-degree direction nearest to the agent's goal vector (``own[..., :2]``)."""
    ang = torch.atan2(own[..., 1], own[..., 0])
    return torch.round(ang / (math.pi / 4)).long() % 8


def _rotate(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def canonical_own(own: torch.Tensor, frame: str) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Own features in the policy's frame, and the octant ``q`` of that frame (None: world frame).

    ``frame="goal"``: every vector is rotated by ``-q * 45`` degrees, ``q`` the octant of the goal
    direction, so the goal points roughly along +x. Because the 8 action directions are also 45
    degrees apart, the policy's local direction ``d`` is the world direction ``(d + q) % 8``
    exactly (:func:`to_world_actions`): an equivariant re-parametrisation, not an approximation.
    """
    feats = own_features(own)
    if frame != "goal":
        return feats, None
    q = goal_octant(own)
    ang = -q.to(feats.dtype) * (math.pi / 4)
    c, s = torch.cos(ang), torch.sin(ang)
    feats = torch.cat([_rotate(feats[..., 2 * i : 2 * i + 2], c, s) for i in range(3)], dim=-1)
    return feats, q


def canonical_entities(entities: torch.Tensor, q: torch.Tensor | None) -> torch.Tensor:
    """Entity positions and velocities ``[M, K, 4]`` rotated into the frame of octant ``q``."""
    if q is None:
        return entities
    ang = (-q.to(entities.dtype) * (math.pi / 4)).unsqueeze(-1)
    c, s = torch.cos(ang), torch.sin(ang)
    return torch.cat([_rotate(entities[..., :2], c, s), _rotate(entities[..., 2:4], c, s)], dim=-1)


def to_world_actions(local: torch.Tensor, q: torch.Tensor | None, num_directions: int = 8) -> torch.Tensor:
    """Map the policy's action indices (``speed * 8 + local direction``) to the env's world indices."""
    if q is None:
        return local
    local = local.long()
    q = q.reshape(local.shape)
    return (local // num_directions) * num_directions + (local % num_directions + q) % num_directions


def to_local_mask(world_bad: torch.Tensor, q: torch.Tensor | None) -> torch.Tensor:
    """A mask ``[M, A]`` over world action indices, reordered into the policy's local action indices."""
    if q is None:
        return world_bad
    local = torch.arange(world_bad.shape[-1], device=world_bad.device).expand_as(world_bad)
    return world_bad.gather(1, to_world_actions(local, q.reshape(-1, 1).expand_as(world_bad)))


MASKED_LOGIT = -1e9  # finite, so that log-probabilities, entropy and KL of masked rows stay free of NaN


class EntityActor(MLPModel):
    """Decentralised actor: own features + obstacle-encoder latent -> MLP -> 40 logits.

    Observation set (``obs_groups[obs_set]``) must be ``[own, entities, entity_count]`` with shapes
    ``[B, 6]``, ``[B, K, 4]`` and ``[B]`` (or ``[B, 1]``). The MLP is rsl-rl's (FC ``hidden_dims[0]``
    then the other hidden layers, then the logits). Non-recurrent over time: the LSTM runs over the
    entity list of one step only.
    """

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (128, 128, 128),
        activation: str = "relu",
        obs_normalization: bool = True,
        distribution_cfg: dict | None = None,
        encoder: str = "lstm",
        encoder_hidden: int = 128,
        position_scale: float = 6.0,
        velocity_scale: float = 1.0,
        relative_velocity: bool = False,
        bf16: bool = False,
        frame: str = "world",
        approach_features: bool = False,
        shared: bool = True,
        num_agents: int = 1,
    ) -> None:
        if frame not in ("world", "goal"):
            raise ValueError(f"network.frame={frame!r}: expected 'world' or 'goal'")
        groups = list(obs_groups[obs_set])
        if not shared:  # the rows' agent identity comes as a fourth group, read by _agent_index
            if groups[3:] != ["agent_id"] or num_agents < 2:
                raise ValueError(f"separate actors need obs groups [own, entities, entity_count, agent_id] and "
                                 f"num_agents >= 2, got {groups} and num_agents={num_agents}")
            obs_groups = {**obs_groups, obs_set: groups[:3]}
        self.frame = frame
        # plain attributes may be set before nn.Module.__init__; the encoder's width is needed
        # by MLPModel.__init__ (through _get_latent_dim) before the encoder module exists
        self._encoder_dim = encoder_hidden if encoder == "lstm" else entity_feature_dim(approach_features)
        super().__init__(
            obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, distribution_cfg
        )
        self.encoder_kind = encoder
        self.encoder = make_encoder(
            encoder,
            hidden_size=encoder_hidden,
            position_scale=position_scale,
            velocity_scale=velocity_scale,
            relative_velocity=relative_velocity,
            bf16=bf16,
            approach_features=approach_features,
        )
        self.bf16 = bf16
        self.raw_logits: torch.Tensor | None = None  # see masked_logits
        # Separate actors: agent 0's normaliser, encoder and MLP are this module's own (so a shared actor's
        # state dict is agent 0's as it stands), agents 1..N-1 have theirs in ``peers``, each built and
        # initialised as an actor of its own.
        self.peers = nn.ModuleList()
        if not shared:
            kwargs = dict(hidden_dims=hidden_dims, activation=activation, obs_normalization=obs_normalization,
                          distribution_cfg=distribution_cfg, encoder=encoder, encoder_hidden=encoder_hidden,
                          position_scale=position_scale, velocity_scale=velocity_scale,
                          relative_velocity=relative_velocity, bf16=bf16, frame=frame,
                          approach_features=approach_features)
            for _ in range(num_agents - 1):
                peer = EntityActor(obs, obs_groups, obs_set, output_dim, **kwargs)
                self.peers.append(ActorCore(peer.obs_normalizer, peer.encoder, peer.mlp))

    @property
    def shared(self) -> bool:
        return len(self.peers) == 0

    def cores(self) -> list[nn.Module]:
        """Each agent's (obs_normalizer, encoder, mlp) holder: this module alone when the actor is shared."""
        return [self, *self.peers]

    def __getstate__(self) -> dict:
        # copies (the KL anchor's reference is a deepcopy) leave out the last logits, which may carry a graph
        return {**self.__dict__, "raw_logits": None}

    # -- observation handling ---------------------------------------------------------------
    def _get_obs_dim(
        self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str
    ) -> tuple[list[str], int]:
        groups = list(obs_groups[obs_set])
        if len(groups) != 3:
            raise ValueError(f"EntityActor needs obs groups [own, entities, entity_count], got {groups}")
        own, ent = obs[groups[0]], obs[groups[1]]
        if own.dim() != 2 or ent.dim() != 3 or ent.shape[-1] != 4:
            raise ValueError(
                f"EntityActor: expected own [B, 6] and entities [B, K, 4], got {own.shape}, {ent.shape}"
            )
        return groups, own.shape[-1]

    def _get_latent_dim(self) -> int:
        return self.obs_dim + self._encoder_dim

    def latent_from_tensors(
        self, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor, core: nn.Module | None = None
    ) -> torch.Tensor:
        core = self if core is None else core
        feats, q = canonical_own(own, self.frame)
        enc = core.encoder(canonical_entities(entities, q), count, feats[..., 2:4])
        return torch.cat([core.obs_normalizer(feats), enc], dim=-1)

    def get_latent(
        self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: HiddenState = None
    ) -> torch.Tensor:
        if not self.shared:
            raise RuntimeError("separate actors have one latent per agent: use masked_logits or logits")
        g = self.obs_groups
        return self.latent_from_tensors(obs[g[0]], obs[g[1]], obs[g[2]])

    def _agent_index(self, obs: TensorDict) -> torch.Tensor:
        return obs["agent_id"].argmax(dim=-1)

    def _split(self, agent: torch.Tensor | None, rows: int) -> list[tuple[nn.Module, torch.Tensor]]:
        """Each agent's weights with the indices of its rows (separate actors), the agent indices checked."""
        if agent is None:
            raise ValueError("separate actors (network.shared_actor=false) need each row's agent index")
        agent = agent.reshape(-1).long()
        if agent.numel() != rows or bool(((agent < 0) | (agent >= len(self.cores()))).any()):
            raise ValueError(f"agent indices must be one per row in 0..{len(self.cores()) - 1}, got "
                             f"{agent.numel()} for {rows} rows with values {sorted(set(agent.tolist()))[:8]}")
        return [(core, (agent == k).nonzero().squeeze(-1)) for k, core in enumerate(self.cores())]

    def _routed(self, agent: torch.Tensor | None, rows: int,
                run: Callable[[nn.Module, torch.Tensor | None], torch.Tensor]) -> torch.Tensor:
        """``run(core, index)`` for each agent's rows (``index`` None: all rows, the shared actor), put back in
        row order."""
        if self.shared:
            return run(self, None)
        out: torch.Tensor | None = None
        for core, index in self._split(agent, rows):
            part = run(core, index)
            if out is None:
                out = part.new_zeros(rows, *part.shape[1:])
            out = out.index_copy(0, index, part)
        assert out is not None
        return out

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: HiddenState = None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        """rsl-rl's MLPModel.forward, plus MAPPO's available actions: where the observation carries
        ``unavailable`` (bool ``[B, 40]``, local action order; the env adapter adds it for a method with
        action masks), those logits are pushed to MASKED_LOGIT before sampling, log-probabilities and entropy."""
        if masks is not None:  # as MLPModel.forward: padded trajectories, but this actor is not recurrent
            obs = unpad_trajectories(obs, masks)
        logits = self.masked_logits(obs)
        if stochastic_output:
            self.distribution.update(logits)
            return self.distribution.sample()
        return self.distribution.deterministic_output(logits)

    def masked_logits(self, obs: TensorDict) -> torch.Tensor:
        """The 40 logits of each row, unavailable actions (if the observation marks them) at MASKED_LOGIT.
        The logits before the mask stay in ``raw_logits`` (the last call's, with their graph): the shield loss of
        a policy trained behind its masks reads them (formation.policies.ppo.ActorAuxLoss)."""
        g = self.obs_groups
        logits = self.logits(obs[g[0]], obs[g[1]], obs[g[2]], None if self.shared else self._agent_index(obs))
        self.raw_logits = logits
        if "unavailable" in obs.keys():
            logits = logits.masked_fill(obs["unavailable"], MASKED_LOGIT)
        return logits

    def logits(self, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor,
               agent: torch.Tensor | None = None) -> torch.Tensor:
        """Raw 40 logits for rows of (own ``[M, 6]``, entities ``[M, K, 4]``, count ``[M]``); separate actors
        also need each row's agent index ``agent`` ``[M]`` (a shared actor ignores it)."""
        def run(core: nn.Module, i: torch.Tensor | None) -> torch.Tensor:
            rows = (own, entities, count) if i is None else (own[i], entities[i], count[i])
            return core.mlp(self.latent_from_tensors(*rows, core=core)).float()

        return self._routed(agent, own.shape[0], run)

    def update_normalization(self, obs: TensorDict) -> None:
        self.normalize_rows(obs[self.obs_groups[0]], None if self.shared else self._agent_index(obs))

    def normalize_rows(self, own: torch.Tensor, agent: torch.Tensor | None = None) -> None:
        """Move the own-feature normaliser(s) with rows of ``own`` (separate actors: each agent's with its rows)."""
        if not self.obs_normalization:
            return
        feats = canonical_own(own, self.frame)[0]
        if self.shared:
            self.obs_normalizer.update(feats)  # type: ignore[operator]
            return
        for core, index in self._split(agent, feats.shape[0]):
            core.obs_normalizer.update(feats[index])  # type: ignore[operator]

    def as_jit(self) -> nn.Module:
        return ExportedActor(self)

    def as_onnx(self) -> nn.Module:
        return ExportedActor(self)


class ActorCore(nn.Module):
    """One agent's weights of a separate-actor :class:`EntityActor` (the parts it computes its logits with)."""

    def __init__(self, obs_normalizer: nn.Module, encoder: nn.Module, mlp: nn.Module) -> None:
        super().__init__()
        self.obs_normalizer, self.encoder, self.mlp = obs_normalizer, encoder, mlp


class ExportedActor(nn.Module):
    """Self-contained greedy actor ``(own [M,6], entities [M,K,4], count [M]) -> world action [M]``; separate
    actors take each row's agent index ``agent`` ``[M]`` as a fourth input.

    Unlike rsl-rl's built-in export (which copies only the MLP), this carries the encoder too.
    Padding is not trimmed (static shapes), which gives identical outputs by construction. Separate actors
    run every agent's network on every row and keep each row's own agent's logits: a graph without
    data-dependent shapes (ONNX, TorchScript), at N times one network's arithmetic (1.65 times its latency
    with onnxruntime at batch 1, docs/deployment.md).
    """

    def __init__(self, actor: EntityActor) -> None:
        super().__init__()
        import copy

        def frozen(core: nn.Module) -> ActorCore:
            encoder = copy.deepcopy(core.encoder)
            if hasattr(encoder, "trim_padding"):
                encoder.trim_padding = False
            if hasattr(encoder, "bf16"):
                encoder.bf16 = False
            return ActorCore(copy.deepcopy(core.obs_normalizer), encoder, copy.deepcopy(core.mlp))

        first = frozen(actor)
        self.obs_normalizer, self.encoder, self.mlp = first.obs_normalizer, first.encoder, first.mlp
        self.peers = nn.ModuleList(frozen(p) for p in actor.peers)
        self.frame = actor.frame

    @property
    def shared(self) -> bool:
        return len(self.peers) == 0

    def local_logits(self, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor,
                     agent: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The logits in the policy's own action order, and the goal octant ``q`` (None: world frame)."""
        feats, q = canonical_own(own, self.frame)
        ents = canonical_entities(entities, q)
        out = []
        for core in (self, *self.peers):
            enc = core.encoder(ents, count, feats[..., 2:4])
            out.append(core.mlp(torch.cat([core.obs_normalizer(feats), enc], dim=-1)).float())
        if len(out) == 1:
            return out[0], q
        assert agent is not None, "separate actors need each row's agent index"
        index = agent.long().reshape(1, -1, 1).expand(1, own.shape[0], out[0].shape[-1])
        return torch.stack(out).gather(0, index).squeeze(0), q

    def forward(self, own: torch.Tensor, entities: torch.Tensor, count: torch.Tensor,
                agent: torch.Tensor | None = None) -> torch.Tensor:
        local, q = self.local_logits(own, entities, count, agent)
        return to_world_actions(local.argmax(dim=-1), q)


class CentralCritic(MLPModel):
    """Centralised critic over ``[state, agent one-hot]``, optionally with PopArt value normalisation.

    With ``value_norm`` the MLP predicts a normalised value and ``forward`` returns
    ``mlp * std + mean``. :meth:`update_value_stats` moves the running statistics of the returns and
    rescales the last layer so that the returned values are unchanged (PopArt, van Hasselt et al.
    2016); :class:`formation.policies.ppo.FormationPPO` scales the value loss by ``1/std^2`` so it is
    the loss of the normalised head.
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (128, 128),
        activation: str = "relu",
        obs_normalization: bool = True,
        distribution_cfg: dict | None = None,
        value_norm: bool = False,
        value_norm_beta: float = 0.995,
    ) -> None:
        super().__init__(
            obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, distribution_cfg
        )
        self.value_norm = value_norm
        self.value_norm_beta = value_norm_beta
        self.register_buffer("v_mean", torch.zeros(1))
        self.register_buffer("v_sq", torch.ones(1))
        self.register_buffer("v_count", torch.zeros(1))

    @property
    def v_std(self) -> torch.Tensor:
        return (self.v_sq - self.v_mean.square()).clamp(min=1e-4).sqrt()

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: HiddenState = None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        out = super().forward(obs, masks, hidden_state, stochastic_output).float()
        if self.value_norm:
            out = out * self.v_std + self.v_mean
        return out

    @torch.no_grad()
    def update_value_stats(self, returns: torch.Tensor) -> None:
        """Move the return statistics (debiased EMA) and rescale the head to preserve outputs."""
        if not self.value_norm:
            return
        old_mean, old_std = self.v_mean.clone(), self.v_std.clone()
        r = returns.float().reshape(-1)
        b = self.value_norm_beta
        self.v_count.mul_(b).add_(1.0 - b)
        w = (1.0 - b) / self.v_count  # debiased weight: the first update takes the batch statistics
        self.v_mean.mul_(1 - w).add_(w * r.mean())
        self.v_sq.mul_(1 - w).add_(w * r.square().mean())
        new_mean, new_std = self.v_mean, self.v_std
        last = [m for m in self.mlp.modules() if isinstance(m, nn.Linear)][-1]
        last.weight.mul_(old_std / new_std)
        last.bias.mul_(old_std).add_(old_mean - new_mean).div_(new_std)


def network_spec(network: dict, num_agents: int, max_entities: int) -> dict:
    """The sizes that make a checkpoint loadable (stored in it and compared on load)."""
    shared = network.get("shared_actor", True)
    if not isinstance(shared, bool):
        raise ValueError(f"network.shared_actor={shared!r}: expected true (one actor for all agents) or false "
                         "(one actor per agent)")
    return {
        "shared_actor": shared,
        "encoder": str(network["encoder"]),
        "encoder_hidden": int(network["encoder_hidden"]),
        "hidden_dims": [int(h) for h in network["hidden_dims"]],
        "critic_hidden_dims": [int(h) for h in network["critic_hidden_dims"]],
        "activation": str(network.get("activation", "relu")),
        "relative_velocity": bool(network.get("relative_velocity", False)),
        "approach_features": bool(network.get("approach_features", False)),
        "frame": str(network.get("frame", "world")),
        "num_agents": int(num_agents),
        "max_entities": int(max_entities),
    }


def dummy_obs(num_agents: int, max_entities: int, rows: int = 2) -> TensorDict:
    """A TensorDict with the adapter's groups and shapes (to build models without an env)."""
    state_dim = num_agents * (6 + 4 * max_entities)
    return TensorDict(
        {
            "own": torch.zeros(rows, 6),
            "entities": torch.zeros(rows, max_entities, 4),
            "entity_count": torch.zeros(rows, dtype=torch.long),
            "state": torch.zeros(rows, state_dim),
            "agent_id": torch.zeros(rows, num_agents),
        },
        batch_size=[rows],
    )


ACTOR_GROUPS = ["own", "entities", "entity_count"]
CRITIC_GROUPS = ["state", "agent_id"]


def actor_groups(network: dict) -> list[str]:
    """The actor's observation groups: separate actors also read the row's agent identity."""
    return ACTOR_GROUPS + ([] if network.get("shared_actor", True) else ["agent_id"])


def actor_cfg(network: dict, bf16: bool | None = None, num_agents: int | None = None) -> dict:
    """rsl-rl ``actor`` config dict for a network spec (separate actors: ``num_agents`` of them, by default the
    spec's own ``num_agents``)."""
    shared = bool(network.get("shared_actor", True))
    return {
        "class_name": "formation.policies.models:EntityActor",
        "shared": shared,
        "num_agents": int(num_agents or network.get("num_agents") or 1),
        "hidden_dims": list(network["hidden_dims"]),
        "activation": network.get("activation", "relu"),
        "obs_normalization": True,
        "encoder": network["encoder"],
        "encoder_hidden": int(network["encoder_hidden"]),
        "relative_velocity": bool(network.get("relative_velocity", False)),
        "approach_features": bool(network.get("approach_features", False)),
        "frame": str(network.get("frame", "world")),
        "bf16": bool(network.get("bf16", False)) if bf16 is None else bf16,
        "distribution_cfg": {
            "class_name": "formation.policies.models:CategoricalDistribution",
            "num_categories": NUM_ACTIONS,
        },
    }


def critic_cfg(network: dict, value_norm: bool) -> dict:
    return {
        "class_name": "formation.policies.models:CentralCritic",
        "hidden_dims": list(network["critic_hidden_dims"]),
        "activation": network.get("activation", "relu"),
        "obs_normalization": True,
        "value_norm": bool(value_norm),
    }


def build_actor(spec: dict, bf16: bool = False) -> EntityActor:
    """Construct an actor from a stored :func:`network_spec` (no environment needed)."""
    obs = dummy_obs(spec["num_agents"], spec["max_entities"])
    cfg = actor_cfg(spec, bf16=bf16)
    cfg.pop("class_name")
    return EntityActor(obs, {"actor": actor_groups(spec)}, "actor", 1, **cfg)


def separate_actor_state(state: dict[str, torch.Tensor], num_agents: int) -> dict[str, torch.Tensor]:
    """A shared actor's state dict copied into every agent's weights of a separate-actor actor for ``num_agents``
    agents: the same policy for every agent to start from, which training then lets each agent specialise."""
    parts = ("obs_normalizer.", "encoder.", "mlp.")
    peers = {f"peers.{k}.{key}": value.clone() for k in range(num_agents - 1) for key, value in state.items()
             if key.startswith(parts)}
    return {**state, **peers}


def widen_actor_state(state: dict[str, torch.Tensor], actor: EntityActor) -> dict[str, torch.Tensor]:
    """An actor state dict fitted to a wider ``actor`` that computes exactly the same policy.

    Two kinds of growth, alone or together: more inputs (``approach_features``: two features appended to each
    entity, and to mappo's latent) and more units (a larger ``encoder_hidden`` or ``hidden_dims`` with the
    same number of layers). Every old unit keeps its weights and ignores whatever is new (zero columns);
    every new unit keeps ``actor``'s random initialisation and its output enters the next layer through zero
    columns. The old function is computed exactly, and the gradient reaches the new units from the first
    step (through their outgoing weights), so training can use the new capacity. The LSTM's four gates are
    widened block by block; the feature scale is the new actor's.
    """
    target = actor.state_dict()
    if set(state) != set(target):  # another encoder or another number of layers: nothing to widen
        diff = sorted(set(state) ^ set(target))
        raise ValueError(f"cannot widen the actor: the layers differ ({', '.join(diff)})")
    out = {}
    for key, want in target.items():
        have = state[key]
        if have.shape == want.shape:
            out[key] = have
        elif key.endswith("features.scale"):
            out[key] = want
        elif have.dim() == want.dim() and all(h <= w for h, w in zip(have.shape, want.shape, strict=True)):
            gates = 4 if ".encoder.lstm." in f".{key}" else 1  # nn.LSTM stacks the i, f, g, o blocks
            if have.shape[0] % gates or want.shape[0] % gates:
                raise ValueError(f"cannot widen {key}: {tuple(have.shape)} -> {tuple(want.shape)}")
            old = have.reshape(gates, have.shape[0] // gates, *have.shape[1:])
            grown = want.detach().clone().reshape(gates, want.shape[0] // gates, *want.shape[1:])
            if have.dim() == 2:
                grown[:, : old.shape[1], old.shape[2] :] = 0.0  # old units ignore the new inputs
            grown[(slice(None), *(slice(0, n) for n in old.shape[1:]))] = old
            out[key] = grown.reshape(want.shape)
        else:
            raise ValueError(f"cannot widen {key}: {tuple(have.shape)} -> {tuple(want.shape)}")
    return out
