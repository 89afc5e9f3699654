"""A falsification campaign: ``budget`` evaluations in batches of ``q``, each batch evaluated by
a batch evaluator (one vectorised rollout in this process, or split over Ray actors: see
:mod:`marlrefine.parallel`); every evaluation stored; resumable."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from marlrefine import records
from marlrefine.envs.base import ParamSpace, VecEnv
from marlrefine.falsify.base import Falsifier
from marlrefine.falsify.store import EvaluationStore
from marlrefine.records import Counterexample, params_array
from marlrefine.rl.evaluate import SpecOutcome, rollout_outcomes
from marlrefine.rl.networks import ActingPolicy, Policy
from marlrefine.specs import Spec


class BatchEvaluator(Protocol):
    """Evaluates one spec on a batch of starts (``marlrefine.parallel`` has the backends)."""

    spec: Spec
    param_space: ParamSpace

    def evaluate(self, params: np.ndarray, seeds: np.ndarray) -> SpecOutcome: ...


def evaluation_seed(seed: int, index: int) -> int:
    """The episode seed of evaluation ``index`` in a campaign seeded ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0] & 0x7FFFFFFF)


@dataclass
class CampaignResult:
    spec: str
    method: str
    records: list[dict[str, Any]] = field(default_factory=list)

    @property
    def evaluations(self) -> int:
        return len(self.records)

    @property
    def violations(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r["violated"]]

    @property
    def first_counterexample(self) -> int | None:
        """1-based number of evaluations until the first counterexample (None if none)."""
        return next((k + 1 for k, r in enumerate(self.records) if r["violated"]), None)

    @property
    def lowest_robustness(self) -> float:
        return min((r["robustness"] for r in self.records), default=float("nan"))


class Campaign:
    """One spec's resumable campaign, a batch at a time: :meth:`propose` the next starts (None when
    the budget is spent or the integer space exhausted), evaluate them anywhere, :meth:`record`
    the outcome. :func:`run_campaigns` drives any number of them."""

    def __init__(self, spec: Spec, falsifier: Falsifier, store: EvaluationStore, budget: int, batch: int, seed: int):
        self.spec, self.falsifier, self.store = spec, falsifier, store
        self.budget, self.batch, self.seed = budget, batch, seed
        self.result = CampaignResult(spec.name, falsifier.method, store.load())
        if len(self.result.records) > budget:
            logging.getLogger("marlrefine").warning(
                f"note: '{store.path}' already holds {len(self.result.records)} evaluations, more than the budget of "
                f"{budget}; nothing new is evaluated and all {len(self.result.records)} are reported")
        space = falsifier.space
        # continuing a history-dependent falsifier: ask for each stored batch again (the same rows,
        # by determinism) before telling it; stop re-asking at the first batch it would not propose
        reask = falsifier.history_dependent and len(self.result.records) < budget
        for group in _batches(self.result.records):
            params = params_array(group, space.names)[0]
            if reask:
                with warnings.catch_warnings():  # a fallback was warned about when the batch was made
                    warnings.simplefilter("ignore")
                    reask = np.array_equal(falsifier.ask(len(group)), params)
            falsifier.tell(params, np.array([r["conjuncts"] for r in group]), np.array([r["violated"] for r in group]))
        self.done = False

    def propose(self) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """The next batch: (params, episode seeds, whether BO fell back to a space-filling batch)."""
        if self.done or len(self.result.records) >= self.budget:
            self.done = True
            return None
        n = min(self.batch, self.budget - len(self.result.records))
        fallbacks = getattr(self.falsifier, "fallbacks", 0)
        params = self.falsifier.ask(n)
        fell_back = getattr(self.falsifier, "fallbacks", 0) > fallbacks  # BO proposed this batch space-filling
        if len(params) == 0:
            self.done = True  # the whole (integer) space has been evaluated
            return None
        start = len(self.result.records)
        return params, np.array([evaluation_seed(self.seed, start + k) for k in range(len(params))]), fell_back

    def record(self, params: np.ndarray, seeds: np.ndarray, fell_back: bool, out: SpecOutcome) -> None:
        """Store the batch's outcome and tell the falsifier."""
        start = len(self.result.records)
        b = self.result.records[-1]["batch"] + 1 if self.result.records else 0
        recs = []
        for k, row in enumerate(self.falsifier.space.as_dict(params)):
            recs.append({
                "index": start + k, "batch": b, "batch_size": len(params), "method": self.falsifier.method,
                "params": row, "seed": int(seeds[k]), "robustness": float(out.robustness[k]),
                "conjuncts": [float(v) for v in out.conjuncts[k]], "violated": bool(out.violated[k]),
                "violation_step": int(out.first_violation[k]), "agents": out.agents[k],
                **({"steps": int(out.steps[k])} if out.steps is not None else {}),
                **({"fallback": True} if fell_back else {}),
            })
        self.store.append(recs)
        self.falsifier.tell(params, out.conjuncts, out.violated)
        self.result.records.extend(recs)


# A round's batches, (campaign, params, seeds) each, to their outcomes (one per batch, in order)
Evaluate = Callable[[list[tuple[Campaign, np.ndarray, np.ndarray]]], list[SpecOutcome]]


def run_campaigns(campaigns: Sequence[Campaign], evaluate: Evaluate,
                  on_batch: Callable[[CampaignResult], None] | None = None) -> None:
    """The one campaign loop: each round, every unfinished campaign proposes its next batch,
    ``evaluate`` scores the round's batches, each is recorded; until every budget is spent (or
    the integer space exhausted)."""
    for campaign in campaigns:
        if on_batch is not None and campaign.result.records:
            on_batch(campaign.result)
    while True:
        proposals: list[tuple[Campaign, tuple[np.ndarray, np.ndarray, bool]]] = []
        for c in campaigns:
            if (proposal := c.propose()) is not None:
                proposals.append((c, proposal))
        if not proposals:
            return
        outcomes = evaluate([(c, params, seeds) for c, (params, seeds, _) in proposals])
        for (campaign, (params, seeds, fell_back)), out in zip(proposals, outcomes, strict=True):
            campaign.record(params, seeds, fell_back, out)
            if on_batch is not None:
                on_batch(campaign.result)


def run_campaign(evaluator: BatchEvaluator, campaign: Campaign,
                 on_batch: Callable[[CampaignResult], None] | None = None) -> CampaignResult:
    """``campaign`` (resumed from its store) evaluated by ``evaluator``, a batch at a time."""
    run_campaigns([campaign], lambda batches: [evaluator.evaluate(p, s) for _, p, s in batches], on_batch)
    return campaign.result


def one_rollout(env: VecEnv, policy: ActingPolicy, deterministic: bool = True) -> Evaluate:
    """Evaluates a round's batches as one vectorised rollout of ``env`` (at least the sum of the
    batches wide), each batch scored on its own campaign's spec: the same outcomes as alone,
    since acting and env steps are batch-invariant."""
    def evaluate(batches: list[tuple[Campaign, np.ndarray, np.ndarray]]) -> list[SpecOutcome]:
        specs = list({c.spec.name: c.spec for c, _, _ in batches}.values())
        out = rollout_outcomes(env, policy, specs, np.concatenate([p for _, p, _ in batches]),
                               np.concatenate([s for _, _, s in batches]), deterministic)
        ends = np.cumsum([len(p) for _, p, _ in batches])
        return [out.specs[c.spec.name].rows(slice(end - len(p), end)) for (c, p, _), end in zip(batches, ends)]
    return evaluate


def run_campaigns_together(env: VecEnv, policy: ActingPolicy, campaigns: Sequence[Campaign], deterministic: bool = True,
                           on_batch: Callable[[CampaignResult], None] | None = None) -> None:
    """Several specs' campaigns in lock-step, each round's batches in :func:`one_rollout`. A
    campaign's records are those :func:`run_campaign` gives it alone."""
    run_campaigns(campaigns, one_rollout(env, policy, deterministic), on_batch)


def _batches(records: list[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    groups: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault(r["batch"], []).append(r)
    return [groups[k] for k in sorted(groups)]


def distinct_counterexamples(records: Sequence[dict[str, Any]], space: ParamSpace, radius: float) -> list[dict[str, Any]]:
    """Greedy de-duplication by unit-cube distance: keep a counterexample farther than ``radius`` from all kept."""
    kept, units = list[dict[str, Any]](), list[np.ndarray]()
    for r in records:
        if not r["violated"]:
            continue
        u = space.to_unit(params_array([r], space.names)[0])[0]
        if all(((u - v) ** 2).sum() > radius ** 2 for v in units):
            kept.append(r)
            units.append(u)
    return kept


def write_counterexamples(run: str | Path, results: dict[str, CampaignResult], space: ParamSpace, radius: float) -> Path:
    """``counterexamples.json``: the distinct counterexamples of every spec, refinement fields still null."""
    items = [Counterexample.from_evaluation(name, r) for name, res in results.items()
             for r in distinct_counterexamples(res.records, space, radius)]
    return records.write_counterexamples(Path(run) / "counterexamples.json", items)


def exhaustive_counterexamples(env: VecEnv, policy: Policy, specs: Sequence[Spec], seed: int = 0,
                               deterministic: bool = True) -> dict[str, np.ndarray]:
    """Ground truth on an integer space: every valid start evaluated; spec -> violating params (n,P)."""
    params = env.param_space.enumerate()
    seeds = np.array([evaluation_seed(seed, k) for k in range(len(params))])
    out = rollout_outcomes(env, policy, specs, params, seeds, deterministic)
    return {s.name: params[out.specs[s.name].violated] for s in specs}
