"""Typed records that the phases of a run hand to each other, with their JSON forms in one place.

- :class:`Counterexample`: one entry of ``RUN/counterexamples.json`` (a distinct violating start
  found by falsification, and after refinement its class);
- :class:`Replay`: every counterexample replayed under one policy (``phases/initial.json`` and
  the ``after`` of later phases);
- :class:`Type1Result`, :class:`Type2Result`, :class:`BaselineResult`, :class:`Measurement`:
  ``phases/<name>.json``;
- :class:`SpecCounts`, :class:`RunMetrics`: ``metrics.json``;
- :func:`params_array`: the (n, P) parameter rows and (n,) seeds of any records that carry
  ``params`` (a name -> value mapping) and ``seed``, in the env's parameter order.

Every ``to_json`` writes the keys in the order the files have always had (so files stay
byte-identical across versions); ``from_json`` reads them back. ``docs/ARCHITECTURE.md`` lists
the fields.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from marlrefine.errors import RunDirError
from marlrefine.rundir import read_json, write_json

PHASE_FIX = "delete it to recompute its phase, or rerun with --force"


@dataclass
class Counterexample:
    """A distinct counterexample of one spec (paper §3): the start ``params`` (with the episode
    ``seed``) under which π_old violated ``spec``.

    ``robustness``/``conjuncts`` are the spec's value (and its top-level conjuncts') on that
    episode, ``violation_step`` the first step at which it failed, ``agents`` which agents (or pairs)
    violated it, ``method``/``index`` which falsifier evaluation found it. Refinement fills in
    ``cls`` (``type1``, ``type2``, ``irrecoverable``, ``uncorrected``; JSON key ``class``), the
    phase that ``corrected_by`` fixed it, and whether it still failed after each refinement type.
    """

    spec: str
    params: dict[str, float]
    seed: int
    robustness: float
    conjuncts: list[float]
    violation_step: int
    agents: Any
    method: str
    index: int
    cls: str | None = None
    corrected_by: str | None = None
    violated_after_type1: bool | None = None
    violated_after_type2: bool | None = None

    @property
    def key(self) -> tuple[Any, ...]:
        """What makes two counterexamples the same one: spec, params and episode seed."""
        return (self.spec, tuple(sorted(self.params.items())), self.seed)

    @classmethod
    def from_evaluation(cls, spec: str, record: Mapping[str, Any]) -> Counterexample:
        """From a falsification store record (:mod:`marlrefine.falsify.store`) that violated ``spec``."""
        return cls(spec, dict(record["params"]), int(record["seed"]), record["robustness"], record["conjuncts"],
                   record["violation_step"], record["agents"], record["method"], record["index"])

    def to_json(self) -> dict[str, Any]:
        out = {"spec": self.spec, "params": self.params, "seed": self.seed, "robustness": self.robustness,
               "conjuncts": self.conjuncts, "violation_step": self.violation_step, "agents": self.agents,
               "method": self.method, "index": self.index, "class": self.cls, "corrected_by": self.corrected_by}
        if self.violated_after_type1 is not None or self.violated_after_type2 is not None:
            out.update(violated_after_type1=self.violated_after_type1, violated_after_type2=self.violated_after_type2)
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Counterexample:
        return cls(d["spec"], dict(d["params"]), int(d["seed"]), d["robustness"], d["conjuncts"], d["violation_step"],
                   d["agents"], d["method"], d["index"], d.get("class"), d.get("corrected_by"),
                   d.get("violated_after_type1"), d.get("violated_after_type2"))


def _field(record: Any, name: str) -> Any:
    return record[name] if isinstance(record, Mapping) else getattr(record, name)


def params_array(records: Sequence[Any], names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(n, P) float parameter rows in the order ``names`` and (n,) int seeds, from store records
    (dicts) or :class:`Counterexample` objects alike."""
    params = np.array([[_field(r, "params")[n] for n in names] for r in records], dtype=np.float64)
    seeds = np.array([_field(r, "seed") for r in records], dtype=np.int64)
    return params.reshape(-1, len(names)), seeds


def read_counterexamples(path: str | Path) -> list[Counterexample]:
    data = read_json(path, "rerun the command that wrote it with --force, or restore it")
    try:
        return [Counterexample.from_json(d) for d in data]
    except (KeyError, TypeError, ValueError, AttributeError):
        raise RunDirError(f"'{path}' is damaged (not a list of counterexamples); rerun the command that wrote it "
                          f"with --force, or restore it") from None


def read_classified(run: str | Path) -> list[Counterexample]:
    """``run/counterexamples.json`` with the classes of ``run/phases/classify.json`` (when it ran)."""
    cex = read_counterexamples(Path(run) / "counterexamples.json")
    f = Path(run) / "phases" / "classify.json"
    if not f.exists():
        return cex
    try:
        return Classes.from_json(read_json(f, PHASE_FIX)).applied(cex)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        raise RunDirError(f"'{f}' is damaged; {PHASE_FIX}") from None


def write_counterexamples(path: str | Path, items: Sequence[Counterexample]) -> Path:
    return write_json(path, [c.to_json() for c in items])


@dataclass
class Replay:
    """Every counterexample replayed deterministically under one policy (exact params and seed)."""

    violated: np.ndarray  # (n,) any spec
    first_violation: np.ndarray  # (n,) earliest step over specs, -1 if none
    success: np.ndarray  # (n,)
    returns: np.ndarray  # (n,)

    @property
    def irrecoverable(self) -> np.ndarray:
        """A spec already fails at the initial state: no policy can help (paper §4)."""
        return np.asarray(self.first_violation == 0)

    @property
    def recoverable(self) -> np.ndarray:
        """(n,) violated (any spec), but not already at the initial state: what refinement can fix.
        The one rule for "recoverable" (the loop's campaigns use it through this replay too)."""
        return np.asarray(self.violated & ~self.irrecoverable)

    def to_json(self) -> dict[str, Any]:
        return {"violated": self.violated.tolist(), "first_violation": self.first_violation.tolist(),
                "success": self.success.tolist(), "returns": self.returns.tolist()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Replay:
        return cls(np.array(d["violated"], bool), np.array(d["first_violation"], int), np.array(d["success"], bool),
                   np.array(d["returns"], float))


CLASSES = ("type1", "type2", "irrecoverable", "uncorrected")  # of a counterexample after refinement (§4)


class PlainRecord(dict[str, Any]):
    """A phase record kept as its JSON object (train, falsify, retest, replays, certify)."""

    required: tuple[str, ...] = ("seconds",)  # the keys every record of the kind has

    def to_json(self) -> dict[str, Any]:
        return dict(self)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> PlainRecord:
        if not isinstance(d, dict) or any(k not in d for k in cls.required):
            raise ValueError(f"a record needs the keys {', '.join(cls.required)}")
        return cls(d)


class LoopRecord(PlainRecord):
    """``phases/loop.json``: the loop's rounds (:class:`marlrefine.loop.Round` rows), π_final."""

    required = ("rounds", "clean", "max_rounds", "refinement_rounds", "final", "final_round", "unresolved", "seconds")


@dataclass
class Classes:
    """``phases/classify.json``: each counterexample's class (paper §4), the refinement type that
    corrected it, and whether it still failed after each type (in the order of counterexamples.json)."""

    classes: list[str]  # type1 | type2 | irrecoverable | uncorrected
    corrected_by: list[str | None]  # type1 | type2 | None
    violated_after_type1: list[bool]
    violated_after_type2: list[bool]

    def applied(self, counterexamples: Sequence[Counterexample]) -> list[Counterexample]:
        """The counterexamples with these fields filled in."""
        return [replace(c, cls=k, corrected_by=f, violated_after_type1=a1, violated_after_type2=a2)
                for c, k, f, a1, a2 in zip(counterexamples, self.classes, self.corrected_by,
                                           self.violated_after_type1, self.violated_after_type2, strict=True)]

    def count(self) -> dict[str, int]:
        return {k: self.classes.count(k) for k in CLASSES}

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Classes:
        return cls(list(d["classes"]), list(d["corrected_by"]), list(d["violated_after_type1"]),
                   list(d["violated_after_type2"]))


@dataclass
class Type1Result:
    """``phases/type1.json``: π_sub (Alg. 1) and the ratio update of π_old (Alg. 2)."""

    steps_sub: int
    steps_update: int
    positive_samples: int  # samples with a positive V_sub advantage that the update kept
    sub_iterations: int
    seconds: dict[str, float]  # "type1_sub", "type1_update"
    after: Replay  # π_updated on every counterexample
    region_starts: int = 0  # starts predicted to violate ([refine] region_starts) trained on beside them
    update_rounds: int | None = None  # Alg. 2's rounds run (fewer than [refine] update_rounds: stopped early)
    # [refine] rule_starts: draws inside the failure rules, how many π_k failed (trained on and
    # checked beside the counterexamples), and the rules drawn in
    rule_starts: dict[str, int] | None = None
    face_starts: int = 0  # [refine] face_starts: counterexamples moved onto the box's faces that π_k failed
    # [refine] sub_check_every: π_sub's checks, {"starts": checked, "every": iterations between
    # checks, "failing": starts still failing at each check} (the last check is at the last iteration)
    sub_checks: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        out = {"steps_sub": self.steps_sub, "steps_update": self.steps_update,
               "positive_samples": self.positive_samples, "sub_iterations": self.sub_iterations,
               "seconds": dict(self.seconds), "after": self.after.to_json()}
        if self.region_starts:  # absent when off, so that earlier phase files read the same
            out["region_starts"] = self.region_starts
        if self.update_rounds is not None:
            out["update_rounds"] = self.update_rounds
        if self.rule_starts is not None:
            out["rule_starts"] = dict(self.rule_starts)
        if self.face_starts:
            out["face_starts"] = self.face_starts
        if self.sub_checks is not None:
            out["sub_checks"] = dict(self.sub_checks)
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Type1Result:
        rounds = d.get("update_rounds")
        return cls(d["steps_sub"], d["steps_update"], d["positive_samples"], d["sub_iterations"], dict(d["seconds"]),
                   Replay.from_json(d["after"]), int(d.get("region_starts", 0)),
                   None if rounds is None else int(rounds),
                   None if d.get("rule_starts") is None else {k: int(v) for k, v in d["rule_starts"].items()},
                   int(d.get("face_starts", 0)), None if d.get("sub_checks") is None else dict(d["sub_checks"]))


@dataclass
class Type2Round:
    saddles: int  # saddle states found this round
    still_failing: int  # recoverable counterexamples π_safe still fails after it
    kept_iteration: int | None  # the iterate kept (fewest failures); 0 = the round's start

    def to_json(self) -> dict[str, Any]:
        return {"saddles": self.saddles, "still_failing": self.still_failing, "kept_iteration": self.kept_iteration}


@dataclass
class Type2Result:
    """``phases/type2.json``: π_safe trained from the saddle states (Alg. 3), round by round."""

    steps: int
    rounds: list[Type2Round]
    seconds: float
    saddle_times: list[int]  # the step of each saddle state of the last round's set
    after: Replay  # π_safe on every counterexample

    def to_json(self) -> dict[str, Any]:
        return {"steps": self.steps, "rounds": [r.to_json() for r in self.rounds], "seconds": self.seconds,
                "saddle_times": list(self.saddle_times), "after": self.after.to_json()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Type2Result:
        return cls(d["steps"], [Type2Round(**r) for r in d["rounds"]], d["seconds"], list(d["saddle_times"]),
                   Replay.from_json(d["after"]))


@dataclass
class BaselineResult:
    """One entry of ``phases/baselines.json`` (Policy A, B or ours, C; paper Fig. 5)."""

    steps: int
    seconds: float
    after: Replay
    # how the policy was made, reported beside its figures: A's "init" ("fresh" | "old"); B's
    # "anchor" (bool) and "sub_policies" (one per violated spec)
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"steps": self.steps, "seconds": self.seconds, "after": self.after.to_json(), **self.details}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> BaselineResult:
        details = {k: v for k, v in d.items() if k not in ("steps", "seconds", "after")}
        return cls(d["steps"], d["seconds"], Replay.from_json(d["after"]), details)


@dataclass
class Measurement:
    """``phases/measure.json``: D_v (Eq. 7) between π_old and π_safe and both mean returns."""

    distance: dict[str, Any]  # mean, std, n, normalised (mean, std, n)
    return_old: float
    return_new: float
    seconds: float

    def to_json(self) -> dict[str, Any]:
        return {"distance": dict(self.distance), "return_old": self.return_old, "return_new": self.return_new,
                "seconds": self.seconds}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Measurement:
        return cls(dict(d["distance"]), d["return_old"], d["return_new"], d["seconds"])


@dataclass
class SpecCounts:
    """Per spec in ``metrics.json``: evaluations that violated it, distinct counterexamples, how
    many still failed after each refinement type, and the retest of π_safe."""

    found: int
    distinct: int
    after_type1: int
    after_type2: int
    irrecoverable: int
    retest_found: int
    retest_recoverable: int
    retest_evaluations: int
    bo_fallbacks: int = 0  # batches of the first campaign that BO proposed space-filling (a failed GP fit)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class PolicyFigures:
    """What one refined policy is against π_old: D_v (Eq. 7), the return kept and the classes of
    the counterexamples it was refined on (``metrics.json``'s ``final`` and ``first_pass``)."""

    policy: str  # its directory in the run
    index: int  # π_k: made by k refinement rounds (1: round 0's π_safe)
    distance: dict[str, Any]
    return_kept: float | None
    return_old: float
    return_new: float | None
    classes: dict[str, int] | None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class RunMetrics:
    """``metrics.json`` of a run (the report reads it; fields in docs/run-directories.md).

    It leads with π_final (``final``: D_v, return kept, classes, certificate); round 0's figures,
    π_1's, are under ``first_pass`` with the per-spec counts of the first campaign."""

    env: str
    policy: str  # π_old's directory
    final: PolicyFigures
    first_pass: PolicyFigures
    specs: dict[str, SpecCounts]  # the first campaign and round 0 (π_1)
    steps: dict[str, int]  # round 0: sub, update, type2
    seconds: dict[str, float]
    baselines: dict[str, dict[str, Any]]  # A, B, C -> corrected_pct, steps, seconds
    replays: list[dict[str, Any]] = field(default_factory=list)
    loop: dict[str, Any] | None = None  # the rounds of the loop (marlrefine.loop), π_final, clean or not
    certificate: dict[str, Any] | None = None  # {"old"|"final": {spec|"any": {p, low, high, rollouts, method}}}
    cost: dict[str, Any] | None = None  # seconds and env steps per phase and round (marlrefine.cost.run_cost)
    numerics: dict[str, Any] | None = None  # what computed it (marlrefine.numerics.numerics_report)

    def to_json(self) -> dict[str, Any]:
        final = self.final.to_json()
        final["certificate"] = (self.certificate or {}).get("final")
        out: dict[str, Any] = {"env": self.env, "policy": self.policy, "final": final}
        if self.loop is not None:
            out["loop"] = self.loop
        if self.certificate is not None:
            out["certificate"] = self.certificate
        out["first_pass"] = {**self.first_pass.to_json(), "specs": {k: v.to_json() for k, v in self.specs.items()},
                             "steps": self.steps}
        out.update(baselines=self.baselines, seconds=self.seconds, cost=self.cost, replays=self.replays,
                   numerics=self.numerics)
        return out
