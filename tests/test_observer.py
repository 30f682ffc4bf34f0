"""GPIO observer (paper, eqs. `gpio2`, `obser_error2`, `ineq`): constants, error dynamics, bound and convergence."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.errors import ObserverError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.gpio_bound import GpioGains, error_matrix, gpio_bound
from fasm.observer.gpio import GpioObserver, gpio_step

PAPER_GAINS = GpioGains(alpha=(5.0, 10.0, 2.0), ts_s=0.04, eta=0.9999, delta_cm=0.8)


def shift_matrix(m: int, ts: float) -> np.ndarray:
    """The paper's A (m x m): ones on the diagonal, ts on the superdiagonal."""
    return np.eye(m) + ts * np.eye(m, k=1)


@pytest.fixture(scope="module")
def bound():
    return gpio_bound(PAPER_GAINS)


def test_error_matrix_is_the_papers_phi():
    ts, a = 0.04, (5.0, 10.0, 2.0)
    expected = np.array([[1 - ts * a[0], ts, 0.0], [-ts * a[1], 1.0, ts], [-ts * a[2], 0.0, 1.0]])
    np.testing.assert_array_equal(error_matrix(a, ts), expected)


def test_paper_constants(bound):
    assert bound.rho == pytest.approx(max(abs(np.linalg.eigvals(bound.Phi))))
    assert bound.rho < 1.0
    assert bound.rho < bound.eta
    assert bound.c1 == pytest.approx(3.23, abs=0.01)
    assert bound.c2 == pytest.approx(91.66, abs=0.05)  # the paper prints 91.68 (docs/DECISIONS.md, "The GPIO's Lyapunov matrix W")
    assert bound.phi_0 == pytest.approx(5.33, abs=0.005)
    assert bound.phi_0 == pytest.approx(np.sqrt(bound.c2 / bound.c1), rel=1e-12)
    # r_d = delta phi_0 = 4.26 cm, in metres (docs/DECISIONS.md, "Units: r_d in metres")
    assert bound.r_d_m == pytest.approx(0.0426, abs=1e-4)
    assert bound.r_d_m == pytest.approx(0.008 * bound.phi_0, rel=1e-12)


def test_W_solves_the_scaled_lyapunov_equation(bound):
    A = bound.Phi / bound.eta
    residual = A.T @ bound.W @ A - bound.W + np.eye(3)
    assert np.max(np.abs(residual)) < 1e-9
    np.testing.assert_allclose(bound.W, bound.W.T, atol=0)
    eig = np.linalg.eigvalsh(bound.W)
    assert eig[0] > 0
    assert bound.c1 == pytest.approx(eig[0]) and bound.c2 == pytest.approx(eig[-1])
    # the LMI of the paper: Phi^T W Phi - eta^2 W <= 0
    assert np.max(np.linalg.eigvalsh(bound.Phi.T @ bound.W @ bound.Phi - bound.eta**2 * bound.W)) <= 1e-9


def test_phi_k_decays_geometrically(bound):
    assert bound.phi(0) == pytest.approx(bound.phi_0)
    assert bound.phi(10) == pytest.approx(bound.eta**10 * bound.phi_0)


@pytest.mark.parametrize("alpha", [(100.0, 10.0, 2.0), (5.0, 10.0, -2.0)])
def test_unstable_gains_are_refused(alpha):
    with pytest.raises(ObserverError, match=r"rho\(Phi\)"):
        gpio_bound(GpioGains(alpha=alpha, ts_s=0.04))


def test_eta_below_rho_is_refused(bound):
    with pytest.raises(ObserverError, match="eta"):
        gpio_bound(GpioGains(eta=0.5 * bound.rho))


def test_error_follows_phi_exactly_for_a_polynomial_trajectory(rng, bound):
    """For D_{k+1} = A D_k (a polynomial of order < m in k), E_{k+1} = Phi E_k with E = D - xi."""
    m, ts = 3, PAPER_GAINS.ts_s
    A = shift_matrix(m, ts)
    alpha = np.asarray(PAPER_GAINS.alpha)
    D = rng.normal(size=(m, 3))
    xi = rng.normal(size=(m, 3))
    for _ in range(50):
        E = D - xi
        xi = gpio_step(xi, D[0], alpha, ts)
        D = A @ D
        np.testing.assert_allclose(D - xi, bound.Phi @ E, rtol=0, atol=1e-12)


def test_error_bound_holds_for_random_initial_errors(rng, bound):
    """||E_k|| <= phi_k ||E_0|| = sqrt(c2/c1) eta^k ||E_0|| (paper, eq. `ineq`), for every k and 500 E_0."""
    E0 = rng.normal(size=(3, 500)) * rng.uniform(1e-3, 1.0, size=(3, 500))
    E = E0.copy()
    norm0 = np.linalg.norm(E0, axis=0)
    worst, growth = 0.0, 0.0
    for k in range(300):
        norm_k = np.linalg.norm(E, axis=0)
        worst = max(worst, float(np.max(norm_k / (bound.phi(k) * norm0))))
        growth = max(growth, float(np.max(norm_k / norm0)))
        E = bound.Phi @ E
    assert worst <= 1.0 + 1e-12
    # the factor sqrt(c2/c1) is needed: the error grows transiently before it decays
    assert growth > 1.0


def test_observer_tracks_a_constant_velocity_obstacle():
    ts = PAPER_GAINS.ts_s
    p0, v = np.array([0.60, -0.40, 0.16]), np.array([0.0, 0.145, 0.0])
    obs = GpioObserver(7, 0.0866, PAPER_GAINS)
    assert obs.update(0.0, p0) is None  # the first measurement only starts the observer
    est = None
    for k in range(1, 101):
        est = obs.update(k * ts, p0 + k * ts * v)
    assert isinstance(est, ObstacleEstimate)
    assert est.obstacle_id == 7 and est.radius_m == 0.0866
    assert est.r_d_m == pytest.approx(gpio_bound(PAPER_GAINS).r_d_m)
    assert est.t_s == pytest.approx(101 * ts)  # the estimate is for one step after the last measurement
    assert np.linalg.norm(est.velocity_W - v) < 1e-3
    assert np.linalg.norm(est.position_W - (p0 + est.t_s * v)) < 1e-4


def test_observer_converges_from_a_wrong_start():
    """A 1 cm error in the first measurement gives a 25 cm/s velocity error; the error then decays with rho(Phi)."""
    ts = PAPER_GAINS.ts_s
    p0, v = np.array([0.60, -0.40, 0.16]), np.array([0.02, 0.065, -0.01])
    obs = GpioObserver(0, 0.1, PAPER_GAINS)
    obs.update(0.0, p0 + np.array([0.0, -0.01, 0.0]))
    errors = []
    for k in range(1, 2001):
        est = obs.update(k * ts, p0 + k * ts * v)
        errors.append(np.linalg.norm(est.position_W - (p0 + est.t_s * v)))
    assert errors[0] > 1e-3
    assert errors[-1] < 1e-6
    assert np.linalg.norm(est.velocity_W - v) < 1e-6
    assert np.linalg.norm(est.D[2]) < 1e-6


def test_observer_without_margin_has_zero_r_d():
    obs = GpioObserver(0, 0.1, PAPER_GAINS, use_margin=False)
    obs.update(0.0, np.zeros(3))
    assert obs.update(0.04, np.zeros(3)).r_d_m == 0.0


def test_predict_positions_is_C_A_power_n_D_at_whole_steps(rng):
    m, ts = 3, 0.04
    A = shift_matrix(m, ts)
    for _ in range(20):
        D = rng.normal(size=(m, 3))
        t_est = rng.uniform(-1.0, 1.0)
        n = np.arange(0, 12)
        est = ObstacleEstimate(0, t_est, D, ts, 0.1, 0.0)
        predicted = predict_positions(est, t_est + ts * n)
        expected = np.stack([(np.linalg.matrix_power(A, int(k)) @ D)[0] for k in n])
        np.testing.assert_allclose(predicted, expected, rtol=0, atol=1e-12)


def test_predict_positions_is_linear_in_time_for_a_velocity_estimate(rng):
    D = np.vstack([rng.normal(size=3), rng.normal(size=3), np.zeros(3)])
    est = ObstacleEstimate(0, 2.0, D, 0.04, 0.1, 0.0)
    t = np.array([2.0, 2.013, 2.5, 3.777])
    np.testing.assert_allclose(predict_positions(est, t), D[0] + (t - 2.0)[:, None] * D[1], atol=1e-12)


def test_a_nan_measurement_does_not_poison_the_observer():
    obs = GpioObserver(0, 0.1, PAPER_GAINS)
    obs.update(0.0, np.zeros(3))
    obs.update(0.04, np.zeros(3))
    try:
        obs.update(0.08, np.array([np.nan, 0.0, 0.0]))
    except ObserverError:
        pass
    est = obs.update(0.12, np.zeros(3))
    assert np.all(np.isfinite(est.D))


def test_a_repeated_timestamp_does_not_start_the_observer_with_an_absurd_velocity():
    obs = GpioObserver(0, 0.1, PAPER_GAINS)
    obs.update(0.0, np.zeros(3))
    try:
        obs.update(0.0, np.array([1e-3, 0.0, 0.0]))
    except ObserverError:
        pass
    est = obs.update(0.04, np.zeros(3))
    assert est is None or np.linalg.norm(est.velocity_W) < 1.0
