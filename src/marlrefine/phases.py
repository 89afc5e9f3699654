"""The phases of a run (paper §4), each declared once in :data:`PHASES` and computed from a typed
:class:`RoundContext` by :func:`run_phase`.

A declaration (:class:`marlrefine.run_store.Phase`) names the phase, its record type
(:mod:`marlrefine.records`), the files it leaves, what it reads (for staleness) and its compute.
:func:`run_phase` is the one resumable runner: a finished phase's ``phases/<name>.json`` is read
back (and its checkpoints loaded), any other is computed, and its record and policies pass
forward in memory (``ctx.records``, ``ctx.policies``); disk is only for resuming.

A refinement round (:func:`refine_round`) is the same phases for every round ``k`` (round 0 in
the run directory, round k >= 1 in ``RUN/rounds/<k>/``)::

    initial (replay π_k) -> type1 = sub_policy (Alg. 1) + ratio_update (Alg. 2) + recheck
      -> type2 (Alg. 3, rounds of saddle states) -> classify -> [baselines A, B; Fig. 5, round 0]
      -> measure (D_v, Eq. 7; returns)

and the next round's campaign is the ``retest`` phase (a fresh campaign on π_{k+1}). The loop
itself (:func:`loop_phase`) runs rounds until a campaign comes back clean, with the rules of
:mod:`marlrefine.loop`. ``docs/ARCHITECTURE.md`` shows the data flow, the files each phase writes
and how to add a phase.
"""

from __future__ import annotations

import copy
import math
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property, partial
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.certify.campaign import FINITE_LIMIT
from marlrefine.config import Config
from marlrefine.envs.base import ParamSpace, VecEnv
from marlrefine.errors import RunDirError
from marlrefine.experiment import new_networks, train_policy
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.regions import predicted_violations
from marlrefine.falsify.store import read_records, store_counts
from marlrefine.loop import Round, choose_final, recoverable, trained_twice, union
from marlrefine.metrics import Distance, policy_distance, return_kept
from marlrefine.records import (
    BaselineResult,
    Classes,
    Counterexample,
    LoopRecord,
    Measurement,
    PlainRecord,
    Replay,
    Type1Result,
    Type2Result,
    Type2Round,
    params_array,
    read_counterexamples,
    write_counterexamples,
)
from marlrefine.refine.classify import classify, corrected_by, replay
from marlrefine.refine.shaping import type1_reward
from marlrefine.refine.type1 import PolicyUpdate, UpdateStats, train_sub_policy, update_policy
from marlrefine.refine.type2 import find_saddle_states, safe_behaviour, train_type2
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.rollout import MixedStarts, every_start, nominal_draws
from marlrefine.run_store import Phase, RunDir, counterexample_digest
from marlrefine.specs import Spec

R = TypeVar("R")
Networks = tuple[Policy, Critic]
Anchor = tuple[torch.Tensor, torch.Tensor]  # (state features, actions) of a policy where it is safe


@dataclass(frozen=True)
class RuleFailures:
    """The failures of π_k drawn inside its failure rules (:attr:`RoundContext.rule_failures`)."""

    params: np.ndarray  # (n, P) the draws π_k violates after the initial state
    seeds: np.ndarray  # (n,) their episode seeds
    drawn: int  # draws replayed
    rules: int  # rules drawn in


@dataclass(frozen=True)
class SeedStreams:
    """The named seeds of one refinement, all derived from ``[refine] seed`` in this one place.

    Round 0 (a single pass) uses the seeds marlrefine has always used, so its files stay
    byte-identical across versions; :meth:`for_round` gives a later round its own streams.
    """

    root: int

    def for_round(self, k: int) -> SeedStreams:
        """Independent streams for refinement round ``k`` (0: these)."""
        if k == 0:
            return self
        return SeedStreams(int(np.random.SeedSequence([self.root, k]).generate_state(1)[0] & 0x7FFFFFF))

    @property
    def sub_init(self) -> int:  # π_sub's fresh networks (sub_init = "fresh")
        return self.root + 1

    @property
    def ratio_update(self) -> int:  # Alg. 2's rollouts and minibatches (ours and Policy B)
        return self.root + 2

    @property
    def baseline_a_init(self) -> int:
        return self.root + 3

    @property
    def measure(self) -> int:  # the nominal starts of D_v and the returns
        return self.root + 4

    @property
    def type2_anchor(self) -> int:
        return self.root + 5

    @property
    def type2_critic(self) -> int:  # a fresh V_safe (type2_critic = "fresh")
        return self.root + 6

    @property
    def type1_anchor(self) -> int:
        return self.root + 7

    @property
    def region(self) -> int:  # the GP fit and episode seeds of the predicted-violation starts
        return self.root + 8

    @property
    def guard(self) -> int:  # the nominal starts of Type-2's guard
        return self.root + 9

    @property
    def certificate(self) -> int:  # the draws and episode seeds of the round certificate
        return self.root + 12

    @property
    def rules(self) -> int:  # the draws inside the failure rules' boxes and their episode seeds
        return self.root + 11  # (type2_round takes the multiples of 10)

    def type2_round(self, k: int) -> int:  # round k of Type-2 training
        return self.root + 10 * k


class RoundContext:
    """What the phases of refinement round ``k`` read.

    ``run``: the run directory; ``dir``: this round's (the run's own for round 0, else
    ``rounds/<k>``); ``cfg`` (a later round trains no baselines), ``specs``, the named ``seeds``;
    the ``counterexamples`` refined on (params and seeds in the env's order); ``campaign``: the
    directory of the campaign on the policy being refined (``campaign/falsify/<spec>.jsonl``);
    ``policies``: π_old ("old"), the policy refined ("start") and every checkpoint made or read
    back in this round; ``records``: the records of this round's phases.
    """

    def __init__(self, run: RunDir, k: int, counterexamples: list[Counterexample], policies: dict[str, Networks],
                 campaign: Path | None = None):
        self.run, self.k = run, k
        self.cfg = run.cfg if k == 0 else replace(run.cfg, refine=replace(run.cfg.refine, baselines=False))
        self.dir = run.round_dir(k, self.cfg)
        self.campaign = self.dir.path if campaign is None else Path(campaign)
        self.progress = run.progress
        self.specs: list[Spec] = specs_from(self.cfg)
        # what Type-1 trains against: the specs tightened by [refine] margin (the checks use self.specs)
        self.train_specs: list[Spec] = [s.tightened(self.cfg.refine.margin) for s in self.specs]
        self.seeds = SeedStreams(self.cfg.refine.seed).for_round(k)
        self.policies: dict[str, Networks] = dict(policies)
        self.records: dict[str, Any] = {}
        self.set_counterexamples(counterexamples)
        self.start_anchor: Anchor | None = None  # type1_anchor's rollouts of π_k, shared by Alg. 2 and Policy B

    def set_counterexamples(self, counterexamples: list[Counterexample]) -> None:
        self.counterexamples = counterexamples
        self.params, self.seeds_of_cex = params_array(counterexamples, self.param_space.names)

    @property
    def param_space(self) -> ParamSpace:
        return self.run.param_space

    @property
    def old(self) -> Networks:
        return self.policies["old"]

    @property
    def recoverable_rows(self) -> np.ndarray:
        """(n,) the counterexamples that π_k violates after the initial state (the ``initial`` replay)."""
        return np.asarray(self.records["initial"].recoverable)

    @cached_property
    def eval_env(self) -> VecEnv:
        """Replays of the counterexamples and the rule draws (up to 64 copies)."""
        return env_from(self.cfg, max(1, min(64, len(self.counterexamples) + self.cfg.refine.rule_starts)))

    @cached_property
    def sub_check_env(self) -> VecEnv:
        """π_sub's convergence check: the replays of :attr:`eval_env` cut at ``[refine]
        refine_horizon`` like its training episodes (π_sub only teaches Alg. 2 those first steps;
        Alg. 2's check and every later one replay the whole horizon)."""
        horizon = self.cfg.refine.refine_horizon
        return env_from(self.cfg, self.eval_env.num_envs, horizon=horizon) if horizon else self.eval_env

    @cached_property
    def guard_env(self) -> VecEnv:
        """Replays of Type-2's guard starts (up to 64 copies)."""
        return env_from(self.cfg, max(1, min(64, self.cfg.refine.guard_episodes)))

    @cached_property
    def train_env(self) -> VecEnv:
        """Refinement training (``[refine] num_envs`` copies, ``refine_horizon`` if set)."""
        rc = self.cfg.refine
        return env_from(self.cfg, rc.num_envs, **({"horizon": rc.refine_horizon} if rc.refine_horizon else {}))

    def recheck(self, policy: Policy, rows: np.ndarray | None = None) -> Replay:
        """Replay the counterexamples (all, or the boolean ``rows``) under ``policy``."""
        if rows is None:
            return replay(self.eval_env, policy, self.specs, self.params, self.seeds_of_cex)
        return replay(self.eval_env, policy, self.specs, self.params[rows], self.seeds_of_cex[rows])

    def type1_starts(self, recoverable: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Type-1's starts: the checked ones (:meth:`checked_starts`: the recoverable
        counterexamples ``recoverable``, then the rule failures) and, with ``[refine]
        region_starts``, up to that many points per spec that the campaign's GP model predicts to
        violate (fresh episode seeds); (params, seeds, how many were predicted)."""
        rc = self.cfg.refine
        params, seeds = self.checked_starts(recoverable)
        if not rc.region_starts:
            return params, seeds, 0
        space = self.param_space
        predicted = []
        for spec in self.specs:
            recs = self.campaign_evaluations[spec.name]
            if not recs:
                continue
            Y = np.array([r["conjuncts"] for r in recs], dtype=np.float64)
            predicted.append(predicted_violations(space, params_array(recs, space.names)[0], Y, rc.region_starts,
                                                  threshold=rc.region_probability, seed=self.seeds.region,
                                                  tree=spec.gp_tree(Y.shape[1])))
        region = np.concatenate(predicted) if predicted else np.empty((0, space.dim))
        region_seeds = np.random.default_rng(self.seeds.region).integers(0, 2**31 - 1, size=len(region))
        return np.concatenate([params, region]), np.concatenate([seeds, region_seeds]), len(region)

    @cached_property
    def campaign_evaluations(self) -> dict[str, list[dict[str, Any]]]:
        """Per spec, the evaluations of the campaign on π_k (none when it has no store), read once
        for the GP region and the rule starts."""
        stores = {spec.name: self.campaign / "falsify" / f"{spec.name}.jsonl" for spec in self.specs}
        return {name: read_records(store) if store.exists() else [] for name, store in stores.items()}

    def checked_starts(self, recoverable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The starts Type-1 trains on and must fix (params, seeds): the recoverable
        counterexamples ``recoverable``, then the :attr:`rule_failures` and the :attr:`face_failures`."""
        rules, faces = self.rule_failures, self.face_failures
        return (np.concatenate([self.params[recoverable], rules.params, faces[0]]),
                np.concatenate([self.seeds_of_cex[recoverable], rules.seeds, faces[1]]))

    @cached_property
    def face_failures(self) -> tuple[np.ndarray, np.ndarray]:
        """``[refine] face_starts`` (a continuous box only): each recoverable counterexample within
        ``neighbourhood`` of the box's faces, moved onto them (every such coordinate set to its
        bound), with its episode seed; the moved starts π_k violates after the initial state
        (params, seeds). A campaign pushes to the box's edge, where a fix of the points inside it
        may not reach (CACC: docs/loop.md)."""
        space = self.param_space
        if not self.cfg.refine.face_starts or space.grid(limit=FINITE_LIMIT) is not None:
            return np.empty((0, space.dim)), np.empty(0, np.int64)
        params, seeds = self.params[self.recoverable_rows], self.seeds_of_cex[self.recoverable_rows]
        moved = space.onto_faces(params, self.cfg.refine.neighbourhood)
        rows = (moved != params).any(axis=1) & space.valid(moved)
        return self.failing_under_start(moved[rows], seeds[rows])

    def failing_under_start(self, params: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The starts among ``params``/``seeds`` that π_k violates after the initial state, replayed
        in :attr:`eval_env` (what the rule draws and the moved counterexamples keep)."""
        r = replay(self.eval_env, self.policies["start"][0], self.specs, params, seeds)
        return params[r.recoverable], seeds[r.recoverable]

    @cached_property
    def rule_failures(self) -> RuleFailures:
        """Failures of π_k in its failure modes (``[refine] rule_starts``, a continuous box only).

        For each spec, the failure rules of :mod:`marlrefine.explain` (a shallow tree's boxes) are
        fitted on the evaluations of the campaign on π_k; ``rule_starts`` uniform draws are
        shared among the rules by the failures each holds, with fresh episode seeds, and replayed
        under π_k: the ones it violates after the initial state are the region's failures."""
        from marlrefine.explain import Evaluations, box_space, fit_rules

        n, space = self.cfg.refine.rule_starts, self.param_space
        empty = RuleFailures(np.empty((0, space.dim)), np.empty(0, np.int64), 0, 0)
        if n == 0 or space.grid(limit=FINITE_LIMIT) is not None:  # a finite space keeps its exact starts
            return empty
        rules = []
        for spec in self.specs:
            recs = self.campaign_evaluations[spec.name]
            violated = np.array([bool(r["violated"]) for r in recs])
            if not violated.any():
                continue
            ev = Evaluations(params_array(recs, space.names)[0], violated, np.ones(len(recs)),
                             np.full(len(recs), "campaign"))
            rules += [(rule, rule.failures_share * violated.sum()) for rule in fit_rules(space, spec.name, ev)]
        if not rules:
            return empty
        held = np.array([h for _, h in rules], dtype=np.float64)
        counts = np.maximum(1, np.floor(n * held / held.sum())).astype(int)
        rng = np.random.default_rng(self.seeds.rules)
        params = np.concatenate([box_space(space, rule).sample(int(c), rng) for (rule, _), c in zip(rules, counts)])
        seeds = rng.integers(0, 2**31 - 1, size=len(params))
        return RuleFailures(*self.failing_under_start(params, seeds), len(params), len(rules))

    def still_failing(self, params: np.ndarray, seeds: np.ndarray, specs: list[Spec] | None = None,
                      env: VecEnv | None = None) -> Callable[[Policy], np.ndarray]:
        """A check for an early stop: which of the starts ``params``, ``seeds`` (their positions)
        does a policy still violate, on ``specs`` (default all), replayed in ``env`` (default
        :attr:`eval_env`)? Each call replays first only those the last call found failing, and all
        of them only when those pass; none means every one passes."""
        specs = self.specs if specs is None else specs
        env = self.eval_env if env is None else env
        failing: np.ndarray = np.arange(len(params))

        def check(policy: Policy) -> np.ndarray:
            nonlocal failing
            if len(failing) < len(params):
                still: np.ndarray = replay(env, policy, specs, params[failing], seeds[failing]).violated
                failing = failing[still]
                if len(failing):
                    return failing
            failing = np.flatnonzero(replay(env, policy, specs, params, seeds).violated)
            return failing

        return check

    def sub_networks(self) -> Networks:
        """π_sub's first networks: round k-1's π_sub where that one was trained (``[refine]
        sub_warm_start``, rounds k >= 1), else :meth:`start_networks`."""
        if self.k > 0 and self.cfg.refine.sub_warm_start:
            previous = self.run.round_dir(self.k - 1, self.cfg)
            done = previous.done("type1")
            if done is not None and done.get("steps_sub", 0) > 0 and (previous.path / "policies" / "sub").exists():
                return previous.load_policy("sub")
        return self.start_networks(self.seeds.sub_init)

    def anchor_env(self) -> VecEnv:
        return env_from(self.cfg, min(256, self.cfg.refine.anchor_episodes))

    def start_networks(self, seed: int) -> Networks:
        """π_sub's and Policy A's first networks: copies of π_k (``sub_init = "old"``) or fresh ones."""
        if self.cfg.refine.sub_init == "old":
            policy, critic = self.policies["start"]
            return copy.deepcopy(policy), copy.deepcopy(critic)
        return new_networks(self.run.arch, seed)

    def save_policy(self, name: str, policy: Policy, critic: Critic, **meta: Any) -> None:
        """Checkpoint ``name`` of this round (for resuming), and the in-memory copy later phases read."""
        self.dir.save_policy(name, policy, critic, **meta)
        self.policies[name] = (policy, critic)


def run_phase(ctx: RoundContext, phase: Phase) -> Any:
    """The one resumable runner: ``phase``'s record read back from ``ctx.dir`` (its checkpoints
    loaded) when it finished, else computed and saved with the phase's wall seconds (read by
    :mod:`marlrefine.cost`); kept in ``ctx.records``. None, and nothing run, when the phase's
    ``when(ctx)`` says the run has no such phase."""
    if phase.when is not None and not phase.when(ctx):
        return None
    if (done := ctx.dir.done(phase.name)) is not None:
        try:
            record = phase.record.from_json(done)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError):
            raise RunDirError(f"'{ctx.dir.phase_file(phase.name)}' is damaged (not a {phase.name} record); delete "
                              f"it to recompute phase '{phase.name}', or rerun with --force") from None
        for name in phase.policies:
            ctx.policies[name] = ctx.dir.load_policy(name)
    else:
        (ctx.dir.path / "phases").mkdir(parents=True, exist_ok=True)
        (ctx.dir.path / "logs").mkdir(exist_ok=True)
        record, seconds = timed(phase.compute, ctx)
        ctx.dir.finish(phase.name, record.to_json(), seconds)
    ctx.records[phase.name] = record
    return record


def timed(fn: Callable[..., R], *args: Any) -> tuple[R, float]:
    """``fn(*args)`` and the seconds it took."""
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


# --------------------------------------------------------------------------- #
# π_old and falsification                                                     #
# --------------------------------------------------------------------------- #
def train_phase(ctx: RoundContext) -> PlainRecord:
    """π_old trained with MAPPO into ``policies/old`` (when the run has no ``[run] policy``)."""
    target = ctx.dir.path / "policies" / "old"
    (policy, critic, _), seconds = timed(lambda: train_policy(ctx.cfg, target, progress=ctx.progress))
    ctx.policies["old"] = (policy, critic)
    return PlainRecord(seconds=seconds)


def falsify_phase(ctx: RoundContext) -> PlainRecord:
    """A resumable campaign per spec on π_old into the run (``falsify/``, ``counterexamples.json``);
    none when the counterexamples were given (``marlrefine refine``)."""
    given = ctx.dir.counterexamples_given
    spent = 0.0 if given else timed(lambda: falsify_policy(ctx.cfg, ctx.old[0], ctx.dir.path,
                                                           progress=ctx.progress))[1]
    # the digest of what it wrote: `refine --run` on this run then knows the file is its own
    return PlainRecord(seconds=spent, given=given,
                       counterexamples=counterexample_digest(ctx.dir.path / "counterexamples.json"))


def campaign(cfg: Config, policy: Policy, out: Path, method: str, seed: int, progress: bool) -> None:
    """A (resumable) campaign on every spec into ``out`` (``out/counterexamples.json``: its distinct ones)."""
    falsify_policy(replace(cfg, falsify=replace(cfg.falsify, method=method, seed=seed)), policy, out, progress=progress)


def retest_phase(ctx: RoundContext) -> PlainRecord:
    """Round k+1's campaign: a fresh one on π_{k+1} (falsify seed + k + 1) into ``retest/``."""
    cfg = ctx.run.cfg  # the run's own (a campaign reads no [refine] option)
    _, seconds = timed(lambda: campaign(cfg, ctx.policies["safe"][0], ctx.dir.path / "retest", cfg.falsify.method,
                                        cfg.falsify.seed + ctx.k + 1, ctx.progress))
    return PlainRecord(seconds=seconds)


# --------------------------------------------------------------------------- #
# Type-1: Alg. 1 (sub-policy) and Alg. 2 (ratio update)                        #
# --------------------------------------------------------------------------- #
def initial_phase(ctx: RoundContext) -> Replay:
    """Every counterexample replayed under π_k (the policy the round refines)."""
    return ctx.recheck(ctx.policies["start"][0])


def sub_policy_phase(ctx: RoundContext, checked: tuple[np.ndarray, np.ndarray], starts: tuple[np.ndarray, np.ndarray],
                     specs: list[Spec] | None = None,
                     log: str = "sub.csv") -> tuple[MAPPOTrainer, dict[str, Any] | None]:
    """Alg. 1: π_sub trained from ``starts`` (params, seeds: the ``checked`` ones first, i.e. the
    recoverable counterexamples and the rule failures, then any predicted ones) with the penalty
    of ``specs`` (default all: φ_X), stopped early once it violates none of ``checked`` within
    ``refine_horizon`` steps, checked every ``sub_check_every`` iterations; between checks half of
    its starts are the ones it still fails. Also the checks' history (:attr:`Type1Result.sub_checks`;
    None without checks)."""
    rc = ctx.cfg.refine
    sub, sub_critic = ctx.sub_networks()
    sub_cfg = rc.train_config(rc.sub_iterations, ctx.cfg.train)
    history: list[int] = []  # starts still failing at each check
    converged: Callable[[Policy], np.ndarray] | None = None
    if rc.sub_check_every:
        sub_cfg = replace(sub_cfg, checkpoint_every=rc.sub_check_every)
        failing = ctx.still_failing(*checked, specs, ctx.sub_check_env)

        def converged(policy: Policy) -> np.ndarray:
            rows = failing(policy)
            history.append(len(rows))
            return rows

    trainer = train_sub_policy(ctx.train_env, sub, sub_critic, specs=ctx.train_specs if specs is None else specs,
                               params=starts[0], seeds=starts[1], train=sub_cfg, shaping=rc.shaping,
                               progress=ctx.progress, log_path=ctx.dir.path / "logs" / log, converged=converged,
                               jitter=rc.neighbourhood, std_floor=rc.sub_std)
    checks = {"starts": len(checked[0]), "every": rc.sub_check_every, "failing": history} if rc.sub_check_every else None
    return trainer, checks


def ratio_update_settings(ctx: RoundContext, advantage: str) -> PolicyUpdate:
    rc, tc = ctx.cfg.refine, ctx.cfg.train
    return PolicyUpdate(ppo=rc.update_ppo, shaping=rc.shaping, rounds=rc.update_rounds, rollouts=rc.update_rollouts,
                        gamma=tc.gamma, lam=tc.lam, seed=ctx.seeds.ratio_update, advantage=advantage,
                        jitter=rc.neighbourhood, gate=rc.gate)


def ratio_update_phase(ctx: RoundContext, start: Networks, sub: Networks, starts: tuple[np.ndarray, np.ndarray],
                       advantage: str = "sub", anchor: Anchor | None = None, specs: list[Spec] | None = None,
                       converged: Callable[[Policy], bool] | None = None) -> tuple[Policy, Critic, UpdateStats]:
    """Alg. 2: ``start`` (π_k) updated towards π_sub from ``starts`` (params, seeds; ``advantage="one"``:
    Policy B), stopped early once ``converged`` holds."""
    return update_policy(ctx.train_env, *start, *sub, specs=ctx.train_specs if specs is None else specs,
                         params=starts[0], seeds=starts[1], settings=ratio_update_settings(ctx, advantage),
                         anchor=anchor, converged=converged)


def type1_anchor(ctx: RoundContext) -> Anchor | None:
    """Alg. 2's anchor, π_k's own safe nominal behaviour (None when ``[refine.update_ppo]
    anchor_coef`` is 0); Policy B gets the same one (rolled out once per context)."""
    rc = ctx.cfg.refine
    if rc.update_ppo.anchor_coef <= 0:
        return None
    if ctx.start_anchor is None:
        ctx.start_anchor = safe_behaviour(ctx.anchor_env(), ctx.policies["start"][0], ctx.specs, rc.anchor_episodes,
                                        ctx.seeds.type1_anchor)
    return ctx.start_anchor


def type1_phase(ctx: RoundContext) -> Type1Result:
    """Alg. 1 then Alg. 2 (skipped when nothing is recoverable), then the recheck; saves π_sub and π_updated."""
    recoverable = ctx.recoverable_rows
    predicted = 0
    if recoverable.any():
        anchor = type1_anchor(ctx)
        params, seeds, predicted = ctx.type1_starts(recoverable)
        starts, checked = (params, seeds), ctx.checked_starts(recoverable)
        (trainer, sub_checks), sub_seconds = timed(lambda: sub_policy_phase(ctx, checked, starts))
        sub, sub_critic = trainer.policy, trainer.critic
        failing = ctx.still_failing(*checked)
        check = (lambda policy: not len(failing(policy))) if ctx.cfg.refine.update_check else None
        (updated, updated_critic, stats), update_seconds = timed(lambda: ratio_update_phase(
            ctx, ctx.policies["start"], (sub, sub_critic), starts, anchor=anchor, converged=check))
        steps = (trainer.env_steps, stats.env_steps, stats.positive, len(trainer.history))
        seconds = {"type1_sub": sub_seconds, "type1_update": update_seconds}
        update_rounds: int | None = stats.rounds
    else:
        sub, sub_critic = ctx.start_networks(ctx.seeds.sub_init)
        (updated, updated_critic), steps, seconds, update_rounds = ctx.policies["start"], (0, 0, 0, 0), {}, None
        sub_checks = None
    ctx.save_policy("sub", sub, sub_critic, steps=steps[0])
    ctx.save_policy("updated", updated, updated_critic, steps=steps[1])
    rules = ctx.rule_failures
    return Type1Result(*steps, seconds=seconds, after=ctx.recheck(updated), region_starts=predicted,
                       update_rounds=update_rounds,
                       rule_starts={"drawn": rules.drawn, "failing": len(rules.params), "rules": rules.rules}
                       if rules.drawn else None, face_starts=len(ctx.face_failures[0]), sub_checks=sub_checks)


# --------------------------------------------------------------------------- #
# Type-2: Alg. 3 from saddle states                                           #
# --------------------------------------------------------------------------- #
def type2_phase(ctx: RoundContext) -> Type2Result:
    """Rounds of Alg. 3: the saddle states of what π_safe still fails, then PPO from them with the
    Type-2 reward, keeping the iterate with the fewest failures; saves π_safe."""
    rc, cfg, recoverable = ctx.cfg.refine, ctx.cfg, ctx.recoverable_rows
    after1 = ctx.records["type1"].after
    updated, updated_critic = ctx.policies["updated"]
    safe, safe_critic = updated, updated_critic
    if rc.type2_critic == "fresh":
        safe_critic = new_networks(ctx.run.arch, ctx.seeds.type2_critic)[1]
    anchor = saddles = None
    steps, rounds, current, stalled = 0, [], after1, 0
    completed = ~after1.violated[recoverable] & after1.success[recoverable]
    guard: tuple[np.ndarray, np.ndarray] | None = None  # the nominal starts a Type-2 iterate must not
    # break: drawn with the first saddles

    def failures(policy: Policy) -> int:  # still violated, or no longer completing what π_updated completed
        r = ctx.recheck(policy, recoverable)
        broken = 0
        assert guard is not None  # drawn before the first training that calls this
        if len(guard[0]):  # nominal starts π_updated was safe on and succeeded from
            g = replay(ctx.guard_env, policy, ctx.specs, *guard)
            broken = int((g.violated | ~g.success).sum())
        return int(r.violated.sum() + (completed & ~r.success).sum()) + broken

    t0 = time.perf_counter()
    for k in range(rc.type2_rounds):
        still = current.violated & recoverable
        if not still.any():
            break
        found = find_saddle_states(partial(env_from, cfg), safe, ctx.specs, ctx.params[still], ctx.seeds_of_cex[still])
        if not len(found):
            break
        # later rounds: the saddles that still fail make up about half of the starts
        saddles = found if saddles is None else saddles.merged(found.repeated(-(-len(saddles) // len(found))))
        if guard is None:
            guard = guard_starts(ctx, updated)
        if anchor is None and rc.type2_ppo.anchor_coef > 0:
            anchor = safe_behaviour(ctx.anchor_env(), updated, ctx.specs, rc.anchor_episodes, ctx.seeds.type2_anchor,
                                    ctx.params[recoverable], ctx.seeds_of_cex[recoverable])
        train_cfg = rc.train_config(rc.type2_iterations, cfg.train, rc.type2_ppo, rc.type2_epsilon)
        train_cfg = replace(train_cfg, seed=ctx.seeds.type2_round(k), checkpoint_every=rc.type2_check_every)
        log = ctx.dir.path / "logs" / ("type2.csv" if k == 0 else f"type2_round{k + 1}.csv")
        safe, safe_critic, trainer, kept = train_type2(
            ctx.train_env, safe, safe_critic, saddles=saddles, specs=ctx.specs, train=train_cfg, shaping=rc.shaping,
            progress=ctx.progress, log_path=log, label=f"type-2 safe policy (round {k + 1})", anchor=anchor,
            failures=failures)
        steps += trainer.env_steps
        current = ctx.recheck(safe)
        rounds.append(Type2Round(int(len(found)), int((current.violated & recoverable).sum()), kept))
        stalled = stalled + 1 if kept == 0 else 0
        if rc.type2_patience and stalled >= rc.type2_patience:
            break  # π_safe is the policy this round started from: more rounds of the same saddles
    seconds = time.perf_counter() - t0
    ctx.save_policy("safe", safe, safe_critic, steps=steps)
    return Type2Result(steps, rounds, seconds, [] if saddles is None else saddles.times.tolist(), ctx.recheck(safe))


def guard_starts(ctx: RoundContext, updated: Policy) -> tuple[np.ndarray, np.ndarray]:
    """``[refine] guard_episodes`` nominal starts (params, seeds) from which ``updated`` violates
    no spec and succeeds: what a Type-2 iterate must not break (empty when off). A finite space
    whose box holds at most that many points gives every valid point once, not draws."""
    n = ctx.cfg.refine.guard_episodes
    if n == 0:
        return np.empty((0, ctx.param_space.dim)), np.empty(0, np.int64)
    rng = np.random.default_rng(ctx.seeds.guard)
    params, seeds = every_start(ctx.param_space, n, rng) or nominal_draws(ctx.param_space, n, rng)
    r = replay(ctx.guard_env, updated, ctx.specs, params, seeds)
    keep = ~r.violated & r.success
    return params[keep], seeds[keep]


# --------------------------------------------------------------------------- #
# Classes and baselines                                                       #
# --------------------------------------------------------------------------- #
def classify_phase(ctx: RoundContext) -> Classes:
    """Each counterexample's class and the phase that corrected it (paper §4)."""
    initial, after1, after2 = ctx.records["initial"], ctx.records["type1"].after, ctx.records["type2"].after
    return Classes([str(k) for k in classify(initial, after2)], corrected_by(after1, after2),
                   [bool(v) for v in after1.violated], [bool(v) for v in after2.violated])


def baseline_a(ctx: RoundContext, c_steps: int) -> BaselineResult:
    """Policy A (Fig. 5): MAPPO from fresh networks (``baseline_a_init``) on half nominal, half
    counterexample starts with the penalty without β (β = 1), until it has taken at least C's
    ``c_steps`` env steps (and ``baseline_a_iterations`` iterations)."""
    rc, cfg, recoverable = ctx.cfg.refine, ctx.cfg, ctx.recoverable_rows
    if rc.baseline_a_init == "old":
        pol_a, crit_a = copy.deepcopy(ctx.old[0]), copy.deepcopy(ctx.old[1])
    else:
        pol_a, crit_a = new_networks(ctx.run.arch, ctx.seeds.baseline_a_init)
    t0 = time.perf_counter()
    steps = 0
    if recoverable.any():
        # an iteration takes at least num_envs steps (episodes of a fresh policy can end at once), so
        # this many iterations always reach C's steps; training stops as soon as they are reached
        cap = max(rc.baseline_a_iterations, 1) + -(-c_steps // rc.num_envs)
        train = replace(rc.train_config(cap, cfg.train), checkpoint_every=1)
        starts = MixedStarts(ctx.params[recoverable], ctx.seeds_of_cex[recoverable], 0.5)
        tr = MAPPOTrainer(ctx.train_env, pol_a, crit_a, train, starts, ctx.specs, type1_reward(rc.shaping, use_beta=False))
        tr.train(ctx.dir.path / "logs" / "baseline_a.csv", progress=ctx.progress,
                 label="baseline A (penalty without β)",
                 on_checkpoint=lambda t: t.env_steps >= c_steps and len(t.history) >= rc.baseline_a_iterations)
        steps = tr.env_steps
    ctx.save_policy("A", pol_a, crit_a, steps=steps)
    return BaselineResult(steps, time.perf_counter() - t0, ctx.recheck(pol_a),
                          {"init": rc.baseline_a_init, "steps_of_c": int(c_steps)})


def baseline_b(ctx: RoundContext) -> BaselineResult:
    """Policy B (Fig. 5, the single-agent method): for each violated spec in turn, its own π_sub
    (Alg. 1 with that spec's penalty, from that spec's recoverable counterexamples), then Alg. 2
    towards it with the advantage fixed to 1; no Type-2. Anchored as C's Alg. 2 is."""
    t0 = time.perf_counter()
    recoverable = ctx.recoverable_rows
    pol_b, steps, subs = ctx.policies["start"], 0, 0
    anchor = type1_anchor(ctx) if recoverable.any() else None
    for spec in ctx.specs:
        rows = recoverable & np.array([c.spec == spec.name for c in ctx.counterexamples], dtype=bool)
        if not rows.any():
            continue
        starts = (ctx.params[rows], ctx.seeds_of_cex[rows])
        trainer, _ = sub_policy_phase(ctx, starts, starts, specs=[spec], log=f"baseline_b_{spec.name}.csv")
        policy_b, critic_b, stats = ratio_update_phase(ctx, pol_b, (trainer.policy, trainer.critic), starts,
                                                       advantage="one", anchor=anchor, specs=[spec])
        pol_b = (policy_b, critic_b)
        steps += trainer.env_steps + stats.env_steps
        subs += 1
    ctx.save_policy("B", *pol_b, steps=steps)
    return BaselineResult(steps, time.perf_counter() - t0, ctx.recheck(pol_b[0]),
                          {"anchor": anchor is not None, "sub_policies": subs})


@dataclass
class Baselines:
    """``phases/baselines.json``: Policy A, B and ours (C) on the same counterexamples."""

    results: dict[str, BaselineResult]

    def to_json(self) -> dict[str, Any]:
        return {k: v.to_json() for k, v in self.results.items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Baselines:
        return cls({k: BaselineResult.from_json(v) for k, v in d.items()})


def baselines_phase(ctx: RoundContext) -> Baselines:
    type1, type2 = ctx.records["type1"], ctx.records["type2"]
    c = BaselineResult(type1.steps_sub + type1.steps_update + type2.steps, sum(type1.seconds.values()) + type2.seconds,
                       type2.after)
    a = baseline_a(ctx, c.steps)
    b = baseline_b(ctx)
    return Baselines({"A": a, "B": b, "C": c})


# --------------------------------------------------------------------------- #
# Measurement, the loop, replays and the certificate                          #
# --------------------------------------------------------------------------- #
def nominal_and_counterexample_distance(cfg: Config, old: Policy, new: Policy, params: np.ndarray, seeds: np.ndarray,
                                        nominal: int, seed: int) -> Distance:
    """D_v(old || new) (Eq. 7) over ``nominal`` nominal starts drawn with ``seed``, then the
    counterexample starts ``params``/``seeds``; the first ``nominal`` returns are the nominal ones."""
    env = env_from(cfg, min(cfg.refine.num_envs * 4, 256))
    try:
        starts, start_seeds = nominal_draws(env.param_space, nominal, np.random.default_rng(seed))
        return policy_distance(env, old, new, np.concatenate([starts, params]), np.concatenate([start_seeds, seeds]),
                               n_nominal=len(starts))
    finally:
        env.close()


def measure_phase(ctx: RoundContext) -> Measurement:
    """D_v(π_old || π_{k+1}) (Eq. 7) over nominal starts plus the round's counterexamples, and both
    policies' mean returns on the nominal starts."""
    t0 = time.perf_counter()
    n = ctx.cfg.refine.distance_episodes
    dist = nominal_and_counterexample_distance(ctx.cfg, ctx.old[0], ctx.policies["safe"][0], ctx.params,
                                               ctx.seeds_of_cex, n, ctx.seeds.measure)
    r_old, r_new = float(dist.returns_old[:n].mean()), float(dist.returns_new[:n].mean())
    return Measurement({"mean": dist.mean, "std": dist.std, "n": dist.n, "normalised": dist.normalised}, r_old, r_new,
                       time.perf_counter() - t0)


def refine_round(ctx: RoundContext) -> None:
    """Refinement round ``ctx.k``: the same phases for every k (:data:`ROUND_PHASES`), π_k in
    ``ctx.policies["start"]`` to π_{k+1} in ``ctx.policies["safe"]``."""
    for phase in ROUND_PHASES:
        run_phase(ctx, phase)


def round_certificate(ctx: RoundContext, union: list[Counterexample]) -> dict[str, Any]:
    """The certificate that steers the loop (``[loop] certificate_rollouts``, issue 28): π_old, π_k
    (the policy round k refined) and π_{k+1} certified on the same draws and episode seeds, from a
    fixed defensive mixture focused on every counterexample found so far (method ``focused``;
    every valid point on a finite space), under ``ROUND/certify_round/<old|start|new>/``.

    π_{k+1} is kept when its P(any) is no higher than π_k's; ``failures``: the draws that the kept
    policy violates, the ``[loop] certificate_counterexamples`` of lowest robustness (candidate
    counterexamples for the next round)."""
    from marlrefine.certify.campaign import certify_policy, rollout_problem

    t0 = time.perf_counter()
    cfg, space, n = ctx.cfg, ctx.param_space, ctx.cfg.loop.certificate_rollouts
    method = "exact" if space.grid(limit=FINITE_LIMIT) is not None else "focused"
    settings = replace(cfg.certify, method=method, samples=n, seed=ctx.seeds.certificate, max_rollouts=0)
    names = space.names
    hints = {spec.name: params_array([c for c in union if c.spec == spec.name], names)[0] for spec in ctx.specs}
    policies = {"old": ctx.old[0], "start": ctx.policies["start"][0], "new": ctx.policies["safe"][0]}
    if ctx.k == 0:  # round 0 refines π_old itself
        policies.pop("start")
    out = ctx.dir.path / "certify_round"
    certs = {name: certify_policy(cfg, policy, out / name, settings, progress=ctx.progress, hints=hints)
             for name, policy in policies.items()}
    certs.setdefault("start", certs["old"])
    kept = certs["new"]["any"]["p"] <= certs["start"]["any"]["p"]
    store = out / ("new" if kept else "start" if ctx.k else "old") / "certify" / "rollouts.jsonl"
    failures = []
    for r in read_records(store, rollout_problem):
        violated = [name for name, v in r["violated"].items() if v]
        if violated:
            lowest = min((r["robustness"][name] for name in violated if r["robustness"][name] is not None),
                         default=-math.inf)
            failures.append(Counterexample(violated[0], r["params"], r["seed"], lowest, [], -1, None, "certificate",
                                           r["index"]))
    failures = sorted(failures, key=lambda c: (c.robustness, c.index))[:cfg.loop.certificate_counterexamples]
    return {"round": ctx.k, "method": method, "rollouts": n,
            **{name: certs[name]["any"] for name in ("old", "start", "new")}, "kept": bool(kept),
            "failures": [c.to_json() for c in failures], "seconds": time.perf_counter() - t0}


def loop_phase(ctx: RoundContext) -> PlainRecord:
    """The counterexample-guided loop (:mod:`marlrefine.loop`) after round 0 (``ctx``, refined).

    Round k+1's campaign (the ``retest`` phase of round k) falsifies π_{k+1}; its recoverable
    counterexamples (none: a confirmation campaign with ``[loop] confirm_method``) decide whether
    round k+1 refines it, on the union of every counterexample found so far. With ``[loop]
    certificate_rollouts`` each round is certified (:func:`round_certificate`): a refined policy
    worse than the one it came from is dropped (the next campaign falsifies that one again), and
    the kept policy's failures there count as its counterexamples. The loop stops clean, or after
    ``[loop] max_rounds`` refinement rounds; π_final is chosen by
    :func:`marlrefine.loop.choose_final` and copied to ``policies/final`` from the checkpoint its
    campaign falsified.
    """
    t0 = time.perf_counter()
    root, run, cfg, lc = ctx, ctx.run, ctx.cfg, ctx.cfg.loop
    nominal_return = ctx.records["measure"].return_old
    union_so_far = list(ctx.counterexamples)
    trained_rounds = {c.key: 1 for c in union_so_far}  # refinement rounds each was trained in
    rounds: list[Round] = []
    certificates: list[dict[str, Any]] = []
    clean = False
    # the checkpoint each campaign falsifies: round k's π_safe, or the policy kept instead of it
    tested = Path(cfg.run.policy).resolve() if cfg.run.policy else run.path / "policies" / "old"

    def steer(ctx: RoundContext) -> None:
        """The round certificate (``[loop] certificate_rollouts``): a policy worse than the one it
        was refined from is dropped, and the next campaign falsifies that one again."""
        nonlocal tested
        if lc.certificate_rollouts:
            certificates.append(round_certificate(ctx, union_so_far))
            if not certificates[-1]["kept"]:
                ctx.policies["safe"] = ctx.policies["start"]
                return
        tested = ctx.dir.path / "policies" / "safe"

    steer(ctx)
    # one pass without its retest ([refine] retest = false) asks for no further campaign
    for k in range(1, lc.max_rounds + 1 if (cfg.refine.retest or lc.max_rounds > 1) else 1):
        policy = ctx.policies["safe"]
        run_phase(ctx, RETEST)
        found_dir = ctx.dir.path / "retest"
        new = recoverable(cfg, policy[0], ctx.specs, read_counterexamples(found_dir / "counterexamples.json"))
        row = Round(k, found_dir.relative_to(run.path).as_posix(), _found(found_dir, cfg), len(new),
                    policy=_relative(tested, run.path))
        rounds.append(row)
        if certificates:  # the certificate's failures of this policy count as the campaign's do
            from_certificate = recoverable(cfg, policy[0], ctx.specs,
                                           [Counterexample.from_json(c) for c in certificates[-1]["failures"]])
            row.certificate = {key: certificates[-1][key] for key in ("old", "start", "new", "kept")}
            row.certificate["recoverable"] = len(from_certificate)
            new = union(new, from_certificate)
        if not new:
            confirm_dir = ctx.dir.path / "confirm"
            _, confirm_seconds = timed(campaign, cfg, policy[0], confirm_dir, lc.confirm_method,
                                       cfg.falsify.seed + k, ctx.progress)
            new = recoverable(cfg, policy[0], ctx.specs, read_counterexamples(confirm_dir / "counterexamples.json"))
            row.confirm = {"campaign": confirm_dir.relative_to(run.path).as_posix(), "method": lc.confirm_method,
                           "found": _found(confirm_dir, cfg), "recoverable": len(new), "seconds": confirm_seconds}
            if not new:
                clean = True
                break
        if k == lc.max_rounds:
            break
        union_so_far = union(union_so_far, new)
        ctx = next_round(ctx, union_so_far, found_dir)
        refine_round(ctx)
        for c in union_so_far:
            trained_rounds[c.key] = trained_rounds.get(c.key, 0) + 1
        m, after2 = ctx.records["measure"], ctx.records["type2"].after
        row.refined_on = len(union_so_far)
        row.still_failing = int((after2.violated & ~ctx.records["initial"].irrecoverable).sum())
        row.distance = m.distance
        row.return_kept = return_kept(nominal_return, m.return_new)
        row.return_new = m.return_new
        row.classes = ctx.records["classify"].count()
        steer(ctx)
    best = choose_final(rounds)
    # π_final: the checkpoint that the chosen round's campaign falsified (the run's π_safe without one)
    chosen = None if best is None else rounds[best].policy
    source = run.path / "policies" / "safe" if chosen is None else _absolute(chosen, run.path)
    final = run.path / "policies" / "final"
    if final.exists():
        shutil.rmtree(final)
    shutil.copytree(source, final)
    root.policies["final"] = run.load_policy("final")
    unresolved = recoverable(cfg, root.policies["final"][0], ctx.specs,
                             trained_twice(union_so_far, trained_rounds))
    return LoopRecord(
        rounds=[r.to_json() for r in rounds], clean=clean if rounds else None, max_rounds=lc.max_rounds,
        refinement_rounds=1 + sum(r.refined_on is not None for r in rounds),
        final=final.relative_to(run.path).as_posix(), final_round=None if best is None else rounds[best].round,
        unresolved=[c.to_json() for c in unresolved], seconds=time.perf_counter() - t0,
        **({"certificates": [{k: v for k, v in c.items() if k != "failures"} | {"failures": len(c["failures"])}
                             for c in certificates]} if certificates else {}))


def _relative(path: Path, root: Path) -> str:
    """``path`` relative to the run ``root`` where it lies inside it (else as given)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


def _absolute(path: str, root: Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else root / p


def next_round(ctx: RoundContext, counterexamples: list[Counterexample], campaign_dir: Path) -> RoundContext:
    """Round k+1's context: π_{k+1} refined on ``counterexamples`` (the union, written once to the
    round's ``counterexamples.json``, read back when resuming), π_old the same."""
    nxt = RoundContext(ctx.run, ctx.k + 1, counterexamples,
                       {"old": ctx.old, "start": ctx.policies["safe"]}, campaign=campaign_dir)
    cex_file = nxt.dir.path / "counterexamples.json"
    if cex_file.exists():
        nxt.set_counterexamples(read_counterexamples(cex_file))
    else:
        (nxt.dir.path / "phases").mkdir(parents=True, exist_ok=True)
        write_counterexamples(cex_file, counterexamples)
    return nxt


def _found(campaign_dir: Path, cfg: Config) -> dict[str, int]:
    """Per spec: the campaign's evaluations that violated it."""
    return {spec.name: store_counts(campaign_dir / "falsify" / f"{spec.name}.jsonl").violated for spec in cfg.specs}


def replays_phase(ctx: RoundContext) -> PlainRecord:
    """One GIF per spec: a counterexample under π_old (left) and π_final (right), paper Fig. 3
    e-h; then up to 3 of the loop's unresolved counterexamples the same way
    (``figures/unresolved_<k>.gif``)."""
    t0 = time.perf_counter()
    counterexamples = ctx.records["classify"].applied(ctx.counterexamples)
    unresolved = [Counterexample.from_json(c) for c in ctx.records["loop"].get("unresolved", [])]
    shown = render_replays(ctx.cfg, ctx.dir.path, ctx.old[0], ctx.policies["final"][0], counterexamples, unresolved)
    return PlainRecord(replays=shown, seconds=time.perf_counter() - t0)


def render_replays(cfg: Config, out: Path, old: Policy, safe: Policy, counterexamples: list[Counterexample],
                   unresolved: Sequence[Counterexample] = (), max_unresolved: int = 3) -> list[dict[str, Any]]:
    """The GIFs of :func:`replays_phase` under ``out/figures/`` (none for an env that cannot render)."""
    from marlrefine.envs import EnvError
    from marlrefine.report.replays import can_render, episode_frames, pick_counterexample, side_by_side, write_gif

    if cfg.run.replay_every < 1 or not can_render(cfg.probe_env):
        return []
    try:
        env = env_from(cfg, 1, render_mode="rgb_array")
    except EnvError as e:  # e.g. a plug-in factory without render_mode: no replays, the run goes on
        warnings.warn(f"replays skipped: {e}", RuntimeWarning, stacklevel=2)
        return []
    as_json = [c.to_json() for c in counterexamples]
    shown = [(pick_counterexample(as_json, spec.name), f"replay_{spec.name}", False) for spec in specs_from(cfg)]
    shown += [(c.to_json(), f"unresolved_{k}", True) for k, c in enumerate(list(unresolved)[:max_unresolved])]
    replays = []
    for c, name, is_unresolved in shown:
        if c is None:
            continue
        (params,), (seed,) = params_array([c], cfg.probe_env.param_space.names)
        try:
            frames = side_by_side(episode_frames(env, old, params, seed, cfg.run.replay_every),
                                  episode_frames(env, safe, params, seed, cfg.run.replay_every))
        except (NotImplementedError, EnvError) as e:  # an env that cannot render: no replays, the run goes on
            warnings.warn(f"replays skipped: env '{cfg.env.id}' does not render ({e or 'no render()'})",
                          RuntimeWarning, stacklevel=2)
            return []
        rel = Path("figures") / f"{name}.gif"
        write_gif(out / rel, frames)
        replays.append({"spec": c["spec"], "path": rel.as_posix(), "class": c.get("class"), "params": c["params"],
                        "seed": int(seed), "frames": len(frames), **({"unresolved": True} if is_unresolved else {})})
    return replays


def certify_phase(ctx: RoundContext) -> PlainRecord:
    """The violation probability of π_old and π_final over the parameter box (``[certify]``), each
    a resumable certification under ``certify/<old|final>/``. Importance sampling starts from the
    lowest points of the campaigns on each policy (π_final's: the campaign of its round) and π_old's."""
    from marlrefine.certify.campaign import Sequential, certify_policy, falsification_hints

    t0 = time.perf_counter()
    out, loop = ctx.dir.path, ctx.records["loop"]
    rows = {r["round"]: r for r in loop.get("rounds", [])}
    final_campaign = out / (rows[loop["final_round"]]["campaign"] if loop.get("final_round") in rows else "retest")
    names = ctx.param_space.names
    hints = {"old": falsification_hints(out, names=names), "final": falsification_hints(final_campaign, out, names=names)}
    old = certify_policy(ctx.cfg, ctx.old[0], out / "certify" / "old", progress=ctx.progress, hints=hints["old"])
    cfg, sequential = ctx.cfg, None
    if sequential_certificate(cfg, old):
        # π_final's rollouts in uniform stages until its interval lies below π_old's
        cfg = replace(cfg, certify=replace(cfg.certify, method="mc"))
        sequential = Sequential(old["any"]["low"], cfg.certify.max_rollouts)
    final = certify_policy(cfg, ctx.policies["final"][0], out / "certify" / "final", progress=ctx.progress,
                           hints=hints["final"], sequential=sequential)
    return PlainRecord(old=old, final=final, seconds=time.perf_counter() - t0)


def sequential_certificate(cfg: Config, old: dict[str, Any]) -> bool:
    """Whether π_final is certified sequentially: ``[certify] max_rollouts`` set, a continuous box
    (a finite one is enumerated exactly) and a π_old that fails somewhere (its lower end above 0)."""
    return bool(cfg.certify.max_rollouts) and old["any"]["method"] != "exact" and old["any"]["low"] > 0


# --------------------------------------------------------------------------- #
# The declarations: every phase of a run, in order                            #
# --------------------------------------------------------------------------- #
TRAIN = Phase("train", PlainRecord, ("policies/old", "phases/train.json"), inputs=("training",), compute=train_phase,
              policies=("old",), when=lambda ctx: not ctx.cfg.run.policy)
FALSIFY = Phase("falsify", PlainRecord, ("falsify", "counterexamples.json", "figures/falsify_*.png",
                                         "phases/falsify.json"),
                inputs=("π_old", "env", "specs", "source"), compute=falsify_phase)
INITIAL = Phase("initial", Replay, ("phases/initial.json",), reads=("falsify",), compute=initial_phase)
TYPE1 = Phase("type1", Type1Result, ("policies/sub", "policies/updated", "logs/sub.csv", "phases/type1.json"),
              reads=("falsify",), inputs=("refine",), compute=type1_phase, policies=("updated",))
TYPE2 = Phase("type2", Type2Result, ("policies/safe", "logs/type2*.csv", "phases/type2.json"), reads=("type1",),
              compute=type2_phase, policies=("safe",))
CLASSIFY = Phase("classify", Classes, ("phases/classify.json",), reads=("type2",), compute=classify_phase)
BASELINES = Phase("baselines", Baselines, ("policies/A", "policies/B", "logs/baseline_a.csv", "logs/baseline_b_*.csv",
                                           "phases/baselines.json"),
                  reads=("type1",), inputs=("refine baselines",), compute=baselines_phase,
                  when=lambda ctx: ctx.cfg.refine.baselines or ctx.dir.done("baselines") is not None)
RETEST = Phase("retest", PlainRecord, ("retest", "phases/retest.json"), reads=("type1",),
               inputs=("refine retest", "falsify"), compute=retest_phase)
MEASURE = Phase("measure", Measurement, ("phases/measure.json",), reads=("type1",), inputs=("refine measure",),
                compute=measure_phase)
LOOP = Phase("loop", LoopRecord, ("rounds", "confirm", "certify_round", "policies/final", "phases/loop.json"),
             reads=("retest", "measure"), inputs=("loop",), compute=loop_phase, policies=("final",))
REPLAYS = Phase("replays", PlainRecord, ("figures/replay_*.gif", "figures/unresolved_*.gif", "phases/replays.json"),
                reads=("type1",), inputs=("replays", "loop"), compute=replays_phase, silent=True)
CERTIFY = Phase("certify", PlainRecord, ("certify", "phases/certify.json"), reads=("loop",), inputs=("certify",),
                compute=certify_phase, when=lambda ctx: ctx.cfg.certify.enabled, silent=True)

PHASES = (TRAIN, FALSIFY, INITIAL, TYPE1, TYPE2, CLASSIFY, BASELINES, RETEST, MEASURE, LOOP, REPLAYS, CERTIFY)
ROUND_PHASES = (INITIAL, TYPE1, TYPE2, CLASSIFY, BASELINES, MEASURE)  # a refinement round, for every k
