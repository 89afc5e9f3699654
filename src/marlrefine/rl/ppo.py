"""The one clipped-surrogate PPO update every trainer uses (paper Eq. 2).

MAPPO, the sub-policy, the Type-1 update of π_old (Alg. 2: the behaviour
log-probs are π_sub's, so the ratio is π_old/π_sub, Eq. 4; only samples with
positive advantage), Policy B (advantage fixed to 1) and Type-2 training
(Alg. 3) all call :func:`ppo_update` with different :class:`Samples` and
:class:`PPOConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from marlrefine.rl.networks import Critic, Policy


@dataclass(frozen=True)
class PPOConfig:
    lr: float = 2.5e-4
    epochs: int = 10
    minibatch_size: int = 64
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    normalize_advantage: bool = True
    clip_value: bool = False
    per_agent_clip: bool = False  # clip ε/M per agent: sufficient for the centralised trust region (paper §4)


@dataclass
class Samples:
    """Flat per-agent samples (N rows). ``behaviour_log_prob`` is the ratio's denominator."""

    features: torch.Tensor  # (N, D_actor)
    actions: torch.Tensor  # (N,) or (N, A)
    behaviour_log_prob: torch.Tensor  # (N,)
    advantages: torch.Tensor  # (N,)
    returns: torch.Tensor  # (N,)
    critic_features: torch.Tensor  # (N, D_critic)
    old_values: torch.Tensor  # (N,)

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def select(self, mask: torch.Tensor) -> "Samples":
        return Samples(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


def make_optimizer(policy: Policy, critic: Critic, lr: float) -> torch.optim.Optimizer:
    return torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=lr, eps=1e-5)


def ppo_update(policy: Policy, critic: Critic, optimizer: torch.optim.Optimizer, samples: Samples,
               cfg: PPOConfig, generator: torch.Generator, n_agents: int = 1,
               update_actor: bool = True, update_critic: bool = True) -> dict[str, float]:
    """Clipped-surrogate epochs over shuffled minibatches; returns mean losses."""
    N = len(samples)
    if N == 0:
        return {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_frac": 0.0, "samples": 0}
    eps = cfg.clip / n_agents if cfg.per_agent_clip else cfg.clip
    params = [p for g in optimizer.param_groups for p in g["params"]]
    stats = {"policy_loss": [], "value_loss": [], "entropy": [], "approx_kl": [], "clip_frac": []}
    mb = max(1, min(cfg.minibatch_size, N))
    for _ in range(cfg.epochs):
        order = torch.randperm(N, generator=generator)
        for start in range(0, N, mb):
            idx = order[start:start + mb]
            loss = torch.zeros(())
            if update_actor:
                logp = policy.log_prob_features(samples.features[idx], samples.actions[idx])
                log_ratio = logp - samples.behaviour_log_prob[idx]
                ratio = log_ratio.exp()
                adv = samples.advantages[idx]
                if cfg.normalize_advantage and len(idx) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                surrogate = torch.min(ratio * adv, ratio.clamp(1 - eps, 1 + eps) * adv)
                entropy = policy.entropy_features(samples.features[idx]).mean()
                policy_loss = -surrogate.mean()
                loss = loss + policy_loss - cfg.ent_coef * entropy
                with torch.no_grad():
                    stats["policy_loss"].append(policy_loss.item())
                    stats["entropy"].append(entropy.item())
                    stats["approx_kl"].append(((ratio - 1) - log_ratio).mean().item())
                    stats["clip_frac"].append(((ratio - 1).abs() > eps).float().mean().item())
            if update_critic:
                v = critic(samples.critic_features[idx])
                ret = samples.returns[idx]
                if cfg.clip_value:
                    old = samples.old_values[idx]
                    v_clip = old + (v - old).clamp(-cfg.clip, cfg.clip)
                    value_loss = 0.5 * torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
                else:
                    value_loss = 0.5 * ((v - ret) ** 2).mean()
                loss = loss + cfg.vf_coef * value_loss
                stats["value_loss"].append(value_loss.item())
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
    out = {k: float(np.mean(v)) if v else 0.0 for k, v in stats.items()}
    out["samples"] = N
    return out
