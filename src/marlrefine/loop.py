"""The counterexample-guided loop: refine until a fresh search comes back empty.

One pass (:mod:`marlrefine.pipeline`) refines π_old on the counterexamples of one campaign and
then falsifies the result with a fresh campaign (the retest). The loop continues from there
(counterexample-guided repair, e.g. Boetius & Leue 2024). Round k looks at the campaign on π_k:

1. the campaign's counterexamples that are **recoverable** under π_k, classified as the
   counterexample table is (:func:`recoverable`: violated, but not already at the initial state);
2. none: a **confirmation** campaign with another method (``[loop] confirm_method``, same budget)
   on π_k; none there either: the loop ends, π_k is clean;
3. otherwise, unless ``max_rounds`` refinements are done, π_k is refined (Type-1, recheck,
   Type-2, classify: the phases of :mod:`marlrefine.phases`) on the **union** of every
   counterexample found so far, giving π_{k+1}; π_{k+1} is falsified with a fresh campaign
   (falsify seed + k + 1) and measured against the original π_old (D_v, return kept).

π_final is the π_k whose campaigns found the fewest recoverable counterexamples (the clean one
when there is one): a round can break what the round before had right, and the fresh campaigns
are the evidence of that.

Round 0 is the pass itself (the run directory's root). Round k >= 1 lives in ``RUN/rounds/<k>/``
with the same layout (``counterexamples.json`` = the union, ``phases/``, ``policies/``,
``retest/``, ``confirm/``). Every piece is resumable: campaigns resume from their stores and
phases from ``phases/<name>.json``, so a killed loop continues at the round and phase in flight.
The final policy is ``RUN/policies/final``; ``RUN/phases/loop.json`` holds the per-round record.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, replace
from pathlib import Path

from marlrefine.builders import env_from, specs_from
from marlrefine.config import Config
from marlrefine.falsify.store import read_records
from marlrefine.phases import SeedStreams, falsify_phase, measure_phase, resumable
from marlrefine.records import Counterexample, Measurement, params_array, read_counterexamples, write_counterexamples
from marlrefine.refine.classify import replay
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.networks import Policy
from marlrefine.run_store import Run


def recoverable(cfg: Config, policy: Policy, found: list[Counterexample]) -> list[Counterexample]:
    """The counterexamples that ``policy`` violates (any spec, replayed exactly) after the
    initial state: the same test as the counterexample table's ``irrecoverable`` class, not a
    per-spec one."""
    if not found:
        return []
    params, seeds = params_array(found, env_from(cfg, 1).param_space.names)
    r = replay(env_from(cfg, max(1, min(64, len(found)))), policy, specs_from(cfg), params, seeds)
    return [c for c, bad, first in zip(found, r.violated, r.first_violation, strict=True) if bad and first > 0]


def _key(c: Counterexample) -> tuple:
    return (c.spec, tuple(sorted(c.params.items())), c.seed)


def union(known: list[Counterexample], new: list[Counterexample]) -> list[Counterexample]:
    """``known`` then the ``new`` ones not already in it (same spec, params and seed), their
    refinement fields cleared."""
    seen = {_key(c) for c in known}
    fresh = []
    for c in new:
        if _key(c) not in seen:
            seen.add(_key(c))
            fresh.append(c)
    clear = dict(cls=None, corrected_by=None, violated_after_type1=None, violated_after_type2=None)
    return [replace(c, **clear) for c in [*known, *fresh]]


@dataclass
class Round:
    """One row of ``loop.json``: the campaign on π_k and what round k did with it."""

    round: int
    campaign: str  # the directory of the campaign on π_k (relative to the run)
    found: dict[str, int]  # per spec: violating evaluations of the campaign
    recoverable: int  # of its distinct counterexamples, recoverable under π_k
    confirm: dict | None = None  # the confirmation campaign when the first one was clean
    refined_on: int | None = None  # counterexamples in the union π_k was refined on
    still_failing: int | None = None  # of those (recoverable), violated by π_{k+1}
    distance: dict | None = None  # D_v(π_old || π_{k+1}), Eq. 7
    return_kept: float | None = None  # of π_{k+1}, against π_old's nominal return

    def to_json(self) -> dict:
        return dict(self.__dict__)


def _found(campaign: Path, cfg: Config) -> dict[str, int]:
    """Per spec: the campaign's evaluations that violated it."""
    out = {}
    for spec in cfg.specs:
        store = campaign / "falsify" / f"{spec.name}.jsonl"
        out[spec.name] = sum(r["violated"] for r in read_records(store)) if store.exists() else 0
    return out


def _campaign(cfg: Config, policy: Policy, out: Path, method: str, seed: int, progress: bool) -> list[Counterexample]:
    """A (resumable) campaign on every spec into ``out``; its distinct counterexamples."""
    falsify_phase(replace(cfg, falsify=replace(cfg.falsify, method=method, seed=seed)), policy, out, progress)
    return read_counterexamples(out / "counterexamples.json")


def run_loop(run: Run, old: Policy, refine_round) -> dict:
    """Rounds 1.. after the pass in ``run`` (round 0); returns the loop's record.

    ``refine_round(store, policy, critic, seeds, campaign)`` runs the refinement phases of one
    round in ``store`` (:func:`marlrefine.pipeline.refine_counterexamples`); ``campaign`` is the
    directory of the campaign on the policy being refined.
    """
    cfg, lc, progress = run.cfg, run.cfg.loop, run.progress
    nominal_return = Measurement.from_json(run.done("measure")).return_old
    union_so_far = read_counterexamples(run.path / "counterexamples.json")
    trained_rounds = {_key(c): 1 for c in union_so_far}  # refinement rounds each was trained in
    policy, critic = run.load_policy("safe")
    campaign = run.path / "retest"
    rounds, clean, policy_dirs = [], False, []
    # one pass without its retest ([refine] retest = false) asks for no further campaign
    for k in range(1, lc.max_rounds + 1 if (cfg.refine.retest or lc.max_rounds > 1) else 1):
        found = _campaign(cfg, policy, campaign, cfg.falsify.method, cfg.falsify.seed + k, progress)
        new = recoverable(cfg, policy, found)
        row = Round(k, campaign.relative_to(run.path).as_posix(), _found(campaign, cfg), len(new))
        rounds.append(row)
        policy_dirs.append(campaign.parent / "policies" / "safe")
        if not new:
            confirm_dir = campaign.parent / "confirm"
            confirmed = _campaign(cfg, policy, confirm_dir, lc.confirm_method, cfg.falsify.seed + k, progress)
            new = recoverable(cfg, policy, confirmed)
            row.confirm = {"campaign": confirm_dir.relative_to(run.path).as_posix(), "method": lc.confirm_method,
                           "found": _found(confirm_dir, cfg), "recoverable": len(new)}
            if not new:
                clean = True
                break
        if k == lc.max_rounds:
            break
        union_so_far = union(union_so_far, new)
        store = Run(run.path / "rounds" / str(k), replace(cfg, refine=replace(cfg.refine, baselines=False)),
                    progress)
        (store.path / "phases").mkdir(parents=True, exist_ok=True)
        (store.path / "logs").mkdir(exist_ok=True)
        if not (store.path / "counterexamples.json").exists():
            write_counterexamples(store.path / "counterexamples.json", union_so_far)
        seeds = SeedStreams(cfg.refine.seed).for_round(k)
        refine_round(store, policy, critic, seeds, campaign)
        policy, critic = store.load_policy("safe")
        classified = read_counterexamples(store.path / "counterexamples.json")
        for c in union_so_far:
            trained_rounds[_key(c)] = trained_rounds.get(_key(c), 0) + 1
        m = resumable(store, "measure", Measurement, lambda: measure_phase(cfg, old, policy, classified, seeds))
        rec = [c for c in classified if c.cls != "irrecoverable"]
        row.refined_on = len(classified)
        row.still_failing = sum(bool(c.violated_after_type2) for c in rec)
        row.distance = m.distance
        row.return_kept = (m.return_new / nominal_return) if nominal_return else None
        campaign = store.path / "retest"
    # π_final: the policy whose fresh campaigns found the fewest recoverable counterexamples (a
    # round can break what the one before had right; ties go to the earlier, less changed one)
    best = min(range(len(rounds)), key=lambda i: (_score(rounds[i]), i)) if rounds else None
    source = policy_dirs[best] if rounds else run.path / "policies" / "safe"
    final = run.path / "policies" / "final"
    if final.exists():
        shutil.rmtree(final)
    shutil.copytree(source, final)
    policy = load_checkpoint(final, expect=run.arch)[0]
    unresolved = _unresolved(cfg, policy, union_so_far, trained_rounds)
    record = {"rounds": [r.to_json() for r in rounds], "clean": clean if rounds else None, "max_rounds": lc.max_rounds,
              "refinement_rounds": 1 + sum(r.refined_on is not None for r in rounds),
              "final": final.relative_to(run.path).as_posix(),
              "final_round": None if best is None else rounds[best].round,
              "unresolved": [c.to_json() for c in unresolved]}
    return record


def _score(row: Round) -> int:
    """Recoverable counterexamples that the campaigns on π_k found (the confirmation's too)."""
    return row.recoverable + (row.confirm["recoverable"] if row.confirm else 0)


def _unresolved(cfg: Config, policy: Policy, cex: list[Counterexample], trained: dict) -> list[Counterexample]:
    """Counterexamples trained on in two rounds or more that π_final still fails (recoverable ones)."""
    twice = [c for c in cex if trained.get(_key(c), 0) >= 2]
    return recoverable(cfg, policy, twice)

