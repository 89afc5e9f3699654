"""Safety specifications: a small STL fragment with vectorised robustness.

Formulas are text, parsed with :mod:`ast` (never ``eval``)::

    spec     := always '(' state ')' | always '[' a ':' b ']' '(' state ')' | state
                (top-level ``and`` of these is allowed too)
    state    := state and state | state or state | not state
              | implies(state, state) | '(' state ')' | expr CMP expr
    expr     := number | signal | signal[i] | signal[i, j] | signal[0]
              | expr (+ - * /) expr | - expr | abs(expr) | min(expr, ...) | max(expr, ...)
    CMP      := < <= > >=

Quantitative semantics (paper §3.2): ``a >= b`` and ``a > b`` give ``a - b``;
``a <= b`` and ``a < b`` give ``b - a``; ``not`` negates; ``and`` is min,
``or`` is max; ``implies(a, b) = max(-a, b)``; ``always`` is the min over the
steps of its window that the episode lived. A bare state formula means
``always``. Robustness > 0 means satisfied and < 0 violated; on the boundary
0 the Boolean semantics decides (``dist > 0`` is violated at dist = 0,
``dist >= 0`` is not), so a trace is a counterexample exactly when
:meth:`Spec.satisfied` is False.

Scopes bind the indices: ``local`` (for all agents i; min over agents),
``mutual`` (for all ordered pairs i != j; min over pairs), ``global`` (no
index). Signals are arrays of shape (B,T) (global), (B,T,M) (per agent) or
(B,T,M,M) (per pair). Evaluation is numpy, vectorised over batch, time and
agents.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass

import numpy as np

from marlrefine.errors import SpecError

SCOPES = ("local", "mutual", "global")
_CMP = {ast.Gt: ">", ast.GtE: ">=", ast.Lt: "<", ast.LtE: "<="}
_ARITH = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/"}
_ARITH_FN: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide,
}
_RESERVED = {"always", "implies", "abs", "min", "max", "i", "j", "and", "or", "not"}
MAX_FORMULA_CHARS = 10_000  # longer formulas are refused before parsing
MAX_FORMULA_DEPTH = 200  # nesting of the syntax tree (operators, calls, parentheses)


# --------------------------------------------------------------------------- #
# Expression tree                                                             #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class _Ctx:
    """What a node needs to evaluate: the signals and the scope layout."""

    signals: Mapping[str, np.ndarray]
    scope: str
    spec: Spec


@dataclass(frozen=True)
class Num:
    value: float

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        return np.float64(self.value)

    def __str__(self) -> str:
        return repr(self.value)


@dataclass(frozen=True)
class Signal:
    """A signal reference, possibly indexed by the scope's i/j or an integer."""

    name: str
    index: tuple  # of "i", "j" or int
    col: int

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        if self.name not in ctx.signals:
            known = ", ".join(sorted(ctx.signals)) or "(none)"
            raise SpecError(
                f"spec '{ctx.spec.name}': unknown signal '{self.name}' at column {self.col} "
                f"in '{ctx.spec.formula}'; known signals: {known}"
            )
        arr = ctx.signals[self.name]
        kind_ndim = arr.ndim - 2  # 0 global, 1 per agent, 2 per pair
        if len(self.index) != kind_ndim:
            kinds = {0: "a global signal (B,T): write it without index",
                     1: f"a per-agent signal (B,T,M): write {self.name}[i] (local/mutual) or {self.name}[0]",
                     2: f"a per-pair signal (B,T,M,M): write {self.name}[i, j] (mutual) or {self.name}[0, 1]"}
            raise SpecError(
                f"spec '{ctx.spec.name}': '{self}' at column {self.col} has {len(self.index)} "
                f"index(es) but '{self.name}' is {kinds[kind_ndim]}"
            )
        # Resolve integer indices first, then lay the remaining i/j axes out as
        # the scope expects: local (B,T,M), mutual (B,T,M,M) with axes (i, j).
        bad = [ix for ix in self.index if isinstance(ix, int) and not -arr.shape[2] <= ix < arr.shape[2]]
        if bad:
            raise SpecError(f"spec '{ctx.spec.name}': index {bad[0]} of '{self}' at column {self.col} "
                            f"is out of range for {arr.shape[2]} agents")
        sym = [ix for ix in self.index if isinstance(ix, str)]
        out = arr[(slice(None), slice(None)) + tuple(ix if isinstance(ix, int) else slice(None) for ix in self.index)]
        if ctx.scope == "global":
            return out
        if ctx.scope == "local":
            return out[..., None] if not sym else out
        # mutual: target axes (i, j)
        if not sym:
            return out[..., None, None]
        if sym == ["i"]:
            return out[..., :, None]
        if sym == ["j"]:
            return out[..., None, :]
        if sym == ["i", "j"]:
            return out
        if sym == ["j", "i"]:
            return np.swapaxes(out, -1, -2)
        raise SpecError(  # x[i, i] or x[j, j]
            f"spec '{ctx.spec.name}': '{self}' at column {self.col} repeats an index; "
            f"a pair signal takes [i, j] or [j, i]"
        )

    def __str__(self) -> str:
        return self.name + (f"[{', '.join(map(str, self.index))}]" if self.index else "")


@dataclass(frozen=True)
class Neg:
    arg: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        return -self.arg.evaluate(ctx)

    def __str__(self) -> str:
        return f"-({self.arg})"


@dataclass(frozen=True)
class Abs:
    arg: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        return np.abs(self.arg.evaluate(ctx))

    def __str__(self) -> str:
        return f"abs({self.arg})"


@dataclass(frozen=True)
class Arith:
    op: str
    left: object
    right: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return _ARITH_FN[self.op](self.left.evaluate(ctx), self.right.evaluate(ctx))

    def __str__(self) -> str:
        return f"({self.left} {self.op} {self.right})"


@dataclass(frozen=True)
class Extremum:
    """``min(...)`` / ``max(...)`` over expressions, or ``and`` / ``or`` over states."""

    fn: str  # "min" or "max"
    args: tuple
    text: str = ""  # how it prints: "and"/"or" for states

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        reduce = np.minimum if self.fn == "min" else np.maximum
        out = self.args[0].evaluate(ctx)
        for a in self.args[1:]:
            out = reduce(out, a.evaluate(ctx))
        return out

    def holds(self, ctx: _Ctx) -> np.ndarray:
        reduce = np.logical_and if self.fn == "min" else np.logical_or
        out = self.args[0].holds(ctx)
        for a in self.args[1:]:
            out = reduce(out, a.holds(ctx))
        return out

    def __str__(self) -> str:
        if self.text:
            return "(" + f" {self.text} ".join(map(str, self.args)) + ")"
        return f"{self.fn}({', '.join(map(str, self.args))})"


@dataclass(frozen=True)
class Compare:
    """Predicate: ``a >= b`` -> a - b, ``a <= b`` -> b - a (strictness ignored)."""

    op: str
    left: object
    right: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        a, b = self.left.evaluate(ctx), self.right.evaluate(ctx)
        return a - b if self.op in (">", ">=") else b - a

    def holds(self, ctx: _Ctx) -> np.ndarray:
        d = self.evaluate(ctx)
        return d > 0 if self.op in (">", "<") else d >= 0

    def __str__(self) -> str:
        return f"{self.left} {self.op} {self.right}"


@dataclass(frozen=True)
class Not:
    arg: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        return -self.arg.evaluate(ctx)

    def holds(self, ctx: _Ctx) -> np.ndarray:
        return np.logical_not(self.arg.holds(ctx))

    def __str__(self) -> str:
        return f"not ({self.arg})"


@dataclass(frozen=True)
class Implies:
    premise: object
    conclusion: object

    def evaluate(self, ctx: _Ctx) -> np.ndarray:
        return np.maximum(-self.premise.evaluate(ctx), self.conclusion.evaluate(ctx))

    def holds(self, ctx: _Ctx) -> np.ndarray:
        return np.logical_or(np.logical_not(self.premise.holds(ctx)), self.conclusion.holds(ctx))

    def __str__(self) -> str:
        return f"implies({self.premise}, {self.conclusion})"


@dataclass(frozen=True)
class Conjunct:
    """One ``always[a:b](state)`` term of a spec; ``b is None`` means unbounded."""

    state: object
    start: int = 0
    stop: int | None = None

    def __str__(self) -> str:
        window = "" if (self.start == 0 and self.stop is None) else f"[{self.start}:{self.stop}]"
        return f"always{window}({self.state})"


# --------------------------------------------------------------------------- #
# Parser                                                                      #
# --------------------------------------------------------------------------- #
def _depth(tree: ast.AST) -> int:
    """Depth of a syntax tree, without recursion (so a hostile formula cannot exhaust the stack)."""
    deepest, stack = 0, [(tree, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        stack.extend((child, d + 1) for child in ast.iter_child_nodes(node))
    return deepest


class _Parser:
    def __init__(self, name: str, scope: str, formula: str):
        self.name, self.scope, self.formula = name, scope, formula

    def fail(self, node: ast.AST | None, msg: str) -> SpecError:
        col = getattr(node, "col_offset", None)
        where = f" at column {col + 1}" if col is not None else ""
        return SpecError(f"spec '{self.name}': {msg}{where} in '{self.formula}'")

    def parse(self) -> tuple[Conjunct, ...]:
        text = self.formula.strip()
        if not text:
            raise SpecError(f"spec '{self.name}': the formula is empty; write e.g. 'always(x[i] > 0)'")
        if len(text) > MAX_FORMULA_CHARS:
            raise SpecError(f"spec '{self.name}': the formula has {len(text)} characters, at most "
                            f"{MAX_FORMULA_CHARS} are allowed; split it into several specs")
        too_deep = SpecError(f"spec '{self.name}': the formula nests more than {MAX_FORMULA_DEPTH} levels deep; "
                             f"flatten it (min(a, b, c, ...) and max(...) take many arguments) or split it into "
                             f"several specs")
        try:
            tree = ast.parse(text, mode="eval").body
        except SyntaxError as e:
            raise SpecError(
                f"spec '{self.name}': malformed formula at column {e.offset}: {e.msg} in '{self.formula}'"
            ) from None
        except (RecursionError, MemoryError):
            raise too_deep from None
        if _depth(tree) > MAX_FORMULA_DEPTH:
            raise too_deep
        return tuple(self.spec(tree))

    # spec := and-of temporal terms | state
    def spec(self, node: ast.AST) -> list[Conjunct]:
        if isinstance(node, ast.BoolOp) and isinstance(node.op, ast.And):
            return [c for v in node.values for c in self.spec(v)]
        if self._is_always(node):
            start, stop = self.window(node.func)
            if len(node.args) != 1 or node.keywords:
                raise self.fail(node, "always takes exactly one state formula")
            return [Conjunct(s, start, stop) for s in self.split_and(self.state(node.args[0]))]
        return [Conjunct(s) for s in self.split_and(self.state(node))]

    @staticmethod
    def split_and(state: object) -> list[object]:
        if isinstance(state, Extremum) and state.text == "and":
            return [c for a in state.args for c in _Parser.split_and(a)]
        return [state]

    @staticmethod
    def _is_always(node: ast.AST) -> bool:
        if not isinstance(node, ast.Call):
            return False
        f = node.func
        return (isinstance(f, ast.Name) and f.id == "always") or (
            isinstance(f, ast.Subscript) and isinstance(f.value, ast.Name) and f.value.id == "always"
        )

    def window(self, func: ast.AST) -> tuple[int, int | None]:
        if isinstance(func, ast.Name):
            return 0, None
        sl = func.slice
        if not isinstance(sl, ast.Slice) or sl.lower is None or sl.upper is None or sl.step is not None:
            raise self.fail(func, "a bounded always is written always[a:b](...) with integers a <= b")
        bounds = []
        for b in (sl.lower, sl.upper):
            if not (isinstance(b, ast.Constant) and type(b.value) is int and b.value >= 0):
                raise self.fail(b, "always[a:b] bounds must be non-negative integers")
            bounds.append(b.value)
        if bounds[0] > bounds[1]:
            raise self.fail(func, f"always[{bounds[0]}:{bounds[1]}] has a > b")
        return bounds[0], bounds[1]

    def state(self, node: ast.AST) -> object:
        if isinstance(node, ast.BoolOp):
            kind = "and" if isinstance(node.op, ast.And) else "or"
            return Extremum("min" if kind == "and" else "max",
                            tuple(self.state(v) for v in node.values), kind)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            return Not(self.state(node.operand))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "implies":
            if len(node.args) != 2 or node.keywords:
                raise self.fail(node, "implies takes two state formulas: implies(a, b)")
            return Implies(self.state(node.args[0]), self.state(node.args[1]))
        if self._is_always(node):
            raise self.fail(node, "always may only appear at the top of a spec")
        if isinstance(node, ast.Compare):
            terms = [node.left, *node.comparators]
            preds = []
            for op, a, b in zip(node.ops, terms[:-1], terms[1:]):
                if type(op) not in _CMP:
                    raise self.fail(node, "comparisons are < <= > >= (== and != have no robustness)")
                preds.append(Compare(_CMP[type(op)], self.expr(a), self.expr(b)))
            return preds[0] if len(preds) == 1 else Extremum("min", tuple(preds), "and")
        raise self.fail(node, f"expected a state formula (comparison, and/or/not, implies), got '{ast.unparse(node)}'")

    def expr(self, node: ast.AST) -> object:
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise self.fail(node, f"expected a number, got {node.value!r}")
            return Num(float(node.value))
        if isinstance(node, ast.Name):
            return self.signal(node, node.id, ())
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name):
            sl = node.slice
            items = sl.elts if isinstance(sl, ast.Tuple) else [sl]
            return self.signal(node, node.value.id, tuple(self.index(n) for n in items))
        if isinstance(node, ast.BinOp) and type(node.op) in _ARITH:
            return Arith(_ARITH[type(node.op)], self.expr(node.left), self.expr(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            arg = self.expr(node.operand)
            return Neg(arg) if isinstance(node.op, ast.USub) else arg
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.keywords:
            fn = node.func.id
            if fn == "abs" and len(node.args) == 1:
                return Abs(self.expr(node.args[0]))
            if fn in ("min", "max") and node.args:
                args = tuple(self.expr(a) for a in node.args)
                return args[0] if len(args) == 1 else Extremum(fn, args)
            raise self.fail(node, f"unknown function or wrong arity '{fn}'; expressions may use abs(e), "
                                  f"min(e, ...), max(e, ...)")
        if isinstance(node, (ast.Compare, ast.BoolOp)) or (
            isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not)
        ):
            raise self.fail(node, "a state formula cannot be used as a number")
        raise self.fail(node, f"unsupported expression '{ast.unparse(node)}'")

    def index(self, node: ast.AST) -> str | int:
        if isinstance(node, ast.Name) and node.id in ("i", "j"):
            if self.scope == "global":
                raise self.fail(node, f"index '{node.id}' in a global spec; global specs take no agent "
                                      f"index (use scope 'local' or 'mutual', or a number like [0])")
            if self.scope == "local" and node.id == "j":
                raise self.fail(node, "index 'j' in a local spec; local specs bind only i (use scope 'mutual' for pairs)")
            return node.id
        if isinstance(node, ast.Constant) and type(node.value) is int:
            return node.value
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant) \
                and type(node.operand.value) is int:
            return -node.operand.value
        raise self.fail(node, f"an index is i, j or an integer, got '{ast.unparse(node)}'")

    def signal(self, node: ast.AST, name: str, index: tuple) -> Signal:
        if name in _RESERVED:
            raise self.fail(node, f"'{name}' is reserved and cannot be a signal name")
        if len(index) > 2:
            raise self.fail(node, f"'{name}' has {len(index)} indices; signals take at most [i, j]")
        if self.scope == "local" and len(index) == 2 and any(isinstance(x, str) for x in index):
            raise self.fail(node, f"'{ast.unparse(node)}' is a pair index in a local spec; use scope 'mutual'")
        return Signal(name, index, getattr(node, "col_offset", 0) + 1)


def earliest_violation(first_steps) -> np.ndarray:
    """Element-wise earliest of several first-violation arrays (-1 = never violated)."""
    out = None
    for f in first_steps:
        f = np.asarray(f)
        out = f.copy() if out is None else np.where((f >= 0) & ((out < 0) | (f < out)), f, out)
    if out is None:
        raise ValueError("earliest_violation needs at least one array")
    return out


def _signals_in(node: object) -> set[str]:
    if isinstance(node, Signal):
        return {node.name}
    found: set[str] = set()
    for f in fields(node):
        value = getattr(node, f.name)
        for child in (value if isinstance(value, tuple) else (value,)):
            if is_dataclass(child):
                found |= _signals_in(child)
    return found


# --------------------------------------------------------------------------- #
# Boolean structure: one GP per predicate, composed by min / max              #
# --------------------------------------------------------------------------- #
# A composition tree over the columns of conjunct_robustness: a column index, or
# ("min" | "max", (children, ...)). min composes a conjunction, max a disjunction.
GPTree = int | tuple


def boolean_split(state: object, negated: bool = False) -> tuple[GPTree, list[object]]:
    """A state formula's and/or/implies/not structure, at any depth, as a min/max tree over its
    predicates (negation pushed to them by De Morgan; ``implies(p, q)`` is ``not p or q``);
    returns (tree over leaf numbers 0..n-1, the n leaf states in that order)."""
    leaves: list[object] = []

    def split(node, neg) -> GPTree:
        if isinstance(node, Extremum) and node.text in ("and", "or"):
            op = "min" if (node.text == "and") != neg else "max"
            return op, tuple(split(a, neg) for a in node.args)
        if isinstance(node, Implies):
            return ("min" if neg else "max"), (split(node.premise, not neg), split(node.conclusion, neg))
        if isinstance(node, Not):
            return split(node.arg, not neg)
        leaves.append(Not(node) if neg else node)
        return len(leaves) - 1

    return split(state, negated), leaves


def _shifted(tree: GPTree, column) -> GPTree:
    """``tree`` with each leaf number l replaced by ``column(l)``."""
    if isinstance(tree, int):
        return column(tree)
    return tree[0], tuple(_shifted(t, column) for t in tree[1])


def _has_max(tree: GPTree) -> bool:
    return not isinstance(tree, int) and (tree[0] == "max" or any(_has_max(t) for t in tree[1]))


def compose(tree: GPTree, Y):
    """Compose the columns of ``Y`` (…, K), numpy or torch, by ``tree``: the spec's robustness
    from its predicates' (exact where min / max commute with the time and agent minima, a
    lower bound where a disjunction sits under ``always``, as in per-predicate GP falsification)."""
    if isinstance(tree, int):
        return Y[..., tree]
    values = [compose(t, Y) for t in tree[1]]
    if isinstance(Y, np.ndarray):
        reduce = np.minimum if tree[0] == "min" else np.maximum
    else:
        import torch
        reduce = torch.minimum if tree[0] == "min" else torch.maximum
    out = values[0]
    for v in values[1:]:
        out = reduce(out, v)
    return out


def holds_probability(tree: GPTree, q: np.ndarray) -> np.ndarray:
    """P(the composition holds) from each column's probability of holding ``q`` (…, K),
    the columns independent: a conjunction multiplies, a disjunction fails only if all fail."""
    if isinstance(tree, int):
        return q[..., tree]
    parts = [holds_probability(t, q) for t in tree[1]]
    if tree[0] == "min":
        return np.prod(np.stack(parts, -1), axis=-1)
    return 1.0 - np.prod(1.0 - np.stack(parts, -1), axis=-1)


def episodes_by_length(lengths: np.ndarray):
    """Yield (rows, steps): the episodes whose length lies in one power-of-two band (1, 2, 3–4,
    5–8, …) and the longest of them, so a group padded to its longest episode is at most twice
    its steps. Empty episodes (length 0) are left out."""
    lengths = np.asarray(lengths)
    band = np.where(lengths > 0, np.ceil(np.log2(np.maximum(lengths, 1))), -1).astype(np.int64)
    for b in np.unique(band[band >= 0]):
        rows = np.flatnonzero(band == b)
        yield rows, int(lengths[rows].max())


# --------------------------------------------------------------------------- #
# Spec                                                                        #
# --------------------------------------------------------------------------- #
class Spec:
    """A named safety specification with a scope (``local``, ``mutual``, ``global``).

    ``robustness`` (B,) is what falsification minimises; ``step_robustness``
    (B,T) is the per-step valuation used for reward shaping and saddle states
    (``+inf`` outside the ``always`` window and after the episode ended, so
    that its min over time is exactly ``robustness``); ``agent_robustness``
    (B,T,M) attributes it to agents; ``conjunct_robustness`` (B,K) splits it
    into the conjuncts that BO models with one GP each (paper §3.2).
    """

    def __init__(self, name: str, scope: str, formula: str):
        if scope not in SCOPES:
            raise SpecError(f"spec '{name}': unknown scope '{scope}'; use one of {', '.join(SCOPES)}")
        self.name, self.scope, self.formula = str(name), scope, str(formula)
        self.terms: tuple[Conjunct, ...] = _Parser(self.name, scope, self.formula).parse()
        self._signal_names = frozenset(n for c in self.terms for n in _signals_in(c.state))
        # the predicates of every conjunct (one GP each) and each conjunct's tree over them
        leaves, trees = [], []
        for c in self.terms:
            tree, states = boolean_split(c.state)
            trees.append(_shifted(tree, lambda k, base=len(leaves): base + k))  # noqa: B008 (bound now)
            leaves += [Conjunct(st, c.start, c.stop) for st in states]
        self.leaves: tuple[Conjunct, ...] = tuple(leaves)
        self._trees = tuple(trees)

    def __repr__(self) -> str:
        return f"Spec({self.name!r}, {self.scope!r}, {self.formula!r})"

    @property
    def conjuncts(self) -> tuple[Spec, ...]:
        """The top-level conjuncts, each as a spec of the same scope."""
        return tuple(Spec(f"{self.name}/{k}", self.scope, str(c)) for k, c in enumerate(self.terms))

    @property
    def signal_names(self) -> frozenset[str]:
        """The signals the formula reads."""
        return self._signal_names

    # -- evaluation ------------------------------------------------------- #
    def _prepare(self, signals: Mapping[str, np.ndarray], lengths) -> tuple[dict, int, int, int | None, np.ndarray]:
        if not isinstance(signals, Mapping):
            raise SpecError(f"spec '{self.name}': signals must be a mapping name -> array, got {type(signals).__name__}")
        arrays: dict[str, np.ndarray] = {}
        shape_bt, n_agents = None, None
        for name, value in signals.items():
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim not in (2, 3, 4) or (arr.ndim == 4 and arr.shape[2] != arr.shape[3]):
                raise SpecError(f"spec '{self.name}': signal '{name}' has shape {arr.shape}; "
                                f"expected (B,T), (B,T,M) or (B,T,M,M)")
            if name in self.signal_names:
                if shape_bt is None:
                    shape_bt = arr.shape[:2]
                elif arr.shape[:2] != shape_bt:
                    raise SpecError(f"spec '{self.name}': signal '{name}' has (B,T) = {arr.shape[:2]} "
                                    f"but other signals have {shape_bt}")
                if arr.ndim > 2:
                    if n_agents is not None and arr.shape[2] != n_agents:
                        raise SpecError(f"spec '{self.name}': signal '{name}' has {arr.shape[2]} agents, others {n_agents}")
                    n_agents = arr.shape[2]
            arrays[name] = arr
        missing = self.signal_names - set(arrays)
        if missing:
            # Let the Signal node raise, with its column.
            ctx = _Ctx(arrays, self.scope, self)
            for c in self.terms:
                c.state.evaluate(ctx)
        if shape_bt is None:  # a formula of constants: take (B,T) from any signal given
            if not arrays:
                raise SpecError(f"spec '{self.name}': no signals given; pass arrays of shape (B,T) or more")
            any_arr = next(iter(arrays.values()))
            shape_bt = any_arr.shape[:2]
            n_agents = any_arr.shape[2] if any_arr.ndim > 2 else None
        if n_agents is None:
            n_agents = next((a.shape[2] for a in arrays.values() if a.ndim > 2 and a.shape[:2] == shape_bt), None)
        B, T = shape_bt
        alive = np.ones((B, T), dtype=bool)
        if lengths is not None:
            lengths = np.asarray(lengths)
            if lengths.shape != (B,) or not np.issubdtype(lengths.dtype, np.integer):
                raise SpecError(f"spec '{self.name}': lengths must be an integer array of shape ({B},), got "
                                f"{lengths.dtype} {lengths.shape}")
            if (lengths < 0).any() or (lengths > T).any():
                raise SpecError(f"spec '{self.name}': lengths must lie in [0, {T}] (T = number of steps)")
            alive = np.arange(T)[None, :] < lengths[:, None]
        return arrays, B, T, n_agents, alive

    def _term_values(self, signals, lengths, boolean: bool = False, terms: tuple[Conjunct, ...] | None = None):
        """Per conjunct (or per term of ``terms``), the state valuation in scope layout: robustness
        with +inf where masked, or (``boolean``) the Boolean semantics with True where masked.
        Both reduce with min (min of bools is logical and)."""
        arrays, B, T, M, alive = self._prepare(signals, lengths)
        ctx = _Ctx(arrays, self.scope, self)
        terms = self.terms if terms is None else terms
        raws = [c.state.holds(ctx) if boolean else c.state.evaluate(ctx) for c in terms]
        if self.scope != "global" and M is None:
            raise SpecError(f"spec '{self.name}': a {self.scope} spec needs at least one per-agent or per-pair signal")
        extra = {"global": 0, "local": 1, "mutual": 2}[self.scope]
        full = (B, T) + (M,) * extra
        neutral = True if boolean else np.inf
        out = []
        for c, raw in zip(terms, raws):
            mask = alive.copy()
            mask[:, : c.start] = False
            if c.stop is not None:
                mask[:, c.stop + 1:] = False
            if mask.all() and self.scope != "mutual":  # nothing to mask: no copy
                v = np.broadcast_to(raw, full)
            else:
                v = np.where(mask.reshape((B, T) + (1,) * extra), raw, neutral)
                v = np.array(np.broadcast_to(v, full), dtype=bool if boolean else np.float64)
                if self.scope == "mutual":
                    v[:, :, np.arange(M), np.arange(M)] = neutral  # pairs i != j only
            out.append(v)
        return out, B, T, M

    @staticmethod
    def _scope_min(v: np.ndarray, B: int, T: int) -> np.ndarray:
        return v.reshape(B, T, -1).min(axis=2)

    def agent_robustness(self, signals, lengths=None, n_agents: int | None = None) -> np.ndarray:
        """(B,T,M) per-step robustness attributed to agents.

        local: the agent's own value; mutual: min over the pairs the agent is
        in (as i or j); global: the same value for every agent (``n_agents``
        is needed only when no signal has an agent axis).
        """
        return self._per_agent(signals, lengths, n_agents, boolean=False)

    def agent_satisfied(self, signals, lengths=None, n_agents: int | None = None) -> np.ndarray:
        """(B,T,M) Boolean counterpart of :meth:`agent_robustness`."""
        return self._per_agent(signals, lengths, n_agents, boolean=True)

    def _per_agent(self, signals, lengths, n_agents, boolean):
        """(B,T,M) per-agent values; on a batch mostly padded after its episodes' ends (a refilled
        collection: many short episodes beside a few long ones) the episodes are evaluated in
        groups of similar length, each on its own steps only. Every node is pointwise in time and
        the steps after an episode's end take the neutral value (+inf, True), so the groups give
        exactly the values of one evaluation over the whole padded batch."""
        if lengths is None or not self.signal_names:
            return self._per_agent_dense(signals, lengths, n_agents, boolean)
        arrays, B, T, M, _ = self._prepare(signals, lengths)  # validated once, for the whole batch
        M = n_agents if M is None else M
        lengths = np.asarray(lengths)
        if M is None or B * T <= 2 * lengths.sum():  # no agent count (the dense pass says so), or little padding
            return self._per_agent_dense(arrays, lengths, n_agents, boolean)
        out = np.full((B, T, M), True if boolean else np.inf, dtype=bool if boolean else np.float64)
        for rows, steps in episodes_by_length(lengths):
            group = {name: arrays[name][rows, :steps] for name in self.signal_names}
            out[rows, :steps] = self._per_agent_dense(group, lengths[rows], n_agents, boolean)
        return out

    def _per_agent_dense(self, signals, lengths, n_agents, boolean):
        terms, B, T, M = self._term_values(signals, lengths, boolean)
        v = terms[0]
        for t in terms[1:]:
            v = np.minimum(v, t)
        if self.scope == "local":
            return v
        if self.scope == "mutual":
            return np.minimum(v.min(axis=3), v.min(axis=2))
        M = M if M is not None else n_agents
        if M is None:
            raise SpecError(f"spec '{self.name}': pass n_agents= to attribute a global spec to agents")
        return np.repeat(v[..., None], M, axis=2)

    def step_robustness(self, signals, lengths=None) -> np.ndarray:
        """(B,T) per-step robustness; +inf outside the window and after the episode."""
        terms, B, T, _ = self._term_values(signals, lengths)
        return np.minimum.reduce([self._scope_min(v, B, T) for v in terms])

    def robustness(self, signals, lengths=None) -> np.ndarray:
        """(B,) trajectory robustness (min over conjuncts, agents/pairs and window)."""
        return self.step_robustness(signals, lengths).min(axis=1)

    def step_satisfied(self, signals, lengths=None) -> np.ndarray:
        """(B,T) Boolean semantics per step (True outside the window / after the end).

        Agrees with ``step_robustness >= 0`` except on the boundary 0, where a
        strict comparison (``dist > 0`` at dist = 0) is violated.
        """
        terms, B, T, _ = self._term_values(signals, lengths, boolean=True)
        return np.minimum.reduce([self._scope_min(v, B, T) for v in terms])

    def satisfied(self, signals, lengths=None) -> np.ndarray:
        """(B,) bool: the trace satisfies the spec (a counterexample where False)."""
        return self.step_satisfied(signals, lengths).all(axis=1)

    def conjunct_robustness(self, signals, lengths=None) -> np.ndarray:
        """(B,K) robustness per predicate of the spec's Boolean structure (``leaves``: each
        top-level conjunct split at every and / or / implies, at any depth), the columns BO
        models with one GP each; a local spec's agents are columns too.

        Columns are predicate-major: for a local spec with L predicates and M agents, column
        l*M + m is predicate l of agent m. ``compose(self.gp_tree(K), ·)`` composes them; for a
        spec without a disjunction that is the row-wise min, which equals ``robustness``.
        """
        terms, B, T, M = self._term_values(signals, lengths, terms=self.leaves)
        cols = []
        for v in terms:
            if self.scope == "local":
                cols.append(v.min(axis=1))  # (B,M)
            else:
                cols.append(v.reshape(B, T, -1).min(axis=2).min(axis=1)[:, None])
        return np.concatenate(cols, axis=1)

    def gp_tree(self, columns: int) -> GPTree | None:
        """How the ``columns`` of :meth:`conjunct_robustness` compose into the spec's robustness
        (min over conjuncts and agents of each conjunct's and/or tree); None when that is the
        plain min over all columns (no disjunction anywhere)."""
        if not any(_has_max(t) for t in self._trees):
            return None
        if self.scope != "local":
            return "min", self._trees
        M = columns // len(self.leaves)
        return "min", tuple(_shifted(t, lambda l, m=m: l * M + m) for t in self._trees for m in range(M))

    def first_violation(self, signals, lengths=None) -> np.ndarray:
        """(B,) first step where the spec is violated, -1 where never."""
        neg = ~self.step_satisfied(signals, lengths)
        return np.where(neg.any(axis=1), neg.argmax(axis=1), -1)

    def tightened(self, margin: float) -> Spec:
        """This spec with a robustness margin: violated wherever its robustness is below
        ``margin`` (> 0), robustness shifted down by it (what refinement trains against with
        ``[refine] margin``, so a fix is not left on the boundary)."""
        return self if margin == 0 else TightenedSpec(self, margin)

    def check_signals(self, known: Sequence[str]) -> None:
        """Raise if the formula names a signal not in ``known`` (config-time check)."""
        unknown = sorted(self.signal_names - set(known))
        if unknown:
            raise SpecError(f"spec '{self.name}': unknown signal '{unknown[0]}' in '{self.formula}'; "
                            f"known signals: {', '.join(sorted(known))}")


class TightenedSpec(Spec):
    """A :class:`Spec` whose every state valuation must hold by ``margin``: robustness r - margin,
    satisfied where r >= margin (:meth:`Spec.tightened`)."""

    def __init__(self, spec: Spec, margin: float):
        if not (math.isfinite(margin) and margin > 0):
            raise SpecError(f"spec '{spec.name}': a margin must be a finite number > 0, got {margin!r}")
        super().__init__(spec.name, spec.scope, spec.formula)
        self.margin = float(margin)

    def __repr__(self) -> str:
        return f"{super().__repr__()}.tightened({self.margin!r})"

    def _term_values(self, signals, lengths, boolean: bool = False, terms: tuple[Conjunct, ...] | None = None):
        values, B, T, M = super()._term_values(signals, lengths, False, terms)
        shifted = [v >= self.margin if boolean else v - self.margin for v in values]
        return shifted, B, T, M
