"""Falsification (paper §3.2, step (1) of §4): search the uncertain initial
conditions for counterexamples with BO, random or Sobol search.

Adding a falsifier: docs/ARCHITECTURE.md ("How to add").

Falsifying a policy, a checkpoint or any callable, against every spec of a config is
:mod:`marlrefine.falsification` (``falsify_policy`` and ``falsify``)."""

from __future__ import annotations

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.base import METHODS, Falsifier
from marlrefine.falsify.bo import BOFalsifier, BOFitWarning
from marlrefine.falsify.random import RandomFalsifier
from marlrefine.falsify.sobol import SobolFalsifier


def make_falsifier(method: str, space: ParamSpace, seed: int = 0, **bo_options) -> Falsifier:
    """``bo`` takes ``initial``, ``candidates``, ``exclusion_radius``, ``mc_samples``."""
    if method == "bo":
        return BOFalsifier(space, seed, **bo_options)
    if method == "random":
        return RandomFalsifier(space, seed)
    if method == "sobol":
        return SobolFalsifier(space, seed)
    raise ValueError(f"unknown falsification method '{method}'; use one of {', '.join(METHODS)}")


__all__ = ["Falsifier", "BOFalsifier", "BOFitWarning", "RandomFalsifier", "SobolFalsifier", "make_falsifier", "METHODS"]
