"""The plant's telemetry batches (formation/telemetry.py): one append a tick, the same batches as
rows added stream by stream; detection onsets and their distances; the link rows' delay quantiles."""

from __future__ import annotations

from array import array

import numpy as np
import pytest

from bus.faults import delay_quantiles
from bus.messages import Detected, Telemetry
from formation import telemetry as tm
from plant.interface import Observation, WorldStats


def _observation(tick: int, n: int, rng: np.random.Generator) -> Observation:
    states = rng.normal(size=(n, 8))
    return Observation(tick, tick * 0.005, states, rng.random(n) < 0.3,
                       [np.zeros((0, 5))] * n, rng.random(n) < 0.2, rows=states.tolist())  # fmt: skip


def _row_by_row(observations, torques, minima, batch: int) -> list[Telemetry]:
    """The plant's streams as a Stream.add per robot and tick (how the rows are defined)."""
    out: list[Telemetry] = []
    tel = tm.Telemetrist("plant", out.append, batch)
    for obs, tq, (a, b, c) in zip(observations, torques, minima, strict=True):
        streams = [tel.stream(f"robot/{i}", tm.ROBOT_COLUMNS) for i in range(len(obs.states))]
        for i, s in enumerate(streams):
            s.add(obs.tick, obs.t, [*obs.states[i], *tq[i], float(obs.fallen[i]),
                                    float(obs.firmware[i])])  # fmt: skip
        tel.stream("world", tm.WORLD_COLUMNS).add(obs.tick, obs.t, [a, b, c])
    tel.flush()
    return out


def test_plant_rows_make_the_batches_of_rows_added_one_by_one() -> None:
    rng = np.random.default_rng(3)
    n, ticks, batch = 4, 23, 10  # two whole batches and a part one, flushed at the end
    observations = [_observation(k, n, rng) for k in range(ticks)]
    torques = [[(float(a), float(b)) for a, b in rng.normal(size=(n, 2))] for _ in range(ticks)]
    minima = [tuple(float(v) for v in rng.random(3)) for _ in range(ticks)]
    got: list[Telemetry] = []
    tel = tm.Telemetrist("plant", got.append, batch)
    for obs, tq, (a, b, c) in zip(observations, torques, minima, strict=True):
        held = list(tq)  # the plant loop's torques, changed in place after the tick
        tm.plant_tick(tel, obs, held, WorldStats(min_clearance=c), a, b)
        held[0] = (99.0, 99.0)
    tel.flush()
    want = _row_by_row(observations, torques, minima, batch)
    assert len(got) == len(want) == 3 * (n + 1)
    for g, w in zip(got, want, strict=True):
        assert (g.stream, g.seq, g.columns, g.text) == (w.stream, w.seq, w.columns, w.text)
        assert np.array_equal(g.ticks, w.ticks) and np.array_equal(g.times, w.times)
        assert np.array_equal(g.values, w.values) and g.values.flags.c_contiguous
    assert tel.sent()["robot/0"] == {"batches": 3, "rows": ticks}


def test_plant_rows_when_the_team_size_changes_mid_batch() -> None:
    """A batch in progress is sent before the streams of the new team size are made."""
    rng = np.random.default_rng(4)
    got: list[Telemetry] = []
    tel = tm.Telemetrist("plant", got.append, 10)
    for k in range(3):
        tm.plant_tick(tel, _observation(k, 2, rng), [(0.0, 0.0)] * 2, WorldStats(), 1.0, 2.0)
    tm.plant_tick(tel, _observation(3, 3, rng), [(0.0, 0.0)] * 3, WorldStats(), 1.0, 2.0)
    assert [(m.stream, len(m.ticks)) for m in got] == [("robot/0", 3), ("robot/1", 3),
                                                       ("world", 3)]  # fmt: skip
    tel.flush()
    assert [(m.stream, len(m.ticks)) for m in got[3:]] == [("robot/0", 1), ("robot/1", 1),
                                                           ("robot/2", 1), ("world", 1)]  # fmt: skip


def _scan(tick: int, rows_per_robot: list[list[tuple[float, ...]]]) -> Observation:
    n = len(rows_per_robot)
    det = [np.array(r, dtype=float).reshape(-1, 5) for r in rows_per_robot]
    return Observation(tick, tick * 0.005, np.zeros((n, 8)), np.zeros(n, bool), det,
                       np.zeros(n, bool))  # fmt: skip


def test_detection_onsets_report_new_pairs_with_their_distances() -> None:
    onsets = tm.DetectionOnsets(scan_every=10)
    obstacle = float(Detected.OBSTACLE)
    robot = float(Detected.ROBOT)
    first = _scan(0, [[(obstacle, 2, 3.0, 4.0, 1.0), (robot, 1, 1.0, 0.0, 0.2)], []])
    new, dist = onsets.update(first)
    assert new == {(0, 2)} and dist[0] == {2: 5.0}  # robots are not onsets
    assert onsets.update(_scan(5, [[], []])) == (set(), [])  # not a scan tick
    again = _scan(10, [[(obstacle, 2, 3.0, 4.0, 1.0)], [(obstacle, 7, 0.0, -2.0, 1.0)]])
    new, dist = onsets.update(again)
    assert new == {(1, 7)} and dist[1] == {7: 2.0} and dist[0] == {}  # (0, 2) goes on
    new, _ = onsets.update(_scan(20, [[], []]))
    assert new == set() and onsets.active == set()
    new, _ = onsets.update(first)  # seen again after a gap: a new onset
    assert new == {(0, 2)}


def test_an_interrupt_while_a_batch_is_sent_loses_that_batch_only() -> None:
    """Ctrl-C in the sink (a pipe write) while the plant's batches go out: the other streams'
    batches of that flush are sent by the next flush, as when each stream flushed itself."""
    rng = np.random.default_rng(5)
    got: list[Telemetry] = []
    calls = []

    def sink(msg: Telemetry) -> None:
        calls.append(msg.stream)
        if len(calls) == 1:
            raise KeyboardInterrupt
        got.append(msg)

    tel = tm.Telemetrist("plant", sink, 2)
    tm.plant_tick(tel, _observation(0, 2, rng), [(0.0, 0.0)] * 2, WorldStats(), 1.0, 2.0)
    try:
        tm.plant_tick(tel, _observation(1, 2, rng), [(0.0, 0.0)] * 2, WorldStats(), 1.0, 2.0)
    except KeyboardInterrupt:
        pass
    else:
        raise AssertionError("the sink's interrupt did not reach the caller")
    tel.flush()
    assert calls[0] == "robot/0" and [m.stream for m in got] == ["robot/1", "world"]
    assert all(list(m.ticks) == [0, 1] for m in got)


def test_link_rows_take_the_quantiles_of_bus_faults_bit_for_bit() -> None:
    """The one-value shortcut (one new delay, a perfect link's zeros) gives what
    bus.faults.delay_quantiles gives, signed zeros and infinities included."""
    rng = np.random.default_rng(6)
    cases = [[0.0] * 10, [-0.0] * 3, [0.0, -0.0], [-0.0, 0.0, 0.0], [0.005] * 7, [np.inf] * 2,
             [-np.inf], [np.nan], [0.1, 0.2, 0.1]]  # fmt: skip
    values = [0.0, -0.0, 0.005, 0.004999999999999893, 0.02]
    cases += [list(rng.choice(values, size=rng.integers(1, 12))) for _ in range(500)]
    for case in cases:
        delays = array("d", case)
        want = np.array(delay_quantiles(delays)).tobytes()
        assert np.array(tm._quantiles(array("d", [7.0, *case]), 1)).tobytes() == want, case
        assert np.array(tm._quantiles(delays, 0)).tobytes() == want, case


def test_float_rows_are_numpys_conversion_bit_for_bit() -> None:
    """struct's packing of a batch's rows gives np.array(rows, dtype=float)'s bytes, and what
    it cannot pack goes to numpy (a row as a scalar, None, arrays); numpy's errors stay."""
    cases = [
        [[1, 2.5, True, np.float64(3), np.int64(7), np.True_, np.nan, -0.0, np.inf, 10**20]] * 3,
        [(0, -1, 2, 40, 39, 1, 0, 0, 0, 0.005, 0.005, 0.005)] * 50,
        [[1.0, None], [2.0, 3.0]],
        [1.0, 2.0],  # width 1, a scalar a row
        [np.arange(4.0), np.ones(4)],
    ]
    for rows in cases:
        width = len(rows[0]) if hasattr(rows[0], "__len__") else 1
        want = np.array(rows, dtype=float).reshape(len(rows), width)
        got = tm.float_rows(rows, width)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
        assert got.flags.writeable and got.flags.c_contiguous
    with pytest.raises(ValueError):
        tm.float_rows([[1.0, 2.0], [3.0]], 2)
