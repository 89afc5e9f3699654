"""MAPPO with parameter sharing and a centralised critic (paper §3.1).

One iteration = ``rollouts`` batches of ``num_envs`` whole episodes ->
GAE(λ) -> one :func:`~marlrefine.rl.ppo.ppo_update`. The same loop trains
π_old from nominal starts, and (with other start providers, reward shaping
and update options) the sub-policy and the Type-2 policy of later stages.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.ranges import COUNT, COUNT0, FRACTION, SIZE, Range, check_ranges
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.ppo import PPOConfig, Samples, make_optimizer, ppo_update
from marlrefine.rl.rollout import Episodes, RewardShaping, StartProvider, collect_episodes, critic_inputs, gae
from marlrefine.specs import Spec

LOG_FIELDS = ("iteration", "env_steps", "episodes", "mean_return", "mean_shaped_return", "success_rate",
              "episode_length", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "seconds")


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    iterations: int = 100
    num_envs: int = 64
    rollouts: int = 1  # batches of num_envs episodes per iteration
    gamma: float = 0.99
    lam: float = 0.95
    checkpoint_every: int = 10
    epsilon: float = 0.0  # probability of a uniform random action during collection
    epsilon_steps: int = 0  # explore only in the first k steps of each episode (0: every step)
    # with ε > 0: "mixture", PPO's importance ratio against the exploring mixture that sampled the
    # actions (its trust region around the policy); "policy", against the policy alone (earlier releases)
    epsilon_log_prob: str = "policy"
    # refill finished copies with new episodes until each copy stepped `horizon` times, so no
    # copy idles while long episodes run (whole episodes still; off: lock-step batches)
    refill: bool = False
    # with refill: cut the episodes still running when their copy has stepped `horizon` times,
    # bootstrapped by the critic (fixed-length rollouts, as CleanRL's PPO): no copy waits for the
    # longest episode; statistics (return, success, violation rates) count the whole episodes only
    cut: bool = False
    # {parameter: [low, high]}: training starts are drawn from this part of the env's box (the
    # parameters not named keep their whole range), e.g. the nominal conditions a policy was
    # trained on, inside the box it is falsified on; {}: the whole box
    start_box: dict = field(default_factory=dict)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self):
        check_ranges(self, {"iterations": COUNT0, "num_envs": SIZE, "rollouts": Range(1, 10_000), "gamma": FRACTION,
                            "lam": FRACTION, "checkpoint_every": COUNT, "epsilon": FRACTION, "epsilon_steps": COUNT0})
        if self.epsilon_log_prob not in ("mixture", "policy"):
            raise ValueError(f"epsilon_log_prob must be 'mixture' or 'policy', got '{self.epsilon_log_prob}'")
        if not isinstance(self.start_box, dict):
            raise ValueError(f"start_box must be a table {{parameter = [low, high]}}, got {self.start_box!r}")
        for name, bounds in self.start_box.items():
            if not (isinstance(bounds, (list, tuple)) and len(bounds) == 2
                    and all(isinstance(b, (int, float)) and not isinstance(b, bool) and np.isfinite(b) for b in bounds)):
                raise ValueError(f"start_box.{name} must be [low, high], two finite numbers, got {bounds!r}")
            if bounds[0] > bounds[1]:
                raise ValueError(f"start_box.{name} has low {bounds[0]} > high {bounds[1]}; swap them")
        if self.cut and not self.refill:
            raise ValueError("cut = true needs refill = true (episodes are cut at each copy's step budget of a "
                             "refilled collection); set refill = true or cut = false")

    def to_dict(self) -> dict:
        return asdict(self)


def read_log(path: str | Path) -> list[dict]:
    """A training log CSV (LOG_FIELDS) as rows of numbers; [] when the file does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [{k: int(float(v)) if k in ("iteration", "env_steps", "episodes") else float(v) for k, v in row.items()}
                for row in csv.DictReader(fh)]


def _log_row(row: dict) -> dict:
    return {f: (round(v, 6) if isinstance(v, float) else v) for f, v in row.items()}


def write_log(path: str | Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(_log_row(row) for row in rows)


def tensorboard_writer(log_path: str | Path):
    """A TensorBoard SummaryWriter beside a training log, when the ``tensorboard`` extra is installed
    (None otherwise: the CSV log and PNG curves are all there is). A run's ``RUN/logs/<name>.csv``
    writes to ``RUN/tb/<name>``; a checkpoint's ``DIR/train_log.csv`` to ``DIR/tb/train_log``."""
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        return None
    from torch.utils.tensorboard import SummaryWriter

    log_path = Path(log_path)
    root = log_path.parent.parent if log_path.parent.name == "logs" else log_path.parent
    return SummaryWriter(log_dir=str(root / "tb" / log_path.stem))


def episodes_to_samples(ep: Episodes, gamma: float, lam: float, critic: Critic) -> Samples:
    """Flatten the active (b, t, m) entries of a batch into PPO samples."""
    adv, ret = gae(ep, gamma, lam)
    assert ep.values is not None  # gae checked it
    T = ep.actions.shape[1]
    mask = ep.active[:, :T]
    steps = np.asarray(mask.any(axis=-1))  # (B,T) the steps someone acts at
    cf = critic_inputs(critic, ep, steps)
    t = torch.as_tensor
    return Samples(
        features=t(np.ascontiguousarray(ep.features[:, :T][mask])),
        actions=t(np.ascontiguousarray(ep.actions[mask])),
        behaviour_log_prob=t((ep.log_probs if ep.behaviour_log_probs is None else ep.behaviour_log_probs)[mask]),
        advantages=t(adv[mask].astype(np.float32)),
        returns=t(ret[mask].astype(np.float32)),
        critic_features=t(np.ascontiguousarray(cf[mask[steps]])),
        old_values=t(ep.values[:, :T][mask].astype(np.float32)),
        proximal_log_prob=None if ep.behaviour_log_probs is None else t(ep.log_probs[mask]),
    )


def concat_samples(parts: Sequence[Samples]) -> Samples:
    """One Samples of ``parts`` (the proximal log-probs kept only when every part has them)."""
    def cat(f: str):
        values = [getattr(p, f) for p in parts]
        return None if any(v is None for v in values) else torch.cat(values)
    return Samples(*(cat(f) for f in Samples.__dataclass_fields__))


def violated(ep: Episodes, name: str) -> np.ndarray:
    """(B,) the episodes that violate spec ``name`` at some step, for some agent."""
    return np.logical_not(ep.satisfied[name].all(axis=(1, 2)))


def mean_over_whole(batches: Sequence[Episodes], per_episode: Callable[[Episodes], np.ndarray]) -> float:
    """The mean of a per-episode quantity over the batches' whole episodes (a prefix cut by the
    step budget is not an episode's outcome)."""
    return float(np.mean(np.concatenate([per_episode(ep)[ep.whole] for ep in batches])))


class MAPPOTrainer:
    """Trains ``policy``/``critic`` in place on ``env``; logs CSV, checkpoints via a callback."""

    def __init__(self, env: VecEnv, policy: Policy, critic: Critic, cfg: TrainConfig, start: StartProvider,
                 specs: Sequence[Spec] = (), reward_shaping: RewardShaping | None = None,
                 anchor: tuple[torch.Tensor, torch.Tensor] | None = None):
        self.env, self.policy, self.critic, self.cfg = env, policy, critic, cfg
        self.anchor = anchor
        self.start, self.specs, self.reward_shaping = start, tuple(specs), reward_shaping
        self.rng = np.random.default_rng(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.optimizer = make_optimizer(policy, critic, cfg.ppo.lr)
        self.env_steps = 0
        self.history: list[dict] = []
        self.violation_rates: dict[str, float] = {}  # per spec, the last iteration's share of violating episodes

    def collect(self) -> list[Episodes]:
        return [collect_episodes(self.env, self.policy, self.start, self.rng, self.generator,
                                 critic=self.critic, specs=self.specs, reward_shaping=self.reward_shaping,
                                 epsilon=self.cfg.epsilon, epsilon_steps=self.cfg.epsilon_steps,
                                 mixture_log_prob=self.cfg.epsilon > 0 and self.cfg.epsilon_log_prob == "mixture",
                                 refill_steps=self.env.horizon if self.cfg.refill else 0, cut=self.cfg.cut)
                for _ in range(self.cfg.rollouts)]

    def iteration(self, k: int) -> dict:
        t0 = time.perf_counter()
        batches = self.collect()
        samples = concat_samples([episodes_to_samples(ep, self.cfg.gamma, self.cfg.lam, self.critic) for ep in batches])
        self.policy.train()
        self.critic.train()
        losses = ppo_update(self.policy, self.critic, self.optimizer, samples, self.cfg.ppo, self.generator,
                            n_agents=self.env.n_agents, anchor=self.anchor)
        self.policy.eval()
        self.critic.eval()
        steps = sum(ep.num_steps for ep in batches)
        self.env_steps += steps

        over_whole = partial(mean_over_whole, batches)
        self.violation_rates = {name: over_whole(partial(violated, name=name)) for name in batches[0].satisfied}
        row = {
            "iteration": k, "env_steps": self.env_steps, "episodes": sum(int(ep.whole.sum()) for ep in batches),
            "mean_return": over_whole(lambda ep: ep.returns()),
            "mean_shaped_return": over_whole(lambda ep: ep.returns(shaped=True)),
            "success_rate": over_whole(lambda ep: ep.success),
            "episode_length": over_whole(lambda ep: ep.lengths),
            **{key: losses[key] for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac")},
            "seconds": time.perf_counter() - t0,
        }
        self.history.append(row)
        return row

    def train(self, log_path: str | Path | None = None, progress: bool = True, label: str = "MAPPO",
              on_checkpoint: Callable[[MAPPOTrainer], bool | None] | None = None) -> list[dict]:
        """Run ``cfg.iterations`` iterations; ``on_checkpoint`` is called every ``checkpoint_every``
        and at the end, and training stops early when it returns ``True`` (e.g. converged; any other
        value, a saved path say, does not stop it)."""
        from marlrefine.progress import progress_bar

        writer, fh, board = None, None, None
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            fh = open(log_path, "w", newline="")
            writer = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
            writer.writeheader()
            board = tensorboard_writer(log_path)
        try:
            with progress_bar(label, total=self.cfg.iterations, enabled=progress) as bar:
                for k in range(1, self.cfg.iterations + 1):
                    row = self.iteration(k)
                    if writer is not None and fh is not None:
                        writer.writerow(_log_row(row))
                        fh.flush()
                    if board is not None:
                        for key, value in row.items():
                            if key not in ("iteration", "env_steps"):
                                board.add_scalar(key, value, row["env_steps"])
                        for name, rate in self.violation_rates.items():
                            board.add_scalar(f"violation_rate/{name}", rate, row["env_steps"])
                    bar.advance(f"return {row['mean_return']:.2f}  success {row['success_rate']:.0%}")
                    if on_checkpoint is not None and (k % self.cfg.checkpoint_every == 0 or k == self.cfg.iterations):
                        stop = on_checkpoint(self)
                        if isinstance(stop, (bool, np.bool_)) and stop:
                            break
        finally:
            if fh is not None:
                fh.close()
            if board is not None:
                board.close()
        return self.history
