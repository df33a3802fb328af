"""L1 adaptive control (eq. 10-11): projection, nominal behaviour, convergence, delay, soundness."""

import math

import numpy as np
import pytest
from closed_loop import LinearPlant, cruise, one_robot, simulate, steady_rms

from agents.design import sampled_channels
from agents.l1 import APPLIED, L1Controller, L1Params, projection
from model.robot import PAPER_K, linear_model
from plant.uncertainty import PAPER_THETA, ThetaTerm, Uncertainty

A, B = linear_model()
TS = 0.005
TORQUE = 15.0

# CHECKS.md: unit steps of the nominal L1 loop at t = 1..4 s (position p, heading psi).
STEP_P = (0.17165, 0.60456, 0.86367, 0.96068)
STEP_PSI = (0.26072, 0.45780, 0.60234, 0.70835)


class ReferenceL1:
    """The L1 law of agents/l1.py's docstring written plainly in numpy, any channel size.

    An independent implementation: the controller's unrolled float code must agree with it.
    """

    def __init__(self, params: L1Params, wheel_torque_max: float = TORQUE):
        self.p = params
        self.torque = wheel_torque_max
        self.ch = sampled_channels(A, B, PAPER_K, TS)
        self.reset(np.zeros(6))

    def reset(self, X):
        X = np.asarray(X, dtype=float)
        self.x_hat = [X[list(c.states)].copy() for c in self.ch]
        self.w, self.sigma, self.u = [1.0, 1.0], [0.0, 0.0], [0.0, 0.0]
        self.theta = [np.zeros(c.n) for c in self.ch]
        self.phi = [None, None]

    def _proj_step(self, value, step, centre, bound):
        c = np.atleast_1d(value - centre).astype(float)
        y = np.atleast_1d(step).astype(float)
        eps = self.p.eps
        f = ((eps + 1) * c @ c - bound**2) / (eps * bound**2)
        if f > 0 and c @ y > 0:
            y = y - c * (c @ y) * f / (c @ c)
        new = c + y
        norm = np.linalg.norm(new)
        if norm > bound:
            new = new * bound / norm
        return centre + (new if np.ndim(value) else new[0])

    def step(self, X, R):
        X, R = np.asarray(X, dtype=float), np.asarray(R, dtype=float)
        want, saved = [], []
        v_max = 2 * self.torque
        for c, ch in enumerate(self.ch):
            x, r = X[list(ch.states)], R[list(ch.states)]
            g = self.p.gamma[c] * TS
            if self.phi[c] is not None:
                v_prev, e_prev = self.phi[c]
                err = (self.x_hat[c] - x) @ ch.Pb
                g_w = g if self.p.adapt_w else 0.0
                s = err / (1 + ch.beta * (g_w * (v_prev / v_max) ** 2 + g * (e_prev @ e_prev + 1)))
                if self.p.adapt_w:
                    lo, hi = self.p.w_bounds
                    self.w[c] = self._proj_step(
                        self.w[c], -g_w * v_prev / v_max * s, (lo + hi) / 2, (hi - lo) / 2
                    )
                sigma_max = v_max if self.p.sigma_max is None else self.p.sigma_max
                self.sigma[c] = self._proj_step(self.sigma[c], -g * s, 0.0, sigma_max)
                self.theta[c] = self._proj_step(
                    self.theta[c], -g * e_prev * s, np.zeros(ch.n), self.p.theta_max
                )
            e = x - r
            v_lqr = -ch.K @ e
            w = self.w[c]
            rest = (w - 1) * v_lqr + self.theta[c] @ e + self.sigma[c]
            target = -rest / w
            u = target + (self.u[c] - target) * math.exp(-self.p.k[c] * w * TS)
            want.append(v_lqr + u)
            saved.append((x, r, e, v_lqr, u))
        v0, v1 = want
        lim = 2 * self.torque
        v0 = min(max(v0, -lim), lim)
        v1 = min(max(v1, -(lim - abs(v0))), lim - abs(v0))
        for c, (ch, v) in enumerate(zip(self.ch, (v0, v1))):
            x, r, e, v_lqr, u = saved[c]
            u = v - v_lqr if v != want[c] else u
            self.u[c] = u
            eta = (self.w[c] - 1) * v + self.theta[c] @ e + self.sigma[c]
            self.x_hat[c] = ch.Ad @ self.x_hat[c] + ch.Gd * (ch.K @ r + u + eta)
            self.phi[c] = (v, e)
        return v0, v1


def test_projection_keeps_estimates_inside_the_bound():
    rng = np.random.default_rng(1)
    theta = np.zeros(3)
    for _ in range(2000):
        y = rng.normal(scale=5.0, size=3)
        theta = theta + 0.05 * projection(theta, y, 0.6, 0.1)
        theta = theta * min(1.0, 0.6 / max(np.linalg.norm(theta), 1e-12))
        assert np.linalg.norm(theta) <= 0.6 + 1e-12
    inner = np.array([0.1, 0.0, 0.0])
    y = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(projection(inner, y, 0.6), y)  # f < 0: untouched
    edge = np.array([0.6, 0.0, 0.0])  # f = 1: the outward part is removed
    assert projection(edge, np.array([1.0, 1.0, 0.0]), 0.6)[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(
        projection(edge, np.array([-1.0, 1.0, 0.0]), 0.6), [-1.0, 1.0, 0.0]
    )


@pytest.mark.parametrize("adapt_w", [False, True])
def test_the_float_code_equals_a_plain_numpy_implementation(adapt_w):
    """Closed loop with the paper's theta(t), noise and torque saturation: both agree."""
    params = L1Params(adapt_w=adapt_w, theta_max=0.05)
    torque = 3.0  # low enough for the cruise to saturate now and then
    fast, ref = L1Controller(A, B, PAPER_K, TS, params, torque), ReferenceL1(params, torque)
    unc = Uncertainty(theta=PAPER_THETA, noise_power=(1e-3, 1e-3), delta_bias=(3.0, -1.0))
    run = simulate(fast, LinearPlant(unc), 5.0, cruise, delay=1)
    ref.reset(run["X"][0])
    saturated = 0
    for X, R, v in zip(run["X"], run["X_ref"], run["v"]):
        want = ref.step(X, R)
        np.testing.assert_allclose(want, v, rtol=1e-9, atol=1e-9)
        saturated += abs(abs(v[0]) + abs(v[1]) - 2 * torque) < 1e-9
    assert saturated > 0  # the limit was exercised


def test_estimates_stay_inside_their_projection_bounds():
    """Disturbances far outside every set: each estimate reaches its bound and stays within."""
    params = L1Params(adapt_w=True, w_bounds=(0.8, 1.2), theta_max=0.05, sigma_max=3.0)
    unc = Uncertainty(
        w=(0.6, 1.4),
        theta=(ThetaTerm(state=4, channel=1, amplitude=2.0, omega=0.0, phase=math.pi / 2),),
        delta_bias=(8.0, -2.0),
    )
    ctrl = L1Controller(A, B, PAPER_K, TS, params, TORQUE)
    run = simulate(ctrl, one_robot(unc), 6.0, cruise)
    tel = run["telemetry"]
    cols = ctrl.columns
    w = tel[:, [cols.index("w_hat_0"), cols.index("w_hat_1")]]
    sigma = tel[:, [cols.index("sigma_hat_0"), cols.index("sigma_hat_1")]]
    theta0 = tel[:, [cols.index(f"theta_hat_0_{i}") for i in range(4)]]
    theta1 = tel[:, [cols.index(f"theta_hat_1_{i}") for i in (4, 5)]]
    assert np.all((w >= 0.8 - 1e-12) & (w <= 1.2 + 1e-12))
    assert np.all(np.abs(sigma) <= 3.0 + 1e-12)
    assert np.all(np.linalg.norm(theta0, axis=1) <= 0.05 + 1e-12)
    assert np.all(np.linalg.norm(theta1, axis=1) <= 0.05 + 1e-12)
    assert np.abs(sigma).max() > 3.0 - 1e-6  # the bound was reached
    assert np.abs(w - 1.0).max() > 0.2 - 1e-6


def test_nominal_predictor_error_stays_zero_and_matches_the_step_oracle():
    """No uncertainty: x_tilde = 0, the estimates stay nominal, the command is the LQR's.

    In tracking-error coordinates the reference enters through K directly rather than
    through C(s), so the unit steps are the LQR's: within the filter's lag (1/k ~ 10 ms)
    of the CHECKS.md L1 oracle.
    """
    ctrl = L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE)
    ref = [1.0, 0, 0, 0, 1.0, 0]
    run = simulate(ctrl, one_robot(), 5.0, lambda t: ref)
    tel = run["telemetry"]
    assert np.abs(tel[:, 0:6]).max() < 1e-9  # x_tilde
    assert np.abs(tel[:, 8:16]).max() < 1e-9  # theta_hat, sigma_hat
    lqr = PAPER_K @ (np.array(ref)[None] - run["X"]).T
    np.testing.assert_allclose(run["v"].T, lqr, atol=1e-9)
    at = {round(t, 6): X for t, X in zip(run["t"], run["X"])}
    for t, p, psi in zip((1, 2, 3, 4), STEP_P, STEP_PSI):
        assert at[t][0] == pytest.approx(p, abs=0.01)
        assert at[t][4] == pytest.approx(psi, abs=0.01)


def test_estimates_converge_on_constant_unknowns():
    """Constant theta (on psi) and delta: the lumped estimate converges to the true one.

    What the control law cancels is eta_hat = (w_hat - 1) v + theta_hat^T e + sigma_hat; it
    converges to the true matched uncertainty theta^T x + delta and x_tilde vanishes.
    """
    theta_psi, bias = 0.3, np.array([0.4, -0.2])
    unc = Uncertainty(
        theta=(ThetaTerm(state=4, channel=1, amplitude=theta_psi, omega=0.0, phase=np.pi / 2),),
        delta_bias=tuple(bias),
    )
    ctrl = L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE)

    def reference(t):
        return [0.0, 0, 0, 0, 1.0 + 0.5 * np.sin(1.3 * t), 0.65 * np.cos(1.3 * t)]

    run = simulate(ctrl, one_robot(unc), 20.0, reference)
    tel, cols = run["telemetry"], ctrl.columns
    e = run["X"] - run["X_ref"]
    theta = [tel[:, cols.index(f"theta_hat_0_{i}")] for i in range(4)]
    est0 = tel[:, cols.index("sigma_hat_0")] + sum(th * e[:, i] for i, th in enumerate(theta))
    est1 = (
        tel[:, cols.index("sigma_hat_1")]
        + tel[:, cols.index("theta_hat_1_4")] * e[:, 4]
        + tel[:, cols.index("theta_hat_1_5")] * e[:, 5]
    )
    err = np.abs(np.stack([est0 - bias[0], est1 - (theta_psi * run["X"][:, 4] + bias[1])]))
    late = run["t"] > 10.0
    assert err[:, 0].max() > 0.3  # it starts wrong ...
    assert err[:, late].max() < 0.02  # ... and ends right
    assert np.abs(tel[late, 0:6]).max() < 1e-3


def test_gamma_sets_the_adaptation_rate():
    """The estimate of a constant bias converges faster with a larger Gamma (issue 8: the
    shipped law's normalised step cancelled Gamma; with small regressors it does not)."""
    times = []
    for gamma in (500.0, 5000.0):
        ctrl = L1Controller(A, B, PAPER_K, TS, L1Params(gamma=gamma), TORQUE)
        run = simulate(ctrl, one_robot(Uncertainty(delta_bias=(2.0, 0.5))), 2.0, lambda t: [0] * 6)
        sigma = run["telemetry"][:, ctrl.columns.index("sigma_hat_0")]
        times.append(run["t"][np.argmax(np.abs(sigma - 2.0) < 0.2)])
    assert times[1] < 0.5 * times[0]


def test_one_and_two_periods_of_actuation_delay():
    """The paper's theta(t) on a 30 s cruise: one period of delay keeps the steady tracking
    error within 3x of the delay-free one, two periods keep the robot upright."""
    unc = Uncertainty(theta=PAPER_THETA, noise_power=(1e-4, 1e-4))
    runs = {}
    for delay in (0, 1, 2):
        ctrl = L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE)
        runs[delay] = simulate(ctrl, LinearPlant(unc), 30.0, cruise, delay=delay)
    rms = {d: steady_rms(r, 10.0) for d, r in runs.items()}
    tilt = {d: np.degrees(np.abs(r["X"][:, 1]).max()) for d, r in runs.items()}
    assert rms[0] < 0.05
    assert rms[1] < 3.0 * rms[0]
    assert tilt[1] < 35.0 and tilt[2] < 35.0
    assert rms[2] < 0.1
    # An L1 at the paper's Gamma with w_hat adapting drifts under two periods (docs/model.md).
    drifting = L1Controller(A, B, PAPER_K, TS, L1Params(gamma=5000.0, adapt_w=True), TORQUE)
    run = simulate(drifting, LinearPlant(unc), 30.0, cruise, delay=2)
    w = run["telemetry"][:, drifting.columns.index("w_hat_0")]
    assert w.min() < 0.8


def test_learning_the_applied_command_keeps_the_robot_upright_under_longer_delays():
    """Three to five periods of actuation delay (15-25 ms): an L1 told nothing of it tilts
    to 15-22 deg and tracks 0.6-0.7 m off; told the torques applied over each period
    (the plant's report), its predictor and filter run on what drove the robot. Within the
    11 ms it is designed for ("auto") the report changes nothing."""
    unc = Uncertainty(theta=PAPER_THETA, noise_power=(1e-4, 1e-4))
    runs = {report: simulate(L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE), LinearPlant(unc),
                             10.0, cruise, delay=2, report=report) for report in (False, True)}  # fmt: skip
    assert np.array_equal(runs[False]["X"], runs[True]["X"])
    for delay in (3, 5):
        runs = {}
        for report in (False, True):
            ctrl = L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE)
            runs[report] = simulate(ctrl, LinearPlant(unc), 30.0, cruise, delay=delay,
                                    report=report)  # fmt: skip
        rms = {k: steady_rms(r, 10.0) for k, r in runs.items()}
        tilt = {k: np.degrees(np.abs(r["X"][:, 1]).max()) for k, r in runs.items()}
        assert rms[False] > 0.3 and tilt[False] > 12.0, delay
        assert rms[True] < 0.05 and tilt[True] < 6.0, delay


def test_recommit_is_the_commit_of_the_applied_command():
    """correct(v): each channel's last commit made again with v, as if v had been sent."""
    X, R = [0.1, 0.02, 0.3, -0.1, 0.2, 0.05], [0.0, 0.0, 0.5, 0.0, 0.3, 0.0]
    told, direct = (L1Controller(A, B, PAPER_K, TS, L1Params(), TORQUE) for _ in range(2))
    for c in (told, direct):
        c.reset(X)
        c.step(X, R)
    told.step(X, R)
    told.correct((1.5, -0.5), math.inf)
    for lo_ya in ("_long", "_yaw"):
        ch = getattr(direct, lo_ya)
        ch.command(X, R)
        ch.commit(1.5 if lo_ya == "_long" else -0.5)
    for a, b in ((told._long, direct._long), (told._yaw, direct._yaw)):
        for name in ("x_hat", "u", "phi_v", "theta", "sigma"):
            assert getattr(a, name) == getattr(b, name), name


def test_applied_chooses_what_the_report_changes():
    """l1.applied: "filter" re-commits (predictor and filter state), "predictor" re-runs the
    prediction only, "none" ignores the report; anything else is refused."""
    X, R = [0.1, 0.02, 0.3, -0.1, 0.2, 0.05], [0.0, 0.0, 0.5, 0.0, 0.3, 0.0]
    after = {}
    for told in ("filter", "predictor", "none"):
        c = L1Controller(A, B, PAPER_K, TS, L1Params(applied=told), TORQUE)
        c.reset(X)
        c.step(X, R)
        before = (c._long.x_hat, c._long.u)
        c.correct((1.5, -0.5), math.inf)
        after[told] = (c._long.x_hat, c._long.u)
        if told == "none":
            assert after[told] == before
    assert after["filter"][0] == after["predictor"][0] != after["none"][0]  # the same prediction
    assert after["predictor"][1] == after["none"][1] != after["filter"][1]  # the filter's state
    for lag_s, margin, like in ((0.010, 0.011, "none"), (0.015, 0.011, "filter"),
                                (math.inf, 0.011, "filter"), (0.015, 0.02, "none")):  # fmt: skip
        c = L1Controller(A, B, PAPER_K, TS, L1Params(applied="auto", lag_margin_s=margin), TORQUE)
        c.reset(X)
        c.step(X, R)
        c.correct((1.5, -0.5), lag_s)
        assert (c._long.x_hat, c._long.u) == after[like], lag_s  # beyond the margin: the filter's
    with pytest.raises(ValueError, match="applied"):
        L1Params(applied="always")
    assert set(APPLIED) == {"auto", "filter", "predictor", "none"}


@pytest.mark.parametrize("Ts", [0.001, 0.005, 0.01])
def test_adaptation_is_sound_at_the_control_period(Ts):
    """The paper's sinusoidal theta: bounded, small tracking error at 1, 5 and 10 ms.

    Forward Euler with the paper's Gamma diverges at these periods (CHECKS.md); the
    implicit step does not.
    """
    ctrl = L1Controller(A, B, PAPER_K, Ts, L1Params(), TORQUE)
    plant = LinearPlant(Uncertainty(theta=PAPER_THETA), Ts=Ts)
    run = simulate(ctrl, plant, 16.0, lambda t: [5.0, 0, 0, 0, 1.0, 0])
    late = run["X"][run["t"] > 12.0]
    assert np.all(np.isfinite(late))
    assert np.abs(late[:, 0] - 5.0).max() < 0.05
    assert np.abs(late[:, 4] - 1.0).max() < 0.05
