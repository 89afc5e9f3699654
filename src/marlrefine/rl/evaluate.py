"""Evaluate a policy from given initial parameters: returns, task success and,
per spec, robustness (overall and per conjunct), violation and the agents
involved. Shared by ``marlrefine evaluate``, falsification and refinement."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.rl.networks import ActingPolicy, Policy
from marlrefine.rl.rollout import Episodes, ParamStarts, collect_episodes
from marlrefine.specs import Spec, SpecError


@dataclass
class SpecOutcome:
    robustness: np.ndarray  # (n,)
    conjuncts: np.ndarray  # (n,K) per conjunct (a local spec's agents are conjuncts too)
    violated: np.ndarray  # (n,) bool (Boolean semantics)
    first_violation: np.ndarray  # (n,) step index into s_0..s_T, -1 if never
    agents: list[list[int]]  # per episode, the agents the violation is attributed to
    steps: np.ndarray | None = None  # (n,) env steps of each episode (the evaluation's cost)

    def rows(self, index: slice) -> SpecOutcome:
        """The outcome of a contiguous block of the episodes."""
        return SpecOutcome(self.robustness[index], self.conjuncts[index], self.violated[index],
                           self.first_violation[index], self.agents[index],
                           None if self.steps is None else self.steps[index])


@dataclass
class Outcomes:
    params: np.ndarray  # (n,P)
    seeds: np.ndarray  # (n,)
    returns: np.ndarray  # (n,) team return
    lengths: np.ndarray  # (n,)
    success: np.ndarray  # (n,) bool
    specs: dict[str, SpecOutcome]
    task: dict[str, np.ndarray] = field(default_factory=dict)  # env.task_measures per episode

    @property
    def violated(self) -> dict[str, np.ndarray]:
        return {k: v.violated for k, v in self.specs.items()}

    @property
    def robustness(self) -> dict[str, np.ndarray]:
        return {k: v.robustness for k, v in self.specs.items()}


def spec_outcome(spec: Spec, ep: Episodes) -> SpecOutcome:
    """Spec outcome of a batch of episodes (robustness from s_0 to the final state)."""
    lengths = ep.lengths + 1
    ok_agent: np.ndarray = ep.satisfied[spec.name] if spec.name in ep.satisfied else \
        spec.agent_satisfied(ep.signals, lengths, n_agents=ep.active.shape[2])
    ok_t = np.asarray(ok_agent.all(axis=2))
    violated = np.asarray(~ok_t.all(axis=1))
    first = np.where(violated, (~ok_t).argmax(axis=1), -1)
    agents = [np.flatnonzero(~ok_agent[b, first[b]]).tolist() if violated[b] else [] for b in range(len(first))]
    robustness, conjuncts = spec.robustness(ep.signals, lengths), spec.conjunct_robustness(ep.signals, lengths)
    if not (np.isfinite(robustness).all() and np.isfinite(conjuncts).all()):
        raise non_finite_robustness(spec, ep, lengths, robustness, conjuncts)
    return SpecOutcome(robustness, conjuncts, violated, first, agents, np.asarray(ep.lengths, dtype=np.int64))


def non_finite_robustness(spec: Spec, ep: Episodes, lengths: np.ndarray, robustness: np.ndarray,
                          conjuncts: np.ndarray) -> SpecError:
    """The one-line error for a trace whose robustness is not a finite number (never a silent counterexample)."""
    b = int(np.flatnonzero(~np.isfinite(robustness) | ~np.isfinite(conjuncts).all(axis=1))[0])
    start = "" if ep.params is None else f" from params {np.round(ep.params[b], 4).tolist()}"
    steps = spec.step_robustness({k: v[b:b + 1] for k, v in ep.signals.items()}, lengths[b:b + 1])[0]
    first_in_window = min(c.start for c in spec.terms)
    if first_in_window >= int(lengths[b]):
        return SpecError(f"spec '{spec.name}': no step of an episode{start} of {int(lengths[b])} states lies in "
                         f"the formula's always[a:b] window, so its robustness is undefined; shorten the window")
    bad = first_in_window + np.flatnonzero(~np.isfinite(steps[first_in_window:int(lengths[b])]))
    t = int(bad[0]) if bad.size else first_in_window
    return SpecError(f"spec '{spec.name}': robustness is {steps[t]} at step {t} of the episode{start}: the formula "
                     f"divides by zero or reads a non-finite signal; guard it, e.g. x / max(y, 1e-6)")


def rollout_batches(env: VecEnv, policy: ActingPolicy, params: np.ndarray, seeds: np.ndarray,
                    deterministic: bool = True, generator: torch.Generator | None = None,
                    specs: Sequence[Spec] = ()) -> list[tuple[Episodes, slice]]:
    """One episode per parameter row, ``env.num_envs`` at a time; each batch with the slice
    of its rows that are real (the last batch is padded by cycling)."""
    params = env.param_space.check_shape(params)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
    n, B = len(params), env.num_envs
    start = ParamStarts(params, seeds, order="cycle")
    rng = np.random.default_rng(0)  # ParamStarts(cycle) draws nothing from it
    acting = cast(Policy, policy)  # without ε-exploration a rollout reads only ActingPolicy's members
    return [(collect_episodes(env, acting, start, rng, generator, deterministic=deterministic, specs=specs),
             slice(0, min(B, n - lo))) for lo in range(0, n, B)]


def rollout_outcomes(env: VecEnv, policy: ActingPolicy, specs: Sequence[Spec], params: np.ndarray, seeds: np.ndarray,
                     deterministic: bool = True, generator: torch.Generator | None = None) -> Outcomes:
    """Roll out one episode per parameter row and evaluate every spec on it."""
    params = env.param_space.check_shape(params)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
    parts = rollout_batches(env, policy, params, seeds, deterministic, generator, specs)
    cat = np.concatenate
    outs = {}
    for s in specs:
        per = [(spec_outcome(s, ep), k) for ep, k in parts]
        outs[s.name] = SpecOutcome(cat([o.robustness[k] for o, k in per]), cat([o.conjuncts[k] for o, k in per]),
                                   cat([o.violated[k] for o, k in per]), cat([o.first_violation[k] for o, k in per]),
                                   [a for o, k in per for a in o.agents[k]],
                                   cat([o.steps[k] for o, k in per if o.steps is not None]))
    measures = [(env.task_measures(ep.signals, ep.lengths), k) for ep, k in parts]
    task = {name: cat([m[name][k] for m, k in measures]) for name in measures[0][0]} if measures else {}
    return Outcomes(params, seeds, cat([ep.returns()[k] for ep, k in parts]), cat([ep.lengths[k] for ep, k in parts]),
                    cat([ep.success[k] for ep, k in parts]), outs, task)
