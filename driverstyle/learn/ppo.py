"""PPO (Schulman et al. 2017), compact: the policy optimiser of GAIL and InfoGAIL.

Written here rather than taken from stable-baselines3 because the policy must stay a
driverstyle network (a BC-initialised :class:`~driverstyle.learn.model.TargetPolicy` or
:class:`~driverstyle.learn.model.StylePolicy` that the model file, ``drive`` and ``evaluate`` use
unchanged), its Gaussian is over the normalised acceleration with a state-dependent σ, and the
rewards come from a discriminator after each rollout; SB3's policies, buffers and reward flow
would each need adapting. The update follows cleanrl's ``ppo_continuous_action.py``: GAE(λ),
the clipped surrogate, a value loss, per-minibatch advantage normalisation, global gradient
clipping, and an early stop of the epoch loop on an approximate KL above ``target_kl``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from driverstyle.learn.model import mlp

_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """PPO hyper-parameters (cleanrl's defaults for continuous control, a gentler actor step
    so that the BC initialisation is refined rather than forgotten)."""

    gamma: float = 0.99  # discount per step (0.1 s: a horizon of ~10 s)
    gae_lambda: float = 0.95
    clip: float = 0.2  # ε of the clipped surrogate
    epochs: int = 5  # passes over each rollout
    minibatch: int = 250  # steps per gradient step
    actor_lr: float = 1e-4  # Adam
    critic_lr: float = 3e-4  # Adam
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    target_kl: float = 0.02  # stop the epochs of one update beyond this approximate KL (nats)


class Critic(nn.Module):
    """V(s[, c]): tanh MLP on the normalised observation (and the one-hot code)."""

    def __init__(self, n_inputs: int, sizes: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.net = mlp(n_inputs, (*sizes, 1), activate_last=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return -0.5 * ((x - mean) * torch.exp(-log_std)) ** 2 - log_std - 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True, kw_only=True, eq=False)
class Rollout:
    """One batch of whole episodes, one entry per step (tensors of the same length n)."""

    inputs: torch.Tensor  # (n, k) what actor and critic see: normalised obs [, one-hot code]
    actions: torch.Tensor  # (n,) sampled normalised accelerations
    log_probs: torch.Tensor  # (n,) under the policy that sampled them
    values: torch.Tensor  # (n,) V(s_t) when sampled
    next_values: torch.Tensor  # (n,) V(s_t+1); 0 after a collision (terminal), V(last obs) at truncation
    episode_end: torch.Tensor  # (n,) bool, the last step of an episode


def advantages(rollout: Rollout, rewards: torch.Tensor, config: PPOConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(λ) advantages and the value targets (advantage + value)."""
    delta = rewards + config.gamma * rollout.next_values - rollout.values
    adv = torch.zeros_like(rewards)
    running = torch.zeros(())
    for t in range(len(rewards) - 1, -1, -1):
        running = delta[t] + config.gamma * config.gae_lambda * running * (~rollout.episode_end[t])
        adv[t] = running
    return adv, adv + rollout.values


class PPO:
    """Clipped-surrogate updates of ``actor`` (inputs → normalised (mean, log_std)) and ``critic``."""

    def __init__(self, *, actor: nn.Module, critic: Critic, config: PPOConfig, generator: torch.Generator):
        self.actor, self.critic, self.config, self.generator = actor, critic, config, generator
        self.optimiser = torch.optim.Adam(
            [{"params": [p for p in actor.parameters() if p.requires_grad], "lr": config.actor_lr},
             {"params": critic.parameters(), "lr": config.critic_lr}], eps=1e-5
        )

    def _minibatches(self, n: int) -> list[torch.Tensor]:
        """A fresh random split of n steps; a remainder under half a minibatch joins the one
        before (a rollout cut short by a collision is not a multiple of the size), so no step
        rests on a handful of samples."""
        chunks = list(torch.randperm(n, generator=self.generator).split(self.config.minibatch))
        if len(chunks) > 1 and 2 * len(chunks[-1]) < self.config.minibatch:
            chunks[-2:] = [torch.cat(chunks[-2:])]
        return chunks

    def update(self, rollout: Rollout, rewards: torch.Tensor, *, train_actor: bool = True) -> dict[str, float]:
        """PPO epochs over one rollout; ``train_actor`` False fits the critic only (a warm-up for
        a critic that starts from nothing next to a BC-trained actor)."""
        cfg = self.config
        adv, returns = advantages(rollout, rewards, cfg)
        n = len(rewards)
        stats = {"approx_kl": 0.0, "clip_fraction": 0.0, "value_loss": 0.0, "epochs": 0}
        for _ in range(cfg.epochs):
            kls = []
            for idx in self._minibatches(n):
                mean, log_std = self.actor(rollout.inputs[idx])
                log_ratio = gaussian_log_prob(mean, log_std, rollout.actions[idx]) - rollout.log_probs[idx]
                ratio = log_ratio.exp()
                a = adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8) if len(a) > 1 else a
                policy_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                value_loss = 0.5 * ((self.critic(rollout.inputs[idx]) - returns[idx]) ** 2).mean()
                entropy = (log_std + _HALF_LOG_2PI_E).mean()
                loss = value_loss + (policy_loss - cfg.entropy_coef * entropy if train_actor else 0.0)
                self.optimiser.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_([p for g in self.optimiser.param_groups for p in g["params"]], cfg.max_grad_norm)
                self.optimiser.step()
                with torch.no_grad():
                    kls.append(((ratio - 1) - log_ratio).mean())  # the k3 estimator, always ≥ 0
                    stats["clip_fraction"] = float(((ratio - 1).abs() > cfg.clip).float().mean())
                stats["value_loss"] = float(value_loss.detach())
            stats["epochs"] += 1
            stats["approx_kl"] = float(torch.stack(kls).mean())
            if train_actor and stats["approx_kl"] > cfg.target_kl:
                break
        return stats
