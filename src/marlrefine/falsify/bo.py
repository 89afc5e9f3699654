"""Bayesian optimisation falsifier on BoTorch (paper §3.2).

One SingleTaskGP per predicate of the spec's Boolean structure (a local spec's
agents are columns too), composed by the spec's min / max tree (``Spec.gp_tree``:
min for and, max for or, at any depth; a plain min without a disjunction) in a
Monte-Carlo objective; q-batch log expected
improvement maximised over a large Sobol candidate set (or every valid point
of a small integer space); inputs in the unit cube, outputs standardised.
After each counterexample a ball around it is removed from the candidates,
so that new counterexamples come from new regions (paper: removal of
explored failure regions). A numerically failing GP fit falls back to a
space-filling proposal with a warning.

``acquisition="fast"`` trades the joint q-batch posterior for speed (the loop runs many
campaigns): each conjunct's GP is fitted on its own, warm-started from the previous step's
hyper-parameters with a bounded number of L-BFGS iterations; log-EI of the min over conjuncts
is estimated per candidate from the independent posterior marginals (seeded Monte Carlo in
numpy); the q-batch is picked greedily, each pick removing the candidates within
``exclusion_radius`` of it. ``benchmarks/falsification.py`` compares both on time and recall.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.base import BO, Falsifier
from marlrefine.falsify.sobol import sobol_points
from marlrefine.specs import GPTree, compose

ACQUISITIONS = ("qlogei", "fast")
FAST_FIT_ITERATIONS = 50  # L-BFGS iterations of a warm-started fit (acquisition="fast")


class BOFitWarning(RuntimeWarning):
    """The GP could not be fitted; a space-filling proposal was used instead."""


def numerical_failures() -> tuple[type[BaseException], ...]:
    """The GP fit's and acquisition's documented numerical failures, the only errors BO falls back
    on: BoTorch's ModelFittingError, linear_operator's NotPSDError and NanError (a Cholesky of a
    non-positive-definite or NaN kernel matrix) and torch's LinAlgError. Anything else is a bug."""
    from botorch.exceptions.errors import ModelFittingError
    from linear_operator.utils.errors import NanError, NotPSDError

    return (ModelFittingError, NotPSDError, NanError, torch.linalg.LinAlgError)


class BOFalsifier(Falsifier):
    method = "bo"

    def __init__(self, space: ParamSpace, seed: int = 0, initial: int = BO.initial, candidates: int = BO.candidates,
                 exclusion_radius: float = BO.exclusion_radius, mc_samples: int = BO.mc_samples,
                 acquisition: str = BO.acquisition,
                 composition: Callable[[int], GPTree | None] | None = None):
        """``composition(K)``: how the K columns told compose into the robustness (a spec's
        ``gp_tree``); None: their min."""
        super().__init__(space, seed)
        self.composition = composition
        if initial < 1 or candidates < 1 or exclusion_radius < 0:
            raise ValueError("bo: initial and candidates must be >= 1, exclusion_radius >= 0")
        if acquisition not in ACQUISITIONS:
            raise ValueError(f"bo: acquisition must be one of {', '.join(ACQUISITIONS)}, got '{acquisition}'")
        self.acquisition = acquisition
        self.history_dependent = acquisition == "fast"
        self._hypers: list[dict] | None = None  # the last fit's GP hyper-parameters (fast: warm start)
        self.initial, self.n_candidates = int(initial), int(candidates)
        self.exclusion_radius, self.mc_samples = float(exclusion_radius), int(mc_samples)
        self.fallbacks = 0
        grid = space.grid()
        self._grid = grid if grid is not None and len(grid) <= candidates else None  # small: every point

    def lowest(self, Y):
        """The composed robustness of columns ``Y`` (…, K), numpy or torch (min without a tree)."""
        tree = self.composition(Y.shape[-1]) if self.composition is not None else None
        if tree is not None:
            return compose(tree, Y)
        return Y.min(axis=-1) if isinstance(Y, np.ndarray) else Y.min(dim=-1).values

    # -- candidates ---------------------------------------------------------- #
    def candidate_set(self) -> np.ndarray:
        """Valid, unevaluated parameter rows outside the exclusion balls."""
        if self._grid is not None:
            cand = self._grid
        else:
            cand = self.space.from_unit(sobol_points(self.space.dim, self.n_candidates, self.seed * 7919 + len(self.X)))
        cand = self.fresh(cand)
        if len(cand) and self.exclusion_radius > 0 and self.violated.any():
            u = self.space.to_unit(cand)
            bad = self.space.to_unit(self.counterexamples)
            d2 = ((u[:, None, :] - bad[None, :, :]) ** 2).sum(-1)
            cand = cand[(d2 > self.exclusion_radius ** 2).all(axis=1)]
        return cand

    def _space_filling(self, cand: np.ndarray, n: int) -> np.ndarray:
        """Greedy maximin: candidates farthest from everything evaluated."""
        if not len(cand):
            return cand
        u = self.space.to_unit(cand)
        ref = self.space.to_unit(self.X) if len(self.X) else np.empty((0, self.space.dim))
        chosen = []
        dist = ((u[:, None] - ref[None]) ** 2).sum(-1).min(1) if len(ref) else np.full(len(u), np.inf)
        for _ in range(min(n, len(u))):
            k = int(np.argmax(dist))
            chosen.append(k)
            dist = np.minimum(dist, ((u - u[k]) ** 2).sum(-1))
            dist[k] = -1
        return cand[chosen]

    # -- proposal ------------------------------------------------------------ #
    def _propose(self, n: int) -> np.ndarray:
        if len(self.X) < self.initial:
            take = min(n, self.initial - len(self.X))
            init = self.fresh(self.space.from_unit(sobol_points(self.space.dim, 4 * self.initial, self.seed)))
            init = init[:take]
            if len(init) == n:
                return init
            rest = self._acquire(n - len(init), pending=init)
            return np.concatenate([init, rest])
        return self._acquire(n)

    def _acquire(self, n: int, pending: np.ndarray | None = None) -> np.ndarray:
        cand = self.candidate_set()
        if pending is not None and len(pending):
            keys = {self._key(p) for p in pending}
            cand = np.array([c for c in cand if self._key(c) not in keys]).reshape(-1, self.space.dim)
        if len(cand) <= n:
            return cand
        if len(self.X) < 2:
            return self._space_filling(cand, n)
        try:
            with torch.random.fork_rng():  # the fit seeds torch's global generator: restore it after
                return self._log_ei(cand, n) if self.acquisition == "qlogei" else self._fast(cand, n)
        except numerical_failures() as e:  # counted: the store marks the batch (``fallback``)
            self.fallbacks += 1
            warnings.warn(f"bo: GP fit/acquisition failed at {len(self.X)} observations ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:120]}); using a space-filling proposal", BOFitWarning, stacklevel=3)
            return self._space_filling(cand, n)

    def fit_model(self):
        """ModelListGP with one standardised SingleTaskGP per conjunct (seeds torch's global generator:
        call it under ``torch.random.fork_rng``)."""
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import ModelListGP, SingleTaskGP
        from botorch.models.transforms.outcome import Standardize
        from gpytorch.mlls import SumMarginalLogLikelihood

        torch.manual_seed(self.seed * 1_000_003 + len(self.X))
        X = torch.as_tensor(self.space.to_unit(self.X), dtype=torch.float64)
        Y = finite_robustness(self.Y)
        with warnings.catch_warnings():  # constant outcomes (e.g. a spec never close to failing) are fine
            warnings.simplefilter("ignore")
            models = [SingleTaskGP(X, torch.as_tensor(Y[:, k:k + 1], dtype=torch.float64),
                                   outcome_transform=Standardize(m=1)) for k in range(Y.shape[1])]
            model = ModelListGP(*models)
            fit_gpytorch_mll(SumMarginalLogLikelihood(model.likelihood, model))
        return model, Y

    def _log_ei(self, cand: np.ndarray, n: int) -> np.ndarray:
        from botorch.acquisition.logei import qLogExpectedImprovement
        from botorch.acquisition.objective import GenericMCObjective
        from botorch.optim import optimize_acqf_discrete
        from botorch.sampling import SobolQMCNormalSampler

        model, Y = self.fit_model()
        # minimise the spec robustness = maximise the objective -min_k y_k
        def objective_of(Z: torch.Tensor, X: torch.Tensor | None = None) -> torch.Tensor:
            return -self.lowest(Z)

        objective = GenericMCObjective(objective_of)
        best_f = float((-self.lowest(Y)).max())
        sampler = SobolQMCNormalSampler(torch.Size([self.mc_samples]), seed=self.seed + len(self.X))
        acq = qLogExpectedImprovement(model, best_f=best_f, sampler=sampler, objective=objective)
        choices = torch.as_tensor(self.space.to_unit(cand), dtype=torch.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            picked, _ = optimize_acqf_discrete(acq, q=n, choices=choices, unique=True)
        # map back to the exact candidate rows
        u = picked.detach().numpy()
        idx = [int(np.argmin(((choices.numpy() - row) ** 2).sum(1))) for row in u]
        return cand[idx]

    # -- acquisition="fast" --------------------------------------------------- #
    def _fit_fast(self):
        """One SingleTaskGP per conjunct, each fitted alone, warm-started from the last fit."""
        torch.manual_seed(self.seed * 1_000_003 + len(self.X))
        Y = finite_robustness(self.Y)
        warm = self._hypers if self._hypers is not None and len(self._hypers) == Y.shape[1] else None
        models = fit_conjunct_gps(self.space.to_unit(self.X), Y, warm=warm)
        self._hypers = [{k: v.detach().clone() for k, v in gp.state_dict().items() if _is_hyper(k)} for gp in models]
        return models, Y

    def _fast(self, cand: np.ndarray, n: int) -> np.ndarray:
        models, Y = self._fit_fast()
        u = self.space.to_unit(cand)
        mean, std = posterior_marginals(models, torch.as_tensor(u, dtype=torch.float64))
        z = np.random.default_rng(self.seed + len(self.X)).standard_normal((self.mc_samples, 1, mean.shape[1]))
        lowest = self.lowest(mean[None] + std[None] * z)  # (S, N): composed over the columns
        best = float(self.lowest(Y).min())
        gain = np.maximum(best - lowest, 0.0).mean(0)  # EI of the min robustness below the best so far
        # candidates with no gain at all are ranked by how far below the best their mean reaches
        score = np.where(gain > 0, np.log(np.maximum(gain, 1e-300)), -1e6 - (self.lowest(mean) - best))
        picked, alive = [], np.ones(len(u), bool)
        r2 = self.exclusion_radius ** 2
        for _ in range(min(n, len(u))):
            k = int(np.argmax(np.where(alive, score, -np.inf)))
            if not alive[k]:
                break
            picked.append(k)
            alive[k] = False
            if r2 > 0:
                alive &= ((u - u[k]) ** 2).sum(-1) > r2
        if len(picked) < n:  # the balls covered everything: fill with the best of the rest
            rest = [k for k in np.argsort(-score) if k not in set(picked)]
            picked += rest[: n - len(picked)]
        return cand[picked]


def fit_conjunct_gps(unit_x: np.ndarray, Y: np.ndarray, warm: list[dict] | None = None) -> list:
    """One standardised SingleTaskGP per column of ``Y`` (finite), each fitted alone on the unit-cube
    inputs ``unit_x``; ``warm``: hyper-parameters to start from, then at most
    ``FAST_FIT_ITERATIONS`` L-BFGS iterations (seeds torch's global generator: fork it around)."""
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms.outcome import Standardize
    from gpytorch.mlls import ExactMarginalLogLikelihood

    X = torch.as_tensor(unit_x, dtype=torch.float64)
    models = []
    with warnings.catch_warnings():  # constant outcomes (e.g. a spec never close to failing) are fine
        warnings.simplefilter("ignore")
        for k in range(Y.shape[1]):
            gp = SingleTaskGP(X, torch.as_tensor(Y[:, k:k + 1], dtype=torch.float64), outcome_transform=Standardize(m=1))
            options: dict[str, Any] = {}
            if warm is not None:
                gp.load_state_dict(warm[k], strict=False)
                options = {"optimizer_kwargs": {"options": {"maxiter": FAST_FIT_ITERATIONS}}}
            fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp), **options)
            models.append(gp)
    return models


def posterior_marginals(models: list, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(N, K) posterior means and standard deviations of each conjunct's GP at the rows ``x``
    (:func:`gp_marginal`)."""
    marginals = [gp_marginal(gp, x) for gp in models]
    mean = np.stack([m.numpy() for m, _ in marginals], -1)
    std = np.sqrt(np.stack([v.clamp_min(1e-12).numpy() for _, v in marginals], -1))
    return mean, std


def gp_marginal(gp, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior mean and variance (N,) of a :func:`fit_conjunct_gps` GP at each row of ``x`` alone,
    in the outcome's units: m(x) + k(x, X) (K + σ²I)⁻¹ (y − m(X)) and k(x, x) − k(x, X) (K + σ²I)⁻¹
    k(X, x), both destandardised.

    ``gp.posterior(x)`` gives the same means (bit for bit) but evaluates the kernel between every
    pair of the N rows for a joint covariance whose diagonal is all BO uses: O(N²) in the
    candidate set (4,096 rows: 0.16–0.22 s a GP on 2 cores) against O(N·n²) here (benchmarks/bo_posterior.py)."""
    with torch.no_grad():
        gp.eval()
        if gp.prediction_strategy is None:  # built (and its caches) by the first posterior call
            gp.posterior(x[:1])
        strategy, train_x = gp.prediction_strategy, gp.train_inputs[0]
        cross = gp.covar_module(x, train_x).to_dense()  # (N, n)
        mean = (cross @ strategy.mean_cache.unsqueeze(-1)).squeeze(-1) + gp.mean_module(x)
        correction = strategy.lik_train_train_covar.solve(cross.transpose(-1, -2))  # (n, N)
        var = gp.covar_module(x, diag=True) - (cross * correction.transpose(-1, -2)).sum(-1)
        scale, shift = gp.outcome_transform.stdvs.squeeze(), gp.outcome_transform.means.squeeze()
        return mean * scale + shift, var * scale ** 2


def finite_robustness(Y: np.ndarray) -> np.ndarray:
    """Vacuous +inf robustness (never in window) as a large finite value (every GP fit)."""
    finite = np.isfinite(Y)
    cap = np.abs(Y[finite]).max() if finite.any() else 1.0
    return np.where(finite, Y, np.sign(Y) * 2 * cap)


def _is_hyper(key: str) -> bool:
    """GP hyper-parameters in a state_dict (not the data-dependent outcome-transform buffers)."""
    return not key.startswith("outcome_transform")
