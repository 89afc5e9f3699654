"""Bayesian optimisation falsifier on BoTorch (paper §3.2).

One SingleTaskGP per spec conjunct (a local spec's agents are conjuncts
too), composed by min in a Monte-Carlo objective; q-batch log expected
improvement maximised over a large Sobol candidate set (or every valid point
of a small integer space); inputs in the unit cube, outputs standardised.
After each counterexample a ball around it is removed from the candidates,
so that new counterexamples come from new regions (paper: removal of
explored failure regions). A numerically failing GP fit falls back to a
space-filling proposal with a warning.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.base import Falsifier
from marlrefine.falsify.sobol import sobol_points


class BOFitWarning(RuntimeWarning):
    """The GP could not be fitted; a space-filling proposal was used instead."""


class BOFalsifier(Falsifier):
    method = "bo"

    def __init__(self, space: ParamSpace, seed: int = 0, initial: int = 10, candidates: int = 2048,
                 exclusion_radius: float = 0.05, mc_samples: int = 128):
        super().__init__(space, seed)
        if initial < 1 or candidates < 1 or exclusion_radius < 0:
            raise ValueError("bo: initial and candidates must be >= 1, exclusion_radius >= 0")
        self.initial, self.n_candidates = int(initial), int(candidates)
        self.exclusion_radius, self.mc_samples = float(exclusion_radius), int(mc_samples)
        self.fallbacks = 0
        self._grid = None
        if space.integer.all():
            try:
                grid = space.enumerate()
                if len(grid) <= candidates:
                    self._grid = grid  # small integer space: every valid point is a candidate
            except ValueError:
                pass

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
                return self._log_ei(cand, n)
        except Exception as e:  # numerical trouble in fitting or acquisition: never crash a campaign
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
        Y = self.Y.copy()
        finite = np.isfinite(Y)
        cap = np.abs(Y[finite]).max() if finite.any() else 1.0
        Y = np.where(finite, Y, np.sign(Y) * 2 * cap)  # vacuous +inf (never in window) -> a large finite value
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
        objective = GenericMCObjective(lambda Z, X=None: -Z.min(dim=-1).values)
        best_f = float((-Y.min(axis=1)).max())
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
