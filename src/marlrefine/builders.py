"""What a :class:`~marlrefine.config.Config` describes, built: its env, its specs.

Plain functions of the config (the config itself only holds validated values)::

    env = env_from(cfg, 64)          # 64 copies of [env] with its options
    specs = specs_from(cfg)          # every [[specs]] entry as a Spec
    spec = spec_from(cfg, "fall")    # one, or a one-line error naming the known ones
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from marlrefine.envs import make_env
from marlrefine.envs.base import VecEnv
from marlrefine.errors import ConfigError
from marlrefine.specs import Spec

if TYPE_CHECKING:
    from marlrefine.config import Config


def env_from(cfg: Config, num_envs: int | None = None, **overrides) -> VecEnv:
    """``num_envs`` copies (default ``[train] num_envs``) of the config's env; ``overrides``
    replace env options (``horizon``, ``n_workers``, ``render_mode``)."""
    return make_env(cfg.env.id, num_envs or cfg.train.num_envs, **{**cfg.env.options, **overrides})


def specs_from(cfg: Config) -> list[Spec]:
    return [Spec(s.name, s.scope, s.formula) for s in cfg.specs]


def spec_from(cfg: Config, name: str) -> Spec:
    for s in specs_from(cfg):
        if s.name == name:
            return s
    raise ConfigError(f"unknown spec '{name}'; the config has {', '.join(s.name for s in cfg.specs)} (or use 'all')")
