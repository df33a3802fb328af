"""Tuning against the scenario's disturbance under one set of robustness constraints.

Stated so that the comparison between controllers is fair (issue 8). For each channel
(longitudinal, yaw) and each controller family, on the nominal linear model sampled at
the control period, with the same balancing feedback K:

* **disturbance**: the scenario's theta(t)^T X and delta(t) (scenarios/paper.toml) seen
  as a matched input disturbance. theta(t) X is dominated by theta(t) X_ref on the
  reference trajectory, so each term theta[state, c] = a sin(omega t) becomes an input
  sinusoid of amplitude a |x_nominal[state]| at omega, with x_nominal the state at the
  end of the paper's run (p = 90 m after 90 s at 1 m/s, psi = 45 deg); delta(t) is white
  noise of intensity ``noise_power``.
* **cost**: the steady-state rms of the tracked output (p, psi) under that disturbance,
  sqrt(sum (a_i |T(omega_i)|)^2 / 2 + (P / pi) int_0^(pi/Ts) |T|^2 d omega), T the closed
  loop from the plant input to the output.
* **constraints** (:class:`Constraints`): closed loop stable, sensitivity peak Ms <= 2 at
  the plant input and a delay margin of at least 11 ms (agents/margins.py): two control
  periods, the most the runtime injects in its tests, plus 10 %. The longitudinal LQR
  loop alone has 11.95 ms, so no augmentation of it can ask for much more.
* **free parameters and method**: PID kp, ki, kd in [0, 10^4] (a log grid, then Nelder-Mead on a
  penalised cost from the best feasible grid points); the DOB's observer bandwidth and the L1's adaptation
  gain Gamma (with the paper's filter k fixed), both one-dimensional: the cost falls as
  they grow, so the optimum is where a constraint becomes active (bisection).

``python -m agents.pid_tuning`` re-runs everything (about a minute) and prints the values
stored as the defaults of PIDGains, DOBParams and L1Params; ``tests/test_pid_tuning.py``
checks that the stored values satisfy the constraints and are constrained local optima.
numpy at import; scipy only inside :func:`tune_pid`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from agents.design import CHANNEL_NAMES, SampledChannel, sampled_channels
from agents.dob import DOBParams, dob_channels
from agents.l1 import L1Params, l1_channels
from agents.margins import (
    ChannelController,
    Loop,
    dob_channel,
    l1_channel,
    loop_at_plant_input,
    margins,
    pid_channel,
)
from agents.motion import PIDGains
from model.robot import PAPER_K, PSI, P, RobotParams, linear_model

CONTROL_PERIOD = 0.005
GAIN_MAX = 1e4
# The state at the end of the paper's run: 90 m along the path at 1 m/s, heading 45 deg.
X_NOMINAL = (90.0, 0.0, 1.0, 0.0, math.pi / 4, 0.0)
# The paper's theta(t) as (state, channel, amplitude, omega rad/s) and delta(t)'s noise power
# per channel, (N m)^2 s: scenarios/paper.toml (tests check they equal plant.uncertainty's).
PAPER_THETA_TERMS = ((P, 0, 0.1, math.pi / 2), (PSI, 1, 0.5, math.pi / 4))
PAPER_NOISE_POWER = (1e-4, 1e-4)

# Results of ``python -m agents.pid_tuning`` (paper's model, K and scenario); the defaults
# of PIDGains, DOBParams and L1Params.gamma repeat them.
TUNED = PIDGains()
TUNED_DOB = DOBParams()
TUNED_L1_GAMMA = L1Params().gamma


@dataclass(frozen=True)
class Constraints:
    ms_max: float = 2.0
    delay_margin_min: float = 0.011  # s


@dataclass(frozen=True)
class Disturbance:
    """A channel's input disturbance: sinusoids (amplitude N m, omega rad/s) and white noise."""

    sinusoids: tuple[tuple[float, float], ...]
    noise_power: float  # (N m)^2 s


def disturbances(
    theta_terms=PAPER_THETA_TERMS, noise_power=PAPER_NOISE_POWER, x_nominal=X_NOMINAL
) -> tuple[Disturbance, Disturbance]:
    """Each channel's input disturbance from theta(t)'s terms (state, channel, amplitude,
    omega) and delta(t)'s noise power (module docstring)."""
    out = []
    for c in range(2):
        sines = tuple(
            (abs(amp * x_nominal[state]), omega)
            for state, channel, amp, omega in theta_terms
            if channel == c
        )
        out.append(Disturbance(sines, float(noise_power[c])))
    lon, yaw = out
    return lon, yaw


def output_response(loop: Loop, output: int, omega: np.ndarray) -> np.ndarray:
    """T(e^(j omega Ts)): from an input disturbance to plant state ``output``, loop closed."""
    z = np.exp(1j * np.asarray(omega, dtype=float) * loop.Ts)
    Acl = loop.A - np.outer(loop.b, loop.c)
    M = z[:, None, None] * np.eye(len(Acl)) - Acl
    rhs = np.broadcast_to(loop.b.astype(complex), (len(z), len(loop.b)))[..., None]
    return np.linalg.solve(M, rhs)[:, output, 0]


def rms_output(loop: Loop, output: int, dist: Disturbance, points: int = 400) -> float:
    """The cost: steady-state rms of the output under the disturbance (module docstring)."""
    var = 0.0
    for a, omega in dist.sinusoids:
        var += 0.5 * (a * abs(output_response(loop, output, np.array([omega]))[0])) ** 2
    if dist.noise_power:
        w = np.linspace(0.0, math.pi / loop.Ts, points)
        T2 = np.abs(output_response(loop, output, w)) ** 2
        var += dist.noise_power / math.pi * float(np.sum(0.5 * (T2[1:] + T2[:-1]) * np.diff(w)))
    return math.sqrt(var)


@dataclass(frozen=True)
class Evaluation:
    cost: float  # m or rad
    ms: float | None
    delay_margin_s: float  # inf: no crossover
    feasible: bool


def evaluate(
    ch: SampledChannel, ctrl: ChannelController, dist: Disturbance, cons: Constraints
) -> Evaluation:
    """Cost and constraints of one controller channel."""
    loop = loop_at_plant_input(ch, ctrl)
    m = margins(loop)
    if not m["stable"]:
        return Evaluation(math.inf, None, 0.0, False)
    dm = math.inf if m["delay_margin_s"] is None else m["delay_margin_s"]
    ok = m["ms"] <= cons.ms_max and dm >= cons.delay_margin_min
    return Evaluation(rms_output(loop, ch.tracked, dist), m["ms"], dm, ok)


def _penalised(ev: Evaluation, cons: Constraints) -> float:
    """The cost, raised steeply with the constraint violation (exterior penalty)."""
    if ev.ms is None or not math.isfinite(ev.cost):
        return 1e6
    violation = max(0.0, ev.ms - cons.ms_max) + max(
        0.0, (cons.delay_margin_min - ev.delay_margin_s) / cons.delay_margin_min
    )
    return ev.cost * (1.0 + 1e3 * violation) + violation


class Problem:
    """The paper's model and K, sampled; the disturbance and the constraints."""

    def __init__(
        self,
        dist: tuple[Disturbance, Disturbance] | None = None,
        cons: Constraints = Constraints(),
        K: np.ndarray = PAPER_K,
        Ts: float = CONTROL_PERIOD,
        wheel_torque_max: float = RobotParams().wheel_torque_max,
    ):
        self.A, self.B = linear_model()
        self.K, self.Ts, self.cons = K, Ts, cons
        self.torque = wheel_torque_max
        self.channels = sampled_channels(self.A, self.B, K, Ts)
        self.dist = disturbances() if dist is None else dist

    def pid(self, c: int, gains) -> Evaluation:
        kp, ki, kd = (float(g) for g in gains)
        ch = self.channels[c]
        return evaluate(ch, pid_channel(ch, kp, ki, kd, self.Ts), self.dist[c], self.cons)

    def dob(self, c: int, bandwidth: float) -> Evaluation:
        bw = [1.0, 1.0]
        bw[c] = float(bandwidth)
        d = dob_channels(self.A, self.B, self.K, self.Ts, DOBParams((bw[0], bw[1])), self.torque)[c]
        return evaluate(d.ch, dob_channel(d), self.dist[c], self.cons)

    def l1(self, c: int, gamma: float, params: L1Params | None = None) -> Evaluation:
        params = L1Params() if params is None else params
        g = list(params.gamma)
        g[c] = float(gamma)
        p = replace(params, gamma=(g[0], g[1]))
        d = l1_channels(self.A, self.B, self.K, self.Ts, p, self.torque)[c]
        return evaluate(d.ch, l1_channel(d), self.dist[c], self.cons)


def tune_pid(problem: Problem, c: int, polish: int = 10) -> tuple[float, float, float]:
    """kp, ki, kd minimising the cost under the constraints.

    A log grid over the box (the landscape has several local optima), then Nelder-Mead
    on the penalised cost from the ``polish`` best feasible grid points, each result
    pulled back onto the feasible set along the segment to its start (bisection). The
    best feasible point wins.
    """
    from scipy.optimize import minimize  # offline tool: a robot process never imports this

    def ev(g) -> Evaluation:
        return problem.pid(c, np.clip(np.asarray(g, dtype=float), 0.0, GAIN_MAX))

    kp = np.concatenate([[0.0], np.geomspace(0.1, GAIN_MAX, 13)])
    ki = np.concatenate([[0.0], np.geomspace(0.01, GAIN_MAX, 13)])
    kd = np.concatenate([[0.0], np.geomspace(0.05, 50.0, 10)])
    grid = []
    for g in itertools.product(kp, ki, kd):
        e = ev(g)
        if e.feasible:
            grid.append((e.cost, np.array(g)))
    grid.sort(key=lambda item: item[0])
    best, best_cost = None, math.inf
    for _, start in grid[:polish]:
        res = minimize(
            lambda g: _penalised(ev(g), problem.cons),
            start,
            method="Nelder-Mead",
            options={"xatol": 1e-6, "fatol": 1e-12, "maxiter": 4000, "adaptive": True},
        )
        x = np.clip(res.x, 0.0, GAIN_MAX)
        if not ev(x).feasible:  # pull back towards the feasible start
            lo, hi = 0.0, 1.0  # fraction of the way from x back to start
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if ev(x + mid * (start - x)).feasible:
                    hi = mid
                else:
                    lo = mid
            x = x + hi * (start - x)
        e = ev(x)
        if e.feasible and e.cost < best_cost:
            best, best_cost = x, e.cost
    if best is None:
        raise ValueError(f"channel {c}: no feasible PID gains on the grid")
    kp_best, ki_best, kd_best = (float(v) for v in best)
    return kp_best, ki_best, kd_best


def largest_feasible(evaluate_at, lo: float, hi: float, rel_tol: float = 1e-4) -> float:
    """The largest x in [lo, hi] with evaluate_at(x) feasible, feasibility monotone in x."""
    if not evaluate_at(lo).feasible:
        raise ValueError(f"no feasible value at the lower bound {lo}")
    if evaluate_at(hi).feasible:
        return hi
    while hi - lo > rel_tol * hi:
        mid = math.sqrt(lo * hi)
        if evaluate_at(mid).feasible:
            lo = mid
        else:
            hi = mid
    return lo


def tune_dob(problem: Problem, c: int) -> float:
    return largest_feasible(lambda w: problem.dob(c, w), 1.0, 130.0)


def tune_l1_gamma(problem: Problem, c: int) -> float:
    return largest_feasible(lambda g: problem.l1(c, g), 10.0, 1e5)


def _row(name: str, ev: Evaluation) -> str:
    dm = ev.delay_margin_s * 1e3
    ms = ev.ms if ev.ms is not None else math.nan
    return f"    {name:<34} cost {ev.cost:.5f}  Ms {ms:.3f}  DM {dm:.2f} ms  ok {ev.feasible}"


def main() -> None:
    problem = Problem()
    pid, dob, gamma = [], [], []
    for c in range(2):
        print(f"{CHANNEL_NAMES[c]}: disturbance {problem.dist[c]}")
        print(_row("LQR alone", problem.pid(c, (0.0, 0.0, 0.0))))
        g = tune_pid(problem, c)
        pid.append(g)
        print(_row(f"PID kp {g[0]:.4g} ki {g[1]:.4g} kd {g[2]:.4g}", problem.pid(c, g)))
        w = tune_dob(problem, c)
        dob.append(w)
        print(_row(f"DOB bandwidth {w:.4g} rad/s", problem.dob(c, w)))
        gm = tune_l1_gamma(problem, c)
        gamma.append(gm)
        print(_row(f"L1 k {L1Params().k[c]:g} gamma {gm:.4g}", problem.l1(c, gm)))
    r = [stored_pid(problem, c, g) for c, g in enumerate(pid)]
    bw = [math.floor(w * 10) / 10 for w in dob]  # rounded down: the largest feasible values
    gms = [float(math.floor(g)) for g in gamma]
    print(
        f"PIDGains(kp=({r[0][0]}, {r[1][0]}), ki=({r[0][1]}, {r[1][1]}), kd=({r[0][2]}, {r[1][2]}))"
    )
    print(f"DOBParams(bandwidth=({bw[0]}, {bw[1]}))")
    print(f"L1Params(gamma=({gms[0]}, {gms[1]}))")


def stored_pid(problem: Problem, c: int, gains, digits: int = 4) -> list[float]:
    """The gains rounded to ``digits`` significant digits, each up or down, whichever
    feasible combination costs least (the optimum sits on a constraint)."""
    best: tuple[float, list[float]] | None = None
    while best is None:
        if digits > 15:
            raise ValueError(f"channel {c}: the gains {gains} are not feasible")
        options: list[tuple[float, ...]] = []
        for g in gains:
            if g == 0.0:
                options.append((0.0,))
                continue
            scale = 10.0 ** (math.floor(math.log10(abs(g))) - digits + 1)
            options.append((math.floor(g / scale) * scale, math.ceil(g / scale) * scale))
        for combo in itertools.product(*options):
            rounded = [float(f"{v:.{digits + 2}g}") for v in combo]
            ev = problem.pid(c, rounded)
            if ev.feasible and (best is None or ev.cost < best[0]):
                best = (ev.cost, rounded)
        digits += 1
    return best[1]


if __name__ == "__main__":
    main()
