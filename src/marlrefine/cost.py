"""Where a run's time and env steps went: every phase of every refinement round
(``metrics.json`` → ``cost``, the report's "Where the time went", ``sweep --refine``).

Read from a finished run directory. Seconds come from the phase records. Env steps are counted
for the trainers (π_sub, Alg. 2, Type-2, baselines A and B) and for the campaigns (each
evaluation record's ``steps``; stores written before they were counted give 0). D_v, the
replays, the round certificates and the certificate roll out too, but their steps are not
counted (None).

``checks``: the rest of a round's refinement phases (initial, Type-1, Type-2, classify) beyond the
training that π_sub, Alg. 2 and Type-2 report: replaying the counterexamples before and after
each algorithm, Alg. 2's and Type-2's anchor (the policy's own nominal rollouts), the rule and
face starts, the saddle states. It is each phase's wall seconds (:data:`WALL_SECONDS`, recorded
since 2026-12-24) less the training in it, so a run made before has no such row.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from marlrefine.falsify.store import store_counts
from marlrefine.run_store import WALL_SECONDS
from marlrefine.rundir import read_json

# the refinement proper, C's cost in the paper's Fig. 5: π_sub, Alg. 2 and Type-2
REFINEMENT = ("pi_sub", "alg2", "type2")
# a round's phases (their records) that hold the refinement, with the replays and checks around it
REFINEMENT_PHASES = ("initial", "type1", "type2", "classify")


def _record(directory: Path, name: str) -> dict[str, Any]:
    """A phase's record in ``directory`` ({} when the phase did not run there)."""
    path = directory / "phases" / f"{name}.json"
    data = read_json(path, f"delete it to recompute phase '{name}', or rerun with --force") if path.exists() else {}
    return data if isinstance(data, dict) else {}


def _campaign(directory: Path, specs: list[str], seconds: float | None) -> dict[str, Any] | None:
    stores = [directory / "falsify" / f"{s}.jsonl" for s in specs]
    if not any(p.exists() for p in stores):
        return None
    return {"seconds": seconds, "env_steps": sum(store_counts(p).env_steps for p in stores if p.exists())}


def round_cost(directory: Path, specs: list[str], k: int, loop_rows: dict[int, dict[str, Any]],
               certificates: dict[int, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Refinement round ``k`` in ``directory`` (the run's for k = 0, else ``rounds/<k>``): its
    phases, its round certificate (``[loop] certificate_rollouts``), then the campaign on the
    policy it made (and the confirmation, when one ran)."""
    phases: dict[str, dict[str, Any]] = {}
    if k == 0:
        falsify = _campaign(directory, specs, _record(directory, "falsify").get("seconds"))
        if falsify is not None:
            phases["falsify"] = falsify
    t1, t2 = _record(directory, "type1"), _record(directory, "type2")
    if t1:
        phases["pi_sub"] = {"seconds": t1["seconds"].get("type1_sub", 0.0), "env_steps": t1["steps_sub"],
                            "iterations": t1["sub_iterations"],
                            **({"checks": t1["sub_checks"]} if t1.get("sub_checks") else {})}
        phases["alg2"] = {"seconds": t1["seconds"].get("type1_update", 0.0), "env_steps": t1["steps_update"]}
    if t2:
        phases["type2"] = {"seconds": t2["seconds"], "env_steps": t2["steps"]}
    walls: list[float] = [w for name in REFINEMENT_PHASES
                          if isinstance(w := _record(directory, name).get(WALL_SECONDS), (int, float))]
    if t1 and len(walls) == len(REFINEMENT_PHASES):
        trained = sum(phases[p]["seconds"] for p in REFINEMENT if p in phases)
        phases["checks"] = {"seconds": round(max(sum(walls) - trained, 0.0), 3), "env_steps": None}
    baselines = _record(directory, "baselines")
    for key in ("A", "B"):
        if key in baselines:
            phases[f"baseline_{key}"] = {"seconds": baselines[key]["seconds"], "env_steps": baselines[key]["steps"]}
    if (measure := _record(directory, "measure")):
        phases["measure"] = {"seconds": measure["seconds"], "env_steps": None}
    if (certificate := (certificates or {}).get(k)) is not None:
        phases["round_certificate"] = {"seconds": certificate.get("seconds"), "env_steps": None}
    retest = _campaign(directory / "retest", specs, _record(directory, "retest").get("seconds"))
    if retest is not None:
        phases["campaign"] = retest
    confirm = (loop_rows.get(k + 1) or {}).get("confirm")
    if confirm:
        confirmation = _campaign(directory / "confirm", specs, confirm.get("seconds"))
        if confirmation is not None:
            phases["confirmation"] = confirmation
    return {"round": k, "phases": phases,
            "refinement_env_steps": sum(phases[p]["env_steps"] for p in REFINEMENT if p in phases)}


def run_cost(run: Path, specs: list[str], loop: dict[str, Any], seconds: dict[str, float]) -> dict[str, Any]:
    """Every round's cost (:func:`round_cost`), the run's own phases (replays, certificate) and
    the totals (seconds, counted env steps, and the refinement's env steps per round)."""
    rows = {r["round"]: r for r in loop.get("rounds", [])}
    certificates = {c["round"]: c for c in loop.get("certificates", [])}
    rounds = [round_cost(run, specs, 0, rows, certificates)]
    k = 1
    while (run / "rounds" / str(k) / "phases").is_dir():
        rounds.append(round_cost(run / "rounds" / str(k), specs, k, rows, certificates))
        k += 1
    other = {name: {"seconds": seconds[name], "env_steps": None} for name in ("replays", "certify") if name in seconds}
    every = [p for r in rounds for p in r["phases"].values()] + list(other.values())
    return {"rounds": rounds, "run": other,
            "total": {"seconds": round(sum(p["seconds"] or 0.0 for p in every), 3),
                      "env_steps": sum(p["env_steps"] or 0 for p in every),
                      "refinement_env_steps": [r["refinement_env_steps"] for r in rounds]}}
