"""A falsification campaign: ``budget`` evaluations in batches of ``q``, each batch evaluated by
a batch evaluator (one vectorised rollout in this process, or split over Ray actors: see
:mod:`marlrefine.parallel`); every evaluation stored; resumable."""

from __future__ import annotations

import logging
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
from marlrefine.rl.networks import Policy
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


def run_campaign(evaluator: BatchEvaluator, falsifier: Falsifier, store: EvaluationStore, budget: int, batch: int,
                 seed: int, on_batch: Callable[[CampaignResult], None] | None = None) -> CampaignResult:
    """Resume from ``store``, then evaluate until ``budget`` (or the space is exhausted), ``batch``
    starts at a time (the evaluator's rollout width)."""
    space: ParamSpace = evaluator.param_space
    spec = evaluator.spec
    result = CampaignResult(spec.name, falsifier.method, store.load())
    if len(result.records) > budget:
        logging.getLogger("marlrefine").warning(
            f"note: '{store.path}' already holds {len(result.records)} evaluations, more than the budget of "
            f"{budget}; nothing new is evaluated and all {len(result.records)} are reported")
    for group in _batches(result.records):
        falsifier.tell(params_array(group, space.names)[0],
                       np.array([r["conjuncts"] for r in group]), np.array([r["violated"] for r in group]))
    if on_batch is not None and result.records:
        on_batch(result)
    while len(result.records) < budget:
        n = min(batch, budget - len(result.records))
        fallbacks = getattr(falsifier, "fallbacks", 0)
        params = falsifier.ask(n)
        fell_back = getattr(falsifier, "fallbacks", 0) > fallbacks  # BO proposed this batch space-filling
        if len(params) == 0:
            break  # the whole (integer) space has been evaluated
        start = len(result.records)
        seeds = np.array([evaluation_seed(seed, start + k) for k in range(len(params))])
        out = evaluator.evaluate(params, seeds)
        b = result.records[-1]["batch"] + 1 if result.records else 0
        recs = []
        for k, row in enumerate(space.as_dict(params)):
            recs.append({
                "index": start + k, "batch": b, "batch_size": len(params), "method": falsifier.method,
                "params": row, "seed": int(seeds[k]), "robustness": float(out.robustness[k]),
                "conjuncts": [float(v) for v in out.conjuncts[k]], "violated": bool(out.violated[k]),
                "violation_step": int(out.first_violation[k]), "agents": out.agents[k],
                **({"steps": int(out.steps[k])} if out.steps is not None else {}),
                **({"fallback": True} if fell_back else {}),
            })
        store.append(recs)
        falsifier.tell(params, out.conjuncts, out.violated)
        result.records.extend(recs)
        if on_batch is not None:
            on_batch(result)
    return result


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
