"""The phases of a run (paper §4), one function each, on a small :class:`RunContext`.

Each phase reads the context (config, specs, counterexamples, envs, named seeds) and the
policies it is given, and returns one typed result (:mod:`marlrefine.records`). The resumable
ones go through :func:`resumable`: a finished phase's ``phases/<name>.json`` is read back, any
other is computed and saved. Nothing here depends on which round of refinement it is: a phase
can run again on a new policy and a grown counterexample set (a new context over the same
store and other seeds: :meth:`SeedStreams.for_round`).

Order in one pass (:func:`marlrefine.pipeline.run_pipeline`)::

    initial (replay π_old) -> type1 = sub_policy (Alg. 1) + ratio_update (Alg. 2) + recheck
      -> type2 (Alg. 3, rounds of saddle states) -> classify -> baselines (A, B; Fig. 5)
      -> retest (falsify π_safe) -> measure (D_v, Eq. 7; returns) -> replays (GIFs)

``docs/ARCHITECTURE.md`` shows the data flow and the files each phase writes.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass, replace
from functools import cached_property, partial
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from marlrefine.builders import env_from, specs_from
from marlrefine.config import Config
from marlrefine.experiment import new_networks
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.regions import predicted_violations
from marlrefine.falsify.store import read_records
from marlrefine.metrics import mean_return, policy_distance
from marlrefine.records import (BaselineResult, Counterexample, Measurement, Replay, Type1Result, Type2Result,
                                Type2Round, params_array, write_counterexamples)
from marlrefine.refine.classify import classify, corrected_by, replay
from marlrefine.refine.shaping import type1_reward
from marlrefine.refine.type1 import PolicyUpdate, train_sub_policy, update_policy
from marlrefine.refine.type2 import find_saddle_states, safe_behaviour, train_type2
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.rollout import MixedStarts, nominal_draws
from marlrefine.run_store import Run
from marlrefine.specs import Spec

R = TypeVar("R")


@dataclass(frozen=True)
class SeedStreams:
    """The named seeds of one refinement, all derived from ``[refine] seed`` in this one place.

    Round 0 (a single pass) uses the seeds marlrefine has always used, so its files stay
    byte-identical across versions; :meth:`for_round` gives a later round its own streams.
    """

    root: int

    def for_round(self, k: int) -> "SeedStreams":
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

    def type2_round(self, k: int) -> int:  # round k of Type-2 training
        return self.root + 10 * k


class RunContext:
    """What the refinement phases read: the run store, its config and specs, the counterexamples
    (params and seeds in the env's order), the two envs they roll out in, the named seeds and the
    directory of the campaign on the policy being refined (``campaign/falsify/<spec>.jsonl``)."""

    def __init__(self, store: Run, counterexamples: list[Counterexample], seeds: SeedStreams | None = None,
                 campaign: Path | None = None):
        self.store, self.cfg = store, store.cfg
        self.campaign = store.path if campaign is None else Path(campaign)
        self.progress = store.progress
        self.specs: list[Spec] = specs_from(self.cfg)
        self.counterexamples = counterexamples
        self.params, self.seeds_of_cex = params_array(counterexamples, self.param_names)
        self.seeds = seeds or SeedStreams(self.cfg.refine.seed)
        self.old_anchor = None  # type1_anchor's rollouts of π_old, shared by Alg. 2 and Policy B

    @cached_property
    def param_space(self):
        return env_from(self.cfg, 1).param_space

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.param_space.names

    @cached_property
    def eval_env(self):
        """Replays of the counterexamples (up to 64 copies)."""
        return env_from(self.cfg, max(1, min(64, len(self.counterexamples))))

    @cached_property
    def guard_env(self):
        """Replays of Type-2's guard starts (up to 64 copies)."""
        return env_from(self.cfg, max(1, min(64, self.cfg.refine.guard_episodes)))

    @cached_property
    def train_env(self):
        """Refinement training (``[refine] num_envs`` copies, ``refine_horizon`` if set)."""
        rc = self.cfg.refine
        return env_from(self.cfg, rc.num_envs, **({"horizon": rc.refine_horizon} if rc.refine_horizon else {}))

    def recheck(self, policy: Policy, rows: np.ndarray | None = None) -> Replay:
        """Replay the counterexamples (all, or the boolean ``rows``) under ``policy``."""
        if rows is None:
            return replay(self.eval_env, policy, self.specs, self.params, self.seeds_of_cex)
        return replay(self.eval_env, policy, self.specs, self.params[rows], self.seeds_of_cex[rows])

    def type1_starts(self, rec: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Type-1's starts: the recoverable counterexamples ``rec`` and, with ``[refine]
        region_starts``, up to that many points per spec that the campaign's GP model predicts to
        violate (fresh episode seeds); (params, seeds, how many were predicted)."""
        rc = self.cfg.refine
        params, seeds = self.params[rec], self.seeds_of_cex[rec]
        if not rc.region_starts:
            return params, seeds, 0
        space = self.param_space
        predicted = []
        for spec in self.specs:
            store = self.campaign / "falsify" / f"{spec.name}.jsonl"
            if not store.exists():
                continue
            recs = read_records(store)
            Y = np.array([r["conjuncts"] for r in recs], dtype=np.float64)
            predicted.append(predicted_violations(space, params_array(recs, space.names)[0], Y, rc.region_starts,
                                                  threshold=rc.region_probability, seed=self.seeds.region,
                                                  tree=spec.gp_tree(Y.shape[1])))
        region = np.concatenate(predicted) if predicted else np.empty((0, space.dim))
        region_seeds = np.random.default_rng(self.seeds.region).integers(0, 2**31 - 1, size=len(region))
        return np.concatenate([params, region]), np.concatenate([seeds, region_seeds]), len(region)

    def anchor_env(self):
        return env_from(self.cfg, min(256, self.cfg.refine.anchor_episodes))

    def start_networks(self, old: Policy, old_critic: Critic, seed: int) -> tuple[Policy, Critic]:
        """π_sub's and Policy A's first networks: copies of π_old (``sub_init = "old"``) or fresh ones."""
        if self.cfg.refine.sub_init == "old":
            return copy.deepcopy(old), copy.deepcopy(old_critic)
        return new_networks(self.store.arch, seed)


def resumable(store: Run, name: str, result_type: type[R], compute: Callable[[], R]) -> R:
    """``phases/<name>.json`` read back as ``result_type`` if the phase finished, else ``compute()`` saved there."""
    if (done := store.done(name)) is not None:
        return result_type.from_json(done)
    result = compute()
    store.finish(name, result.to_json())
    return result


def timed(fn: Callable[[], R]) -> tuple[R, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


# --------------------------------------------------------------------------- #
# Falsification                                                               #
# --------------------------------------------------------------------------- #
def falsify_phase(cfg: Config, policy: Policy, out: str | Path, progress: bool) -> float:
    """Falsify every spec (a resumable campaign each) into ``out``; the seconds it took."""
    return timed(lambda: falsify_policy(cfg, policy, out, progress=progress))[1]


def retest_phase(cfg: Config, safe: Policy, out: str | Path, progress: bool) -> float:
    """A fresh campaign (falsify seed + 1) on π_safe: does the search still find violations?"""
    retest_cfg = replace(cfg, falsify=replace(cfg.falsify, seed=cfg.falsify.seed + 1))
    return falsify_phase(retest_cfg, safe, out, progress)


# --------------------------------------------------------------------------- #
# Type-1: Alg. 1 (sub-policy) and Alg. 2 (ratio update)                        #
# --------------------------------------------------------------------------- #
def sub_policy_phase(ctx: RunContext, old: Policy, old_critic: Critic, rec: np.ndarray,
                     starts: tuple[np.ndarray, np.ndarray], specs: list[Spec] | None = None,
                     log: str = "sub.csv") -> MAPPOTrainer:
    """Alg. 1: π_sub trained from ``starts`` (params, seeds: the recoverable counterexamples
    ``rec``, and any predicted ones) with the penalty of ``specs`` (default all: φ_X), stopped
    early once it violates none of them from ``rec``, checked every ``sub_check_every`` iterations."""
    rc = ctx.cfg.refine
    specs = ctx.specs if specs is None else specs
    sub, sub_critic = ctx.start_networks(old, old_critic, ctx.seeds.sub_init)
    sub_cfg = rc.train_config(rc.sub_iterations, ctx.cfg.train)
    if rc.sub_check_every:
        sub_cfg = replace(sub_cfg, checkpoint_every=rc.sub_check_every)

    def converged(policy) -> bool:
        return not replay(ctx.eval_env, policy, specs, ctx.params[rec], ctx.seeds_of_cex[rec]).violated.any()

    return train_sub_policy(ctx.train_env, sub, sub_critic, specs=specs, params=starts[0],
                            seeds=starts[1], train=sub_cfg, shaping=rc.shaping, progress=ctx.progress,
                            log_path=ctx.store.path / "logs" / log,
                            converged=converged if rc.sub_check_every else None, jitter=rc.neighbourhood)


def ratio_update_settings(ctx: RunContext, advantage: str) -> PolicyUpdate:
    rc, tc = ctx.cfg.refine, ctx.cfg.train
    return PolicyUpdate(ppo=rc.update_ppo, shaping=rc.shaping, rounds=rc.update_rounds, rollouts=rc.update_rollouts,
                        gamma=tc.gamma, lam=tc.lam, seed=ctx.seeds.ratio_update, advantage=advantage,
                        jitter=rc.neighbourhood, gate=rc.gate)


def ratio_update_phase(ctx: RunContext, old: Policy, old_critic: Critic, sub: Policy, sub_critic: Critic,
                       starts: tuple[np.ndarray, np.ndarray], advantage: str = "sub", anchor=None,
                       specs: list[Spec] | None = None):
    """Alg. 2: π_old updated towards π_sub from ``starts`` (params, seeds; ``advantage="one"``: Policy B)."""
    return update_policy(ctx.train_env, old, old_critic, sub, sub_critic, specs=ctx.specs if specs is None else specs,
                         params=starts[0], seeds=starts[1], settings=ratio_update_settings(ctx, advantage),
                         anchor=anchor)


def type1_anchor(ctx: RunContext, old: Policy):
    """Alg. 2's anchor, π_old's own safe nominal behaviour (None when ``[refine.update_ppo]
    anchor_coef`` is 0); Policy B gets the same one (rolled out once per context)."""
    rc = ctx.cfg.refine
    if rc.update_ppo.anchor_coef <= 0:
        return None
    if ctx.old_anchor is None:
        ctx.old_anchor = safe_behaviour(ctx.anchor_env(), old, ctx.specs, rc.anchor_episodes, ctx.seeds.type1_anchor)
    return ctx.old_anchor


def type1_phase(ctx: RunContext, old: Policy, old_critic: Critic, rec: np.ndarray) -> Type1Result:
    """Alg. 1 then Alg. 2 (skipped when nothing is recoverable), then the recheck; saves π_sub and π_updated."""
    predicted = 0
    if rec.any():
        anchor = type1_anchor(ctx, old)
        params, seeds, predicted = ctx.type1_starts(rec)
        starts = (params, seeds)
        trainer, sub_seconds = timed(lambda: sub_policy_phase(ctx, old, old_critic, rec, starts))
        sub, sub_critic = trainer.policy, trainer.critic
        (updated, updated_critic, stats), update_seconds = timed(lambda: ratio_update_phase(
            ctx, old, old_critic, sub, sub_critic, starts, anchor=anchor))
        steps = (trainer.env_steps, stats.env_steps, stats.positive, len(trainer.history))
        seconds = {"type1_sub": sub_seconds, "type1_update": update_seconds}
    else:
        sub, sub_critic = ctx.start_networks(old, old_critic, ctx.seeds.sub_init)
        updated, updated_critic, steps, seconds = old, old_critic, (0, 0, 0, 0), {}
    ctx.store.save_policy("sub", sub, sub_critic, steps=steps[0])
    ctx.store.save_policy("updated", updated, updated_critic, steps=steps[1])
    return Type1Result(*steps, seconds=seconds, after=ctx.recheck(updated), region_starts=predicted)


# --------------------------------------------------------------------------- #
# Type-2: Alg. 3 from saddle states                                           #
# --------------------------------------------------------------------------- #
def type2_phase(ctx: RunContext, updated: Policy, updated_critic: Critic, after1: Replay,
                rec: np.ndarray) -> Type2Result:
    """Rounds of Alg. 3: the saddle states of what π_safe still fails, then PPO from them with the
    Type-2 reward, keeping the iterate with the fewest failures; saves π_safe."""
    rc, cfg = ctx.cfg.refine, ctx.cfg
    safe, safe_critic = updated, updated_critic
    if rc.type2_critic == "fresh":
        safe_critic = new_networks(ctx.store.arch, ctx.seeds.type2_critic)[1]
    anchor = saddles = None
    steps, rounds, current = 0, [], after1
    completed = ~after1.violated[rec] & after1.success[rec]
    guard = None  # the nominal starts a Type-2 iterate must not break: drawn with the first saddles

    def failures(policy) -> int:  # still violated, or no longer completing what π_updated completed
        r = ctx.recheck(policy, rec)
        broken = 0
        if len(guard[0]):  # nominal starts π_updated was safe on and succeeded from
            g = replay(ctx.guard_env, policy, ctx.specs, *guard)
            broken = int((g.violated | ~g.success).sum())
        return int(r.violated.sum() + (completed & ~r.success).sum()) + broken

    t0 = time.perf_counter()
    for k in range(rc.type2_rounds):
        still = current.violated & rec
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
                                    ctx.params[rec], ctx.seeds_of_cex[rec])
        train_cfg = rc.train_config(rc.type2_iterations, cfg.train, rc.type2_ppo, rc.type2_epsilon)
        train_cfg = replace(train_cfg, seed=ctx.seeds.type2_round(k), checkpoint_every=rc.type2_check_every)
        safe, safe_critic, trainer, kept = train_type2(
            ctx.train_env, safe, safe_critic, saddles=saddles, specs=ctx.specs, train=train_cfg, shaping=rc.shaping,
            progress=ctx.progress, log_path=ctx.store.path / "logs" / ("type2.csv" if k == 0 else f"type2_round{k + 1}.csv"),
            label=f"type-2 safe policy (round {k + 1})", anchor=anchor, failures=failures)
        steps += trainer.env_steps
        current = ctx.recheck(safe)
        rounds.append(Type2Round(int(len(found)), int((current.violated & rec).sum()), kept))
    seconds = time.perf_counter() - t0
    ctx.store.save_policy("safe", safe, safe_critic, steps=steps)
    return Type2Result(steps, rounds, seconds, [] if saddles is None else saddles.times.tolist(), ctx.recheck(safe))


def guard_starts(ctx: RunContext, updated: Policy) -> tuple[np.ndarray, np.ndarray]:
    """``[refine] guard_episodes`` nominal starts (params, seeds) from which ``updated`` violates
    no spec and succeeds: what a Type-2 iterate must not break (empty when off)."""
    n = ctx.cfg.refine.guard_episodes
    if n == 0:
        return np.empty((0, ctx.param_space.dim)), np.empty(0, np.int64)
    params, seeds = nominal_draws(ctx.param_space, n, np.random.default_rng(ctx.seeds.guard))
    r = replay(ctx.guard_env, updated, ctx.specs, params, seeds)
    keep = ~r.violated & r.success
    return params[keep], seeds[keep]


# --------------------------------------------------------------------------- #
# Classes and baselines                                                       #
# --------------------------------------------------------------------------- #
def classify_phase(ctx: RunContext, initial: Replay, after1: Replay, after2: Replay) -> list[Counterexample]:
    """Each counterexample's class and the phase that corrected it (paper §4), written back to
    ``counterexamples.json``."""
    classes = classify(initial, after2)
    fixed_by = corrected_by(after1, after2)
    out = [replace(c, cls=str(k), corrected_by=f, violated_after_type1=bool(a1), violated_after_type2=bool(a2))
           for c, k, f, a1, a2 in zip(ctx.counterexamples, classes, fixed_by, after1.violated, after2.violated,
                                      strict=True)]
    write_counterexamples(ctx.store.path / "counterexamples.json", out)
    return out


def baseline_a(ctx: RunContext, old: Policy, old_critic: Critic, rec: np.ndarray, c_steps: int) -> BaselineResult:
    """Policy A (Fig. 5): MAPPO from fresh networks (``baseline_a_init``) on half nominal, half
    counterexample starts with the penalty without β (β = 1), until it has taken at least C's
    ``c_steps`` env steps (and ``baseline_a_iterations`` iterations)."""
    rc, cfg = ctx.cfg.refine, ctx.cfg
    if rc.baseline_a_init == "old":
        pol_a, crit_a = copy.deepcopy(old), copy.deepcopy(old_critic)
    else:
        pol_a, crit_a = new_networks(ctx.store.arch, ctx.seeds.baseline_a_init)
    t0 = time.perf_counter()
    steps = 0
    if rec.any():
        # an iteration takes at least num_envs steps (episodes of a fresh policy can end at once), so
        # this many iterations always reach C's steps; training stops as soon as they are reached
        cap = max(rc.baseline_a_iterations, 1) + -(-c_steps // rc.num_envs)
        train = replace(rc.train_config(cap, cfg.train), checkpoint_every=1)
        tr = MAPPOTrainer(ctx.train_env, pol_a, crit_a, train, MixedStarts(ctx.params[rec], ctx.seeds_of_cex[rec], 0.5),
                          ctx.specs, type1_reward(rc.shaping, use_beta=False))
        tr.train(ctx.store.path / "logs" / "baseline_a.csv", progress=ctx.progress,
                 label="baseline A (penalty without β)",
                 on_checkpoint=lambda t: t.env_steps >= c_steps and len(t.history) >= rc.baseline_a_iterations)
        steps = tr.env_steps
    ctx.store.save_policy("A", pol_a, crit_a, steps=steps)
    return BaselineResult(steps, time.perf_counter() - t0, ctx.recheck(pol_a),
                          {"init": rc.baseline_a_init, "steps_of_c": int(c_steps)})


def baseline_b(ctx: RunContext, old: Policy, old_critic: Critic, rec: np.ndarray) -> BaselineResult:
    """Policy B (Fig. 5, the single-agent method): for each violated spec in turn, its own π_sub
    (Alg. 1 with that spec's penalty, from that spec's recoverable counterexamples), then Alg. 2
    towards it with the advantage fixed to 1; no Type-2. Anchored as C's Alg. 2 is."""
    t0 = time.perf_counter()
    pol_b, crit_b, steps, subs = old, old_critic, 0, 0
    anchor = type1_anchor(ctx, old) if rec.any() else None
    for spec in ctx.specs:
        rows = rec & np.array([c.spec == spec.name for c in ctx.counterexamples], dtype=bool)
        if not rows.any():
            continue
        starts = (ctx.params[rows], ctx.seeds_of_cex[rows])
        trainer = sub_policy_phase(ctx, old, old_critic, rows, starts, specs=[spec], log=f"baseline_b_{spec.name}.csv")
        pol_b, crit_b, stats = ratio_update_phase(ctx, pol_b, crit_b, trainer.policy, trainer.critic, starts,
                                                  advantage="one", anchor=anchor, specs=[spec])
        steps += trainer.env_steps + stats.env_steps
        subs += 1
    ctx.store.save_policy("B", pol_b, crit_b, steps=steps)
    return BaselineResult(steps, time.perf_counter() - t0, ctx.recheck(pol_b),
                          {"anchor": anchor is not None, "sub_policies": subs})


@dataclass
class Baselines:
    """``phases/baselines.json``: Policy A, B and ours (C) on the same counterexamples."""

    results: dict[str, BaselineResult]

    def to_json(self) -> dict:
        return {k: v.to_json() for k, v in self.results.items()}

    @classmethod
    def from_json(cls, d: dict) -> "Baselines":
        return cls({k: BaselineResult.from_json(v) for k, v in d.items()})


def baselines_phase(ctx: RunContext, old: Policy, old_critic: Critic, rec: np.ndarray, type1: Type1Result,
                    type2: Type2Result) -> Baselines:
    c = BaselineResult(type1.steps_sub + type1.steps_update + type2.steps, sum(type1.seconds.values()) + type2.seconds,
                       type2.after)
    a = baseline_a(ctx, old, old_critic, rec, c.steps)
    b = baseline_b(ctx, old, old_critic, rec)
    return Baselines({"A": a, "B": b, "C": c})


# --------------------------------------------------------------------------- #
# Measurement and replays                                                     #
# --------------------------------------------------------------------------- #
def measure_phase(cfg: Config, old: Policy, safe: Policy, counterexamples: list[Counterexample],
                  seeds: SeedStreams) -> Measurement:
    """D_v(π_old || π_safe) (Eq. 7) over nominal starts plus the counterexamples, and both policies'
    mean returns on the nominal starts."""
    t0 = time.perf_counter()
    env = env_from(cfg, min(cfg.refine.num_envs * 4, 256))
    rng = np.random.default_rng(seeds.measure)
    nominal, nominal_seeds = nominal_draws(env.param_space, cfg.refine.distance_episodes, rng)
    cp, cs = params_array(counterexamples, env.param_space.names)
    dist = policy_distance(env, old, safe, np.concatenate([nominal, cp]), np.concatenate([nominal_seeds, cs]),
                           n_nominal=len(nominal))
    r_old = mean_return(env, old, nominal, nominal_seeds)
    r_new = mean_return(env, safe, nominal, nominal_seeds)
    return Measurement({"mean": dist.mean, "std": dist.std, "n": dist.n, "normalised": dist.normalised}, r_old, r_new,
                       time.perf_counter() - t0)


def certify_phase(cfg: Config, out: Path, old: Policy, final: Policy, final_campaign: Path, progress: bool) -> dict:
    """The violation probability of π_old and π_final over the parameter box (``[certify]``), each
    a resumable certification under ``out/certify/<old|final>/``. Importance sampling starts from
    the lowest points of the campaigns on each policy (π_final's: ``final_campaign``) and π_old's."""
    from marlrefine.certify.campaign import certify_policy, falsification_hints

    names = env_from(cfg, 1).param_space.names
    hints = {"old": falsification_hints(out, names=names), "final": falsification_hints(final_campaign, out, names=names)}
    return {name: certify_policy(cfg, policy, out / "certify" / name, progress=progress, hints=hints[name])
            for name, policy in (("old", old), ("final", final))}


def replays_phase(cfg: Config, out: Path, old: Policy, safe: Policy, counterexamples: list[Counterexample],
                  unresolved: list[Counterexample] = (), max_unresolved: int = 3) -> list[dict]:
    """One GIF per spec: a counterexample under π_old (left) and the refined policy (right: π_final
    of the loop), paper Fig. 3 e-h; then up to ``max_unresolved`` of the loop's unresolved
    counterexamples the same way (``figures/unresolved_<k>.gif``)."""
    from marlrefine.envs import EnvError
    from marlrefine.report.replays import can_render, episode_frames, pick_counterexample, side_by_side, write_gif

    probe = env_from(cfg, 1)
    if cfg.run.replay_every < 1 or not can_render(probe):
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
        (params,), (seed,) = params_array([c], probe.param_space.names)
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
