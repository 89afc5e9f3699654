"""Environments: the VecEnv protocol, parameter spaces and the env registry.

Adding an env: docs/ARCHITECTURE.md ("How to add"), and docs/own-env.md for a PettingZoo one.
"""

from __future__ import annotations

from typing import Any, Callable

from marlrefine.envs.base import EnvError, ParamSpace, VecEnv, check_options


def _gridworld(num_envs: int, **options: Any) -> VecEnv:
    from marlrefine.envs.gridworld import GridWorld
    return GridWorld(num_envs, **check_options(GridWorld, "gridworld", options))


def _cacc(num_envs: int, **options: Any) -> VecEnv:
    from marlrefine.envs.cacc import CACC
    return CACC(num_envs, **check_options(CACC, "cacc", options))


def _multiwalker(num_envs: int, **options: Any) -> VecEnv:
    from marlrefine.envs.multiwalker import Multiwalker
    return Multiwalker(num_envs, **check_options(Multiwalker, "multiwalker", options))


def _ant(num_envs: int, **options: Any) -> VecEnv:
    from marlrefine.envs.ant import Ant
    return Ant(num_envs, **check_options(Ant, "ant", options))


REGISTRY: dict[str, Callable[..., VecEnv]] = {"gridworld": _gridworld, "cacc": _cacc, "multiwalker": _multiwalker,
                                              "ant": _ant}


def make_env(env_id: str, num_envs: int = 1, **options: Any) -> VecEnv:
    """Build ``num_envs`` copies of a registered env with its options."""
    if env_id not in REGISTRY:
        raise EnvError(f"unknown env '{env_id}'; registered envs: {', '.join(sorted(REGISTRY))}")
    try:
        return REGISTRY[env_id](num_envs, **options)
    except TypeError as e:
        raise EnvError(f"env '{env_id}': bad options {sorted(options)} ({e})") from None


def as_parallel_env(env_id: str, **options: Any):
    """A PettingZoo ParallelEnv over one copy of a registered env."""
    from marlrefine.envs.pettingzoo import VecEnvParallel
    return VecEnvParallel(lambda n: make_env(env_id, n, **options))


__all__ = ["EnvError", "ParamSpace", "VecEnv", "make_env", "as_parallel_env", "REGISTRY"]
