"""Experiment configuration: TOML -> frozen dataclasses, validated at load time.

Sections: ``[env]`` (``id`` or ``factory``, plus the env's options), ``[[specs]]`` (name, scope,
formula), ``[policy]`` (architecture), ``[train]`` with ``[train.ppo]``, ``[falsify]``,
``[refine]`` with ``[refine.ppo]``, ``[refine.update_ppo]``, ``[refine.type2_ppo]`` and
``[refine.shaping]``, ``[run]``, ``[parallel]``, ``[loop]`` and ``[certify]``
(docs/configuration.md has every key).
Unknown keys, wrong types, bad formulas and signals the env does not have
are reported with the key path and the fix. ``to_toml`` writes the resolved
config that every run stores beside its results.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from marlrefine.builders import env_from, specs_from
from marlrefine.envs.base import VecEnv
from marlrefine.errors import ConfigError, EnvError, RunDirError
from marlrefine.falsify.base import BO, METHODS
from marlrefine.ranges import COUNT, COUNT0, FRACTION, MAX_COPIES, PROBABILITY, SIZE, Range, check_ranges
from marlrefine.refine.shaping import ShapingConfig
from marlrefine.refine.type1 import GATES
from marlrefine.rl.mappo import TrainConfig
from marlrefine.rl.networks import ACTIVATIONS
from marlrefine.rl.ppo import PPOConfig
from marlrefine.rundir import check_name


@dataclass(frozen=True)
class EnvConfig:
    id: str
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SpecConfig:
    name: str
    scope: str
    formula: str


@dataclass(frozen=True)
class PolicyConfig:
    hidden: tuple = (64, 64)
    activation: str = "relu"
    agent_id: bool = True
    critic: str = "central"
    log_std_init: float = -0.5

    def __post_init__(self):
        if self.critic not in ("central", "local"):
            raise ValueError(f"critic must be 'central' or 'local', got '{self.critic}'")
        hidden = self.hidden
        if not hidden or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096 for h in hidden):
            raise ValueError(f"hidden must be a non-empty list of layer widths in 1..4096, e.g. [64, 64], "
                             f"got {list(hidden)!r}")
        check_ranges(self, {"log_std_init": Range(-20, 5)})
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got '{self.activation}'")


@dataclass(frozen=True)
class FalsifyConfig:
    """Falsification campaign options (paper §3.2); CLI flags override them."""

    method: str = "bo"  # bo | random | sobol
    budget: int = 200  # evaluations per spec
    batch: int = 8  # evaluations per rollout (BO q-batch)
    seed: int = 0
    initial: int = BO.initial  # Sobol initial design of bo
    candidates: int = BO.candidates  # Sobol candidate set of bo's acquisition
    exclusion_radius: float = BO.exclusion_radius  # ball removed around each counterexample; the dedup distance
    mc_samples: int = BO.mc_samples
    # bo's acquisition: "qlogei" (joint q-batch log-EI, BoTorch) or "fast" (per-candidate log-EI of
    # the min from warm-started per-conjunct GPs, greedy batch; see marlrefine.falsify.bo)
    acquisition: str = BO.acquisition
    deterministic: bool = True  # policy actions during falsification
    plot_param: str = ""  # parameter on the x axis of the Fig. 4 plot (default: the first)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got '{self.method}'")
        if self.acquisition not in ("qlogei", "fast"):
            raise ValueError(f"acquisition must be 'qlogei' or 'fast', got '{self.acquisition}'")
        check_ranges(self, {"budget": Range(1, 1_000_000), "batch": SIZE, "initial": Range(1, 100_000),
                            "candidates": Range(1, 1_000_000), "exclusion_radius": FRACTION, "mc_samples": SIZE})

    def bo_options(self) -> dict:
        """The BO falsifier's options, the acquisition included (a store names them without
        ``"qlogei"``: :func:`marlrefine.falsification.stored_bo_options`)."""
        return {"initial": self.initial, "candidates": self.candidates, "exclusion_radius": self.exclusion_radius,
                "mc_samples": self.mc_samples, "acquisition": self.acquisition}


def _refine_ppo() -> PPOConfig:
    return PPOConfig(lr=1e-3, epochs=4, minibatch_size=512, clip=0.2, ent_coef=0.01)


def _update_ppo() -> PPOConfig:
    return PPOConfig(lr=1e-3, epochs=4, minibatch_size=256, clip=0.2, ent_coef=0.0, normalize_advantage=False,
                     surrogate="log")


def _type2_ppo() -> PPOConfig:
    return PPOConfig(lr=1e-3, epochs=4, minibatch_size=512, clip=0.2, ent_coef=0.0, surrogate="log", anchor_coef=1.0)


# a certificate's rows beside its specs: any spec fails, and the floor (a spec fails at the
# initial state); no spec may take these names
CERTIFICATE_KEYS = ("any", "floor")


@dataclass(frozen=True)
class RefineConfig:
    """Refinement options (paper §4, Alg. 1-3) and the baselines of Fig. 5."""

    seed: int = 0
    num_envs: int = 64
    sub_iterations: int = 60  # Alg. 1: PPO iterations of π_sub on the counterexample starts
    # Every k iterations replay the counterexamples under π_sub (deterministic) and stop once none
    # fails any more (0: always train sub_iterations)
    sub_check_every: int = 0
    # Alg. 1-2 (and Policy B) starts: half of the episodes from a counterexample moved by up to this
    # fraction of each parameter's range, so the fix covers its neighbourhood, where a retest
    # searches (0: the counterexamples exactly, as the paper)
    neighbourhood: float = 0.0
    # π_sub's initial weights: "fresh" (new networks) or "old" (a copy of π_old and V_old, so Alg. 1
    # fine-tunes the behaviour near the counterexamples; needed where a fresh policy cannot learn the
    # task in sub_iterations, e.g. a 570-step platoon)
    sub_init: str = "fresh"
    # Episodes of the refinement trainers (Alg. 1-3 and Policy A) are cut after this many steps,
    # the value bootstrapped there (0: the env's horizon). Counterexamples that fail early only
    # need the first seconds corrected; every check (replay, retest, D_v, return) uses the full horizon.
    refine_horizon: int = 0
    # Beyond the paper: Type-1 (Alg. 1-2) also starts from up to this many points per spec where the
    # campaign's GP model predicts a violation with probability >= region_probability
    # (marlrefine.falsify.regions), so it corrects regions, not only points (0: off)
    region_starts: int = 0
    region_probability: float = 0.2
    # Beyond the paper (issue 28): this many uniform draws inside each spec's failure rules
    # (marlrefine.explain's boxes, fitted on the campaign of π_k), replayed under π_k; the ones it
    # fails are trained on and checked beside the counterexamples, so a round fixes the failure
    # region and not only its points (0: off; a finite space keeps its exact starts)
    rule_starts: int = 0
    # Beyond the paper (issue 28): Type-1 (Alg. 1 and 2) trains against every spec tightened by this
    # robustness margin (in each spec's own units), so a fix holds by that much and does not sit on
    # the boundary where the next campaign finds it again; every check replays the specs as
    # written (0: off, the paper)
    margin: float = 0.0
    # Beyond the paper: π_sub (a box policy) explores with an action std of at least this fraction
    # of each action's range while Alg. 1 trains it, and keeps its own std for Alg. 2 (0: off)
    sub_std: float = 0.0
    # Beyond the paper: Type-1 also trains on and must fix each recoverable counterexample within
    # `neighbourhood` of the box's faces moved onto them, where π_k fails it (false: off)
    face_starts: bool = False
    # Round k >= 1's π_sub starts from round k-1's trained π_sub, which already avoids the earlier
    # counterexamples of the union (false: from sub_init's networks every round)
    sub_warm_start: bool = True
    update_rounds: int = 10  # Alg. 2: collect-with-π_sub + update-π_old rounds, at most
    # Alg. 2 stops after the first round whose π_updated violates none of the recoverable
    # counterexamples (false: always update_rounds)
    update_check: bool = True
    update_rollouts: int = 2  # batches of num_envs episodes per round
    type2_iterations: int = 300  # Alg. 3: PPO iterations of π_safe from saddle states
    type2_epsilon: float = 0.2  # Type-2 explores around π_updated with (1-ε)·π + ε·uniform
    type2_rounds: int = 5  # repeat Alg. 3 on what still fails (new saddle states, earlier ones kept)
    # stop Type-2 after this many rounds in a row that kept no iterate (each left π_safe as it was;
    # in 16 recorded Type-2 phases no round after such a round kept one); 0: run all type2_rounds
    type2_patience: int = 1
    type2_check_every: int = 10  # replay the counterexamples every k iterations; keep the best iterate
    # Beyond the paper: that check also replays this many nominal starts on which π_updated is safe
    # and succeeds, and counts each one the iterate breaks (violates, or no longer succeeds from)
    # as a failure, so Type-2 keeps no iterate that fixes its points by breaking others (0: off)
    guard_episodes: int = 0
    # V_safe: "fresh" (default) learns the Type-2 (safety) objective from scratch; "copy" starts
    # from V_updated as Alg. 3 writes, whose values are of the task reward the Type-2 objective drops.
    type2_critic: str = "fresh"
    anchor_episodes: int = 1000  # nominal episodes of π_updated whose safe steps anchor π_safe (type2_ppo.anchor_coef)
    ppo: PPOConfig = field(default_factory=_refine_ppo)  # π_sub training (Alg. 1)
    update_ppo: PPOConfig = field(default_factory=_update_ppo)  # the Alg. 2 ratio update
    type2_ppo: PPOConfig = field(default_factory=_type2_ppo)  # π_safe training (Alg. 3)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)
    # also train Policy A and B (paper Fig. 5): off by default, they cost more than C itself;
    # `marlrefine baselines RUN` adds them to a finished run
    baselines: bool = False
    # Policy A trains until it has taken at least C's env steps, and at least this many iterations
    baseline_a_iterations: int = 0
    baseline_a_init: str = "fresh"  # Policy A's networks: "fresh" (the paper: from scratch) or "old" (π_old's)
    gate: str = GATES[0]  # Alg. 2's gate: "trajectory" or "sample" (marlrefine.refine.type1.GATES)
    # Type-2's PPO ratio with ε-exploration: against the policy alone ("policy") or against the exploring
    # mixture that sampled the actions ("mixture": the importance ratio, its trust region centred on the
    # policy). "policy" by measurement: on the grid world the mixture's weight π/μ all but drops the
    # exploratory actions that find the safe alternative (docs/departures.md)
    type2_log_prob: str = "policy"
    retest: bool = True  # fresh falsification campaign of π_safe (falsify.budget per spec)
    distance_episodes: int = 1000  # n of D_v and the return kept

    def __post_init__(self):
        # 0 means off (or "the env's horizon") where COUNT0 allows it
        check_ranges(self, {"num_envs": SIZE, "sub_iterations": COUNT0, "sub_check_every": COUNT0,
                            "neighbourhood": FRACTION, "refine_horizon": COUNT0, "region_starts": Range(0, MAX_COPIES),
                            "rule_starts": Range(0, MAX_COPIES), "margin": Range(0, 1e6), "sub_std": Range(0, 1),
                            "region_probability": PROBABILITY, "update_rounds": Range(1, 10_000),
                            "update_rollouts": Range(1, 10_000), "type2_iterations": COUNT0,
                            "type2_epsilon": Range(0, 1, high_open=True), "type2_rounds": Range(1, 10_000),
                            "type2_patience": COUNT0,
                            "type2_check_every": COUNT, "guard_episodes": Range(0, MAX_COPIES * 16),
                            "anchor_episodes": Range(0, MAX_COPIES * 16), "baseline_a_iterations": COUNT0,
                            "distance_episodes": Range(1, MAX_COPIES * 16)})
        if self.sub_init not in ("fresh", "old"):
            raise ValueError(f"sub_init must be 'fresh' or 'old', got '{self.sub_init}'")
        if self.face_starts and self.neighbourhood <= 0:
            raise ValueError("face_starts moves counterexamples within neighbourhood of a face onto it: "
                             "set neighbourhood > 0 (e.g. 0.05) or face_starts = false")
        for key, allowed in (("baseline_a_init", ("fresh", "old")), ("gate", GATES),
                             ("type2_log_prob", ("mixture", "policy"))):
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be {' or '.join(repr(a) for a in allowed)}, got '{getattr(self, key)}'")
        if self.type2_critic not in ("fresh", "copy"):
            raise ValueError(f"type2_critic must be 'fresh' or 'copy', got '{self.type2_critic}'")

    def train_config(self, iterations: int, train: TrainConfig, ppo: PPOConfig | None = None,
                     epsilon: float = 0.0) -> TrainConfig:
        """A TrainConfig for the refinement trainers (same γ, λ as π_old's training)."""
        return TrainConfig(seed=self.seed, iterations=iterations, num_envs=self.num_envs, rollouts=1,
                           gamma=train.gamma, lam=train.lam, checkpoint_every=max(iterations, 1),
                           epsilon=epsilon, epsilon_log_prob=self.type2_log_prob, ppo=ppo or self.ppo)


@dataclass(frozen=True)
class LoopConfig:
    """The counterexample-guided loop (``marlrefine run``): refine, falsify the refined policy
    with a fresh campaign, and refine again on every counterexample so far, until a campaign
    and a confirmation campaign with another method come back without a recoverable one."""

    max_rounds: int = 4  # refinement rounds at most (1: one pass, then the retest)
    confirm_method: str = "sobol"  # the confirmation campaign's method (same budget as [falsify])
    # Steer the loop by a certificate (issue 28): after each refinement round, π_old, π_k and
    # π_{k+1} are certified on the same this-many draws, focused on every counterexample so far
    # (every valid point on a finite space); π_{k+1} is kept only if its P(any) is no higher than
    # π_k's, and the kept policy's failures there join the next round's counterexamples (0: off)
    certificate_rollouts: int = 0
    # of the kept policy's failures in that certificate, the lowest-robustness this many at most
    # join the next round (a focused certificate fails hundreds of times where π_old does)
    certificate_counterexamples: int = 16

    def __post_init__(self):
        check_ranges(self, {"max_rounds": Range(1, 100), "certificate_rollouts": Range(0, 1_000_000),
                            "certificate_counterexamples": Range(0, 65_536)})
        if self.confirm_method not in METHODS:
            raise ValueError(f"confirm_method must be bo, random or sobol, got '{self.confirm_method}'")


CERTIFY_METHODS = ("auto", "exact", "mc", "is", "focused")
MAX_CERTIFY_SAMPLES = 1_000_000  # rollouts per policy (their parameters and outcomes are held in memory)


@dataclass(frozen=True)
class CertifyConfig:
    """``marlrefine certify`` and the run's certify phase: the violation probability under the
    uniform distribution on the parameter box, with 95 % intervals (:mod:`marlrefine.certify`)."""

    enabled: bool = True  # the run's certify phase (π_old and π_final); the command ignores it
    # auto (exact on finite spaces, else is) | exact | mc | is | focused (one stage from a fixed
    # defensive mixture on the hints: the counterexamples, the same draws for every policy)
    method: str = "auto"
    samples: int = 1000  # rollouts per policy (exact: every valid point instead)
    seed: int = 0
    batch: int = 64  # rollouts vectorised at a time (and the store's crash granularity)
    # The run's certify phase on a continuous box: π_final's rollouts added in uniform stages of
    # `samples` until its P(any) interval lies below π_old's, at most this many (0: one
    # certificate of `samples`, like π_old's; see certify.campaign.Sequential)
    max_rollouts: int = 0

    def __post_init__(self):
        if self.method not in CERTIFY_METHODS:
            raise ValueError(f"method must be {', '.join(CERTIFY_METHODS)}, got '{self.method}'")
        check_ranges(self, {"samples": Range(1, MAX_CERTIFY_SAMPLES), "batch": SIZE,
                            "max_rollouts": Range(0, MAX_CERTIFY_SAMPLES)})
        if self.max_rollouts and self.max_rollouts < self.samples:
            raise ValueError(f"max_rollouts must be 0 (off) or at least samples ({self.samples}), "
                             f"got {self.max_rollouts}")


@dataclass(frozen=True)
class RunConfig:
    policy: str = ""  # load π_old from this checkpoint instead of training it
    replay_every: int = 4  # GIF replays (envs that render): a frame every k steps; 0 = no replays

    def __post_init__(self):
        check_ranges(self, {"replay_every": Range(0, 10_000)})


@dataclass(frozen=True)
class ParallelConfig:
    """Where falsification batches and sweep runs execute (see :mod:`marlrefine.parallel`)."""

    backend: str = "local"  # local (this process, vectorised) | ray
    workers: int = 2  # Ray actors a falsification batch is split over / sweep runs at a time
    address: str = ""  # "" starts a local Ray; "auto" or HOST:PORT joins a running cluster

    def __post_init__(self):
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got '{self.backend}'")
        check_ranges(self, {"workers": Range(1, 1024)})


@dataclass(frozen=True)
class Config:
    env: EnvConfig
    specs: tuple
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    falsify: FalsifyConfig = field(default_factory=FalsifyConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    run: RunConfig = field(default_factory=RunConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    certify: CertifyConfig = field(default_factory=CertifyConfig)
    source: str = ""

    def to_dict(self) -> dict:
        return {
            "env": {"id": self.env.id, **self.env.options},
            "specs": [dataclasses.asdict(s) for s in self.specs],
            "policy": _plain(dataclasses.asdict(self.policy)),
            "train": _plain({k: v for k, v in dataclasses.asdict(self.train).items()
                             if k != "start_box" or v}),  # no empty [train.start_box] table
            "falsify": _plain(dataclasses.asdict(self.falsify)),
            "refine": _plain(dataclasses.asdict(self.refine)),
            "run": _plain(dataclasses.asdict(self.run)),
            "parallel": _plain(dataclasses.asdict(self.parallel)),
            "loop": _plain(dataclasses.asdict(self.loop)),
            "certify": _plain(dataclasses.asdict(self.certify)),
        }

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())

    @cached_property
    def probe_env(self) -> VecEnv:
        """One copy of the env (in this process), built once per config, for reading what it is:
        its parameter space, spaces, sizes and signals. Never stepped: roll out on ``env_from``."""
        return env_from(self, 1, **({"n_workers": 1} if "n_workers" in self.env.options else {}))


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _build(cls, data: Any, where: str, base: Any = None):
    """A dataclass from a TOML table, checking keys and scalar types.

    Keys not given keep the value of ``base`` (a nested table's own defaults).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown key '{where}.{unknown[0]}'; valid keys in [{where}]: {', '.join(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing key '{where}.{f.name}'")
            continue
        value, want = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(want):
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
            value = _build(want, value, f"{where}.{f.name}", default)
        elif want is tuple:
            if not isinstance(value, list):
                raise ConfigError(f"'{where}.{f.name}' must be a list, got {value!r}")
            value = tuple(value)
        elif want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        elif want is float and isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"'{where}.{f.name}' must be a finite number, got {value!r}")
        elif want in (int, float, str, bool) and (not isinstance(value, want) or (want is int and isinstance(value, bool))):
            raise ConfigError(f"'{where}.{f.name}' must be {want.__name__}, got {value!r}")
        kwargs[f.name] = value
    try:  # the dataclass's own checks (__post_init__) name the key; prefix where it sits
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{where}.{e}") from None


def parse_config(data: dict, source: str = "<dict>") -> Config:
    """Validate a config mapping (as read from TOML) and return a :class:`Config`."""
    known = {"env", "specs", "policy", "train", "falsify", "refine", "run", "parallel", "loop", "certify"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown section [{unknown[0]}]; sections: {', '.join(sorted(known))}")
    if "env" in data and not isinstance(data["env"], dict):
        raise ConfigError(f"{source}: 'env' must be the [env] table, got {data['env']!r}; write [env] id = \"gridworld\"")
    if "env" not in data or "id" not in data.get("env", {}):
        raise ConfigError(f"{source}: missing [env] id, e.g. [env] id = \"gridworld\"")
    env_table = dict(data["env"])
    if not isinstance(env_table["id"], str):
        raise ConfigError(f"{source}: [env] id must be a string such as \"gridworld\", got {env_table['id']!r}")
    try:
        check_name(env_table["id"], "[env] id")
    except RunDirError as e:
        raise ConfigError(f"{source}: {e}") from None
    env_cfg = EnvConfig(env_table.pop("id"), env_table)
    if not isinstance(data.get("specs", []), list):
        raise ConfigError(f"{source}: 'specs' must be a list of [[specs]] tables, got {data['specs']!r}")
    specs = []
    for k, s in enumerate(data.get("specs", [])):
        specs.append(_build(SpecConfig, s, f"specs[{k}]"))
        try:
            check_name(specs[-1].name, f"specs[{k}].name")
        except RunDirError as e:
            raise ConfigError(f"{source}: {e}") from None
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: duplicate spec names in {names}")
    if reserved := [n for n in names if n in CERTIFICATE_KEYS]:
        raise ConfigError(f"{source}: spec name '{reserved[0]}' is reserved (a certificate's "
                          f"{' and '.join(repr(k) for k in CERTIFICATE_KEYS)} rows); rename the spec")
    cfg = Config(env_cfg, tuple(specs), _build(PolicyConfig, data.get("policy", {}), "policy"),
                 _build(TrainConfig, data.get("train", {}), "train"),
                 _build(FalsifyConfig, data.get("falsify", {}), "falsify"),
                 _build(RefineConfig, data.get("refine", {}), "refine"),
                 _build(RunConfig, data.get("run", {}), "run"),
                 _build(ParallelConfig, data.get("parallel", {}), "parallel"),
                 _build(LoopConfig, data.get("loop", {}), "loop"),
                 _build(CertifyConfig, data.get("certify", {}), "certify"), source)
    f = cfg.falsify
    env = cfg.probe_env  # validates env options
    if f.plot_param and f.plot_param not in env.param_space.names:
        raise ConfigError(f"falsify.plot_param '{f.plot_param}' is not a parameter; use one of "
                          f"{', '.join(env.param_space.names)}")
    try:
        env.param_space.narrowed(cfg.train.start_box)
    except EnvError as e:
        raise ConfigError(f"{source}: [train] start_box: {e}") from None
    for spec in specs_from(cfg):  # parses formulas (SpecError names the column)
        spec.check_signals(list(env.signal_shapes))
    return cfg


def load_config(path: str | Path) -> Config:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file '{p}' not found; see configs/ for examples")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text (byte {e.start}); save the config as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None
    return parse_config(data, str(p))


# --------------------------------------------------------------------------- #
# Minimal TOML writer (for resolved configs; values are str/int/float/bool/lists/tables)
# --------------------------------------------------------------------------- #
def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: dict, prefix: str = "") -> str:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and not _is_table_list(v)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    table_lists = {k: v for k, v in data.items() if _is_table_list(v)}
    lines = [f"{k} = {_value(v)}" for k, v in scalars.items()]
    for k, v in tables.items():
        name = f"{prefix}{k}"
        body = dumps_toml(v, name + ".")
        lines += ["", f"[{name}]", body] if body else ["", f"[{name}]"]
    for k, items in table_lists.items():
        for item in items:
            lines += ["", f"[[{prefix}{k}]]", dumps_toml(item, f"{prefix}{k}.")]
    return "\n".join(line for line in lines).strip("\n") + ("\n" if not prefix else "")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)
