"""The GPIO's error bound (paper, eqs. `obser_error2`, `ineq`): its gains, its error matrix and the radius r_d that
the observer adds to every obstacle's margin.

    E_{k+1} = Phi E_k,   rho(Phi) < eta < 1,   (Phi/eta)^T W (Phi/eta) - W = -I   (docs/DECISIONS.md, "The GPIO's Lyapunov matrix W")
    c1 = lambda_min(W), c2 = lambda_max(W), phi_0 = sqrt(c2/c1), r_d = delta phi_0

A cell's gains (`fasm.cell.observer_gains`) are checked against it when the cell is made, so it lives below the
observer service.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasm.errors import ObserverError

CM = 0.01  # the paper gives delta and r_d in centimetres (docs/DECISIONS.md, "Units: r_d in metres")


@dataclass(frozen=True)
class GpioGains:
    """Gains alpha_1..alpha_m [1/s^i], sampling period ts [s], decay bound eta and initial-error bound delta [cm]."""

    alpha: tuple[float, ...] = (5.0, 10.0, 2.0)
    ts_s: float = 0.04
    eta: float = 0.9999
    delta_cm: float = 0.8

    @property
    def order(self) -> int:
        return len(self.alpha)


@dataclass(frozen=True)
class GpioBound:
    """The quantified estimation error bound of one set of gains."""

    Phi: np.ndarray
    rho: float
    eta: float
    W: np.ndarray
    c1: float
    c2: float
    phi_0: float
    r_d_m: float

    def phi(self, k: int) -> float:
        """phi_k = eta^k sqrt(c2 / c1)."""
        return self.eta**k * np.sqrt(self.c2 / self.c1)


def error_matrix(alpha: tuple[float, ...], ts_s: float) -> np.ndarray:
    """Phi (m x m) of the estimation error system E_{k+1} = Phi E_k (paper, eq. `obser_error2`)."""
    m = len(alpha)
    Phi = np.eye(m) + ts_s * np.eye(m, k=1)
    Phi[:, 0] -= ts_s * np.asarray(alpha, dtype=float)
    return Phi


def discrete_lyapunov(A: np.ndarray) -> np.ndarray:
    """The W solving A^T W A - W = -I (unique when rho(A) < 1), via the Kronecker form."""
    m = A.shape[0]
    vec_w = np.linalg.solve(np.eye(m * m) - np.kron(A.T, A.T), np.eye(m).reshape(-1))
    W = vec_w.reshape(m, m)
    return 0.5 * (W + W.T)


def gpio_bound(gains: GpioGains) -> GpioBound:
    """Phi, its spectral radius and the error bound; refuses gains that give no bound."""
    if gains.order < 1 or not all(np.isfinite(gains.alpha)):
        raise ObserverError(f"alpha={list(gains.alpha)}: expected one or more finite gains alpha_1..alpha_m")
    if not gains.ts_s > 0:
        raise ObserverError(f"ts={gains.ts_s} s: the sampling period must be positive")
    if not gains.delta_cm > 0:
        raise ObserverError(f"delta={gains.delta_cm} cm: the bound on the initial error must be positive")
    Phi = error_matrix(gains.alpha, gains.ts_s)
    rho = float(max(abs(np.linalg.eigvals(Phi))))
    if rho >= 1.0:
        raise ObserverError(
            f"alpha={list(gains.alpha)} with ts={gains.ts_s} s gives rho(Phi)={rho:.6f} >= 1: the observer error "
            "does not converge; choose gains whose error matrix has all eigenvalues inside the unit circle "
            "(e.g. alpha=(5, 10, 2) at ts=0.04 s)"
        )
    if not rho < gains.eta < 1.0:
        raise ObserverError(f"eta={gains.eta}: expected rho(Phi)={rho:.6f} < eta < 1")
    W = discrete_lyapunov(Phi / gains.eta)
    eig = np.linalg.eigvalsh(W)
    c1, c2 = float(eig[0]), float(eig[-1])
    phi_0 = float(np.sqrt(c2 / c1))
    return GpioBound(Phi, rho, gains.eta, W, c1, c2, phi_0, gains.delta_cm * phi_0 * CM)
