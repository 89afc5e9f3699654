"""The run directory of ``marlrefine run`` / ``refine``: resumable phases and the inputs they read.

Layout (docs/run-directories.md, docs/ARCHITECTURE.md)::

    RUN/.lock                  held while a process writes the run (one writer at a time)
    RUN/inputs.json            per phase, a digest of every input it reads (see :func:`phase_inputs`)
    RUN/config.toml            the resolved config of the last run that wrote here
    RUN/phases/<phase>.json    a finished phase's result
    RUN/policies/<name>/       checkpoints (old, sub, updated, safe, A, B, final)
    RUN/falsify/, RUN/retest/  falsification stores; counterexamples.json; logs/; figures/
    RUN/confirm/, RUN/rounds/  the loop's confirmation campaigns and rounds 1.. (marlrefine.loop)

A re-run compares the inputs of every phase that has left anything on disk with the recorded
ones. Phases whose inputs changed are stale: the run refuses, naming the phase and what changed,
unless ``force`` is given, in which case exactly the stale phases (and so everything that read
them) are deleted and recomputed. Replays are the exception: they only present results, so a
stale replay is redone without asking. Nothing else is ever recomputed behind the user's back,
and a finished phase is never re-run when its inputs are unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from marlrefine.builders import env_from
from marlrefine.config import Config
from marlrefine.experiment import architecture_for
from marlrefine.rl.checkpoint import CheckpointError, load_checkpoint, read_meta, save_checkpoint
from marlrefine.rl.networks import Architecture
from marlrefine.rundir import RunDirError, digest, write_json

INPUTS_FORMAT = "marlrefine-run-inputs/1"
PHASES = ("train", "falsify", "initial", "type1", "type2", "baselines", "retest", "measure", "loop", "replays",
          "certify")
# phases recomputed when stale without --force: the replays (presentation) and the certificate,
# whose only own input is [certify] (any change before them makes an earlier phase stale first)
REDONE_SILENTLY = ("replays", "certify")
# a loop whose only changed input is max_rounds keeps its rounds (each depends on the rounds before
# it, not on how many may follow): only its record and π_final are redone, without --force
_LOOP_RECORD = ("policies/final", "phases/loop.json")
# options added after runs were first recorded: left out of the digests while off, so that runs
# made before them still match ({section: {option: (its off value, the options that come with it)}})
_ADDED_OFF = {"falsify": {"acquisition": ("qlogei", ())},
              "refine": {"region_starts": (0, ("region_probability",)), "guard_episodes": (0, ())}}
_ARTIFACTS = {
    "train": ("policies/old", "phases/train.json"),
    "falsify": ("falsify", "counterexamples.json", "figures/falsify_*.png", "phases/falsify.json"),
    "initial": ("phases/initial.json",),
    "type1": ("policies/sub", "policies/updated", "logs/sub.csv", "phases/type1.json"),
    "type2": ("policies/safe", "logs/type2*.csv", "phases/type2.json"),
    "baselines": ("policies/A", "policies/B", "logs/baseline_a.csv", "logs/baseline_b_*.csv", "phases/baselines.json"),
    "retest": ("retest", "phases/retest.json"),
    "measure": ("phases/measure.json",),
    "loop": ("rounds", "confirm", "policies/final", "phases/loop.json"),
    "replays": ("figures/replay_*.gif", "figures/unresolved_*.gif", "phases/replays.json"),
    "certify": ("certify", "phases/certify.json"),
}
# refinement options that only their own phase reads
_REFINE_OWN = {"baselines": ("baselines", "baseline_a_iterations", "baseline_a_init"), "retest": ("retest",),
               "measure": ("distance_episodes",)}


def counterexample_digest(cex: list[dict]) -> str:
    """What refinement reads of ``counterexamples.json`` (not the class fields it writes back)."""
    return digest([[c["spec"], c["params"], c["seed"]] for c in cex])


def _recorded(options: dict, section: str) -> dict:
    """``options`` without the added ones that are off (``_ADDED_OFF``)."""
    out = dict(options)
    for key, (off, with_it) in _ADDED_OFF.get(section, {}).items():
        if out[key] == off:
            for k in (key, *with_it):
                del out[k]
    return out


def _loop_record_only(phase: str, changed: list[str]) -> bool:
    """A loop stale only through max_rounds: its rounds stay, its record and π_final are redone."""
    return phase == "loop" and changed == ["[loop] max_rounds"]


def phase_inputs(cfg: Config, policy_identity: str | None = None, given: str | None = None) -> dict[str, dict[str, str]]:
    """Per phase, ``{what it reads: digest}``; a phase's inputs include those of the phases it reads.

    ``policy_identity`` names π_old loaded from ``[run] policy`` (a digest of its weights); None
    means the run trains it, and then the inputs of that training name it. ``given`` is the
    digest of a ``counterexamples.json`` refined without falsifying (``refine``).
    The ``[parallel]`` section is in none of them: results do not depend on the backend.
    """
    asdict = dataclasses.asdict
    falsify_options = _recorded(asdict(cfg.falsify), "falsify")
    env = {"[env]": digest({"id": cfg.env.id, **cfg.env.options})}
    specs = {f"spec '{s.name}'": digest([s.scope, s.formula]) for s in cfg.specs}
    specs["the list of specs"] = digest([s.name for s in cfg.specs])
    train = {**env, "[policy]": digest(asdict(cfg.policy)), "[train]": digest(asdict(cfg.train))}
    if policy_identity is None:
        policy_identity = "trained from " + digest(train)
    falsify = {"π_old": policy_identity, **env, **specs,
               **({"[falsify]": digest(falsify_options)} if given is None else {"counterexamples.json": given})}
    refine_all = _recorded(asdict(cfg.refine), "refine")
    own = {k for keys in _REFINE_OWN.values() for k in keys}
    refine = {**falsify, "[policy]": digest(asdict(cfg.policy)),
              "[train] gamma, lam": digest([cfg.train.gamma, cfg.train.lam]),
              "[refine]": digest({k: v for k, v in refine_all.items() if k not in own})}
    out = {"train": train if not cfg.run.policy else {}, "falsify": falsify, "initial": falsify,
           "type1": refine, "type2": refine, "replays": {**refine, "[run] replay_every": digest(cfg.run.replay_every)}}
    for phase, keys in _REFINE_OWN.items():
        extra = {k: refine_all[k] for k in keys}
        out[phase] = {**refine, f"[refine] {', '.join(keys)}": digest(extra)}
    out["retest"]["[falsify]"] = digest(falsify_options)
    loop_options = {k: v for k, v in asdict(cfg.loop).items() if k != "max_rounds"}
    loop = {"[loop]": digest(loop_options), "[loop] max_rounds": digest(cfg.loop.max_rounds)}
    out["loop"] = {**out["retest"], **out["measure"], **loop}
    out["replays"] = {**out["replays"], **loop}
    out["certify"] = {**out["loop"], "[certify]": digest(asdict(cfg.certify))}
    return {p: out[p] for p in PHASES}


def given_architecture(cfg: Config) -> Architecture | None:
    """The architecture of ``[run] policy`` when it fits the config's env (so that π_sub, V_safe and
    Policy A start as networks of π_old's shape, e.g. an imported SB3 policy's); None otherwise
    (no given policy, or one that does not fit, which loading it then reports)."""
    if not cfg.run.policy or not (Path(cfg.run.policy) / "meta.json").is_file():
        return None
    try:
        given = Architecture.from_dict(read_meta(cfg.run.policy)["architecture"])
    except (CheckpointError, KeyError, TypeError, ValueError):
        return None
    env_arch = architecture_for(env_from(cfg, 1), cfg)
    fits = all(getattr(given, k) == getattr(env_arch, k) for k in ("obs_dim", "state_dim", "n_agents", "action"))
    return given if fits else None


class Run:
    """A run directory with resumable phases (see the module docstring)."""

    def __init__(self, path: str | Path, cfg: Config, progress: bool = True):
        self.path, self.cfg, self.progress = Path(path), cfg, progress
        self.arch = given_architecture(cfg) or architecture_for(env_from(cfg, 1), cfg)

    # -- phase results --------------------------------------------------------- #
    def phase_file(self, name: str) -> Path:
        return self.path / "phases" / f"{name}.json"

    def done(self, name: str) -> dict | None:
        f = self.phase_file(name)
        return json.loads(f.read_text()) if f.exists() else None

    def finish(self, name: str, result: dict[str, Any]) -> dict:
        write_json(self.phase_file(name), result)
        return result

    def save_policy(self, name: str, policy, critic, **meta) -> Path:
        return save_checkpoint(self.path / "policies" / name, policy, critic,
                               {"env": {"id": self.cfg.env.id, "options": self.cfg.env.options},
                                "config": self.cfg.to_dict(), "phase": name, **meta})

    def load_policy(self, name: str):
        policy, critic, _ = load_checkpoint(self.path / "policies" / name, expect=self.arch)
        return policy, critic

    # -- inputs and staleness ---------------------------------------------------- #
    def artifacts(self, phase: str, given: bool = False, changed: list[str] | None = None) -> list[Path]:
        """What ``phase`` has left on disk (a given counterexamples.json is input, not output); with
        ``changed`` = only max_rounds, of the loop only its record and π_final."""
        patterns = ("phases/falsify.json",) if phase == "falsify" and given else _ARTIFACTS[phase]
        if _loop_record_only(phase, changed or []):
            patterns = _LOOP_RECORD
        return [p for pattern in patterns for p in sorted(self.path.glob(pattern))]

    def stale_phases(self, current: dict[str, dict[str, str]], given: bool = False) -> dict[str, list[str]]:
        """Started phases whose recorded inputs differ from ``current``: phase -> what changed."""
        f = self.path / "inputs.json"
        recorded = json.loads(f.read_text()).get("phases") if f.exists() else None
        stale = {}
        for phase in PHASES:
            if not self.artifacts(phase, given):
                continue
            if recorded is None:
                stale[phase] = ["the run was made without input records (an older marlrefine)"]
                continue
            before = recorded.get(phase, {})
            changed = [k for k in dict.fromkeys([*current[phase], *before]) if before.get(k) != current[phase].get(k)]
            if changed:
                stale[phase] = changed
        return stale

    def reconcile(self, current: dict[str, dict[str, str]], force: bool, given: bool = False) -> None:
        """Refuse, or (``force``, or only phases redone silently stale) delete the stale phases; record ``current``."""
        stale = self.stale_phases(current, given)
        first = next((p for p in PHASES if p in stale), None)
        silent = [p for p, changed in stale.items() if p in REDONE_SILENTLY or _loop_record_only(p, changed)]
        if first is not None and not force and any(p not in silent for p in stale):
            changed = stale[first]
            more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
            raise RunDirError(f"run directory '{self.path}' holds results computed from other inputs: "
                              f"{changed[0]}{more} changed since phase '{first}' ran; rerun with --force to "
                              f"recompute '{first}' and what depends on it, or use another --out")
        for phase in stale:
            for p in self.artifacts(phase, given, stale[phase]):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        if stale:
            for name in ("metrics.json", "report.md"):
                (self.path / name).unlink(missing_ok=True)
            logging.getLogger("marlrefine").warning(
                f"note: '{self.path}': recomputing {', '.join(stale)} ({stale[first][0]} changed)")
        write_json(self.path / "inputs.json", {"format": INPUTS_FORMAT, "phases": current})
