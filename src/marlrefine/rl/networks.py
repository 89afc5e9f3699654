"""Actor and critic networks (MAPPO with parameter sharing, paper §3.1).

The actor is shared by all agents (optionally told its agent id by a one-hot);
discrete actions are Categorical, continuous actions a tanh-squashed Gaussian
with a learned state-independent log-std, scaled to the action bounds, so the
action sent to the env is the one whose log-probability is computed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}
ACTIVATIONS = tuple(_ACTIVATIONS)  # the names a [policy] activation may take
_EPS = 1e-6


@dataclass(frozen=True)
class ActionSpec:
    """What the actor must produce: ``n`` discrete choices, or ``low``/``high`` boxes."""

    kind: str  # "discrete" | "box"
    n: int = 0
    low: tuple = ()
    high: tuple = ()

    @classmethod
    def from_space(cls, space: spaces.Space) -> ActionSpec:
        if isinstance(space, spaces.Discrete):
            return cls("discrete", n=int(space.n))
        if isinstance(space, spaces.Box) and len(space.shape) == 1:
            return cls("box", low=tuple(map(float, space.low)), high=tuple(map(float, space.high)))
        raise ValueError(f"unsupported action space {space}; use Discrete or a 1-D Box")

    @property
    def dim(self) -> int:
        return self.n if self.kind == "discrete" else len(self.low)


@dataclass(frozen=True)
class Architecture:
    """Everything needed to rebuild the networks from a checkpoint's meta.json."""

    obs_dim: int
    state_dim: int
    n_agents: int
    action: ActionSpec
    hidden: tuple = (64, 64)
    activation: str = "relu"
    agent_id: bool = True
    critic: str = "central"  # "central" (env.state() + agent id) or "local" (the agent's obs)
    log_std_init: float = -0.5
    # box actions: "tanh" squashes the Gaussian into [low, high] (ours); "clip" clips it there
    # (Stable-Baselines3's Gaussian policies, imported by marlrefine.sb3)
    action_squash: str = "tanh"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["action"]["low"], d["action"]["high"] = list(self.action.low), list(self.action.high)
        if self.action_squash == "tanh":  # the default: checkpoints stay as they were written before the option
            del d["action_squash"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Architecture:
        d = dict(d)
        a = dict(d.pop("action"))
        action = ActionSpec(a["kind"], int(a.get("n", 0)), tuple(a.get("low", ())), tuple(a.get("high", ())))
        return cls(action=action, hidden=tuple(d.pop("hidden")), **d)

    @property
    def actor_in(self) -> int:
        return self.obs_dim + (self.n_agents if self.agent_id else 0)

    @property
    def critic_in(self) -> int:
        if self.critic == "central":
            return self.state_dim + self.n_agents
        return self.actor_in


def mlp(sizes: list[int], activation: str) -> nn.Sequential:
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation '{activation}'; use one of {sorted(_ACTIVATIONS)}")
    layers: list[nn.Module] = []
    for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if k < len(sizes) - 2:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def agent_onehot(shape_prefix: tuple, n_agents: int) -> np.ndarray:
    """(…, M, M) identity broadcast to the leading dims."""
    return np.broadcast_to(np.eye(n_agents, dtype=np.float32), shape_prefix + (n_agents, n_agents))


ROW_BLOCK = 64  # the acting forward pass runs on a multiple of this many rows


def padded_rows(rows: torch.Tensor) -> torch.Tensor:
    """``rows`` (n, …) zero-padded to a multiple of :data:`ROW_BLOCK` rows.

    A CPU matmul picks its kernel by the input's shape: on 1–3 rows (a matrix-vector product) or
    7, a row rounds differently than inside a larger batch, and an elementwise op's last
    (n·K mod vector width) entries take a scalar path. On multiples of 64 rows every row goes
    through the same kernel and vector lanes, which the replay tests check exactly
    (tests/test_batch_invariance.py)."""
    pad = (-rows.shape[0]) % ROW_BLOCK
    if pad == 0:
        return rows
    return torch.cat([rows, rows.new_zeros((pad,) + tuple(rows.shape[1:]))])


FORWARD_BLOCK = 4096  # rows per block of a large forward pass (a multiple of ROW_BLOCK)


def forward_in_blocks(net: nn.Module, rows: torch.Tensor) -> torch.Tensor:
    """``net`` on ``rows`` (n, …), :data:`FORWARD_BLOCK` padded rows at a time: every row's output
    is the one a single padded pass gives, bit for bit (each block is a multiple of
    :data:`ROW_BLOCK` rows), while a block's activations stay in cache (the critic's values of a
    CACC collection, 110 K rows, 1.8–2.6× faster than in one piece: benchmarks/critic_blocks.py)."""
    padded = padded_rows(rows)
    starts = range(0, max(len(padded), 1), FORWARD_BLOCK)  # one (empty) block for no rows
    return torch.cat([net(padded[i:i + FORWARD_BLOCK]) for i in starts])[: rows.shape[0]]


class ActingPolicy(Protocol):
    """What rollouts, evaluation and falsification need of a policy (:class:`Policy` is one; so is
    :class:`marlrefine.falsification.CallablePolicy`)."""

    @property
    def n_agents(self) -> int: ...

    @property
    def action_kind(self) -> str:
        """``"box"`` (continuous actions, (B,M,A)) or ``"discrete"`` (integer actions, (B,M))."""

    def features(self, obs: np.ndarray) -> np.ndarray:
        """Actor inputs (…, M, D) for observations (…, M, O)."""

    def act(self, obs: np.ndarray, deterministic: bool = False, generator: torch.Generator | None = None,
            epsilon: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B,M[,A]) and their log-probs (B,M) for observations (B,M,O)."""


class Policy(nn.Module):
    """The shared actor. Inputs are ``features(obs)``: obs (…, M, O) plus the id one-hot."""

    def __init__(self, arch: Architecture):
        super().__init__()
        self.arch = arch
        self.body = mlp([arch.actor_in, *arch.hidden, arch.action.dim], arch.activation)
        if arch.action.kind == "box":
            self.log_std = nn.Parameter(torch.full((arch.action.dim,), float(arch.log_std_init)))
            self.register_buffer("low", torch.tensor(arch.action.low, dtype=torch.float32))
            self.register_buffer("high", torch.tensor(arch.action.high, dtype=torch.float32))

    @property
    def n_agents(self) -> int:
        return self.arch.n_agents

    @property
    def action_kind(self) -> str:
        return self.arch.action.kind

    def features(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.arch.obs_dim or obs.shape[-2] != self.arch.n_agents:
            raise ValueError(f"observations must end in (M={self.arch.n_agents}, O={self.arch.obs_dim}), got {obs.shape}")
        if not self.arch.agent_id:
            return obs
        return np.concatenate([obs, agent_onehot(obs.shape[:-2], self.arch.n_agents)], axis=-1)

    # -- distribution pieces on feature tensors ---------------------------- #
    def _head(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)

    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        if self.arch.action_squash == "clip":
            return torch.maximum(torch.minimum(u, self.high), self.low)
        return self.low + (torch.tanh(u) + 1.0) * 0.5 * (self.high - self.low)

    def log_prob_features(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π(a|s) on feature rows x (…, D); actions as sent to the env."""
        return self._log_prob_of_head(self._head(x), actions)

    def _log_prob_of_head(self, out: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π(a|s) from the head's output on the rows (the same arithmetic as log_prob_features)."""
        if self.arch.action.kind == "discrete":
            return torch.log_softmax(out, dim=-1).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        if self.arch.action_squash == "clip":  # the Gaussian's density at the (clipped) action, as SB3 takes it
            normal = -0.5 * ((actions - out) / self.log_std.exp()) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)
            return normal.sum(-1)
        y = (2.0 * (actions - self.low) / (self.high - self.low) - 1.0).clamp(-1 + _EPS, 1 - _EPS)
        u = torch.atanh(y)
        std = self.log_std.exp()
        normal = -0.5 * ((u - out) / std) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)
        jac = torch.log(1 - y ** 2 + _EPS) + torch.log(0.5 * (self.high - self.low))
        return (normal - jac).sum(-1)

    def entropy_features(self, x: torch.Tensor) -> torch.Tensor:
        """Entropy (Categorical) or the pre-squash Gaussian entropy (box: state-independent, so
        the head is not run)."""
        if self.arch.action.kind == "discrete":
            logp = torch.log_softmax(self._head(x), dim=-1)
            return -(logp.exp() * logp).sum(-1)
        ent = 0.5 + 0.5 * math.log(2 * math.pi) + self.log_std
        return ent.sum().expand(x.shape[:-1])

    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False, generator: torch.Generator | None = None,
            epsilon: float = 0.0, log_prob: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B,M[,A]) and their log-probs (B,M) under this policy, for obs (B,M,O); with
        ``log_prob`` False the log-probs are not computed (zeros), as evaluation rollouts need.

        ``epsilon`` > 0 explores: with probability ε an agent's action is drawn uniformly
        instead. The log-prob returned is still this policy's (the trust region's centre);
        :meth:`mixture_log_prob` gives the exploring mixture's, the importance ratio's
        denominator.

        Batch-invariant: an observation's action and log-prob are bit-identical whatever the batch
        it comes in and its row there (:func:`padded_rows`), so a counterexample replays alone.
        """
        x = torch.as_tensor(self.features(obs))
        lead, n = x.shape[:-1], math.prod(x.shape[:-1])
        out = self._head(padded_rows(x.reshape(n, -1)))  # (N', K): rows 0..n-1 are the observations
        if self.arch.action.kind == "discrete":
            if deterministic:
                a = out[:n].argmax(-1)
            else:
                probs = torch.softmax(out, -1)[:n]
                a = torch.multinomial(probs, 1, generator=generator).reshape(n)
            a_rows = padded_rows(a)
            a = a.reshape(lead)
        else:
            u = out
            if not deterministic:
                noise = torch.randn(lead + (out.shape[-1],), generator=generator)
                u = out + self.log_std.exp() * padded_rows(noise.reshape(n, -1))
            a_rows = self._squash(u)
            a = a_rows[:n].reshape(lead + (out.shape[-1],))
        if epsilon > 0 and not deterministic:
            explore = torch.rand(a.shape[:2], generator=generator) < epsilon
            if self.arch.action.kind == "discrete":
                uniform = torch.randint(0, self.arch.action.n, a.shape, generator=generator)
            else:
                uniform = self.low + torch.rand(a.shape, generator=generator) * (self.high - self.low)
            a = torch.where(explore.reshape(explore.shape + (1,) * (a.dim() - 2)), uniform, a)
            a_rows = padded_rows(a.reshape((n,) + a.shape[len(lead):]))
        if not log_prob:
            return a.numpy(), np.zeros(tuple(lead), np.float32)
        logp = self._log_prob_of_head(out, a_rows)[:n].reshape(lead)  # the head is a function of x alone
        return a.numpy(), logp.numpy()

    def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> torch.Tensor:
        return self.log_prob_features(torch.as_tensor(self.features(obs)), torch.as_tensor(actions))

    def mixture_log_prob(self, log_prob: np.ndarray, epsilon: float) -> np.ndarray:
        """log((1 - ε) π(a|s) + ε u(a)) from log π(a|s): the density of the exploring mixture
        that :meth:`act` samples with ``epsilon``, u uniform over the actions (1/n, or 1/volume
        of the action box)."""
        if epsilon <= 0:
            return log_prob
        if self.arch.action.kind == "discrete":
            log_uniform = -math.log(self.arch.action.n)
        else:
            log_uniform = -float(torch.log(self.high - self.low).sum())
        return np.logaddexp(math.log1p(-epsilon) + log_prob, math.log(epsilon) + log_uniform).astype(log_prob.dtype)


class Critic(nn.Module):
    """Value network; central (state + agent id) or local (the actor's features).

    Values are learned on a normalised scale (MAPPO's value normalisation, Yu et al.
    2022): running mean/variance of the return targets are kept in buffers (saved with
    the checkpoint); ``forward`` gives values in reward units.
    """

    def __init__(self, arch: Architecture):
        super().__init__()
        self.arch = arch
        self.body = mlp([arch.critic_in, *arch.hidden, 1], arch.activation)
        self.register_buffer("ret_mean", torch.zeros(()))
        self.register_buffer("ret_var", torch.ones(()))
        self.register_buffer("ret_count", torch.zeros(()))

    def features(self, states: np.ndarray, obs: np.ndarray, policy_features: np.ndarray) -> np.ndarray:
        """Per-agent critic inputs (…, M, D) from states (…, S) or the agents' features."""
        if self.arch.critic == "local":
            return policy_features
        M = self.arch.n_agents
        s = np.broadcast_to(np.asarray(states, dtype=np.float32)[..., None, :], states.shape[:-1] + (M, states.shape[-1]))
        return np.concatenate([s, agent_onehot(states.shape[:-1], M)], axis=-1)

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalized(x) * self.ret_var.sqrt() + self.ret_mean

    def normalize(self, returns: torch.Tensor) -> torch.Tensor:
        return (returns - self.ret_mean) / self.ret_var.sqrt()

    @torch.no_grad()
    def update_normalizer(self, returns: torch.Tensor) -> None:
        """Merge a batch of return targets into the running mean/variance (Chan et al.)."""
        n = float(returns.numel())
        if n == 0:
            return
        mean, var = returns.mean(), returns.var(unbiased=False)
        total = self.ret_count + n
        delta = mean - self.ret_mean
        new_mean = self.ret_mean + delta * n / total
        m2 = self.ret_var * self.ret_count + var * n + delta ** 2 * self.ret_count * n / total
        self.ret_mean.copy_(new_mean)
        self.ret_var.copy_((m2 / total).clamp_min(1e-4))
        self.ret_count.copy_(total)


__all__ = ["ActionSpec", "Architecture", "Policy", "Critic", "mlp", "forward_in_blocks"]
