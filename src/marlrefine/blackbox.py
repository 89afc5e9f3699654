"""Falsify any policy from Python: a callable from observations to actions, on any VecEnv.

    import marlrefine
    results = marlrefine.falsify(my_policy, env, specs, method="bo", budget=200, seed=0, out="runs/mine")

``my_policy(obs)`` maps observations (B, M, O) to actions (B, M[, A]) (integer actions for a
Discrete space); nothing else of it is read, so it can be SB3, a hand-written controller or an
ONNX session. The stores (``OUT/falsify/<spec>.jsonl``) and ``OUT/counterexamples.json`` are
the same as ``marlrefine falsify`` writes. Refinement changes a policy's weights, so it needs a
marlrefine checkpoint; :func:`require_refinable` says so in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from gymnasium import spaces

from marlrefine.envs.base import EnvError, VecEnv
from marlrefine.falsification import spec_campaign
from marlrefine.falsify.campaign import CampaignResult, write_counterexamples
from marlrefine.parallel import LocalEvaluator
from marlrefine.rl.checkpoint import policy_fingerprint
from marlrefine.rl.networks import Policy
from marlrefine.rundir import DirectoryLock, check_name, prepare_dir, write_json
from marlrefine.specs import Spec


class CallablePolicy:
    """An :class:`~marlrefine.rl.networks.ActingPolicy` over ``fn(obs) -> actions`` (deterministic:
    falsification rolls out deterministically; the log-probs are zeros)."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], env: VecEnv):
        self.fn, self.n_agents = fn, env.n_agents
        self.action_kind = "discrete" if isinstance(env.action_space, spaces.Discrete) else "box"
        self._shape = () if self.action_kind == "discrete" else tuple(env.action_space.shape)

    def features(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32)

    def act(self, obs, deterministic=True, generator=None, epsilon=0.0):
        actions = np.asarray(self.fn(np.asarray(obs)))
        want = np.shape(obs)[:2] + self._shape
        if actions.shape != want:
            raise EnvError(f"the policy returned actions of shape {actions.shape} for observations of shape "
                           f"{np.shape(obs)}; return (B, M{', A' if self._shape else ''}) = {want}")
        return actions, np.zeros(want[:2], np.float32)


def falsify(policy: Callable[[np.ndarray], np.ndarray] | Policy, env: VecEnv | Callable[[int], VecEnv],
            specs: Spec | Sequence[Spec], *, out: str | Path, method: str = "bo", budget: int = 200, batch: int = 8,
            seed: int = 0, policy_id: str | None = None, progress: bool = True, **bo_options
            ) -> dict[str, CampaignResult]:
    """One resumable campaign per spec on ``env`` (a VecEnv of ``batch`` copies, or a factory
    ``make(num_envs) -> VecEnv``), stores under ``out/falsify/``, ``out/counterexamples.json``.

    ``policy_id`` names the policy in the stores' identity (default: a marlrefine policy's weight
    digest, or the callable's qualified name): a store of another policy is refused, not mixed.
    ``bo_options`` go to the BO falsifier (``candidates``, ``initial``, ``exclusion_radius``, ...).
    """
    specs = [specs] if isinstance(specs, Spec) else list(specs)
    if not specs:
        raise ValueError("falsify: give at least one Spec")
    for spec in specs:
        check_name(spec.name, "spec name")
    vec = env if isinstance(env, VecEnv) else env(batch)
    if not isinstance(vec, VecEnv):
        raise EnvError(f"falsify: env must be a VecEnv or a factory returning one, got {type(vec).__name__}; wrap a "
                       f"PettingZoo ParallelEnv in marlrefine.envs.pettingzoo.ParallelEnvVec")
    for spec in specs:
        spec.check_signals(list(vec.signal_shapes))
    if isinstance(policy, Policy):
        acting, policy_name = policy, policy_id or policy_fingerprint(policy)
    elif callable(policy):
        acting = CallablePolicy(policy, vec)
        policy_name = policy_id or f"callable {getattr(policy, '__module__', '?')}.{getattr(policy, '__qualname__', '?')}"
    else:
        raise TypeError(f"falsify: policy must be a callable obs -> actions or a marlrefine Policy, "
                        f"got {type(policy).__name__}")
    run = prepare_dir(out, "out")
    results = {}
    with DirectoryLock(run / "falsify", "falsification store"):
        write_json(run / "source.json", {"policy": policy_name, "black_box": not isinstance(policy, Policy),
                                         "env": vec.env_id, "specs": [s.name for s in specs]})
        evaluator = LocalEvaluator(vec, acting, specs[0], deterministic=True)
        for spec in specs:
            identity = {"method": method, "seed": seed, "batch": batch, "deterministic": True, "policy": policy_name,
                        "env": {"id": vec.env_id, "space": repr(vec.param_space)}}
            results[spec.name] = spec_campaign(evaluator.with_spec(spec), run, identity, budget, bo_options, progress)
        write_counterexamples(run, results, vec.param_space, bo_options.get("exclusion_radius", 0.05))
    return results


def require_refinable(run: str | Path) -> None:
    """A one-line error when ``run``'s counterexamples came from a black-box policy."""
    import json

    source = Path(run) / "source.json"
    if source.exists() and json.loads(source.read_text()).get("black_box"):
        raise EnvError(f"'{run}' was falsified with a black-box policy; refinement changes a policy's weights, so it "
                       f"needs a marlrefine checkpoint: pass --policy DIR (train one, or import yours)")


__all__ = ["CallablePolicy", "falsify", "require_refinable"]
