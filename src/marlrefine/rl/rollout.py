"""Batched episode collection with the two hooks later stages need.

* a **start-state provider** decides how the B copies begin: nominal random
  parameters (:class:`NominalStarts`), given parameters and seeds
  (:class:`ParamStarts`: counterexamples) or a snapshot (:class:`SnapshotStarts`:
  saddle states);
* a **reward-shaping callback** receives the finished :class:`Episodes`,
  whose ``robustness`` holds every spec's per-step, per-agent robustness
  (B,T+1,M), and returns the rewards (B,T,M) to learn from.

Episodes run until every copy is done (or the horizon), so the spec sees
whole traces. With ``refill_steps > 0`` a copy whose episode ends starts the
next one at once (a fresh start drawn from the same provider), so no copy
idles while others still run; the episodes are then repacked one per row,
each still whole. With ``cut`` as well, the episodes still running when their copy has
stepped ``refill_steps`` times end there instead (fixed-length rollouts, as CleanRL's PPO
collects): no copy waits, and the cut episodes are marked truncated, so GAE bootstraps them.
Arrays are (batch, time, agents, ...).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from marlrefine.envs.base import ParamSpace, VecEnv
from marlrefine.errors import EnvError
from marlrefine.rl.networks import Critic, Policy, forward_in_blocks
from marlrefine.specs import Spec


class StartProvider(Protocol):
    def __call__(self, env: VecEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reset/restore ``env``; return obs (B,M,O), params (B,P) and seeds (B,)."""


def pick_rows(order: str, cursor: int, n: int, k: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """k of n rows and the next cursor: in order from ``cursor`` (``order="cycle"``) or uniformly
    at random with ``rng`` (the cursor unchanged)."""
    if order == "cycle":
        return (cursor + np.arange(k)) % n, (cursor + k) % n
    return rng.integers(0, n, size=k), cursor


class DrawnStarts:
    """Starts drawn as parameter rows and seeds by ``draw(env, rng, k)``; a call resets all B
    copies from B of them (refill draws k at a time)."""

    def draw(self, env, rng, k: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def __call__(self, env, rng):
        params, seeds = self.draw(env, rng, env.num_envs)
        return env.reset(seed=seeds.tolist(), params=params), params, seeds


def nominal_draws(space, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n uniform parameter rows of ``space``, then n episode seeds, from ``rng``: the nominal
    starts of evaluation, measurement and Type-2's guard."""
    params = space.sample(n, rng)
    return params, rng.integers(0, 2**31 - 1, size=len(params))


def every_start(space, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Each valid point of a finite space whose box holds at most ``n`` points, once, with an
    episode seed from ``rng``: the exact stand-in for ``n`` nominal draws (None: not such a space)."""
    grid = space.grid(limit=n) if n > 0 else None
    return None if grid is None else (grid, rng.integers(0, 2**31 - 1, size=len(grid)))


@dataclass
class NominalStarts(DrawnStarts):
    """Uncertain parameters drawn uniformly from the env's ParamSpace (or ``space``, a part of
    it: :meth:`ParamSpace.narrowed`), one seed per copy."""

    space: ParamSpace | None = None

    def draw(self, env, rng, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Parameters (k,P) and seeds (k,) of k starts (what a refill of k copies uses)."""
        seeds = rng.integers(0, 2**31 - 1, size=k)
        return (env.param_space if self.space is None else self.space).sample(k, rng), seeds


@dataclass
class ParamStarts(DrawnStarts):
    """Given parameter rows (and seeds), e.g. counterexamples; B rows drawn per call.

    ``order="cycle"`` walks the rows in order (evaluation, exhaustive checks);
    ``"random"`` draws rows uniformly with the rollout rng (training). ``jitter > 0`` moves
    half of the drawn rows by up to that fraction of each parameter's range (uniform, kept
    valid): training on the neighbourhood of each counterexample, not just the point. ``focus``
    (row indices, set between draws): half of the ``"random"`` draws come from these rows, e.g.
    the counterexamples a trainer still fails.
    """

    params: np.ndarray
    seeds: np.ndarray = None  # type: ignore[assignment]  # None: all zeros (set in __post_init__)
    order: str = "random"
    jitter: float = 0.0
    cursor: int = field(default=0, repr=False)  # the next row of a "cycle"
    focus: np.ndarray | None = None

    def __post_init__(self):
        self.params = np.atleast_2d(np.asarray(self.params, dtype=np.float64))
        if self.seeds is None:
            self.seeds = np.zeros(len(self.params), dtype=np.int64)
        self.seeds = np.asarray(self.seeds, dtype=np.int64).reshape(-1)
        if len(self.seeds) != len(self.params):
            raise ValueError(f"ParamStarts: {len(self.params)} parameter rows but {len(self.seeds)} seeds")

    def draw(self, env, rng, k: int) -> tuple[np.ndarray, np.ndarray]:
        rows, self.cursor = pick_rows(self.order, self.cursor, len(self.params), k, rng)
        if self.order == "random" and self.focus is not None and len(self.focus):
            rows = np.where(rng.random(k) < 0.5, self.focus[rng.integers(0, len(self.focus), size=k)], rows)
        params, seeds = self.params[rows], self.seeds[rows]
        if self.jitter > 0:
            space = env.param_space
            noise = rng.uniform(-1.0, 1.0, params.shape) * self.jitter * (space.high - space.low)
            moved = space.clip(params + noise)
            keep = (rng.random(len(params)) < 0.5) & space.valid(moved)
            params = np.where(keep[:, None], moved, params)
        return params, seeds


@dataclass
class MixedStarts(DrawnStarts):
    """Each copy starts from one of ``params`` with probability ``fraction``, else nominally
    (Policy A: nominal plus counterexample starts)."""

    params: np.ndarray
    seeds: np.ndarray
    fraction: float = 0.5

    def draw(self, env, rng, k: int) -> tuple[np.ndarray, np.ndarray]:
        nominal = env.param_space.sample(k, rng)
        pick = rng.random(k) < self.fraction
        rows = rng.integers(0, len(self.params), size=k)
        params = np.where(pick[:, None], np.asarray(self.params, float)[rows], nominal)
        seeds = np.where(pick, np.asarray(self.seeds)[rows], rng.integers(0, 2**31 - 1, size=k))
        return params, seeds


@dataclass
class SnapshotStarts:
    """Start every copy from one row of a batched snapshot of N states (saddle
    states, Alg. 3); B rows are drawn per call (``"random"``) or walked in order (``"cycle"``)."""

    snapshot: dict
    params: np.ndarray
    seeds: np.ndarray
    order: str = "random"
    cursor: int = field(default=0, repr=False)  # the next row of a "cycle"

    def __call__(self, env, rng):
        rows, self.cursor = pick_rows(self.order, self.cursor, len(self.params), env.num_envs, rng)
        return env.restore({k: v[rows] for k, v in self.snapshot.items()}), self.params[rows], self.seeds[rows]


@dataclass
class Episodes:
    """B episodes of up to T steps. Step t is valid where ``t < lengths[b]``."""

    obs: np.ndarray  # (B,T+1,M,O) observations, the last one after the final step
    features: np.ndarray  # (B,T+1,M,D) actor inputs
    states: np.ndarray  # (B,T+1,S)
    actions: np.ndarray  # (B,T,M[,A])
    log_probs: np.ndarray  # (B,T,M) log-probs of the actions under the acting policy (zeros if deterministic)
    env_rewards: np.ndarray  # (B,T,M) as the env gave them
    rewards: np.ndarray  # (B,T,M) after shaping
    active: np.ndarray  # (B,T+1,M) agent acts at step t
    lengths: np.ndarray  # (B,) steps lived
    success: np.ndarray  # (B,) task completed
    truncated: np.ndarray  # (B,) ended by the horizon
    signals: dict[str, np.ndarray]  # name -> (B,T+1,...) from s_0 to s_T
    params: np.ndarray  # (B,P)
    seeds: np.ndarray  # (B,)
    robustness: dict[str, np.ndarray] = field(default_factory=dict)  # spec -> (B,T+1,M)
    satisfied: dict[str, np.ndarray] = field(default_factory=dict)  # spec -> (B,T+1,M) bool
    values: np.ndarray | None = None  # (B,T+1,M)
    snapshots: list[dict] | None = None  # env.snapshot() of s_0 .. s_T, when asked for
    # (B,T,M) log-probs under the exploring mixture that sampled the actions, when it differs from
    # the policy (ε > 0 with mixture_log_prob); None: the policy's own (log_probs) sampled them
    behaviour_log_probs: np.ndarray | None = None
    # (B,) steps each copy could take from its start before the horizon (VecEnv.steps_left at
    # the start of a lock-step collection); None where the env does not say, or for refills
    steps_left: np.ndarray | None = None
    # (B,) the episode was cut by the collection's step budget (``collect_episodes(cut=True)``),
    # not ended by the env: a prefix, truncated for GAE; None: every episode is whole
    cut: np.ndarray | None = None

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def whole(self) -> np.ndarray:
        """(B,) bool: the episodes that ended in the env (not cut by a step budget), which
        statistics such as mean return, success and violation rates are taken over."""
        return np.ones(len(self.lengths), dtype=bool) if self.cut is None else ~self.cut

    def returns(self, shaped: bool = False) -> np.ndarray:
        """(B,) team return: rewards summed over steps and agents."""
        r = self.rewards if shaped else self.env_rewards
        return r.sum(axis=(1, 2))


RewardShaping = Callable[[Episodes], np.ndarray]


@torch.inference_mode()
def collect_episodes(env: VecEnv, policy: Policy, start: StartProvider, rng: np.random.Generator,
                     generator: torch.Generator | None = None, *, deterministic: bool = False,
                     critic: Critic | None = None, specs: Sequence[Spec] = (),
                     reward_shaping: RewardShaping | None = None, epsilon: float = 0.0,
                     epsilon_steps: int = 0, snapshots: bool = False, refill_steps: int = 0,
                     cut: bool = False, mixture_log_prob: bool = False) -> Episodes:
    """Roll out B episodes in lock-step until all are done (at most ``env.horizon`` steps).

    ``epsilon`` > 0 explores: each agent acts uniformly at random with probability ε, in
    the first ``epsilon_steps`` steps of the episode only when that is > 0 (Type-2 explores
    the decision at the saddle state, then follows the policy). With ``mixture_log_prob`` the
    exploring mixture's log-probs are kept too (``Episodes.behaviour_log_probs``), so that PPO's
    importance ratio is taken against what sampled the actions. ``snapshots`` keeps
    ``env.snapshot()`` of every state (saddle-state search).

    ``refill_steps > 0`` refills: a copy whose episode ends starts a new one at once from
    ``start.draw`` (:meth:`VecEnv.reset_copies`), until it has stepped ``refill_steps`` times;
    the episodes in flight then run to their end. Every episode is returned whole, one per row
    (so B is the number of episodes), exactly as a lock-step rollout of the same starts gives it.
    With ``cut`` the episodes in flight end when their copy has stepped ``refill_steps`` times
    (``Episodes.cut``; truncated, so GAE bootstraps them): every copy steps exactly that often,
    and the collection is the refilled one stopped there. Training only: a cut episode's specs
    see a prefix of its trace.
    """
    if cut and refill_steps <= 0:
        raise ValueError("cut needs refill_steps > 0 (the step budget at which episodes in flight are cut)")
    if refill_steps > 0:
        if snapshots or epsilon_steps > 0 or not hasattr(start, "draw"):
            raise ValueError("refill_steps needs a start provider with draw() (nominal, params, mixed starts) "
                             "and no snapshots or epsilon_steps")
        raw = _refilled_steps(env, policy, start, rng, generator, deterministic, epsilon, refill_steps, cut,
                              mixture_log_prob)
    else:
        raw = _lockstep_steps(env, policy, start, rng, generator, deterministic, epsilon, epsilon_steps, snapshots,
                              mixture_log_prob)
    return _as_episodes(raw, env.n_agents, policy, critic, specs, reward_shaping)


def _move(policy, live, actions, logp, reward, eps: float, mixture_log_prob: bool) -> dict:
    """One step's actions, log-probs (and the mixture's, when kept) and rewards, 0 where not ``live``."""
    move = {"actions": actions, "log_probs": np.where(live[:, None], logp, 0.0),
            "rewards": np.where(live[:, None], reward, 0.0)}
    if mixture_log_prob:
        move["behaviour_log_probs"] = np.where(live[:, None], policy.mixture_log_prob(logp, eps), 0.0)
    return move


def _non_finite_copy(obs: np.ndarray) -> int | None:
    """The first copy whose observation is NaN or infinite, or None (one reduction when all are finite)."""
    if np.isfinite(obs).all():
        return None
    return int(np.flatnonzero(~np.isfinite(obs.reshape(len(obs), -1)).all(axis=1))[0])


def _non_finite_observation(env, params: np.ndarray, step: int) -> EnvError:
    """The one-line error for a NaN or infinite observation at ``step`` of the episode from
    ``params``: a start the env cannot simulate (e.g. two MPE agents on one point, whose contact
    force divides by their distance), on which a policy would otherwise act silently or fail
    deep inside torch."""
    start = ", ".join(f"{n}={v:.6g}" for n, v in zip(env.param_space.names, np.asarray(params, dtype=float)))
    return EnvError(f"{env.env_id}: non-finite observation (NaN or inf) at step {step} of the episode from {start}: "
                    f"the env cannot simulate this start; make its reset or set_params handle it, or narrow the "
                    f"param bounds")


def _act(policy: Policy, obs: np.ndarray, deterministic: bool, generator: torch.Generator | None,
         epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """One step's actions and log-probs; a :class:`Policy` skips the log-probs of a deterministic
    (evaluation) rollout, which nothing reads (zeros). Any other ActingPolicy is called as is."""
    if deterministic and isinstance(policy, Policy):
        return policy.act(obs, deterministic=True, generator=generator, epsilon=epsilon, log_prob=False)
    return policy.act(obs, deterministic=deterministic, generator=generator, epsilon=epsilon)


def _env_actions(policy: Policy, actions: np.ndarray) -> np.ndarray:
    return actions.astype(np.int64) if policy.action_kind == "discrete" else actions


_SIGNAL = "signal:"  # key prefix of the signals in a state view


def _state_view(env: VecEnv, obs: np.ndarray) -> dict[str, np.ndarray]:
    """What a collector keeps of the state just reached, flat: observations, the critic's
    state, the active agents and every signal (under ``signal:<name>``)."""
    return {"obs": obs, "states": env.state(), "active": env.active(),
            **{_SIGNAL + k: v for k, v in env.signals().items()}}


def _with_signals(arrays: dict[str, np.ndarray]) -> dict:
    """A flat view's arrays with the signals gathered back under ``signals``."""
    out: dict[str, Any] = {k: v for k, v in arrays.items() if not k.startswith(_SIGNAL)}
    out["signals"] = {k[len(_SIGNAL):]: v for k, v in arrays.items() if k.startswith(_SIGNAL)}
    return out


def _stacked(items: list[dict[str, np.ndarray]], axis: int) -> dict[str, np.ndarray]:
    return {k: np.stack([item[k] for item in items], axis) for k in items[0]}


def _lockstep_steps(env, policy, start, rng, generator, deterministic, epsilon, epsilon_steps, snapshots,
                    mixture_log_prob) -> dict:
    """Every copy steps until all are done; a finished copy stays frozen (the env's contract)."""
    B = env.num_envs
    obs, params, seeds = start(env, rng)
    steps_left = env.steps_left()
    seen = [_state_view(env, obs)]
    moves = []  # per step: actions, behaviour log-probs and rewards
    snap_l: list | None = [env.snapshot()] if snapshots else None
    lengths = np.zeros(B, dtype=np.int64)
    done = np.zeros(B, dtype=bool)
    success = np.zeros(B, dtype=bool)
    truncated = np.zeros(B, dtype=bool)
    for t in range(env.horizon):
        eps = epsilon if (epsilon_steps <= 0 or t < epsilon_steps) else 0.0
        if (c := _non_finite_copy(obs)) is not None:
            raise _non_finite_observation(env, params[c], t)
        actions, logp = _act(policy, obs, deterministic, generator, eps)
        obs, reward, step_done, info = env.step(_env_actions(policy, actions))
        live = ~done
        lengths += live
        newly = step_done & live
        success = np.where(newly, info["success"], success)
        truncated = np.where(newly, info["truncated"], truncated)
        done = done | step_done
        seen.append(_state_view(env, obs))
        moves.append(_move(policy, live, actions, logp, reward, 0.0 if deterministic else eps, mixture_log_prob))
        if snap_l is not None:
            snap_l.append(env.snapshot())
        if done.all():
            break
    return {**_with_signals(_stacked(seen, 1)), **_stacked(moves, 1), "lengths": lengths, "success": success,
            "truncated": truncated, "params": params, "seeds": np.asarray(seeds), "snapshots": snap_l,
            "steps_left": None if steps_left is None else np.asarray(steps_left, dtype=np.int64).copy()}


def _refilled_steps(env, policy, start, rng, generator, deterministic, epsilon, refill_steps, cut,
                    mixture_log_prob) -> dict:
    """Step every copy, refilling finished ones (see :func:`collect_episodes`); then split the
    per-copy streams into episodes, one per row, with a finished episode's last state repeated
    after its end as a frozen lock-step copy would show it. With ``cut``, an episode still
    running when its copy has stepped ``refill_steps`` times ends there."""
    B = env.num_envs
    obs, params, seeds = start(env, rng)
    seen = [_state_view(env, obs)]  # seen[k]: the copies after global step k-1, before refills
    firsts = [seen[0]]  # every episode's s_0, in episode order (per refill: the refilled rows)
    moves = []
    # per episode: its copy, global start step, length, success, truncation, cut by the budget
    ep = {"copy": np.arange(B), "start": np.zeros(B, np.int64), "length": np.zeros(B, np.int64),
          "success": np.zeros(B, bool), "truncated": np.zeros(B, bool), "cut": np.zeros(B, bool)}
    current = np.arange(B)  # the episode each copy is running
    stepped = np.zeros(B, dtype=np.int64)
    running = np.ones(B, dtype=bool)
    k = 0
    while running.any():
        if (c := _non_finite_copy(obs)) is not None:
            raise _non_finite_observation(env, params[current[c]], k - int(ep["start"][current[c]]))
        actions, logp = _act(policy, obs, deterministic, generator, epsilon)
        obs, reward, step_done, info = env.step(_env_actions(policy, actions))
        k += 1
        stepped += running
        seen.append(_state_view(env, obs))
        moves.append(_move(policy, running, actions, logp, reward, 0.0 if deterministic else epsilon,
                           mixture_log_prob))
        ended = np.flatnonzero(step_done & running)
        e = current[ended]
        ep["length"][e] = k - ep["start"][e]
        ep["success"][e], ep["truncated"][e] = info["success"][ended], info["truncated"][ended]
        running[ended] = False
        if cut:
            over = np.flatnonzero(running & (stepped >= refill_steps))
            e = current[over]
            ep["length"][e] = k - ep["start"][e]
            ep["truncated"][e], ep["cut"][e] = True, True
            running[over] = False
        refill = ended[stepped[ended] < refill_steps]
        if len(refill):
            p, sd = start.draw(env, rng, len(refill))
            obs = env.reset_copies(refill, sd, p)
            firsts.append({name: v[refill] for name, v in _state_view(env, obs).items()})
            current[refill] = len(ep["copy"]) + np.arange(len(refill))
            n = len(refill)
            new = {"copy": refill, "start": np.full(n, k, np.int64), "length": np.zeros(n, np.int64),
                   "success": np.zeros(n, bool), "truncated": np.zeros(n, bool), "cut": np.zeros(n, bool)}
            ep = {key: np.concatenate([ep[key], new[key]]) for key in ep}
            params, seeds = np.concatenate([params, p]), np.concatenate([np.asarray(seeds), np.asarray(sd)])
            running[refill] = True
    copy_of, start_of, lengths = ep["copy"][:, None], ep["start"][:, None], ep["length"]
    T = int(lengths.max())
    step_of = start_of + np.minimum(np.arange(T + 1)[None, :], lengths[:, None])  # frozen after the end
    act_of = start_of + np.minimum(np.arange(T)[None, :], np.maximum(lengths[:, None] - 1, 0))
    out = {}
    for name, stream in _stacked(seen, 0).items():  # (K+1, B, ...) -> (E, T+1, ...)
        out[name] = _gathered(stream, step_of * B + copy_of)
        out[name][:, 0] = np.concatenate([f[name] for f in firsts])
    lived = np.arange(T)[None, :] < lengths[:, None]
    for name, stream in _stacked(moves, 0).items():  # (K, B, ...) -> (E, T, ...)
        arr = _gathered(stream, act_of * B + copy_of)
        mask = lived.reshape(lived.shape + (1,) * (arr.ndim - 2))
        out[name] = arr if name == "actions" else np.where(mask, arr, 0).astype(arr.dtype)
    return {**_with_signals(out), "lengths": lengths, "success": ep["success"], "truncated": ep["truncated"],
            "params": params, "seeds": np.asarray(seeds), "snapshots": None, "cut": ep["cut"] if cut else None}


def _gathered(stream: np.ndarray, flat_index: np.ndarray) -> np.ndarray:
    """``stream[step, copy]`` (K, B, ...) at the flat indices ``step * B + copy`` (E, T): one
    ``np.take`` on the (K·B, ...) rows, faster than the two-array fancy index it equals."""
    rows = stream.reshape((-1,) + stream.shape[2:])
    return np.take(rows, flat_index, axis=0)


def _as_episodes(raw: dict, M: int, policy: Policy, critic: Critic | None, specs: Sequence[Spec],
                 reward_shaping: RewardShaping | None) -> Episodes:
    """Masks, spec robustness, shaped rewards and values of collected steps (both collectors)."""
    lengths = raw["lengths"]
    T = raw["actions"].shape[1]
    alive = np.arange(T + 1)[None, :] < lengths[:, None]  # acting steps 0..len-1
    active = raw["active"] & alive[..., None]
    signals = raw["signals"]
    ep = Episodes(
        obs=raw["obs"], features=policy.features(raw["obs"]), states=raw["states"], actions=raw["actions"],
        log_probs=raw["log_probs"].astype(np.float32), env_rewards=raw["rewards"], rewards=raw["rewards"],
        active=active, lengths=lengths, success=raw["success"], truncated=raw["truncated"], signals=signals,
        params=raw["params"], seeds=raw["seeds"], snapshots=raw["snapshots"],
        behaviour_log_probs=raw["behaviour_log_probs"].astype(np.float32) if "behaviour_log_probs" in raw else None,
        steps_left=raw.get("steps_left"), cut=raw.get("cut"),
    )
    for spec in specs:
        ep.robustness[spec.name] = spec.agent_robustness(signals, lengths + 1, n_agents=M)
        ep.satisfied[spec.name] = spec.agent_satisfied(signals, lengths + 1, n_agents=M)
    if reward_shaping is not None:
        shaped = np.asarray(reward_shaping(ep), dtype=np.float64)
        if shaped.shape != ep.env_rewards.shape:
            raise ValueError(f"reward_shaping returned shape {shaped.shape}, expected {ep.env_rewards.shape}")
        ep.rewards = np.where(active[:, :T], shaped, 0.0)
    if critic is not None:
        ep.values = critic_values(critic, ep)
    return ep


def critic_inputs(critic: Critic, ep: Episodes, steps: np.ndarray) -> np.ndarray:
    """The critic's inputs (n, M, D) at the n steps where ``steps`` ((B, T') bool over each
    episode's first T' states) is set, in (b, t) order: built on those steps alone, not on the
    padded batch."""
    T = steps.shape[1]
    return critic.features(ep.states[:, :T][steps], ep.obs[:, :T][steps], ep.features[:, :T][steps])


def critic_values(critic: Critic, ep: Episodes) -> np.ndarray:
    """V(s_t) (B,T+1,M) of every episode's states s_0..s_len, computed on those rows alone (in
    padded blocks, batch-invariant as :meth:`Policy.act` is); after an episode's end its
    last value repeats, as its frozen state gives it. A refilled or early-ending batch is mostly
    frozen rows, which are not run through the critic."""
    T1, lengths = ep.obs.shape[1], ep.lengths
    kept = np.arange(T1)[None, :] <= lengths[:, None]  # s_0 .. s_len
    cf = critic_inputs(critic, ep, kept)  # (n, M, D)
    n, M = cf.shape[:2]
    rows = torch.as_tensor(cf.reshape(n * M, -1))
    flat = forward_in_blocks(critic, rows).numpy().reshape(n, M)
    first = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])  # each episode's s_0 in ``flat``
    return flat[first[:, None] + np.minimum(np.arange(T1)[None, :], lengths[:, None])]


def gae(ep: Episodes, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(λ) advantages and returns (B,T,M) per agent.

    An agent's trace continues while it stays active; when the episode is cut
    by the horizon the last value is bootstrapped; a finished agent (or a
    terminated episode) contributes 0 beyond its end.
    """
    if ep.values is None:
        raise ValueError("gae needs values: collect episodes with a critic")
    B, T = ep.rewards.shape[:2]
    v = ep.values
    act = ep.active
    cut = np.zeros((B, T + 1), dtype=bool)
    cut[np.arange(B), ep.lengths] = ep.truncated  # horizon reached after the last step
    adv = np.zeros_like(ep.rewards)
    running = np.zeros((B,) + ep.rewards.shape[2:])
    for t in reversed(range(T)):
        cont = act[:, t + 1]
        boot = cont | (cut[:, t + 1, None] & act[:, t])
        delta = ep.rewards[:, t] + gamma * v[:, t + 1] * boot - v[:, t]
        running = delta + gamma * lam * cont * running
        running = np.where(act[:, t], running, 0.0)
        adv[:, t] = running
    return adv, adv + v[:, :T]
