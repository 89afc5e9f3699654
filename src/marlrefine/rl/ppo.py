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

from marlrefine.ranges import MAX_COUNT, RATE, WEIGHT, Range, check_ranges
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
    # "ratio": the clipped surrogate min(ρA, clip(ρ)A) (Eq. 2). "log": the same trust region applied to
    # A·log π (gradient A·∇log π where PPO's is ρ·A·∇log π); it does not vanish when the behaviour policy
    # (π_sub, or an exploring mixture) takes actions the current, saturated policy almost never takes.
    surrogate: str = "ratio"
    # Weight of the anchor term -log π(a*|s*) on (s*, a*) pairs of a reference policy (keeps π close to
    # it where it was already safe: the "minimal change" of Type-2, paper §4.2). 0 = no anchor.
    anchor_coef: float = 0.0
    value_norm: bool = True  # learn values on a running-normalised return scale (MAPPO's ValueNorm)
    # Dual-clip PPO (Ye et al. 2020): with A < 0 the surrogate is at least dual_clip·A, so a huge
    # ratio on a bad action cannot dominate the step (0 = off; 3 is the usual value)
    dual_clip: float = 0.0

    def __post_init__(self):
        check_ranges(self, {"lr": RATE, "epochs": Range(1, 1000), "minibatch_size": Range(1, MAX_COUNT),
                            "clip": RATE, "vf_coef": WEIGHT, "ent_coef": WEIGHT, "max_grad_norm": Range(0, 1e6, True),
                            "anchor_coef": WEIGHT, "dual_clip": Range(0, 1e3)})
        if self.surrogate not in ("ratio", "log"):
            raise ValueError(f"surrogate must be 'ratio' or 'log', got '{self.surrogate}'")
        if self.dual_clip and self.dual_clip <= 1:
            raise ValueError(f"dual_clip must be 0 (off) or > 1 (e.g. 3), got {self.dual_clip}")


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
    # (N,) log-probs of the policy that acted, where an exploring mixture sampled the actions
    # (``behaviour_log_prob`` is then the mixture's): the trust region's centre (decoupled PPO,
    # Hilton et al. 2022). None: the behaviour policy itself.
    proximal_log_prob: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def select(self, mask: torch.Tensor) -> Samples:
        return Samples(*(None if (v := getattr(self, f)) is None else v[mask]  # type: ignore[arg-type]
                          for f in self.__dataclass_fields__))


def make_optimizer(policy: Policy, critic: Critic, lr: float) -> torch.optim.Optimizer:
    """Adam over both networks. ``foreach``: one call per step for all parameter tensors (on the
    CPU torch's default is a Python loop over them); the same arithmetic, bit for bit."""
    return torch.optim.Adam([*policy.parameters(), *critic.parameters()], lr=lr, eps=1e-5, foreach=True)


def normalised_advantages(adv: torch.Tensor, cfg: PPOConfig) -> torch.Tensor:
    """Per-minibatch standardisation (CleanRL's ``norm_adv``), when the config asks for it."""
    if cfg.normalize_advantage and len(adv) > 1:
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    return adv


def policy_surrogate(logp: torch.Tensor, behaviour_logp: torch.Tensor, adv: torch.Tensor, eps: float,
                     cfg: PPOConfig, proximal_logp: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The per-sample surrogate L(θ) of Eq. 2 and the ratio ρ = π_θ/π_proximal (and log ρ).

    Args:
        logp: (N,) log π_θ(a|s) of the minibatch.
        behaviour_logp: (N,) log-prob of what sampled the actions (π_old, π_sub in Alg. 2, or
            an exploring mixture).
        adv: (N,) advantages.
        eps: the clip range ε (ε/M per agent with ``per_agent_clip``).
        proximal_logp: (N,) log-prob of the policy at collection, the trust region's centre,
            where it differs from the behaviour (an exploring mixture); None: the behaviour.

    ``"ratio"``: w·min(ρA, clip(ρ, 1±ε)A), with dual clip max(·, w·cA) for A < 0 (Ye et al.
    2020); ``"log"``: w·A·log π inside the trust region, 0 outside it. w = π_proximal/π_behaviour
    is the importance weight of the decoupled objective (Hilton et al. 2022); 1 without a
    separate proximal policy, and at most 1/(1 - ε) for an ε-mixture.
    """
    # bounded: a saturated tanh action recomputed in float32 can give a log-prob far from
    # the behaviour one when the std is small; exp() of that must not overflow
    centre = behaviour_logp if proximal_logp is None else proximal_logp
    log_ratio = (logp - centre).clamp(-20.0, 20.0)
    ratio = log_ratio.exp()
    if cfg.surrogate == "log":
        outside = ((adv > 0) & (ratio > 1 + eps)) | ((adv < 0) & (ratio < 1 - eps))
        surrogate = torch.where(outside, torch.zeros_like(logp), adv * logp)
    else:
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - eps, 1 + eps) * adv)
        if cfg.dual_clip:  # for A < 0 the objective is bounded below by c·A
            surrogate = torch.where(adv < 0, torch.max(surrogate, cfg.dual_clip * adv), surrogate)
    if proximal_logp is not None:
        surrogate = (proximal_logp - behaviour_logp).clamp(-20.0, 20.0).exp() * surrogate
    return surrogate, ratio, log_ratio


def anchor_loss(policy: Policy, anchor: tuple[torch.Tensor, torch.Tensor], n: int,
                generator: torch.Generator) -> torch.Tensor:
    """−log π(a*|s*) on ``n`` (s*, a*) pairs drawn from a reference policy's safe behaviour."""
    pick = torch.randint(0, len(anchor[0]), (n,), generator=generator)
    return -policy.log_prob_features(anchor[0][pick], anchor[1][pick]).mean()


def value_loss(critic: Critic, samples: Samples, idx: torch.Tensor, cfg: PPOConfig) -> torch.Tensor:
    """½(V − R)² on the normalised return scale (identity when value_norm is off), clipped
    around the old values with ``clip_value`` (as in PPO's reference implementation)."""
    v = critic.normalized(samples.critic_features[idx])
    ret = critic.normalize(samples.returns[idx])
    if cfg.clip_value:
        old = critic.normalize(samples.old_values[idx])
        v_clip = old + (v - old).clamp(-cfg.clip, cfg.clip)
        return 0.5 * torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
    return 0.5 * ((v - ret) ** 2).mean()


def ppo_update(policy: Policy, critic: Critic, optimizer: torch.optim.Optimizer, samples: Samples,
               cfg: PPOConfig, generator: torch.Generator, n_agents: int = 1,
               update_actor: bool = True, update_critic: bool = True,
               anchor: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, float]:
    """``cfg.epochs`` passes over shuffled minibatches of the loss
    −L(θ) − c_ent·H + c_anchor·L_anchor + c_v·L_V; returns the mean losses.

    Args:
        samples: N flat per-agent samples; ``behaviour_log_prob`` is the ratio's denominator.
        generator: shuffles the minibatches and draws the anchor pairs.
        n_agents: M, for the per-agent clip ε/M.
        update_actor, update_critic: which of the two losses to include.
        anchor: (features, actions) of a reference policy, used when ``cfg.anchor_coef`` > 0.

    A minibatch whose loss is not finite is skipped (counted in ``skipped_minibatches``);
    actor and critic gradients are clipped separately.
    """
    N = len(samples)
    if N == 0:
        return {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_frac": 0.0, "samples": 0}
    eps = cfg.clip / n_agents if cfg.per_agent_clip else cfg.clip
    if update_critic and cfg.value_norm:
        critic.update_normalizer(samples.returns)
    stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac",
                                                      "anchor_loss", "skipped")}
    use_anchor = anchor is not None and cfg.anchor_coef > 0 and len(anchor[0]) > 0
    mb = max(1, min(cfg.minibatch_size, N))
    for _ in range(cfg.epochs):
        order = torch.randperm(N, generator=generator)
        for start in range(0, N, mb):
            idx = order[start:start + mb]
            loss = torch.zeros(())
            if update_actor:
                features = samples.features[idx]
                logp = policy.log_prob_features(features, samples.actions[idx])
                adv = normalised_advantages(samples.advantages[idx], cfg)
                proximal = None if samples.proximal_log_prob is None else samples.proximal_log_prob[idx]
                surrogate, ratio, log_ratio = policy_surrogate(logp, samples.behaviour_log_prob[idx], adv, eps, cfg,
                                                               proximal)
                entropy = policy.entropy_features(features).mean()
                policy_loss = -surrogate.mean()
                loss = loss + policy_loss - cfg.ent_coef * entropy
                if use_anchor and anchor is not None:
                    l_anchor = anchor_loss(policy, anchor, len(idx), generator)
                    loss = loss + cfg.anchor_coef * l_anchor
                    stats["anchor_loss"].append(l_anchor.item())
                with torch.no_grad():
                    stats["policy_loss"].append(policy_loss.item())
                    stats["entropy"].append(entropy.item())
                    stats["approx_kl"].append(((ratio - 1) - log_ratio).mean().item())
                    stats["clip_frac"].append(((ratio - 1).abs() > eps).float().mean().item())
            if update_critic:
                l_value = value_loss(critic, samples, idx, cfg)
                loss = loss + cfg.vf_coef * l_value
                stats["value_loss"].append(l_value.item())
            optimizer.zero_grad()
            if not torch.isfinite(loss):  # never let one bad minibatch write NaN into the weights
                stats["skipped"].append(1.0)
                continue
            loss.backward()
            # actor and critic clipped apart: a large value loss must not shrink the policy step
            nn.utils.clip_grad_norm_(list(policy.parameters()), cfg.max_grad_norm)
            nn.utils.clip_grad_norm_(list(critic.parameters()), cfg.max_grad_norm)
            optimizer.step()
    skipped = len(stats.pop("skipped"))
    out = {k: float(np.mean(v)) if v else 0.0 for k, v in stats.items()}
    out["skipped_minibatches"] = skipped
    out["samples"] = N
    return out
