"""Failure modes as readable rules: where in the parameter box each spec fails (``marlrefine explain``).

For each spec, a shallow decision tree (scikit-learn's CART) is fitted on the evaluations at
hand. These are the campaign's (``falsify/<spec>.jsonl``, weight 1) and, where the run has a
certificate, its rollouts of π_old, whose importance weights are normalised to mean 1 so that
they stand for the uniform distribution on the box. Each leaf that predicts a failure is an
axis-aligned box, read as a rule: "collision when mid_offset ≥ 4.91 and mid_speed ≥ 0.87".

Per rule (:class:`Rule`):

- its share of the box's volume (the valid points' share, exact on a finite space);
- its share of the failures found;
- its precision and recall on held-back evaluations: on a finite space every valid point, rolled
  out (exact ground truth); otherwise the 30 % of the evaluations the tree was not fitted on;
- its failure rate under π_old and π_final (:class:`BoxRate`): every valid point of the box on a
  finite space, else uniform rollouts inside it, with Clopper–Pearson 95 % intervals.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marlrefine.certify.estimate import clopper_pearson
from marlrefine.config import Config
from marlrefine.envs.base import ParamSpace
from marlrefine.errors import RunDirError
from marlrefine.falsify.store import read_records
from marlrefine.records import params_array
from marlrefine.rl.networks import Policy
from marlrefine.specs import Spec

FORMAT = "marlrefine-explain/1"
HELD_BACK = 0.3  # share of the evaluations held back on a continuous space
VOLUME_SAMPLES = 20_000  # uniform draws that estimate a rule's volume share on a continuous space
EXACT_LIMIT = 100_000  # a finite box of at most this many valid points is rated on all of them


@dataclass(frozen=True)
class Evaluations:
    """A spec's evaluations of π_old: parameter rows, violated or not, and weights."""

    params: np.ndarray  # (n, P)
    violated: np.ndarray  # (n,) bool
    weights: np.ndarray  # (n,)
    source: np.ndarray  # (n,) "campaign" | "certificate"

    def rows(self, index: np.ndarray) -> Evaluations:
        return Evaluations(self.params[index], self.violated[index], self.weights[index], self.source[index])


@dataclass
class BoxRate:
    """How often a policy fails inside a rule's box: p with a 95 % interval over ``n`` starts."""

    p: float
    low: float
    high: float
    violations: int
    n: int
    method: str  # "exact" (every valid point of the box) or "mc" (uniform rollouts inside it)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Rule:
    """A failure mode: an axis-aligned box of the parameter space where ``spec`` fails."""

    spec: str
    bounds: dict[str, tuple[float, float]]  # the constrained parameters only (the others: their full range)
    volume: float  # share of the valid points of the box that lie in it
    failures_share: float  # share of the failures found (the evaluations the tree was fitted on) inside it
    precision: float | None  # of the held-back evaluations inside it, the share that fail
    recall: float | None  # of the held-back failures, the share inside it
    held_back: str  # "exhaustive" (every valid point) or "split" (30 % of the evaluations)
    rates: dict[str, BoxRate] = field(default_factory=dict)  # "old", "final"

    def text(self, space: ParamSpace) -> str:
        """The rule in words: "collision when mid_offset ≥ 4.91 and mid_speed ≥ 0.87"."""
        parts = []
        for name, (lo, hi) in self.bounds.items():
            i = space.names.index(name)
            at_low, at_high = lo <= space.low[i], hi >= space.high[i]
            if not at_low and not at_high:
                parts.append(f"{_num(lo)} ≤ {name} ≤ {_num(hi)}")
            elif not at_low:
                parts.append(f"{name} ≥ {_num(lo)}")
            elif not at_high:
                parts.append(f"{name} ≤ {_num(hi)}")
        return f"{self.spec} when " + (" and ".join(parts) if parts else "anywhere")

    def contains(self, space: ParamSpace, params: np.ndarray) -> np.ndarray:
        inside = np.ones(len(params), dtype=bool)
        for name, (lo, hi) in self.bounds.items():
            column = params[:, space.names.index(name)]
            inside &= (column >= lo) & (column <= hi)
        return inside

    def to_json(self, space: ParamSpace) -> dict[str, Any]:
        return {"spec": self.spec, "rule": self.text(space), "bounds": {k: list(v) for k, v in self.bounds.items()},
                "volume": self.volume, "failures_share": self.failures_share, "precision": self.precision,
                "recall": self.recall, "held_back": self.held_back,
                "rates": {k: v.to_json() for k, v in self.rates.items()}}


def _num(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


# --------------------------------------------------------------------------- #
# the evaluations                                                             #
# --------------------------------------------------------------------------- #
def run_evaluations(run: Path, spec: str, names: tuple[str, ...]) -> Evaluations:
    """The campaign's evaluations of ``spec`` in ``run`` and, when there is a certificate of π_old
    (``certify/old/`` of a run, or ``certify/`` of a ``marlrefine certify`` directory), its rollouts."""
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]] = []
    store = run / "falsify" / f"{spec}.jsonl"
    if store.exists():
        records = read_records(store)
        if records:
            params, _ = params_array(records, names)
            parts.append((params, np.array([bool(r["violated"]) for r in records]), np.ones(len(records)), "campaign"))
    for rollouts in (run / "certify" / "old" / "certify" / "rollouts.jsonl", run / "certify" / "rollouts.jsonl"):
        if rollouts.exists():
            records = [r for r in _certificate_records(rollouts) if spec in r["violated"]]
            if records:
                params, _ = params_array(records, names)
                weights = np.array([float(r["weight"]) for r in records])
                weights = weights / weights.mean() if weights.mean() > 0 else np.ones(len(records))
                parts.append((params, np.array([bool(r["violated"][spec]) for r in records]), weights, "certificate"))
            break
    if not parts:
        return Evaluations(np.empty((0, len(names))), np.empty(0, bool), np.empty(0), np.empty(0, dtype=str))
    return Evaluations(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                       np.concatenate([p[2] for p in parts]),
                       np.concatenate([np.full(len(p[0]), p[3]) for p in parts]))


def _certificate_records(path: Path) -> list[dict[str, Any]]:
    """The records of a certificate's final stage (the draws its estimate is made from)."""
    from marlrefine.certify.campaign import rollout_problem

    records = read_records(path, rollout_problem)
    last = max((r["stage"] for r in records), default=None)
    return [r for r in records if r["stage"] == last]


# --------------------------------------------------------------------------- #
# the rules                                                                   #
# --------------------------------------------------------------------------- #
def fit_rules(space: ParamSpace, spec: str, ev: Evaluations, max_depth: int = 3, max_rules: int = 3,
              seed: int = 0) -> list[Rule]:
    """The failure boxes of a depth-``max_depth`` tree on ``ev`` (unit-cube features), the
    ``max_rules`` that hold the most failures; each leaf's box is the intersection of its path's
    splits. Precision, recall and rates are left for :func:`score_rules` and :func:`rate_rules`."""
    from sklearn.tree import DecisionTreeClassifier

    if not ev.violated.any():
        return []
    X = space.to_unit(ev.params)
    tree = DecisionTreeClassifier(max_depth=max_depth, min_samples_leaf=max(2, len(X) // 100),
                                  class_weight="balanced", random_state=seed)
    tree.fit(X, ev.violated.astype(int), sample_weight=ev.weights)
    t = tree.tree_
    leaves: list[tuple[int, np.ndarray, np.ndarray]] = []

    def walk(node: int, lo: np.ndarray, hi: np.ndarray) -> None:
        if t.children_left[node] == -1:
            leaves.append((node, lo, hi))
            return
        f, thr = int(t.feature[node]), float(t.threshold[node])
        left_hi, right_lo = hi.copy(), lo.copy()
        left_hi[f], right_lo[f] = min(hi[f], thr), max(lo[f], thr)
        walk(int(t.children_left[node]), lo, left_hi)
        walk(int(t.children_right[node]), right_lo, hi)

    walk(0, np.zeros(space.dim), np.ones(space.dim))
    leaf_of = tree.apply(X)
    rules = []
    for node, lo, hi in leaves:
        mine = leaf_of == node
        if int(np.argmax(t.value[node][0])) != 1 or not ev.violated[mine].any():
            continue
        box_lo, box_hi = space.low + lo * (space.high - space.low), space.low + hi * (space.high - space.low)
        bounds = {}
        for i, name in enumerate(space.names):
            if lo[i] > 0 or hi[i] < 1:
                a, b = float(box_lo[i]), float(box_hi[i])
                if space.integer[i]:  # a split at 2.5 means "≥ 3" / "≤ 2"
                    a, b = (float(np.ceil(a)) if lo[i] > 0 else a), (float(np.floor(b)) if hi[i] < 1 else b)
                bounds[name] = (a, b)
        share = float(ev.violated[mine].sum() / ev.violated.sum())
        rules.append(Rule(spec, bounds, 0.0, share, None, None, ""))
    rules.sort(key=lambda r: -r.failures_share)
    return rules[:max_rules]


def volume_share(space: ParamSpace, rule: Rule, seed: int = 0) -> float:
    """The share of the valid points of the box inside ``rule``: counted on a finite space, the
    product of the interval shares on a plain continuous box, else estimated from
    :data:`VOLUME_SAMPLES` uniform draws (a constraint, or mixed integer parameters)."""
    points = space.grid(limit=1_000_000)
    if points is None and space.constraint is None and not space.integer.any():  # a plain box: exact
        share = 1.0
        for name, (lo, hi) in rule.bounds.items():
            i = space.names.index(name)
            width = space.high[i] - space.low[i]
            share *= (min(hi, space.high[i]) - max(lo, space.low[i])) / width if width > 0 else 1.0
        return float(max(share, 0.0))
    if points is None:
        points = space.sample(VOLUME_SAMPLES, np.random.default_rng(seed))
    return float(rule.contains(space, points).mean()) if len(points) else 0.0


def score_rules(space: ParamSpace, rules: list[Rule], held_params: np.ndarray, held_violated: np.ndarray,
                held_weights: np.ndarray, how: str) -> None:
    """Each rule's (weighted) precision and recall on the held-back evaluations, in place."""
    for rule in rules:
        inside = rule.contains(space, held_params)
        w_in, w_fail = held_weights[inside].sum(), held_weights[held_violated].sum()
        rule.precision = float(held_weights[inside & held_violated].sum() / w_in) if w_in > 0 else None
        rule.recall = float(held_weights[inside & held_violated].sum() / w_fail) if w_fail > 0 else None
        rule.held_back = how


def box_space(space: ParamSpace, rule: Rule) -> ParamSpace:
    """The rule's box as a parameter space of its own (the env's constraint kept). Its bounds are
    clamped to the box: one mapped back from the unit cube can pass it by a rounding."""
    inside = {}
    for name, (lo, hi) in rule.bounds.items():
        i = space.names.index(name)
        inside[name] = (max(space.low[i], lo), min(space.high[i], hi))
    return space.narrowed(inside)


def box_rate(cfg: Config, policy: Policy, spec: Spec, space: ParamSpace, rule: Rule, samples: int,
             seed: int) -> BoxRate:
    """How often ``policy`` fails ``spec`` from starts in ``rule``'s box: every valid point of a finite
    box (exact, up to :data:`EXACT_LIMIT` points), else ``samples`` uniform ones (Clopper–Pearson)."""
    from marlrefine.experiment import evaluate_policy

    box = box_space(space, rule)
    points = box.grid(limit=max(samples, EXACT_LIMIT))
    method = "exact" if points is not None else "mc"
    if points is None:
        points = box.sample(samples, np.random.default_rng(seed))
    if len(points) == 0:
        return BoxRate(0.0, 0.0, 1.0, 0, 0, method)
    out = evaluate_policy(cfg, policy, params=points, seed=seed, specs=[spec])
    k, n = int(out.specs[spec.name].violated.sum()), len(points)
    low, high = (k / n, k / n) if method == "exact" else clopper_pearson(k, n)
    return BoxRate(k / n, low, high, k, n, method)


@dataclass(frozen=True)
class Exhaustive:
    """Every valid point of a finite space, and from which of them each policy violates the spec
    (each policy rolled out once, then every rule's box read off by a mask)."""

    points: np.ndarray  # (n, P)
    violated: dict[str, np.ndarray]  # policy name -> (n,) bool

    def rate(self, space: ParamSpace, rule: Rule, name: str) -> BoxRate:
        """``name``'s exact failure rate over the valid points of ``rule``'s box."""
        inside = rule.contains(space, self.points)
        k, n = int((self.violated[name] & inside).sum()), int(inside.sum())
        return BoxRate(k / n, k / n, k / n, k, n, "exact") if n else BoxRate(0.0, 0.0, 1.0, 0, 0, "exact")


def explain_spec(cfg: Config, space: ParamSpace, spec: Spec, ev: Evaluations, policies: dict[str, Policy],
                 samples: int, seed: int = 0, exhaustive: Exhaustive | None = None) -> list[Rule]:
    """The rules of one spec, scored and rated. ``exhaustive`` (a finite space, π_old among its
    policies): every valid point is the held-back set, the rules are fitted on the campaign's
    evaluations alone (an exact certificate would hold the answer), and the rates are exact;
    otherwise 30 % of ``ev`` is held back and the rates come from :func:`box_rate`."""
    if exhaustive is not None:  # fitted on the campaign alone, held back: every valid start
        campaign = ev.rows(np.flatnonzero(ev.source == "campaign"))
        fit = campaign if campaign.violated.any() else ev
        n = len(exhaustive.points)
        held = Evaluations(exhaustive.points, exhaustive.violated["old"], np.ones(n), np.full(n, "exhaustive"))
        how = "exhaustive"
    else:
        order = np.random.default_rng(seed).permutation(len(ev.params))
        cut = int(round(len(order) * (1 - HELD_BACK)))
        fit, held = ev.rows(order[:cut]), ev.rows(order[cut:])
        how = "split"
    rules = fit_rules(space, spec.name, fit, seed=seed)
    score_rules(space, rules, held.params, held.violated, held.weights, how)
    for rule in rules:
        rule.volume = volume_share(space, rule, seed)
        for name, policy in policies.items():
            rule.rates[name] = (exhaustive.rate(space, rule, name) if exhaustive is not None
                                else box_rate(cfg, policy, spec, space, rule, samples, seed))
    return rules


# --------------------------------------------------------------------------- #
# a run                                                                       #
# --------------------------------------------------------------------------- #
def explain_run(run: Path, cfg: Config, policies: dict[str, Policy], samples: int = 200, seed: int = 0,
                progress: bool = True) -> dict[str, Any]:
    """Every spec's rules for the run (or falsify / certify directory) ``run``; writes
    ``run/explain.json``. ``policies``: the ones to rate each rule under ("old", "final")."""
    from marlrefine.builders import specs_from
    from marlrefine.experiment import evaluate_policy
    from marlrefine.progress import progress_bar
    from marlrefine.rundir import write_json

    space = cfg.probe_env.param_space
    specs = specs_from(cfg)
    points = space.grid(limit=EXACT_LIMIT)
    outcomes = {}
    if points is not None and "old" in policies:  # a finite space: each policy on every valid point, once
        outcomes = {name: evaluate_policy(cfg, policy, params=points, seed=seed, specs=specs).specs
                    for name, policy in policies.items()}
    out: dict[str, Any] = {"format": FORMAT, "samples": samples, "seed": seed, "specs": {}}
    with progress_bar("explain", total=len(specs), enabled=progress) as bar:
        for spec in specs:
            ev = run_evaluations(run, spec.name, space.names)
            exhaustive = None if not outcomes or points is None else Exhaustive(
                points, {name: o[spec.name].violated for name, o in outcomes.items()})
            rules = explain_spec(cfg, space, spec, ev, policies, samples, seed, exhaustive)
            out["specs"][spec.name] = {
                "evaluations": int(len(ev.params)), "failures": int(ev.violated.sum()),
                "sources": {s: int((ev.source == s).sum()) for s in ("campaign", "certificate") if (ev.source == s).any()},
                "rules": [r.to_json(space) for r in rules]}
            bar.advance(f"{spec.name}: {len(rules)} rule(s)")
    write_json(run / "explain.json", out)
    return out


def read_explain(run: Path) -> dict[str, Any] | None:
    """``run/explain.json`` when ``marlrefine explain`` wrote one."""
    from marlrefine.rundir import read_json

    path = run / "explain.json"
    if not path.exists():
        return None
    data = read_json(path, f"rerun `marlrefine explain {run}` to rewrite it")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RunDirError(f"'{path}' is not a marlrefine explanation; rerun `marlrefine explain {run}`")
    return data
