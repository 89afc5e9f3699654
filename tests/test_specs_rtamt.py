"""Spec robustness equals rtamt's offline discrete-time robustness (the oracle).

Random formulas (hypothesis) are rendered twice: in our syntax and in rtamt's
(implies as ->, bare state formulas wrapped in always, per-agent signals
expanded to one variable per agent / ordered pair).
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

rtamt = pytest.importorskip("rtamt")

from marlrefine.specs import Spec, compose  # noqa: E402

CONST = st.floats(-3, 3, allow_nan=False).map(lambda v: round(v, 3))


def expr_tree(leaves):
    base = st.one_of(st.sampled_from(leaves).map(lambda s: ("sig", s)), CONST.map(lambda c: ("num", c)))
    return st.recursive(
        base,
        lambda sub: st.one_of(
            st.tuples(st.sampled_from(["+", "-", "*"]), sub, sub),
            st.tuples(st.just("/"), sub, st.sampled_from([0.5, 2.0, -4.0]).map(lambda c: ("num", c))),
            st.tuples(st.just("abs"), sub),
            st.tuples(st.just("neg"), sub),
        ),
        max_leaves=4,
    )


def state_tree(leaves):
    pred = st.tuples(st.sampled_from([">", ">=", "<", "<="]), expr_tree(leaves), expr_tree(leaves))
    return st.recursive(
        pred,
        lambda sub: st.one_of(
            st.tuples(st.sampled_from(["and", "or", "implies"]), sub, sub),
            st.tuples(st.just("not"), sub),
        ),
        max_leaves=4,
    )


def render_expr(t, leaf, rt):
    k = t[0]
    if k == "sig":
        return leaf(t[1])
    if k == "num":
        v = t[1]
        return f"(0.0 - {abs(v)!r})" if (rt and v < 0) else repr(v)
    if k in "+-*/":
        return f"({render_expr(t[1], leaf, rt)} {k} {render_expr(t[2], leaf, rt)})"
    if k == "abs":
        return f"abs({render_expr(t[1], leaf, rt)})"
    return f"(0.0 - {render_expr(t[1], leaf, rt)})" if rt else f"-({render_expr(t[1], leaf, rt)})"


def render_state(t, leaf, rt):
    k = t[0]
    if k in (">", ">=", "<", "<="):
        return f"({render_expr(t[1], leaf, rt)} {k} {render_expr(t[2], leaf, rt)})"
    if k == "not":
        return f"not({render_state(t[1], leaf, rt)})"
    a, b = render_state(t[1], leaf, rt), render_state(t[2], leaf, rt)
    if k == "implies":
        return f"({a} -> {b})" if rt else f"implies({a}, {b})"
    return f"({a} {k} {b})"


WINDOWS = st.one_of(st.none(), st.tuples(st.integers(0, 3), st.integers(0, 4)).map(lambda w: (min(w), max(w))))


def temporal(state_str, window):
    return f"always({state_str})" if window is None else f"always[{window[0]}:{window[1]}]({state_str})"


def check_predicate_split(spec, signals, got):
    """BO's columns: without a disjunction their min is exactly the robustness; with one, the
    spec's min / max tree over them is a lower bound of it (max under always), and exact on one step."""
    cols = spec.conjunct_robustness(signals)
    tree = spec.gp_tree(cols.shape[1])
    if tree is None:
        np.testing.assert_allclose(cols.min(axis=1), got, atol=0)
        return
    assert (compose(tree, cols) <= got + 1e-12).all()
    first = {k: v[:, :1] for k, v in signals.items()}
    np.testing.assert_allclose(compose(tree, spec.conjunct_robustness(first)), spec.robustness(first), atol=1e-12)


def rtamt_robustness(formula, variables, trace):
    spec = rtamt.StlDiscreteTimeSpecification()
    for v in variables:
        spec.declare_var(v, "float")
    spec.spec = formula
    spec.parse()
    T = len(next(iter(trace.values())))
    data = {"time": list(range(T)), **{k: [float(x) for x in v] for k, v in trace.items()}}
    return float(spec.evaluate(data)[0][1])


@settings(max_examples=220, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(terms=st.lists(st.tuples(state_tree(["x", "y", "z"]), WINDOWS, st.booleans()), min_size=1, max_size=2),
       seed=st.integers(0, 2**32 - 1), T=st.integers(5, 12))
def test_global_robustness_matches_rtamt(terms, seed, T):
    ours, theirs = [], []
    for tree, window, bare in terms:
        if bare and window is None:
            ours.append(render_state(tree, str, False))  # a bare state formula means always
        else:
            ours.append(temporal(render_state(tree, str, False), window))
        theirs.append(temporal(render_state(tree, str, True), window))
    spec = Spec("g", "global", " and ".join(f"({o})" if not o.startswith("always") else o for o in ours))
    rng = np.random.default_rng(seed)
    B = 3
    signals = {k: rng.normal(size=(B, T)) for k in "xyz"}
    got = spec.robustness(signals)
    rt_formula = " and ".join(f"({t})" for t in theirs)
    for b in range(B):
        want = rtamt_robustness(rt_formula, "xyz", {k: v[b] for k, v in signals.items()})
        assert got[b] == pytest.approx(want, abs=1e-9, rel=1e-12)
    check_predicate_split(spec, signals, got)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=state_tree(["x[i]", "g"]), window=WINDOWS, seed=st.integers(0, 2**32 - 1))
def test_local_robustness_matches_rtamt_per_agent(tree, window, seed):
    M, T = 3, 8
    spec = Spec("l", "local", temporal(render_state(tree, str, False), window))
    rng = np.random.default_rng(seed)
    signals = {"x": rng.normal(size=(2, T, M)), "g": rng.normal(size=(2, T))}
    got = spec.robustness(signals)
    check_predicate_split(spec, signals, got)
    for b in range(2):
        trace = {"g": signals["g"][b], **{f"x{m}": signals["x"][b, :, m] for m in range(M)}}
        wants = []
        for m in range(M):
            f = temporal(render_state(tree, lambda s: f"x{m}" if s == "x[i]" else s, True), window)
            wants.append(rtamt_robustness(f, ["g"] + [f"x{k}" for k in range(M)], trace))
        assert got[b] == pytest.approx(min(wants), abs=1e-9)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=state_tree(["d[i,j]", "x[i]", "x[j]"]), seed=st.integers(0, 2**32 - 1))
def test_mutual_robustness_matches_rtamt_over_ordered_pairs(tree, seed):
    M, T = 3, 6
    spec = Spec("m", "mutual", temporal(render_state(tree, str, False), None))
    rng = np.random.default_rng(seed)
    signals = {"d": rng.normal(size=(1, T, M, M)), "x": rng.normal(size=(1, T, M))}
    trace = {f"x{m}": signals["x"][0, :, m] for m in range(M)}
    trace.update({f"d{k}{l}": signals["d"][0, :, k, l] for k in range(M) for l in range(M)})
    wants = []
    for k in range(M):
        for l in range(M):
            if k == l:
                continue
            leaf = {"d[i,j]": f"d{k}{l}", "x[i]": f"x{k}", "x[j]": f"x{l}"}.__getitem__
            wants.append(rtamt_robustness(temporal(render_state(tree, leaf, True), None), list(trace), trace))
    assert spec.robustness(signals)[0] == pytest.approx(min(wants), abs=1e-9)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=state_tree(["x", "y"]), seed=st.integers(0, 2**32 - 1))
def test_lengths_mask_equals_rtamt_on_the_lived_prefix(tree, seed):
    T = 10
    spec = Spec("g", "global", temporal(render_state(tree, str, False), None))
    rng = np.random.default_rng(seed)
    signals = {k: rng.normal(size=(4, T)) for k in "xy"}
    lengths = rng.integers(2, T + 1, size=4)  # rtamt cannot evaluate a 1-sample trace
    got = spec.robustness(signals, lengths)
    for b in range(4):
        L = int(lengths[b])
        want = rtamt_robustness(temporal(render_state(tree, str, True), None), "xy",
                                {k: v[b, :L] for k, v in signals.items()})
        assert got[b] == pytest.approx(want, abs=1e-9)
