"""Warm start: behaviour cloning of the actor on ORCA-F demonstrations (the CADRL/CrowdNav recipe).

The expert drives the training environment (same observations, same K) across the curriculum's
densities; its continuous velocity is mapped to the nearest of the 40 discrete actions, expressed
in the actor's frame, and the actor is fitted by cross-entropy. PPO then fine-tunes it; during the
first ``critic_warmup`` PPO iterations only the critic learns (the actor is restored after each
update) so that a random critic's advantages do not erase the cloned behaviour.
"""

from __future__ import annotations

import time
from typing import Any

import torch
import torch.nn.functional as F

from formation.policies.learned import agent_index
from formation.policies.models import EntityActor, goal_octant


def nearest_action(vel: torch.Tensor, action_table: torch.Tensor) -> torch.Tensor:
    """World-frame action index ``[...]`` whose velocity is nearest to ``vel [..., 2]``."""
    d = (vel.unsqueeze(-2) - action_table).norm(dim=-1)
    return d.argmin(dim=-1)


def to_local_actions(world: torch.Tensor, q: torch.Tensor | None, num_directions: int = 8) -> torch.Tensor:
    """Inverse of :func:`formation.policies.models.to_world_actions`."""
    speed = world // num_directions
    if q is not None:
        q = q.reshape(world.shape)
        world = speed * num_directions + (world % num_directions - q) % num_directions
    # the 8 zero-speed actions are the same command: one label for all of them
    return torch.where(speed == 0, torch.zeros_like(world), world)


@torch.no_grad()
def collect_demonstrations(
    env: Any, expert: Any, steps: int, stages: list[tuple[int, int]], frame: str, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Run ``expert`` for ``steps`` steps, each world at a random curriculum stage; returns rows."""
    gen = torch.Generator().manual_seed(seed)
    table = torch.tensor(stages, dtype=torch.long)
    pick = torch.randint(0, len(stages), (env.num_envs,), generator=gen)
    env.set_obstacle_counts(table[pick, 0], table[pick, 1])
    obs, _ = env.reset(seed=env.seed + 7919)  # the env's own (training) episode seeds, never evaluation's
    own_l, ent_l, cnt_l, lab_l, agent_l = [], [], [], [], []
    successes = episodes = 0
    for _ in range(steps):
        vel = expert.act(obs)
        world = nearest_action(vel, env.action_table)  # [B, N]
        own = obs["own"].reshape(-1, 6)
        q = goal_octant(own) if frame == "goal" else None
        own_l.append(own.clone())
        ent_l.append(obs["entities"].reshape(own.shape[0], -1, 4).clone())
        cnt_l.append(obs["entity_count"].reshape(-1).clone())
        lab_l.append(to_local_actions(world.reshape(-1), q))
        agent_l.append(agent_index(obs))
        obs, _, _, _, info = env.step(world)  # the expert's discretised action drives the world
        done = info["done"]
        if bool(done.any()):
            episodes += int(done.sum())
            successes += int(info["episode"]["success"][done].sum())
    return {
        "own": torch.cat(own_l),
        "entities": torch.cat(ent_l),
        "entity_count": torch.cat(cnt_l),
        "action": torch.cat(lab_l),
        "agent": torch.cat(agent_l),
        "expert_success": torch.tensor(successes / max(episodes, 1)),
        "expert_episodes": torch.tensor(episodes),
    }


def behaviour_clone(
    actor: EntityActor,
    data: dict[str, torch.Tensor],
    epochs: int = 8,
    batch_size: int = 4096,
    lr: float = 1e-3,
    seed: int = 0,
) -> dict[str, float]:
    """Fit the actor's logits to the demonstrated actions (cross-entropy); returns final metrics."""
    gen = torch.Generator().manual_seed(seed)
    n = data["action"].shape[0]
    actor.train()
    actor.normalize_rows(data["own"], data["agent"])
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    t0 = time.time()
    loss_v = acc = 0.0
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        tot_loss = tot_acc = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            logits = actor.logits(data["own"][idx], data["entities"][idx], data["entity_count"][idx],
                                  data["agent"][idx])
            target = data["action"][idx]
            loss = F.cross_entropy(logits, target)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            opt.step()
            tot_loss += float(loss.detach()) * idx.numel()
            tot_acc += float((logits.argmax(-1) == target).float().sum())
        loss_v, acc = tot_loss / n, tot_acc / n
    return {"bc_loss": loss_v, "bc_accuracy": acc, "bc_rows": float(n), "bc_seconds": time.time() - t0}
