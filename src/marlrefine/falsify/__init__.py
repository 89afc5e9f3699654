"""Falsification (paper §3.2, step (1) of §4): search the uncertain initial
conditions for counterexamples with BO, random or Sobol search.

Adding a falsifier: docs/ARCHITECTURE.md ("How to add").

The package itself can be called: ``marlrefine.falsify(policy, env, specs, method="bo",
budget=..., seed=..., out=...)`` falsifies any callable policy (:func:`marlrefine.blackbox.falsify`)."""

from __future__ import annotations

import sys
import types

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.base import Falsifier
from marlrefine.falsify.bo import BOFalsifier, BOFitWarning
from marlrefine.falsify.random import RandomFalsifier
from marlrefine.falsify.sobol import SobolFalsifier

METHODS = ("bo", "random", "sobol")


def make_falsifier(method: str, space: ParamSpace, seed: int = 0, **bo_options) -> Falsifier:
    """``bo`` takes ``initial``, ``candidates``, ``exclusion_radius``, ``mc_samples``."""
    if method == "bo":
        return BOFalsifier(space, seed, **bo_options)
    if method == "random":
        return RandomFalsifier(space, seed)
    if method == "sobol":
        return SobolFalsifier(space, seed)
    raise ValueError(f"unknown falsification method '{method}'; use one of {', '.join(METHODS)}")


class _CallablePackage(types.ModuleType):
    """This package's module type: calling it is :func:`marlrefine.blackbox.falsify`."""

    def __call__(self, *args, **kwargs):
        from marlrefine.blackbox import falsify
        return falsify(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage

__all__ = ["Falsifier", "BOFalsifier", "BOFitWarning", "RandomFalsifier", "SobolFalsifier", "make_falsifier", "METHODS"]
