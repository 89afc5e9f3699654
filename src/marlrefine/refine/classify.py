"""Outcome of each counterexample under a policy, and its class (paper §4).

``irrecoverable``: a spec is violated at the initial state (no policy can help);
``type1``: the task is completed without any violation; ``type2``: no
violation but the task is not completed (the agents hold a safe region);
``uncorrected``: still violated. A counterexample counts as fixed only when
*no* spec is violated (a fix that trades one violation for another is not one).
"""

from __future__ import annotations

import numpy as np

from marlrefine.envs.base import VecEnv
from marlrefine.records import Replay
from marlrefine.rl.evaluate import rollout_outcomes
from marlrefine.rl.networks import Policy
from marlrefine.specs import Spec, earliest_violation


def replay(env: VecEnv, policy: Policy, specs: list[Spec], params: np.ndarray, seeds: np.ndarray) -> Replay:
    """Deterministic replay of every counterexample (exact: same params, same seed)."""
    if len(params) == 0:
        e = np.empty(0)
        return Replay(e.astype(bool), e.astype(int), e.astype(bool), e)
    out = rollout_outcomes(env, policy, specs, params, seeds, deterministic=True)
    violated = np.any([s.violated for s in out.specs.values()], axis=0)
    first = earliest_violation(s.first_violation for s in out.specs.values())
    return Replay(violated, first, out.success, out.returns)


def classify(initial: Replay, final: Replay) -> np.ndarray:
    """Class of each counterexample from its replay under π_old (initial) and π_safe (final)."""
    return np.where(initial.irrecoverable, "irrecoverable",
                    np.where(final.violated, "uncorrected", np.where(final.success, "type1", "type2")))


def corrected_by(after_type1: Replay, after_type2: Replay) -> list[str | None]:
    """The phase after which each counterexample first stopped failing."""
    return ["type1" if not a else ("type2" if not b else None)
            for a, b in zip(after_type1.violated, after_type2.violated)]
