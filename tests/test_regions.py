"""The predicted violation region (issue 16 item 4): GP probability of a violation, and the
starts Type-1 draws from it."""

import numpy as np

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.regions import predicted_violations, violation_probability
from marlrefine.falsify.sobol import sobol_points

SPACE = ParamSpace(["x", "y"], [0.0, -1.0], [1.0, 1.0])


def _evaluations(n=40):
    X = SPACE.from_unit(sobol_points(2, n, 3))
    # two conjuncts: the spec fails where x < 0.3 (first) or y > 0.8 (second)
    Y = np.stack([X[:, 0] - 0.3, 0.8 - X[:, 1]], axis=1)
    return X, Y


def test_violation_probability_follows_the_min_over_conjuncts():
    X, Y = _evaluations()
    at = np.array([[0.05, 0.0], [0.9, 0.0], [0.9, 0.98], [0.6, -0.5]])
    p = violation_probability(SPACE, X, Y, at)
    assert p[0] > 0.95 and p[2] > 0.95  # either conjunct below zero
    assert p[1] < 0.05 and p[3] < 0.05


def test_predicted_starts_lie_in_the_region_spaced_and_new():
    X, Y = _evaluations()
    got = predicted_violations(SPACE, X, Y, 25, threshold=0.5, spacing=0.05, seed=1)
    assert 0 < len(got) <= 25
    truly_bad = (got[:, 0] < 0.3) | (got[:, 1] > 0.8)
    assert truly_bad.mean() >= 0.9
    u = SPACE.to_unit(got)
    d = np.sqrt(((u[:, None] - u[None]) ** 2).sum(-1)) + np.eye(len(u))
    assert d.min() > 0.05
    assert not any((np.abs(X - g).max(axis=1) < 1e-12).any() for g in got)
    again = predicted_violations(SPACE, X, Y, 25, threshold=0.5, spacing=0.05, seed=1)
    assert np.array_equal(got, again)  # seeded


def test_no_region_where_nothing_is_predicted_to_fail():
    X = SPACE.from_unit(sobol_points(2, 30, 0))
    Y = np.stack([X[:, 0] + 5.0], axis=1)  # robust everywhere by a wide margin
    assert predicted_violations(SPACE, X, Y, 10, threshold=0.2).shape == (0, 2)
    assert predicted_violations(SPACE, X, Y, 0).shape == (0, 2)
