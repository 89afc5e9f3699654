"""Append-only JSON-lines store of evaluations, one file per spec.

The first line is a header, ``{"store": "marlrefine-evaluations/1", "identity": {...}}``: the
options the campaign was made with (spec text, method, seed, policy weights, env). The identity
lives with the data, so a store is resumed only by the campaign that made it; a file without the
header is refused, never adopted.

Every batch is appended, flushed and fsynced before the falsifier hears of it. On load, a torn
last line or an incomplete trailing batch (a crash while writing) is cut off, with one line on
stderr saying so; a resumed campaign re-evaluates exactly that batch and the final file equals
that of an uninterrupted run. Any other damage (a line that is not an evaluation record) is a
one-line :class:`StoreError`.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marlrefine.errors import StoreError
from marlrefine.rundir import write_text

FORMAT = "marlrefine-evaluations/1"
log = logging.getLogger("marlrefine")


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def is_finite_number(x: Any) -> bool:
    """A JSON number (not a bool) that is finite."""
    return (isinstance(x, (int, float)) and not isinstance(x, bool)) and math.isfinite(x)


def record_problem(rec: Any, position: int) -> str | None:
    """Why ``rec`` is not the evaluation record expected at ``position`` (None if it is)."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    missing = [k for k in ("index", "batch", "batch_size", "params", "seed", "robustness", "conjuncts", "violated",
                           "violation_step") if k not in rec]
    if missing:
        return f"no '{missing[0]}' field"
    if not _is_int(rec["index"]) or rec["index"] != position:
        return f"index {rec['index']!r} where {position} belongs"
    if not (_is_int(rec["batch"]) and _is_int(rec["batch_size"]) and rec["batch_size"] >= 1):
        return "batch and batch_size must be integers"
    if not isinstance(rec["params"], dict) or not all(is_finite_number(v) for v in rec["params"].values()):
        return "params must map names to finite numbers"
    if not is_finite_number(rec["robustness"]) or not isinstance(rec["conjuncts"], list) \
            or not all(is_finite_number(v) for v in rec["conjuncts"]):
        return "robustness and conjuncts must be finite numbers"
    if not isinstance(rec["violated"], bool) or not _is_int(rec["violation_step"]) or not _is_int(rec["seed"]):
        return "violated must be a bool, violation_step and seed integers"
    return None


class EvaluationStore:
    """The store at ``path`` of the campaign ``identity``. ``fmt`` and ``problem`` (why a record is
    not one, or None) let another kind of run (``marlrefine certify``) keep its own records with
    the same header, batching and crash rules."""

    def __init__(self, path: str | os.PathLike[str], identity: dict[str, Any], fmt: str = FORMAT,
                 problem: Callable[[Any, int], str | None] = record_problem):
        self.path = Path(path)
        self.identity = identity
        self.format, self.problem = fmt, problem

    def _damaged(self, line_no: int, why: str) -> StoreError:
        return StoreError(f"'{self.path}' line {line_no} is {why}; the store is damaged: move it away to start "
                          f"this campaign afresh, or use a new --out")

    def _check_identity(self, stored: Any) -> None:
        if not isinstance(stored, dict):
            raise self._damaged(1, "a header without an identity")
        keys = list(self.identity) + [k for k in stored if k not in self.identity]
        keys.sort(key=lambda k: k != "method")  # the method first: it explains the other differences
        diff = [k for k in keys if stored.get(k) != self.identity.get(k)]
        if diff:
            k = diff[0]
            hint = f"--method {stored.get(k)}" if k == "method" else "the same options"
            raise StoreError(f"'{self.path}' was made with {k} = {stored.get(k)!r}, not {self.identity.get(k)!r}; "
                             f"rerun with {hint} to resume it, or use a new --out")

    def _write_header(self) -> None:
        write_text(self.path, json.dumps({"store": self.format, "identity": self.identity}, sort_keys=True) + "\n")

    def load(self) -> list[dict[str, Any]]:
        """The complete batches on disk (the file is truncated to them); creates the store if new."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        raw = self.path.read_bytes() if self.path.exists() else b""
        lines = raw.splitlines(keepends=True)
        if not lines or (len(lines) == 1 and not lines[0].endswith(b"\n")):
            self._write_header()  # new, or killed while the header was written (os.replace makes that rare)
            return []
        try:
            header = json.loads(lines[0])
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or header.get("store") != self.format:
            raise StoreError(f"'{self.path}' has no marlrefine store header on line 1 (an older store, or not a "
                             f"store); it is not resumed: move it away, or use a new --out")
        self._check_identity(header.get("identity"))
        body = lines[1:]
        torn = body.pop() if body and not body[-1].endswith(b"\n") else b""
        records: list[dict[str, Any]] = []
        for k, line in enumerate(body):
            rec, problem = parse_record(line, len(records), self.problem)
            if problem:
                raise self._damaged(k + 2, problem if rec is None else f"not an evaluation record ({problem})")
            records.append(rec)
        keep = len(records)  # whole batches only
        if records:
            last = records[-1]["batch"]
            in_last = sum(1 for r in records if r["batch"] == last)
            if in_last < records[-1]["batch_size"]:
                keep -= in_last
        if torn or keep < len(records):
            with open(self.path, "wb") as fh:
                fh.write(b"".join(lines[: 1 + keep]))
                fh.flush()
                os.fsync(fh.fileno())
            cut = ([f"a torn last line ({len(torn)} bytes)"] if torn else []) + \
                  ([f"an incomplete batch of {len(records) - keep} evaluations"] if keep < len(records) else [])
            log.warning(f"note: '{self.path}': cut {' and '.join(cut)} left by an interrupted run; "
                        f"resuming after evaluation {keep}")
        return records[:keep]

    def append(self, records: list[dict[str, Any]]) -> None:
        data = "".join(json.dumps(r, allow_nan=False) + "\n" for r in records).encode()
        with open(self.path, "ab") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def parse_record(line: str | bytes, position: int, problem: Callable[[Any, int], str | None] = record_problem
                 ) -> tuple[Any, str | None]:
    """A store line as a record and why it is not the one expected at ``position`` (None: it is);
    (None, "not valid JSON") for a line that does not parse."""
    try:
        rec = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None, "not valid JSON"
    return rec, problem(rec, position)


def read_records(path: str | os.PathLike[str], problem: Callable[[Any, int], str | None] = record_problem
                 ) -> list[dict[str, Any]]:
    """The records of a finished store (header skipped; ``problem`` checks each, an evaluation
    record by default), for reports and metrics; a line that is not one is a one-line StoreError."""
    try:
        lines = Path(path).read_text().splitlines()
    except UnicodeDecodeError:
        raise StoreError(f"'{path}' is not a text file; move it away and rerun to recompute the campaign") from None
    records: list[dict[str, Any]] = []
    for k, line in enumerate(lines[1:]):
        if not line.strip():
            continue
        rec, why = parse_record(line, len(records), problem)
        if why:
            raise StoreError(f"'{path}' line {k + 2} is not an evaluation record ({why}); delete that line "
                             f"(or the store, to recompute its campaign) and rerun")
        records.append(rec)
    return records


@dataclass(frozen=True)
class StoreCounts:
    """What a finished store's evaluations add up to (per spec: the store is one spec's)."""

    evaluations: int
    violated: int  # evaluations that violated the spec
    recoverable: int  # of those, violated after the initial state (the spec's own violation step > 0)
    fallbacks: int = 0  # batches that BO proposed space-filling because its GP fit failed numerically
    env_steps: int = 0  # env steps of its evaluations (records written before they were counted: 0)


def store_counts(path: str | os.PathLike[str]) -> StoreCounts:
    """The one count of a store's evaluations (all zero when it does not exist)."""
    records = read_records(path) if Path(path).exists() else []
    return StoreCounts(len(records), sum(bool(r["violated"]) for r in records),
                       sum(bool(r["violated"]) and r["violation_step"] > 0 for r in records),
                       len({r["batch"] for r in records if r.get("fallback")}),
                       sum(int(r.get("steps", 0)) for r in records))
