"""Executors: where falsification batches and sweep runs execute.

Two backends behind one small interface:

* ``local`` (the default): today's in-process path; a batch of q candidates is one vectorised
  rollout of q env copies, sweep runs execute one after the other.
* ``ray``: each worker is a Ray actor holding its own env and policy copy; a batch of q is split
  into contiguous chunks, one per actor, and gathered in order. Sweep runs are Ray tasks
  (retried when their worker process dies).

**Results do not depend on the backend or the number of workers.** Every env copy is its own
simulator, and an evaluation's episode seed is fixed by its index. The policy forward pass is the
one shared computation, and it is batch-invariant (``Policy.act``: a row's action does not depend
on the batch it comes in). So an actor evaluates its chunk alone, each row goes through the same
arithmetic as in the local rollout, and the stores are byte-identical (a test). Stochastic actions would draw
from one generator over the whole batch, so the ray backend needs deterministic falsification.

What travels to a worker: the config as a plain dict, the actor's weights as numpy arrays and
the spec text. Ray moves them with its own serialiser. Nothing of ours is pickled to disk.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from marlrefine.builders import env_from
from marlrefine.config import Config, ConfigError, ParallelConfig, parse_config
from marlrefine.errors import ParallelError
from marlrefine.rl.evaluate import SpecOutcome, rollout_outcomes
from marlrefine.rl.networks import ActingPolicy, Architecture, Policy
from marlrefine.specs import Spec


def policy_payload(policy: Policy) -> dict:
    """What a worker needs to rebuild the actor: its architecture and weights (plain data)."""
    return {"arch": policy.arch.to_dict(),
            "weights": {k: v.detach().cpu().numpy() for k, v in policy.state_dict().items()}}


def policy_from_payload(payload: dict) -> Policy:
    policy = Policy(Architecture.from_dict(payload["arch"]))
    policy.load_state_dict({k: torch.as_tensor(np.array(v)) for k, v in payload["weights"].items()})
    policy.eval()
    return policy


def single_process_env(cfg: Config, num_envs: int):
    """``num_envs`` copies in this process (a Ray actor is one process: no nested shards)."""
    return env_from(cfg, num_envs, **({"n_workers": 1} if "n_workers" in cfg.env.options else {}))


def evaluate_chunk(env, policy: Policy, spec: Spec, params: np.ndarray, seeds: np.ndarray,
                   deterministic: bool) -> dict:
    """One chunk of a falsification batch as plain arrays."""
    out = rollout_outcomes(env, policy, [spec], params, seeds, deterministic).specs[spec.name]
    return {"robustness": out.robustness, "conjuncts": out.conjuncts, "violated": out.violated,
            "first_violation": out.first_violation, "agents": out.agents, "steps": out.steps}


def _join(parts: Sequence[dict]) -> SpecOutcome:
    cat = np.concatenate
    return SpecOutcome(cat([p["robustness"] for p in parts]), cat([p["conjuncts"] for p in parts]),
                       cat([p["violated"] for p in parts]), cat([p["first_violation"] for p in parts]),
                       [a for p in parts for a in p["agents"]], cat([p["steps"] for p in parts]))


# --------------------------------------------------------------------------- #
# Batch evaluators (falsification)                                            #
# --------------------------------------------------------------------------- #
class LocalEvaluator:
    """A batch as one vectorised rollout in this process (the default path)."""

    def __init__(self, env, policy: ActingPolicy, spec: Spec, deterministic: bool = True):
        self.env, self.policy, self.spec, self.deterministic = env, policy, spec, deterministic
        self.param_space = env.param_space

    def evaluate(self, params: np.ndarray, seeds: np.ndarray) -> SpecOutcome:
        return rollout_outcomes(self.env, self.policy, [self.spec], params, seeds,
                                self.deterministic).specs[self.spec.name]

    def with_spec(self, spec: Spec) -> LocalEvaluator:
        """The same env and policy evaluating another spec."""
        other = copy.copy(self)
        other.spec = spec
        return other

    def close(self) -> None:
        pass


class _RolloutWorker:
    """A Ray actor: its own env (``chunk`` copies) and policy copy; evaluates chunks of batches."""

    def __init__(self, config: dict, payload: dict, chunk: int, threads: int = 1):
        torch.set_num_threads(threads)
        self.cfg = parse_config(config, "<ray worker>")
        self.env = single_process_env(self.cfg, chunk)
        self.policy = policy_from_payload(payload)

    def pid(self) -> int:
        return os.getpid()

    def evaluate(self, spec: dict, params, seeds, deterministic: bool) -> dict:
        return evaluate_chunk(self.env, self.policy, Spec(spec["name"], spec["scope"], spec["formula"]),
                              np.asarray(params), np.asarray(seeds), deterministic)


class RayEvaluator:
    """A batch of q split over ``workers`` Ray actors in contiguous chunks, gathered in order.

    An actor that dies is restarted by Ray and its chunk retried (``max_restarts``,
    ``max_task_retries``); an evaluation is a pure function of (params, seed), so a retry
    returns the same values and the store is unchanged.
    """

    def __init__(self, cfg: Config, policy: Policy, spec: Spec, batch: int, deterministic: bool = True,
                 workers: int = 2):
        if not deterministic:
            raise ConfigError("the ray backend needs falsify.deterministic = true: stochastic actions draw from one "
                              "generator over the whole batch, so a split batch would differ")
        ray = import_ray()
        self.cfg, self.spec, self.batch, self.deterministic = cfg, spec, int(batch), deterministic
        self.param_space = cfg.probe_env.param_space
        self.workers = max(1, min(int(workers), self.batch))
        self.chunks = np.array_split(np.arange(self.batch), self.workers)
        chunk = max(len(c) for c in self.chunks)
        actor = ray.remote(num_cpus=1, max_restarts=3, max_task_retries=3)(_RolloutWorker)
        payload = policy_payload(policy)  # by value: a restarted actor needs its arguments again
        self.actors = [actor.remote(cfg.to_dict(), payload, chunk) for _ in range(self.workers)]
        self._ray = ray

    def with_spec(self, spec: Spec) -> RayEvaluator:
        """The same actors evaluating another spec."""
        other = copy.copy(self)
        other.spec = spec
        return other

    def evaluate(self, params: np.ndarray, seeds: np.ndarray) -> SpecOutcome:
        params, seeds = np.asarray(params, np.float64), np.asarray(seeds, np.int64)
        if len(params) > self.batch:
            raise ValueError(f"RayEvaluator: {len(params)} rows, but the batch is {self.batch}")
        spec = {"name": self.spec.name, "scope": self.spec.scope, "formula": self.spec.formula}
        futures = []
        for actor, rows in zip(self.actors, self.chunks):
            rows = rows[rows < len(params)]
            if len(rows):
                futures.append(actor.evaluate.remote(spec, params[rows], seeds[rows], self.deterministic))
        try:
            parts = self._ray.get(futures)
        except Exception as e:  # noqa: BLE001 - one line for the user
            raise ParallelError(f"a Ray rollout worker failed ({type(e).__name__}: {str(e).splitlines()[0]}); "
                                f"the store keeps every finished batch, rerun the same command to resume") from None
        return _join(parts)

    def close(self) -> None:
        for a in self.actors:
            self._ray.kill(a)
        self.actors = []


# --------------------------------------------------------------------------- #
# Ray session and task mapping (sweeps)                                       #
# --------------------------------------------------------------------------- #
def import_ray():
    try:
        import ray
    except ImportError:
        raise ParallelError("the ray backend needs Ray: pip install -e '.[ray]' (or use --backend local)") from None
    return ray


def ensure_ray(p: ParallelConfig, num_cpus: int | None = None, temp_dir: str | None = None) -> None:
    """Start (``address = ""``) or join (``"auto"``, ``HOST:PORT``) Ray, once per process."""
    ray = import_ray()
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")  # a local cluster needs no token
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if p.address:
        if p.address != "auto":
            _check_reachable(p.address)  # ray.init would retry an unreachable address for minutes
        kwargs["address"] = p.address
    else:
        kwargs.update(num_cpus=num_cpus or max(p.workers, 1), object_store_memory=256 * 2**20)
        # workers import an [env] factory's module from the working directory, as this process does
        path = os.pathsep.join(x for x in (os.getcwd(), os.environ.get("PYTHONPATH", "")) if x)
        kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
        if temp_dir:
            kwargs["_temp_dir"] = temp_dir
    try:
        ray.init(**kwargs)
    except Exception as e:  # noqa: BLE001
        where = p.address or "a local cluster"
        raise ParallelError(f"could not start or join Ray at {where} ({type(e).__name__}: "
                            f"{str(e).splitlines()[0] if str(e) else ''}); check --address or use --backend local") from None


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A one-line error, fast, when HOST:PORT does not answer (ray.init would retry for minutes)."""
    import socket

    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ParallelError(f"--address must be auto or HOST:PORT (e.g. 10.0.0.5:6379), got '{address}'")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise ParallelError(f"no Ray cluster answers at {address} ({e.strerror or e}); start one with "
                            f"`ray start --head` there, or use --address auto / --backend local") from None


@dataclass
class TaskFailure:
    """A task that failed for good (after Ray's retries): what and why, in one line."""

    key: str
    error: str


def map_tasks(fn: Callable[..., dict], tasks: Sequence[tuple[str, dict]], p: ParallelConfig,
              on_done: Callable[[str, dict | TaskFailure], None] | None = None) -> dict[str, dict | TaskFailure]:
    """``fn(**kwargs)`` for every ``(key, kwargs)``: in this process one after another (``local``),
    or as Ray tasks, ``p.workers`` at a time, each retried up to 3 times if its worker process dies.
    Results by key; a task that fails is a :class:`TaskFailure`, the others still run."""
    results: dict[str, dict | TaskFailure] = {}

    def done(key, value):
        results[key] = value
        if on_done is not None:
            on_done(key, value)

    if p.backend == "local":
        for key, kwargs in tasks:
            try:
                done(key, fn(**kwargs))
            except (ValueError, RuntimeError, OSError) as e:
                done(key, TaskFailure(key, f"{type(e).__name__}: {e}"))
        return results
    ensure_ray(p)
    ray = import_ray()
    remote = ray.remote(num_cpus=1, max_retries=3)(fn)
    pending = list(tasks)
    running: dict[Any, str] = {}
    while pending or running:
        while pending and len(running) < p.workers:
            key, kwargs = pending.pop(0)
            running[remote.remote(**kwargs)] = key
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            key = running.pop(ref)
            try:
                done(key, ray.get(ref))
            except Exception as e:  # noqa: BLE001 - reported per task
                done(key, TaskFailure(key, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"))
    return results
