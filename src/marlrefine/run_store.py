"""The run directory of ``marlrefine run`` / ``refine`` (:class:`RunDir`), the declaration of a
phase (:class:`Phase`) and the staleness of phases whose inputs changed.

Layout (docs/run-directories.md, docs/ARCHITECTURE.md)::

    RUN/.lock                  held while a process writes the run (one writer at a time)
    RUN/inputs.json            per phase, a digest of every input it reads (see :func:`phase_inputs`)
    RUN/config.toml            the resolved config of the last run that wrote here
    RUN/phases/<phase>.json    a finished phase's record
    RUN/policies/<name>/       checkpoints (old, sub, updated, safe, A, B, final)
    RUN/falsify/, RUN/retest/  falsification stores; counterexamples.json; logs/; figures/
    RUN/confirm/, RUN/rounds/  the loop's confirmation campaigns and rounds 1.. (marlrefine.loop)

Every phase is declared once (:data:`marlrefine.phases.PHASES`): its name, record type, the files
it leaves, what it reads and its compute. A re-run compares the inputs of every phase that has
left anything on disk with the recorded ones. Phases whose inputs changed are stale: the run
refuses, naming the phase and what changed, unless ``force`` is given, in which case exactly the
stale phases (and so everything that read them) are deleted and recomputed. Phases declared
``silent`` (the replays and the certificate: they only present or measure results, and their
own inputs are only their own config sections) are redone without asking. Nothing else is ever
recomputed behind the user's back, and a finished phase is never re-run when its inputs are
unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from marlrefine.config import Config
from marlrefine.envs.base import ParamSpace
from marlrefine.errors import RunDirError
from marlrefine.experiment import architecture_for
from marlrefine.records import read_counterexamples
from marlrefine.rl.checkpoint import CheckpointError, load_checkpoint, read_meta, save_checkpoint
from marlrefine.rl.networks import Architecture, Critic, Policy
from marlrefine.rundir import digest, read_json, write_json

INPUTS_FORMAT = "marlrefine-run-inputs/1"
# the key of a phase record (phases/<name>.json) that holds the phase's wall seconds: written by
# RunDir.finish, left out by RunDir.done (it is not part of the record), read by marlrefine.cost
WALL_SECONDS = "wall_seconds"
# a loop whose only changed input is max_rounds keeps its rounds (each depends on the rounds before
# it, not on how many may follow): only its record and π_final are redone, without --force
_LOOP_RECORD = ("policies/final", "phases/loop.json")
# options added after runs were first recorded: left out of the digests while off, so that runs
# made before them still match ({section: {option: (its off value, the options that come with it)}})
_ADDED_OFF: dict[str, dict[str, tuple[Any, tuple[str, ...]]]] = {"falsify": {"acquisition": ("qlogei", ())},
              "loop": {"certificate_rollouts": (0, ("certificate_counterexamples",))},
              "refine": {"region_starts": (0, ("region_probability",)), "guard_episodes": (0, ()),
                         "rule_starts": (0, ()), "margin": (0.0, ()), "type2_patience": (0, ()),
                         "sub_std": (0.0, ()), "face_starts": (False, ())},
              "train": {"start_box": ({}, ())}}
# refinement options that only one phase reads (the rest of [refine] is every refinement phase's)
REFINE_OWN = {"baselines": ("baseline_a_iterations", "baseline_a_init"), "retest": ("retest",),
              "measure": ("distance_episodes",)}
# [refine] baselines is whether a run has the baselines phase (its ``when``), not an input: turning
# it on for a finished run (``marlrefine baselines RUN``) adds the phase, turning it off keeps it


@dataclass(frozen=True)
class Phase:
    """A phase of a run, declared once (:data:`marlrefine.phases.PHASES`).

    ``record``: the type of ``phases/<name>.json`` (``to_json`` / ``from_json``); ``artifacts``: the
    glob patterns of what it leaves in a run directory (deleted when it is stale); ``reads``: the
    earlier phases whose inputs it shares (it read their results); ``inputs``: the groups of
    :func:`input_groups` it reads itself; ``compute(ctx)``: the record, from a typed context;
    ``policies``: the checkpoints it saves that later phases read, loaded when it is resumed;
    ``when(ctx)``: whether the run has the phase at all (None: always); ``silent``: redone without
    ``--force`` when stale.
    """

    name: str
    record: Any
    artifacts: tuple[str, ...]
    _: KW_ONLY
    compute: Callable[[Any], Any]
    reads: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    policies: tuple[str, ...] = ()
    when: Callable[[Any], bool] | None = None
    silent: bool = False


def counterexample_digest(path: Path) -> str:
    """What refinement reads of a ``counterexamples.json``: spec, params and seed of each."""
    return digest([[c.spec, c.params, c.seed] for c in read_counterexamples(path)])


def _recorded(options: dict[str, Any], section: str) -> dict[str, Any]:
    """``options`` without the added ones that are off (``_ADDED_OFF``)."""
    out = dict(options)
    for key, (off, with_it) in _ADDED_OFF.get(section, {}).items():
        if out[key] == off:
            for k in (key, *with_it):
                del out[k]
    return out


def input_groups(cfg: Config, policy_identity: str | None = None, given: str | None = None) -> dict[str, dict[str, str]]:
    """The inputs a phase can declare, by group: ``{group: {what it is, in words: digest}}``.

    ``policy_identity`` names π_old loaded from ``[run] policy`` (a digest of its weights); None
    means the run trains it, and then the inputs of that training name it. ``given`` is the digest
    of a ``counterexamples.json`` refined without falsifying (``refine``). The ``[parallel]``
    section is in none of them: results do not depend on the backend.
    """
    asdict = dataclasses.asdict
    falsify_options = {"[falsify]": digest(_recorded(asdict(cfg.falsify), "falsify"))}
    env = {"[env]": digest({"id": cfg.env.id, **cfg.env.options})}
    training = {**env, "[policy]": digest(asdict(cfg.policy)), "[train]": digest(_recorded(asdict(cfg.train), "train"))}
    specs = {f"spec '{s.name}'": digest([s.scope, s.formula]) for s in cfg.specs}
    specs["the list of specs"] = digest([s.name for s in cfg.specs])
    refine_all = {k: v for k, v in _recorded(asdict(cfg.refine), "refine").items() if k != "baselines"}
    own = {k for keys in REFINE_OWN.values() for k in keys}
    groups = {
        "training": {} if cfg.run.policy else training,
        "π_old": {"π_old": policy_identity or "trained from " + digest(training)},
        "env": env,
        "specs": specs,
        "source": falsify_options if given is None else {"counterexamples.json": given},
        "falsify": falsify_options,
        "refine": {"[policy]": digest(asdict(cfg.policy)),
                   "[train] gamma, lam": digest([cfg.train.gamma, cfg.train.lam]),
                   "[refine]": digest({k: v for k, v in refine_all.items() if k not in own})},
        "loop": {"[loop]": digest({k: v for k, v in _recorded(asdict(cfg.loop), "loop").items() if k != "max_rounds"}),
                 "[loop] max_rounds": digest(cfg.loop.max_rounds)},
        "replays": {"[run] replay_every": digest(cfg.run.replay_every)},
        "certify": {"[certify]": digest(asdict(cfg.certify))},
    }
    for phase, keys in REFINE_OWN.items():
        groups[f"refine {phase}"] = {f"[refine] {', '.join(keys)}": digest({k: refine_all[k] for k in keys})}
    return groups


def phase_inputs(cfg: Config, phases: Sequence[Phase], policy_identity: str | None = None,
                 given: str | None = None) -> dict[str, dict[str, str]]:
    """Per phase, ``{what it reads: digest}``: the inputs of the phases it reads, then its own groups."""
    groups = input_groups(cfg, policy_identity, given)
    out: dict[str, dict[str, str]] = {}
    for phase in phases:
        merged: dict[str, str] = {}
        for earlier in phase.reads:
            merged.update(out[earlier])
        for group in phase.inputs:
            merged.update(groups[group])
        out[phase.name] = merged
    return out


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
    env_arch = architecture_for(cfg.probe_env, cfg)
    fits = all(getattr(given, k) == getattr(env_arch, k) for k in ("obs_dim", "state_dim", "n_agents", "action"))
    return given if fits else None


class RunDir:
    """A run directory (or one round's directory inside it): phase records, checkpoints, staleness.

    ``counterexamples_given``: the run refines a ``counterexamples.json`` it did not falsify
    (``marlrefine refine``), which is then an input, not the falsify phase's output.
    ``param_space`` and ``arch`` are read once per run (one probe env each); a round's directory
    (:meth:`round_dir`) reads its run's (``root``).
    """

    def __init__(self, path: str | Path, cfg: Config, progress: bool = True, counterexamples_given: bool = False,
                 root: RunDir | None = None):
        self.path, self.cfg, self.progress = Path(path), cfg, progress
        self.counterexamples_given = counterexamples_given
        self.root = self if root is None else root

    @cached_property
    def param_space(self) -> ParamSpace:
        return self.cfg.probe_env.param_space if self.root is self else self.root.param_space

    @cached_property
    def arch(self) -> Architecture:
        if self.root is not self:
            return self.root.arch
        return given_architecture(self.cfg) or architecture_for(self.cfg.probe_env, self.cfg)

    def round_dir(self, k: int, cfg: Config) -> RunDir:
        """Round ``k``'s directory (``RUN/rounds/<k>``; round 0 is the run directory itself)."""
        if k == 0:
            return self
        return RunDir(self.path / "rounds" / str(k), cfg, self.progress, root=self)

    # -- phase records ---------------------------------------------------------- #
    def phase_file(self, name: str) -> Path:
        return self.path / "phases" / f"{name}.json"

    def done(self, name: str) -> dict[str, Any] | None:
        f = self.phase_file(name)
        if not f.exists():
            return None
        done: dict[str, Any] | None = read_json(f, f"delete it to recompute phase '{name}', or rerun with --force")
        if isinstance(done, dict):  # the record itself, without the seconds finish() stored beside it
            done.pop(WALL_SECONDS, None)
        return done

    def finish(self, name: str, result: dict[str, Any], seconds: float | None = None) -> dict[str, Any]:
        """Save phase ``name``'s record, with the phase's wall ``seconds`` under :data:`WALL_SECONDS`."""
        write_json(self.phase_file(name), result if seconds is None else {**result, WALL_SECONDS: round(seconds, 3)})
        return result

    def save_policy(self, name: str, policy: Policy, critic: Critic, **meta: Any) -> Path:
        return save_checkpoint(self.path / "policies" / name, policy, critic,
                               {"env": {"id": self.cfg.env.id, "options": self.cfg.env.options},
                                "config": self.cfg.to_dict(), "phase": name, **meta})

    def refresh_policy_meta(self) -> None:
        """Every checkpoint of the run names the run's current config in its meta.json: a resume
        with another [loop] or [certify] keeps the policies whose inputs did not change, and their
        meta.json must not show the config they were first saved under."""
        current = self.cfg.to_dict()
        for path in [*self.path.glob("policies/*/meta.json"), *self.path.glob("rounds/*/policies/*/meta.json")]:
            meta = read_json(path, "delete the checkpoint to recompute it, or rerun with --force")
            if isinstance(meta, dict) and meta.get("config") != current:
                write_json(path, {**meta, "config": current}, sort_keys=True)

    def load_policy(self, name: str) -> tuple[Policy, Critic]:
        policy, critic, _ = load_checkpoint(self.path / "policies" / name, expect=self.arch)
        return policy, critic

    # -- inputs and staleness ---------------------------------------------------- #
    def artifacts(self, phase: Phase, changed: list[str] | None = None) -> list[Path]:
        """What ``phase`` has left on disk (a given counterexamples.json is input, not output); with
        ``changed`` = only max_rounds, of the loop only its record and π_final."""
        given = phase.name == "falsify" and self.counterexamples_given
        patterns = ("phases/falsify.json",) if given else phase.artifacts
        if _loop_record_only(phase.name, changed or []):
            patterns = _LOOP_RECORD
        return [p for pattern in patterns for p in sorted(self.path.glob(pattern))]

    def stale_phases(self, phases: Sequence[Phase], current: dict[str, dict[str, str]]) -> dict[str, list[str]]:
        """Started phases whose recorded inputs differ from ``current``: phase -> what changed."""
        f = self.path / "inputs.json"
        try:
            recorded = json.loads(f.read_text()).get("phases") if f.exists() else None
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise RunDirError(f"'{f}' is damaged; rerun with --force to recompute the run, or use another --out") from None
        stale = {}
        for phase in phases:
            if not self.artifacts(phase):
                continue
            if recorded is None:
                stale[phase.name] = ["the run was made without input records (an older marlrefine)"]
                continue
            before = recorded.get(phase.name, {})
            now = current[phase.name]
            changed = [k for k in dict.fromkeys([*now, *before]) if before.get(k) != now.get(k)]
            if changed:
                stale[phase.name] = changed
        return stale

    def reconcile(self, phases: Sequence[Phase], current: dict[str, dict[str, str]], force: bool) -> None:
        """Refuse, or (``force``, or only silent phases stale) delete the stale phases; record ``current``."""
        stale = self.stale_phases(phases, current)
        by_name = {p.name: p for p in phases}
        first = next((p.name for p in phases if p.name in stale), None)
        silent = [p for p, changed in stale.items() if by_name[p].silent or _loop_record_only(p, changed)]
        if first is not None and not force and any(p not in silent for p in stale):
            changed = stale[first]
            more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
            raise RunDirError(f"run directory '{self.path}' holds results computed from other inputs: "
                              f"{changed[0]}{more} changed since phase '{first}' ran; rerun with --force to "
                              f"recompute '{first}' and what depends on it, or use another --out")
        for name, changed in stale.items():
            for p in self.artifacts(by_name[name], changed):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        if first is not None:
            for name in ("metrics.json", "report.md"):
                (self.path / name).unlink(missing_ok=True)
            logging.getLogger("marlrefine").warning(
                f"note: '{self.path}': recomputing {', '.join(stale)} ({stale[first][0]} changed)")
        write_json(self.path / "inputs.json", {"format": INPUTS_FORMAT, "phases": current})


def _loop_record_only(phase: str, changed: list[str]) -> bool:
    """A loop stale only through max_rounds: its rounds stay, its record and π_final are redone."""
    return phase == "loop" and changed == ["[loop] max_rounds"]
