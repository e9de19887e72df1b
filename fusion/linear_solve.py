"""gtsam's linear algebra for a trial's whitened rows (:class:`fusion.trial_problem.Blocks`): one
``JacobianFactor`` per step (the dynamics from the step before and that frame's measurements),
eliminated by gtsam's sequential QR into a Bayes net — the Gauss-Newton step, the marginal
covariances and the marginalisation of the oldest state of a fixed-lag window. States are keyed by
their step index. Every matrix is already whitened, so each factor's noise is gtsam's unit model.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import gtsam
import numpy as np

from fusion.trial_problem import Blocks


@lru_cache(maxsize=32)
def _unit(rows: int) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Unit.Create(rows)


@dataclasses.dataclass(frozen=True)
class LinearPrior:
    """Whitened rows ‖A·(x − x_lin) − b‖² on one state: the trial's initial prior, or what
    marginalising the states before it left (fixed at the linearisation point ``x_lin``)."""

    a: np.ndarray
    b: np.ndarray
    x_lin: np.ndarray

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) of the rows in δ = x' − x about a new linearisation point x."""
        return self.a, self.b - self.a @ (x - self.x_lin)


def graph(blocks: Blocks, prior: tuple[np.ndarray, np.ndarray]) -> gtsam.GaussianFactorGraph:
    """The blocks as gtsam factors, with ``prior`` (A, b) on the first step's state."""
    g = gtsam.GaussianFactorGraph()
    a0, b0 = blocks.first_rows(prior)
    g.add(gtsam.JacobianFactor(blocks.start, a0, b0, _unit(len(b0))))
    unit = _unit(blocks.b.shape[1])
    for j in range(1, len(blocks.b)):
        g.add(gtsam.JacobianFactor(blocks.start + j - 1, blocks.a_prev[j], blocks.start + j, blocks.a_cur[j],
                                   blocks.b[j], unit))
    return g


def _ordering(keys) -> gtsam.Ordering:
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    return ordering


def solve(blocks: Blocks, prior: tuple[np.ndarray, np.ndarray], *,
          newest_first: bool = False) -> tuple[np.ndarray, gtsam.GaussianBayesNet]:
    """The least-squares step δ (L, dim) of the blocks, and the Bayes net of their elimination,
    oldest first (:func:`marginal_covariances` reads it) or ``newest_first`` (then its last
    conditional is the oldest state's marginal: :func:`oldest_marginal`)."""
    length, dim = blocks.b.shape[0], blocks.a_cur.shape[2]
    keys = range(blocks.start, blocks.start + length)
    bayes_net = graph(blocks, prior).eliminateSequential(_ordering(reversed(keys) if newest_first else keys))
    return bayes_net.optimize().vector().reshape(length, dim), bayes_net


def oldest_marginal(bayes_net: gtsam.GaussianBayesNet) -> np.ndarray:
    """The oldest state's marginal covariance (dim, dim) from a chain eliminated newest first:
    its conditional has no parents, R·δ = d + e, so Σ = (RᵀR)⁻¹."""
    r_inv = np.linalg.inv(bayes_net.at(bayes_net.size() - 1).R())
    return r_inv @ r_inv.T


def marginal_covariances(bayes_net: gtsam.GaussianBayesNet, dim: int) -> np.ndarray:
    """Each state's marginal covariance (L, dim, dim) from a chain eliminated oldest first.

    The conditional of step k is R_k·δ_k + S_k·δ_{k+1} = d_k + e with e ~ N(0, I), so going back
    from the newest (Σ = (RᵀR)⁻¹), Σ_k = R_k⁻¹R_k⁻ᵀ + G_k·Σ_{k+1}·G_kᵀ with G_k = R_k⁻¹S_k."""
    length = bayes_net.size()
    r_inv = np.linalg.inv(np.array([bayes_net.at(i).R() for i in range(length)]))
    g = np.array([r_inv[i] @ bayes_net.at(i).S() for i in range(length - 1)])
    own = r_inv @ r_inv.transpose(0, 2, 1)
    cov = np.empty((length, dim, dim))
    cov[-1] = own[-1]
    for i in range(length - 2, -1, -1):
        cov[i] = own[i] + g[i] @ cov[i + 1] @ g[i].T
    return cov


def marginalise_first(blocks: Blocks, prior: tuple[np.ndarray, np.ndarray], x_next: np.ndarray) -> LinearPrior:
    """The prior on the second state of ``blocks`` that eliminating the first one leaves: the
    first state's prior and measurements, and the dynamics rows that tie it to the second."""
    dim, start = blocks.a_cur.shape[2], blocks.start
    a0, b0 = blocks.first_rows(prior)
    g = gtsam.GaussianFactorGraph()
    g.add(gtsam.JacobianFactor(start, a0, b0, _unit(len(b0))))
    g.add(gtsam.JacobianFactor(start, blocks.a_prev[1, :dim], start + 1, blocks.a_cur[1, :dim], blocks.b[1, :dim],
                               _unit(dim)))
    _, rest = g.eliminatePartialSequential(_ordering([start]))
    a, b = rest.jacobian()
    return LinearPrior(a=np.asarray(a), b=np.asarray(b).ravel(), x_lin=np.asarray(x_next, dtype=float).copy())
