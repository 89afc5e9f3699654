"""Environments: the VecEnv protocol, parameter spaces and the env registry.

Adding an env: docs/ARCHITECTURE.md ("How to add"), and docs/own-env.md for a PettingZoo one.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import re
import sys
from collections.abc import Callable
from typing import Any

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


ENTRY_POINT_GROUP = "marlrefine.envs"  # installed packages may register env factories here
_FACTORY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")


def load_factory(target: str) -> Callable[..., VecEnv]:
    """The env factory ``"package.module:function"`` (``[env] factory``), imported from the
    working directory or the installed packages. A factory is called as
    ``factory(num_envs, **options) -> VecEnv`` with the other ``[env]`` keys as options."""
    if not isinstance(target, str) or not _FACTORY.match(target):
        raise EnvError(f"[env] factory must be 'package.module:function', got {target!r}")
    module_name, name = target.split(":")
    added = os.getcwd() not in sys.path
    if added:  # a module beside the config, as a user runs `marlrefine` from that directory
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise EnvError(f"[env] factory '{target}': cannot import '{module_name}' ({e}); put {module_name}.py in "
                       f"the working directory or install its package") from None
    except SyntaxError as e:
        raise EnvError(f"[env] factory '{target}': {e.filename or module_name} line {e.lineno}: syntax error "
                       f"({e.msg}); fix the module") from None
    finally:
        if added:
            sys.path.remove(os.getcwd())
    factory = getattr(module, name, None)
    if not callable(factory):
        raise EnvError(f"[env] factory '{target}': module '{module_name}' has no function '{name}'")
    return factory


def _entry_point(env_id: str) -> Callable[..., VecEnv] | None:
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == env_id:
            return ep.load()
    return None


def make_env(env_id: str, num_envs: int = 1, **options: Any) -> VecEnv:
    """Build ``num_envs`` copies of an env with its options: ``options["factory"]`` (the config's
    ``[env] factory``) if given, else a built-in env, else an entry point of ``marlrefine.envs``."""
    target = options.pop("factory", None)
    factory: Callable[..., VecEnv] | None
    if target is not None:
        factory, where = load_factory(target), f"factory '{target}'"
    elif env_id in REGISTRY:
        factory, where = REGISTRY[env_id], f"env '{env_id}'"
    elif (factory := _entry_point(env_id)) is not None:
        where = f"env '{env_id}' (entry point)"
    else:
        raise EnvError(f"unknown env '{env_id}'; built in: {', '.join(sorted(REGISTRY))}. For your own env set "
                       f"[env] factory = \"your_module:make_env\" (a function (num_envs, **options) -> VecEnv, "
                       f"docs/own-env.md), or register it as an entry point in the group '{ENTRY_POINT_GROUP}'")
    try:
        env = factory(num_envs, **options)
    except EnvError:
        raise
    except TypeError as e:
        raise EnvError(f"{where}: bad options {sorted(options)} ({e})") from None
    except Exception as e:  # noqa: BLE001 - a plug-in's own failure, in one line
        if target is None:
            raise
        raise EnvError(f"{where} failed: {type(e).__name__}: {e}") from None
    if not isinstance(env, VecEnv):
        raise EnvError(f"{where} returned {type(env).__name__}, not a VecEnv; wrap a PettingZoo ParallelEnv in "
                       f"marlrefine.envs.pettingzoo.ParallelEnvVec (docs/own-env.md)")
    return env


def as_parallel_env(env_id: str, **options: Any):
    """A PettingZoo ParallelEnv over one copy of a registered env."""
    from marlrefine.envs.pettingzoo import VecEnvParallel
    return VecEnvParallel(lambda n: make_env(env_id, n, **options))


__all__ = ["EnvError", "ParamSpace", "VecEnv", "make_env", "as_parallel_env", "REGISTRY"]
