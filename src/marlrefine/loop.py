"""The rules of the counterexample-guided loop: refine until a fresh search comes back empty.

A refinement round (:func:`marlrefine.phases.refine_round`) refines π_k on counterexamples and
gives π_{k+1}; round k+1's campaign then falsifies π_{k+1} (counterexample-guided repair, e.g.
Boetius & Leue 2024). The loop (:func:`marlrefine.phases.loop_phase`) applies these rules to it:

1. a campaign's counterexamples count when they are **recoverable** under the policy it
   falsified (:func:`recoverable`: replayed exactly, violated, but not already at the initial
   state: the same rule as the counterexample table's, :attr:`marlrefine.records.Replay.recoverable`);
2. none: a **confirmation** campaign with another method (``[loop] confirm_method``, same budget);
   none there either: the loop ends, the policy is clean;
3. otherwise, unless ``max_rounds`` refinement rounds are done, the next round refines it on the
   **union** of every counterexample found so far (:func:`union`);
4. π_final is the policy whose campaigns found the fewest recoverable counterexamples
   (:func:`choose_final`): a round can break what the round before had right, and the fresh
   campaigns are the evidence of that.

Round 0 refines π_old in the run directory; round k >= 1 lives in ``RUN/rounds/<k>/`` with the
same layout (``counterexamples.json`` = the union, ``phases/``, ``policies/``, ``retest/`` = round
k+1's campaign, ``confirm/``). Every piece is resumable: campaigns resume from their stores and
phases from ``phases/<name>.json``. The final policy is ``RUN/policies/final``;
``RUN/phases/loop.json`` holds the per-round record (:class:`Round`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from marlrefine.builders import env_from
from marlrefine.config import Config
from marlrefine.records import Counterexample, params_array
from marlrefine.refine.classify import replay
from marlrefine.rl.networks import Policy
from marlrefine.specs import Spec


def recoverable(cfg: Config, policy: Policy, specs: Sequence[Spec], found: list[Counterexample]) -> list[Counterexample]:
    """The counterexamples that ``policy`` violates (any spec, replayed exactly) after the
    initial state: :attr:`marlrefine.records.Replay.recoverable`, not a per-spec test."""
    if not found:
        return []
    env = env_from(cfg, max(1, min(64, len(found))))
    params, seeds = params_array(found, env.param_space.names)
    r = replay(env, policy, list(specs), params, seeds)
    return [c for c, keep in zip(found, r.recoverable, strict=True) if keep]


def union(known: list[Counterexample], new: list[Counterexample]) -> list[Counterexample]:
    """``known`` then the ``new`` ones not already in it (same spec, params and seed), their
    refinement fields cleared."""
    seen = {c.key for c in known}
    fresh = []
    for c in new:
        if c.key not in seen:
            seen.add(c.key)
            fresh.append(c)
    return [replace(c, cls=None, corrected_by=None, violated_after_type1=None, violated_after_type2=None)
            for c in [*known, *fresh]]


@dataclass
class Round:
    """One row of ``loop.json``: the campaign on π_k (k >= 1) and what round k did with it."""

    round: int
    campaign: str  # the directory of the campaign on π_k (relative to the run)
    found: dict[str, int]  # per spec: violating evaluations of the campaign
    recoverable: int  # of its distinct counterexamples, recoverable under π_k
    confirm: dict[str, Any] | None = None  # the confirmation campaign when the first one was clean
    refined_on: int | None = None  # counterexamples in the union π_k was refined on
    still_failing: int | None = None  # of those (not irrecoverable), violated by π_{k+1}
    distance: dict[str, Any] | None = None  # D_v(π_old || π_{k+1}), Eq. 7
    return_kept: float | None = None  # of π_{k+1}, against π_old's nominal return
    return_new: float | None = None  # π_{k+1}'s nominal return
    classes: dict[str, int] | None = None  # the classes of the union under π_{k+1}
    policy: str | None = None  # the checkpoint the campaign falsified (relative to the run)
    # [loop] certificate_rollouts: P(any) of π_old, π_{k-1} and π_k on the round certificate's
    # draws, whether π_k was kept, and how many of its failures are recoverable counterexamples
    certificate: dict[str, Any] | None = None

    @property
    def score(self) -> int:
        """Recoverable counterexamples that the campaigns on π_k found (the confirmation's and the
        round certificate's too)."""
        return (self.recoverable + (self.confirm["recoverable"] if self.confirm else 0)
                + (self.certificate["recoverable"] if self.certificate else 0))

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None or k not in ("policy", "certificate")}


def choose_final(rounds: Sequence[Round]) -> int | None:
    """The index of π_final among the rounds' policies: the fewest recoverable counterexamples
    found by its campaigns (ties go to the earlier, less changed one); None without campaigns."""
    return min(range(len(rounds)), key=lambda i: (rounds[i].score, i)) if rounds else None


def trained_twice(counterexamples: list[Counterexample], trained_rounds: dict[tuple[Any, ...], int]) -> list[Counterexample]:
    """The counterexamples trained on in two refinement rounds or more (candidates for
    ``unresolved``: those π_final still fails)."""
    return [c for c in counterexamples if trained_rounds.get(c.key, 0) >= 2]
