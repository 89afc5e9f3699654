"""A certification run: rollouts from the estimator's draws, a resumable store, the certificate.

``certify_policy(cfg, policy, out)`` writes

    out/rollouts.jsonl     every rollout (a header with the run's identity, then one record per
                           rollout: stage, chain, params, episode seed, importance weight, and
                           per spec violated / robustness), appended a batch at a time
    out/certificate.json   {"<spec>" or "any": {"p", "low", "high", "rollouts", "method", "violations"}}
    out/config.toml        the resolved config

Every draw is a pure function of (seed, the records of earlier stages), so a killed run resumes
from its store and ends byte-identical to an uninterrupted one (the store's crash rules are those
of falsification: :class:`marlrefine.falsify.store.EvaluationStore`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marlrefine.builders import env_from, specs_from
from marlrefine.certify.estimate import (
    DEFENSIVE,
    SIGMA_FLOOR,
    WIDEN,
    Proposal,
    clopper_pearson,
    cross_entropy_fit,
    weighted_interval,
)
from marlrefine.config import CertifyConfig, Config
from marlrefine.envs.base import ParamSpace
from marlrefine.errors import ConfigError, RunDirError, StoreError
from marlrefine.experiment import check_policy_fits, require_specs
from marlrefine.falsify.campaign import evaluation_seed
from marlrefine.falsify.store import EvaluationStore, is_finite_number, read_records
from marlrefine.progress import progress_bar
from marlrefine.records import params_array
from marlrefine.rl.checkpoint import policy_fingerprint
from marlrefine.rl.evaluate import rollout_outcomes
from marlrefine.rl.networks import Policy
from marlrefine.rundir import DirectoryLock, prepare_dir, write_json
from marlrefine.specs import earliest_violation

FORMAT = "marlrefine-certify/1"
FINITE_LIMIT = 100_000  # a finite space up to this many valid points is enumerated by "exact"
REFITS = 5  # cross-entropy stages per chain at most after the uniform stage (method "is")


def rollout_problem(rec: Any, position: int) -> str | None:
    """Why ``rec`` is not the certification record expected at ``position`` (None if it is)."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    missing = [k for k in ("index", "batch", "batch_size", "stage", "chain", "params", "seed", "weight", "violated",
                           "robustness") if k not in rec]
    if missing:
        return f"no '{missing[0]}' field"
    if rec["index"] != position:
        return f"index {rec['index']!r} where {position} belongs"
    if not isinstance(rec["params"], dict) or not all(is_finite_number(v) for v in rec["params"].values()):
        return "params must map names to finite numbers"
    if not is_finite_number(rec["weight"]) or rec["weight"] < 0:
        return "weight must be a finite number >= 0"
    if not isinstance(rec["violated"], dict) or not all(isinstance(v, bool) for v in rec["violated"].values()):
        return "violated must map spec names to booleans"
    return None


def resolve_method(method: str, space: ParamSpace, points: np.ndarray | None) -> str:
    """``auto``: exact enumeration on a finite space (``points``: its valid points, else None),
    importance sampling otherwise."""
    if method == "auto":
        return "exact" if points is not None else "is"
    if method == "exact" and points is None:
        raise ConfigError(f"certify method 'exact' needs a finite parameter space (all-integer, at most "
                          f"{FINITE_LIMIT} points); this one is {space}: use --method is or mc")
    if method in ("is", "focused") and space.constraint is not None and points is None:
        raise ConfigError(f"certify method '{method}' needs a plain box (this env's parameter space has a validity "
                          "constraint, whose volume the weights would need): use --method mc")
    return method


@dataclass
class Draws:
    """One stage's starts: params (n, P), and the importance weight of each (prior over proposal)."""

    params: np.ndarray
    weight: np.ndarray  # p(x) / q(x)


class Sampler:
    """The proposals of one certification run on ``space`` (uniform prior; finite spaces: over
    their valid points)."""

    def __init__(self, space: ParamSpace, seed: int, points: np.ndarray | None):
        self.space, self.seed, self.points = space, int(seed), points

    def rng(self, stage: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 7121, stage])

    def uniform(self, n: int, stage: int) -> Draws:
        if self.points is not None:
            pick = self.rng(stage).integers(0, len(self.points), size=n)
            return Draws(self.points[pick], np.ones(n))
        return Draws(self.space.sample(n, self.rng(stage)), np.ones(n))

    def mixture_density(self, proposals: list[Proposal], shares: np.ndarray, params: np.ndarray) -> np.ndarray:
        """sum_c share_c q_c(x) against the prior (normalised over the valid points when finite)."""
        u = self.space.to_unit(params)
        if self.points is None:
            return sum(s * q.density(u) for q, s in zip(proposals, shares, strict=True))
        pu = self.space.to_unit(self.points)
        return sum(s * q.density(u) / q.density(pu).mean() for q, s in zip(proposals, shares, strict=True))

    def draw(self, proposals: list[Proposal], counts: list[int], stage: int) -> Draws:
        """counts[c] draws from proposal c; balance-heuristic weights over the whole mixture."""
        rng = self.rng(stage)
        parts = []
        for q, n in zip(proposals, counts, strict=True):
            if n == 0:
                continue
            if self.points is None:
                parts.append(self.space.from_unit(q.sample(n, rng)))
            else:
                dens = q.density(self.space.to_unit(self.points))
                parts.append(self.points[rng.choice(len(self.points), size=n, p=dens / dens.sum())])
        params = np.concatenate(parts) if parts else np.empty((0, self.space.dim))
        shares = np.asarray(counts, dtype=np.float64) / max(1, sum(counts))
        return Draws(params, 1.0 / self.mixture_density(proposals, shares, params))


class Rollouts:
    """The store and the rollouts of one certification run, a batch of ``batch`` at a time."""

    def __init__(self, store: EvaluationStore, env, policy: Policy, specs, seed: int, bar):
        self.store, self.env, self.policy, self.specs, self.seed, self.bar = store, env, policy, specs, seed, bar
        self.records = store.load()
        if self.records:
            self.bar.advance("resumed", n=len(self.records))
        self._next = 0  # records consumed so far by the stages replayed

    def stage(self, draws: Draws, stage: int, chain: int) -> list[dict]:
        """The records of ``draws``: read back where the store has them, else rolled out and stored."""
        space = self.env.param_space
        out = []
        n = len(draws.params)
        drawn = space.as_dict(draws.params)
        k = 0
        while k < n:
            start = self._next + k
            if start < len(self.records):
                rec = self.records[start]
                if rec["stage"] != stage or rec["chain"] != chain or rec["params"] != drawn[k]:
                    raise StoreError(f"'{self.store.path}' record {start} is not this run's draw {start} (stage "
                                     f"{rec['stage']}, expected {stage}); the store is damaged or from another "
                                     f"version: move it away, or use a new --out")
                out.append(rec)
                k += 1
                continue
            m = min(self.env.num_envs, n - k)
            params = draws.params[k:k + m]
            seeds = np.array([evaluation_seed(self.seed, start + j) for j in range(m)])
            res = rollout_outcomes(self.env, self.policy, self.specs, params, seeds)
            # some spec fails at the initial state (the certificate's floor; Replay.irrecoverable)
            at_start = earliest_violation(res.specs[s.name].first_violation for s in self.specs) == 0
            batch = self.records[-1]["batch"] + 1 if self.records else 0
            recs = [{"index": start + j, "batch": batch, "batch_size": m, "stage": stage, "chain": chain,
                     "params": row, "seed": int(seeds[j]), "weight": float(draws.weight[k + j]),
                     "violated": {s.name: bool(res.specs[s.name].violated[j]) for s in self.specs},
                     "at_start": bool(at_start[j]),
                     "robustness": {s.name: _finite_or_none(res.specs[s.name].robustness[j]) for s in self.specs}}
                    for j, row in enumerate(drawn[k:k + m])]
            self.store.append(recs)
            self.records.extend(recs)
            out.extend(recs)
            k += m
            self.bar.advance(f"stage {stage}", n=m)
        self._next += n
        return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _robustness(recs: list[dict], spec: str) -> np.ndarray:
    return np.array([np.inf if r["robustness"][spec] is None else r["robustness"][spec] for r in recs])


def hint_proposal(space: ParamSpace, rows: np.ndarray) -> Proposal:
    """The defensive proposal fitted to ``rows`` (params where a spec is known to fail or nearly)."""
    return cross_entropy_fit(space.to_unit(rows), np.zeros(len(rows)), np.ones(len(rows)), min_elite=len(rows))


def _fit(space: ParamSpace, chain: list[dict], spec: str) -> Proposal:
    """The cross-entropy proposal from a chain's weighted draws."""
    return cross_entropy_fit(space.to_unit(params_array(chain, space.names)[0]), _robustness(chain, spec),
                             np.array([r["weight"] for r in chain]))


def _sequential_stages(rollouts: Rollouts, sampler: Sampler, samples: int,
                       sequential: Sequential) -> tuple[list[dict], str]:
    """Uniform stages of ``samples`` (stage k from its own seeded stream, so the union is i.i.d.
    uniform) until P(any)'s upper bound at the Bonferroni level lies below ``sequential.below``:
    the records, and "separated" or "max_samples"."""
    records: list[dict] = []
    k = 0  # rollouts so far that violate a spec
    for stage in range(sequential.looks(samples)):
        n = min(samples, sequential.max_samples - len(records))
        new = rollouts.stage(sampler.uniform(n, stage), stage, 0)
        records += new
        k += sum(any(r["violated"].values()) for r in new)
        if clopper_pearson(k, len(records), sequential.level(samples))[1] < sequential.below:
            return records, "separated"
    return records, "max_samples"


def _estimate(recs: list[dict], target, method: str, rollouts: int, level: float = 0.95) -> dict:
    """p, its interval at ``level`` (95 %), and ``rollouts`` (all of the run's, adaptation stages included)."""
    hits = np.array([target(r) for r in recs], dtype=bool)
    n, k = len(recs), int(hits.sum())
    weights = np.array([r["weight"] for r in recs])
    # "is" whose final stage was uniform (no chain found a violation) is plain Monte Carlo
    if method in ("is", "focused") and not (weights == 1.0).all():
        p, low, high = weighted_interval(weights, hits)
    else:
        p = k / n if n else 0.0
        low, high = (p, p) if method == "exact" else clopper_pearson(k, n, level)
    return {"p": p, "low": low, "high": high, "rollouts": rollouts, "method": method, "violations": k,
            "estimated_from": n, **({"level": level} if level != 0.95 else {})}


def stage_size(samples: int, chains: int) -> int:
    """Rollouts per adaptation stage for ``samples`` in all: at most half of them adapt the
    proposals (a uniform stage, then up to ``REFITS`` per chain), the rest estimate."""
    return max(1, (samples // 2) // (1 + chains * REFITS))


# the importance sampler's constants (part of a store's identity: other constants, other draws)
SAMPLER_SETTINGS = {"defensive": DEFENSIVE, "sigma_floor": SIGMA_FLOOR, "widen": WIDEN, "refits": REFITS}


def falsification_hints(*campaigns: Path, names: tuple[str, ...], lowest: int = 10) -> dict[str, np.ndarray]:
    """Per spec, the ``lowest`` robustness evaluations of the falsification stores
    ``<campaign>/falsify/<spec>.jsonl`` (params rows): where ``is`` starts its chains."""
    found: dict[str, list] = {}
    for campaign in campaigns:
        for store in sorted(Path(campaign, "falsify").glob("*.jsonl")):
            found.setdefault(store.stem, []).extend(read_records(store))
    return {spec: params_array(sorted(recs, key=lambda r: r["robustness"])[:lowest], names)[0]
            for spec, recs in found.items()}


@dataclass(frozen=True)
class Sequential:
    """Sequential Monte Carlo: stages of ``samples`` uniform rollouts until the upper end of
    P(any spec fails)'s interval lies below ``below`` (e.g. another policy's lower end), or
    ``max_samples`` rollouts are spent. Every look's Clopper–Pearson interval is taken at level
    1 − 0.05 / K over the K = ⌈max_samples / samples⌉ looks planned (Bonferroni), so stopping at
    the first look that separates keeps the 95 % guarantee."""

    below: float
    max_samples: int

    def looks(self, samples: int) -> int:
        return max(1, -(-self.max_samples // samples))

    def level(self, samples: int) -> float:
        return 1 - 0.05 / self.looks(samples)


def certify_policy(cfg: Config, policy: Policy, out: str | Path, settings: CertifyConfig | None = None,
                   progress: bool = True, hints: dict[str, np.ndarray] | None = None,
                   sequential: Sequential | None = None) -> dict:
    """The certificate of ``policy`` under ``settings`` (default ``cfg.certify``), resumable in
    ``out``; ``hints`` (per spec, params rows where it is known to fail or nearly) start the
    importance sampler's chains there (:func:`falsification_hints`); ``sequential`` (method mc
    only) adds stages of rollouts until the interval lies below a bound (:class:`Sequential`)."""
    require_specs(cfg)
    s = settings or cfg.certify
    out = prepare_dir(out)
    specs = specs_from(cfg)
    env = env_from(cfg, s.batch)
    check_policy_fits(cfg, policy, env=env)
    space = env.param_space
    points = space.grid(FINITE_LIMIT)
    method = resolve_method(s.method, space, points)
    sampler = Sampler(space, s.seed, points)
    total = len(points) if method == "exact" and points is not None else s.samples
    least = 8 * (1 + len(specs) * REFITS)
    if method == "is" and total < least:
        raise ConfigError(f"certify: {total} samples are too few for importance sampling over {len(specs)} specs; "
                          f"give at least {least}")
    if sequential is not None and method != "mc":
        raise ConfigError(f"certify: sequential certification (--below) draws uniform stages: it needs method 'mc', "
                          f"not '{method}'; pass --method mc")
    if sequential is not None and not (0 < sequential.below <= 1 and sequential.max_samples >= total):
        raise ConfigError(f"certify: --below must be a probability in (0, 1] and --max-samples at least --samples "
                          f"({total}), got {sequential.below} and {sequential.max_samples}")
    hints = ({k: v for k, v in (hints or {}).items() if k in {x.name for x in specs} and len(v)}
             if method in ("is", "focused") else {})
    identity = {"method": method, "samples": total, "seed": s.seed, "policy": policy_fingerprint(policy),
                "env": {"id": cfg.env.id, **cfg.env.options}, "specs": [[x.name, x.scope, x.formula] for x in specs],
                **({"sampler": SAMPLER_SETTINGS} if method in ("is", "focused") else {}),
                **({"hints": {k: v.tolist() for k, v in sorted(hints.items())}} if hints else {}),
                **({"sequential": {"below": sequential.below, "max_samples": sequential.max_samples}}
                   if sequential else {})}
    if (out / "phases").is_dir() or (out / "inputs.json").exists():
        raise RunDirError(f"certify --out '{out}' is a run directory (a run writes its own certificate into "
                          f"certify/); pass another directory")
    with DirectoryLock(out, "certify directory"):  # the whole directory: it writes config.toml too
        (out / "config.toml").write_text(cfg.to_toml())
        store = EvaluationStore(out / "certify" / "rollouts.jsonl", identity, FORMAT, rollout_problem)
        try:
            planned = sequential.max_samples if sequential else total
            with progress_bar(f"certify ({method})", total=planned, enabled=progress) as bar:
                rollouts = Rollouts(store, env, policy, specs, s.seed, bar)
                if sequential is None:
                    final = _run_stages(rollouts, sampler, specs, method, total, hints)
                else:
                    final, stopped = _sequential_stages(rollouts, sampler, total, sequential)
        finally:
            env.close()
    level = sequential.level(total) if sequential else 0.95
    spent = len(final) if sequential else total
    certificate = {x.name: _estimate(final, lambda r, n=x.name: r["violated"][n], method, spent, level) for x in specs}
    certificate["any"] = _estimate(final, lambda r: any(r["violated"].values()), method, spent, level)
    if all("at_start" in r for r in final):  # stores written before the field have no floor
        certificate["floor"] = _estimate(final, lambda r: r["at_start"], method, spent, level)
    if sequential is not None:
        certificate["sequential"] = {"below": sequential.below, "max_samples": sequential.max_samples,
                                     "stages": len(final) // total, "looks": sequential.looks(total), "level": level,
                                     "stopped": stopped}
    write_json(out / "certificate.json", certificate)
    return certificate


def _run_stages(rollouts: Rollouts, sampler: Sampler, specs, method: str, total: int,
                hints: dict[str, np.ndarray] | None = None) -> list[dict]:
    """Every stage of ``method``; the records the estimate is made from (the last stage's)."""
    if method == "exact":
        pts = sampler.points
        assert pts is not None  # resolve_method gives "exact" only on a finite space
        return rollouts.stage(Draws(pts, np.ones(len(pts))), 0, 0)
    if method == "mc" or (method == "focused" and not hints):
        return rollouts.stage(sampler.uniform(total, 0), 0, 0)
    space = sampler.space
    if method == "focused":  # one fixed stage from the hints' proposals: the same draws for every policy
        focus = [hint_proposal(space, rows) for _, rows in sorted((hints or {}).items())]
        share, extra = divmod(total, len(focus))
        return rollouts.stage(sampler.draw(focus, [share + (j < extra) for j in range(len(focus))], 0), 0, 0)
    per = stage_size(total, len(specs))
    uniform = rollouts.stage(sampler.uniform(per, 0), 0, 0)
    used, stage = per, 1
    proposals, found = [], []
    for c, spec in enumerate(specs):  # one cross-entropy chain per spec
        chain = list(uniform)  # every draw so far of this chain, each weighted against its own proposal
        seed_rows = (hints or {}).get(spec.name)
        q = None
        for _ in range(REFITS):
            if q is None and seed_rows is not None and len(seed_rows):
                # the first proposal from the falsifier's lowest-robustness points (not in the estimate)
                q = hint_proposal(space, seed_rows)
            else:
                q = _fit(space, chain, spec.name)
            recs = rollouts.stage(sampler.draw([q], [per], stage), stage, c)
            chain += recs
            used += per
            stage += 1
            if sum(r["violated"][spec.name] for r in recs) >= per // 2:
                break  # the proposal is on the violation set: no further refit needed
        proposals.append(_fit(space, chain, spec.name))
        found.append(any(r["violated"][spec.name] for r in chain))
    last = total - used
    if not any(found):  # nowhere to focus: uniform draws bound p far tighter than a defensive mixture
        return rollouts.stage(sampler.uniform(last, stage), stage, -1)
    # the final draws go to the chains that found violations, the remainder one each to the first
    share, extra = divmod(last, sum(found))
    counts = [0] * len(specs)
    for j, failing_spec in enumerate(np.flatnonzero(found)):
        counts[int(failing_spec)] = int(share + (j < extra))
    return rollouts.stage(sampler.draw(proposals, counts, stage), stage, -1)
