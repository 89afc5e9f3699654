"""Spec language: semantics on hand-made traces, masking, attribution, errors."""

import numpy as np
import pytest

from marlrefine.specs import Spec, SpecError


def test_semantics_by_hand():
    x = np.array([[1.0, 3.0, -2.0, 5.0]])
    y = np.array([[0.0, 1.0, 1.0, 1.0]])
    s = {"x": x, "y": y}
    assert Spec("a", "global", "always(x >= 0)").robustness(s)[0] == -2.0
    assert Spec("a", "global", "x >= 0").robustness(s)[0] == -2.0  # bare = always
    assert Spec("a", "global", "always[0:1](x >= 0)").robustness(s)[0] == 1.0
    assert Spec("a", "global", "always(x <= 4)").robustness(s)[0] == -1.0
    assert Spec("a", "global", "always(x > 0 or y >= 1)").robustness(s)[0] == 0.0
    assert Spec("a", "global", "always(implies(y > 0.5, x > -3))").robustness(s)[0] == 1.0
    assert Spec("a", "global", "always(not (x > 4))").robustness(s)[0] == -1.0
    assert Spec("a", "global", "always(min(x, y) > -10 and max(x, y) < 9)").robustness(s)[0] == 4.0
    assert Spec("a", "global", "always(abs(x) / 2 - -1 * y >= 0)").robustness(s)[0] == pytest.approx(0.5)
    assert Spec("a", "global", "always(-1 < x < 4)").robustness(s)[0] == -1.0  # chained = and


def test_step_robustness_windows_and_lengths():
    x = np.array([[1.0, -1.0, 2.0, -5.0], [3.0, 2.0, 1.0, 0.5]])
    spec = Spec("w", "global", "always[1:2](x > 0)")
    step = spec.step_robustness({"x": x}, lengths=np.array([4, 2]))
    assert np.array_equal(step, [[np.inf, -1.0, 2.0, np.inf], [np.inf, 2.0, np.inf, np.inf]])
    assert np.array_equal(spec.robustness({"x": x}, lengths=np.array([4, 2])), [-1.0, 2.0])
    # min over time of the step values is the robustness, always
    assert np.array_equal(step.min(axis=1), spec.robustness({"x": x}, np.array([4, 2])))
    # a masked step cannot violate
    assert Spec("m", "global", "always(x > 0)").robustness({"x": x}, lengths=np.array([1, 4]))[0] == 1.0


def test_local_attribution_and_conjuncts():
    r = np.zeros((1, 3, 2))
    r[0, 1, 1] = -3.0
    spec = Spec("flame", "local", "always(reward[i] + 2 >= 0 and reward[i] < 5)")
    rob = spec.agent_robustness({"reward": r})
    assert rob.shape == (1, 3, 2)
    assert rob[0, 1, 1] == -1.0 and rob[0, 1, 0] == 2.0
    assert [c.formula for c in spec.conjuncts] == ["always((reward[i] + 2.0) >= 0.0)", "always(reward[i] < 5.0)"]
    cols = spec.conjunct_robustness({"reward": r})  # 2 conjuncts x 2 agents
    assert np.array_equal(cols, [[2.0, -1.0, 5.0, 5.0]])
    assert spec.first_violation({"reward": r})[0] == 1


def test_mutual_pairs_and_strict_boundary():
    d = np.full((2, 3, 3, 3), 5.0)
    d[:, :, np.arange(3), np.arange(3)] = 0.0  # the diagonal is never a pair
    d[1, 2, 0, 2] = d[1, 2, 2, 0] = 0.0  # agents 0 and 2 touch at t = 2
    spec = Spec("c", "mutual", "always(dist[i,j] > 0)")
    assert np.array_equal(spec.robustness({"dist": d}), [5.0, 0.0])
    # robustness 0 on a strict comparison is a violation (Boolean semantics)
    assert np.array_equal(spec.satisfied({"dist": d}), [True, False])
    assert Spec("c", "mutual", "always(dist[i,j] >= 0)").satisfied({"dist": d})[1]
    att = spec.agent_satisfied({"dist": d})[1, 2]
    assert att.tolist() == [False, True, False]  # both agents of the pair
    x = np.arange(6, dtype=float).reshape(1, 2, 3)  # x[i] - x[j] > -10
    assert Spec("o", "mutual", "x[i] - x[j] > -10").robustness({"x": x})[0] == 8.0


def test_global_attribution_needs_agents_and_integer_index():
    g = np.array([[1.0, -1.0]])
    spec = Spec("g", "global", "always(g > 0)")
    assert spec.agent_robustness({"g": g}, n_agents=3).shape == (1, 2, 3)
    with pytest.raises(SpecError, match="n_agents"):
        spec.agent_robustness({"g": g})
    x = np.array([[[1.0, 7.0]]])
    assert Spec("k", "global", "x[1] > 0").robustness({"x": x})[0] == 7.0


@pytest.mark.parametrize("scope, formula, match", [
    ("global", "always(x > 0", r"malformed formula at column \d+"),
    ("global", "always(x >> 0)", "column"),
    ("global", "always(x == 0)", "comparisons are"),
    ("global", "always(foo(x) > 0)", "unknown function .*column 8"),
    ("global", "always(x[i] > 0)", "index 'i' in a global spec"),
    ("local", "always(d[i, j] > 0)", "pair index in a local spec|index 'j' in a local spec"),
    ("local", "always(x[j] > 0)", "index 'j' in a local spec"),
    ("global", "always[3:1](x > 0)", "a > b"),
    ("global", "always[0:1.5](x > 0)", "non-negative integers"),
    ("global", "x > 0 and always(x > 0) > 1", "column"),
    ("global", "always(implies(x > 0))", "implies takes two"),
    ("global", "always(x + (y > 0) > 0)", "cannot be used as a number"),
    ("global", "", "empty"),
    ("global", "always(always(x > 0))", "top of a spec"),
    ("sideways", "x > 0", "unknown scope"),
    ("global", "always(x > 'a')", "expected a number"),
])
def test_parse_errors_are_one_line_and_name_the_problem(scope, formula, match):
    with pytest.raises(SpecError, match=match) as e:
        Spec("s", scope, formula)
    assert "\n" not in str(e.value)


def test_unknown_signal_lists_known_ones():
    spec = Spec("s", "local", "always(speed[i] > 0)")
    with pytest.raises(SpecError, match=r"unknown signal 'speed' at column 8 .*known signals: gap, x"):
        spec.robustness({"x": np.zeros((1, 2, 2)), "gap": np.zeros((1, 2, 2, 2))})
    with pytest.raises(SpecError, match="unknown signal 'speed'"):
        spec.check_signals(["x"])


def test_index_misuse_against_signal_shapes():
    agent = np.zeros((1, 2, 2))
    with pytest.raises(SpecError, match="per-agent signal"):
        Spec("s", "local", "always(x > 0)").robustness({"x": agent})
    with pytest.raises(SpecError, match="global signal"):
        Spec("s", "local", "always(g[i] > 0)").robustness({"g": np.zeros((1, 2)), "x": agent})
    with pytest.raises(SpecError, match="out of range"):
        Spec("s", "global", "always(x[5] > 0)").robustness({"x": agent})


@pytest.mark.parametrize("signals, lengths, match", [
    ({"x": np.zeros(3)}, None, "expected .B,T."),
    ({"x": np.zeros((2, 3)), "y": np.zeros((3, 3))}, None, r"\(B,T\)"),
    ({"x": np.zeros((2, 3)), "y": np.zeros((2, 3))}, np.array([1, 9]), r"lengths must lie in \[0, 3\]"),
    ({"x": np.zeros((2, 3)), "y": np.zeros((2, 3))}, np.array([1.0, 2.0]), "integer array"),
])
def test_bad_signal_shapes_and_lengths(signals, lengths, match):
    with pytest.raises(SpecError, match=match):
        Spec("s", "global", "always(x + y > 0)").robustness(signals, lengths)


@pytest.mark.parametrize("scope,formula,signal", [
    ("mutual", "always(gap[i,j] > 0)", "gap"),
    ("local", "always(err[i] < 0.5)", "err"),
    ("global", "always(implies(g > 0, v > 0))", None),
])
def test_a_tightened_spec_must_hold_by_its_margin(scope, formula, signal):
    """[refine] margin: robustness r - m, satisfied exactly where r >= m, per step, per agent and
    per conjunct; margin 0 is the spec itself."""
    rng = np.random.default_rng(0)
    signals = ({"gap": rng.normal(0.3, 0.2, (16, 6, 3, 3))} if signal == "gap" else
               {"err": rng.normal(0.25, 0.08, (16, 6, 3))} if signal == "err" else
               {"g": rng.normal(0.2, 0.3, (16, 6)), "v": rng.normal(0.45, 0.15, (16, 6))})
    spec = Spec("s", scope, formula)
    tight = spec.tightened(0.1)
    assert spec.tightened(0.0) is spec
    np.testing.assert_allclose(tight.step_robustness(signals), spec.step_robustness(signals) - 0.1)
    np.testing.assert_array_equal(tight.satisfied(signals), spec.robustness(signals) >= 0.1)
    np.testing.assert_array_equal(tight.step_satisfied(signals), spec.step_robustness(signals) >= 0.1)
    np.testing.assert_allclose(tight.conjunct_robustness(signals), spec.conjunct_robustness(signals) - 0.1)
    kw = {"n_agents": 3} if scope == "global" else {}
    np.testing.assert_array_equal(tight.agent_satisfied(signals, **kw), spec.agent_robustness(signals, **kw) >= 0.1)
    assert 0 < (spec.satisfied(signals) & ~tight.satisfied(signals)).sum()  # the margin bites somewhere
    with pytest.raises(SpecError, match="margin must be a finite number > 0"):
        spec.tightened(-0.1)


@pytest.mark.parametrize("spec", [
    Spec("own", "local", "always[2:40](x[i] > 0.2 and y < 1)"),
    Spec("pair", "mutual", "always(d[i, j] > 0.1 or x[i] > 0.9)"),
    Spec("team", "global", "always[0:30](min(x[0], x[1]) + y > 0.5)"),
    Spec("own", "local", "always(x[i] > 0.2)").tightened(0.05),
])
def test_a_batch_of_uneven_episodes_gives_each_episode_its_own_values(spec):
    """A refilled batch is mostly padding after short episodes' ends; each row's per-agent
    robustness and satisfaction must be that episode's alone (evaluated by itself on its own
    steps), and neutral (+inf, True) after its end."""
    rng = np.random.default_rng(0)
    B, T, M = 40, 120, 3
    lengths = np.concatenate([[T, 0, 1, 2], rng.integers(1, 12, B - 5), [77]])  # a few long, most short
    signals = {"x": rng.uniform(0, 1, (B, T, M)), "y": rng.uniform(0, 1.2, (B, T)),
               "d": rng.uniform(0, 1, (B, T, M, M))}
    robustness = spec.agent_robustness(signals, lengths, n_agents=M)
    satisfied = spec.agent_satisfied(signals, lengths, n_agents=M)
    assert robustness.shape == satisfied.shape == (B, T, M)
    for b, n in enumerate(lengths):
        alone = {k: v[b: b + 1, :n] for k, v in signals.items()}
        if n > 0:
            assert np.array_equal(robustness[b, :n], spec.agent_robustness(alone, n_agents=M)[0])
            assert np.array_equal(satisfied[b, :n], spec.agent_satisfied(alone, n_agents=M)[0])
        assert np.all(robustness[b, n:] == np.inf) and satisfied[b, n:].all()
