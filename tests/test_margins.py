"""Margins: the linearised controllers are the running ones, and python-control agrees."""

import math

import control
import numpy as np
import pytest

from agents.design import sampled_channels
from agents.margins import (
    controller_channels,
    design_report,
    l1_reference_margins,
    loop_at_plant_input,
    margins,
)
from agents.motion import CONTROLLERS, MotionSpec, make_controller
from model.robot import PAPER_K, linear_model

A, B = linear_model()
TS = 0.005
SPEC = MotionSpec("l1", A, B, PAPER_K, TS)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_linearised_channels_reproduce_the_running_controller(name):
    """Small random tracking errors: the float step and the state space give the same v."""
    ctrl = make_controller(MotionSpec(name, A, B, PAPER_K, TS))
    per_channel = controller_channels(SPEC)[name]
    rng = np.random.default_rng(3)
    amplitude = 1e-5
    xs = amplitude * rng.standard_normal((400, 6))
    # The PID's reference model starts where the robot is; started at rest with X_ref = 0 it
    # stays 0, which is the loop's linearisation (the model does not depend on X).
    ctrl.reset(xs[0].tolist() if name != "pid" else [0.0] * 6)
    got = np.array([ctrl.step(x.tolist(), [0.0] * 6) for x in xs])
    for c, (ch, lin) in enumerate(per_channel):
        s = np.zeros(len(lin.F))
        if name in ("l1", "dob"):  # reset: the predictor starts at the measured state
            s[: ch.n] = xs[0, list(ch.states)]
        want = []
        for x in xs:
            e = x[list(ch.states)]
            want.append(lin.H @ s + lin.J @ e)
            s = lin.F @ s + lin.G @ e
        # Second-order terms (theta_hat^T e) are ~amplitude^2.
        np.testing.assert_allclose(got[:, c], want, rtol=1e-6, atol=1e-12 + 1e-6 * amplitude)


def _python_control_margins(loop):
    """Ms and the delay margin from control.stability_margins, its crossovers checked.

    The polynomial method reports spurious crossovers near the plant's double pole at z = 1
    (where |L| is 2-10): only those where python-control's own frequency response has
    |L| = 1 count. When it finds no sensitivity peak (the 10-state L1 loop), Ms is taken
    from python-control's frequency response on a dense grid.
    """
    sys_ = control.ss(loop.A, loop.b[:, None], loop.c[None, :], 0, loop.Ts)
    _, pm, sm, _, wgc, _ = control.stability_margins(sys_, returnall=True)
    real = [(p, w) for p, w in zip(pm, wgc) if abs(abs(sys_(np.exp(1j * w * loop.Ts))) - 1) < 1e-4]
    dm = min(math.radians(p % 360.0) / w for p, w in real)
    if np.size(sm):
        ms = 1.0 / float(np.min(sm))
    else:
        w = np.geomspace(1e-2, math.pi / loop.Ts * 0.9999, 3000)
        S = 1.0 / np.abs(1.0 + control.frequency_response(sys_, w).complex.ravel())
        i = int(np.argmax(S))
        fine = np.linspace(w[max(i - 1, 0)], w[min(i + 1, len(w) - 1)], 2000)
        ms = float(np.max(1.0 / np.abs(1.0 + control.frequency_response(sys_, fine).complex)))
    return ms, dm


@pytest.mark.parametrize("channel", [0, 1])
def test_the_summarys_lqr_margins_match_python_control(channel):
    ch = sampled_channels(A, B, PAPER_K, TS)[channel]
    # python-control builds the loop itself: its own ZOH of the plant, the static gain K.
    Pd = control.c2d(control.ss(ch.A, ch.b[:, None], np.eye(ch.n), 0), TS, "zoh")
    L = control.ss(Pd.A, Pd.B, ch.K[None, :], 0, TS)
    _, pm, sm, _, wgc, _ = control.stability_margins(L, returnall=True)
    ok = [(p, w) for p, w in zip(pm, wgc) if abs(abs(L(np.exp(1j * w * TS))) - 1) < 1e-6]
    dm_pc = min(math.radians(p % 360.0) / w for p, w in ok)
    ms_pc = 1.0 / float(np.min(sm))
    ours = design_report(SPEC)["margins"]["lqr"][("longitudinal", "yaw")[channel]]
    assert ours["ms"] == pytest.approx(ms_pc, rel=1e-6)
    assert ours["delay_margin_s"] == pytest.approx(dm_pc, rel=1e-6)
    # The figures of the paper's K: 1.358 / 11.95 ms (longitudinal), 1.192 / 21.75 ms (yaw).
    assert ours["ms"] == pytest.approx((1.3577, 1.1916)[channel], abs=1e-4)
    assert ours["delay_margin_s"] == pytest.approx((0.011946, 0.021747)[channel], abs=1e-6)


@pytest.mark.parametrize("name", ["pid", "dob", "l1"])
def test_other_margins_match_python_control_on_the_same_loop(name):
    for ch, lin in controller_channels(SPEC)[name]:
        loop = loop_at_plant_input(ch, lin)
        ours = margins(loop)
        ms_pc, dm_pc = _python_control_margins(loop)
        assert ours["ms"] == pytest.approx(ms_pc, rel=1e-4)
        assert ours["delay_margin_s"] == pytest.approx(dm_pc, rel=1e-4)


def _radius_with_delay(loop, d: int) -> float:
    """Spectral radius of the loop closed through d samples of delay."""
    n = len(loop.A)
    M = np.zeros((n + d, n + d))
    M[:n, :n] = loop.A
    if d == 0:
        M[:n, :n] -= np.outer(loop.b, loop.c)
    else:
        M[:n, n + d - 1] = loop.b
        M[n, :n] = -loop.c
        for j in range(1, d):
            M[n + j, n + j - 1] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(M))))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_the_delay_margin_is_where_the_delayed_loop_goes_unstable(name):
    for ch, lin in controller_channels(SPEC)[name]:
        loop = loop_at_plant_input(ch, lin)
        dm = margins(loop)["delay_margin_s"]
        below = int(dm / TS)
        assert _radius_with_delay(loop, below) < 1.0
        assert _radius_with_delay(loop, below + 1) > 1.0


def test_l1_reference_system_margins_match_python_control():
    """The continuous L1 reference loop ((s + k) / s) K (sI - A)^-1 b + k / s."""
    ref = l1_reference_margins(SPEC)
    for c, ch in enumerate(sampled_channels(A, B, PAPER_K, TS)):
        k = SPEC.l1.k[c]
        KP = control.ss(ch.A, ch.b[:, None], ch.K[None, :], 0)
        s = control.tf("s")
        L = control.minreal((s + k) / s * control.ss2tf(KP) + k / s, verbose=False)
        _, pm, _, _, wgc, _ = control.stability_margins(L, returnall=True)
        ok = [(p, w) for p, w in zip(pm, wgc) if abs(abs(L(1j * w)) - 1) < 1e-6]
        dm = min(math.radians(p % 360.0) / w for p, w in ok)
        assert ref[("longitudinal", "yaw")[c]]["delay_margin_s"] == pytest.approx(dm, rel=1e-5)
