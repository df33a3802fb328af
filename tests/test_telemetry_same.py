"""The telemetry of whole runs is the same as the producers' reference definitions make it
(formation/telemetry.py): the plant's rows, the link rows and the detection onsets are built
by faster paths (one append a tick, rows converted per batch by struct, cached link order) and
must give every message bit for bit as the straightforward code does: a row per robot added by
``Stream.add``, every batch converted by ``np.array``. Runs with faults on every channel,
crashes, pauses, a partition, falls, detections, switches and moving obstacles; each run's
messages are hashed in order (source, stream, seq, columns, text, and the arrays' bytes)."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from bus.faults import CHANNELS, channel_of, delay_quantiles
from bus.messages import DET_KIND, DET_X, DET_Y, Telemetry
from formation import telemetry as tm
from formation.inprocess import run_inprocess
from formation.scenario import load

RUNS = {
    "paper, faults": ("paper", {
        "scenario.duration_s": 8.0, "faults.channels": ["share", "sensor", "command"],
        "faults.loss": 0.1, "faults.delay_ms": 20.0, "faults.jitter_ms": 10.0,
        "faults.duplicate": 0.05, "faults.crashes": [{"agent": 1, "at_s": 3.0, "down_s": 2.0}],
        "faults.pauses": [{"agent": 2, "at_s": 5.0, "pause_s": 1.0}],
        "faults.partitions": [{"links": "all", "start_s": 6.0, "end_s": 7.0}],
    }),
    "dense field, near": ("dense_field", {
        "scenario.duration_s": 10.0,
        "obstacles": [{"center": [6.0, -1.2], "radius_m": 0.8},
                      {"center": [6.2, 1.4], "radius_m": 0.8},
                      {"center": [9.0, 0.1], "radius_m": 0.8}],
    }),
    "crossing, near": ("crossing", {
        "scenario.duration_s": 10.0,
        "obstacles": [{"center": [8.0, -5.0], "radius_m": 1.0, "velocity": [0.0, 0.8]},
                      {"center": [11.0, 0.0], "radius_m": 0.8, "waypoints": [[11.0, 3.0]],
                       "speeds_m_s": 0.5, "then": "reverse"}],
    }),
}  # fmt: skip
# What each run must hold, so that every producer's path is compared.
EVENTS = {
    "paper, faults": {"fault", "fall", "crash", "restart", "pause", "resume", "firmware_on"},
    "dense field, near": {"detection", "switch"},
    "crossing, near": {"detection", "switch"},
}


# -- the reference definitions ---------------------------------------------------------------
def _plant_tick(tel, obs, torques, world_stats, cmin_obs, cmin_rob) -> None:
    for i in range(len(obs.states)):
        tel.stream(f"robot/{i}", tm.ROBOT_COLUMNS).add(
            obs.tick, obs.t,
            [*obs.states[i], *torques[i], float(obs.fallen[i]), float(obs.firmware[i])],
        )  # fmt: skip
    tel.stream("world", tm.WORLD_COLUMNS).add(
        obs.tick, obs.t, [cmin_obs, cmin_rob, world_stats.min_clearance]
    )


def _link_stats(tel, injector, tick, t) -> None:
    s = tel.stream("bus", tm.BUS_COLUMNS)
    for lk, st in sorted(injector.all_stats().items()):
        n = len(st.delays)
        d = (np.nan,) * 3 if n == st.reported else delay_quantiles(st.delays[st.reported :])
        st.reported = n
        ends = [-1 if who == "plant" else int(who) for who in lk]
        s.add(tick, t, [CHANNELS.index(channel_of(lk)), *ends, st.sent, st.delivered,
                        st.dropped, st.duplicated, st.partitioned, st.out_of_range, *d])  # fmt: skip


def _onsets(self, obs):
    if obs.tick % self.scan_every:
        return set(), []
    seen = {(i, int(row[1])): row for i, det in enumerate(obs.detections) for row in det
            if row[DET_KIND] == tm.OBSTACLE_KIND}  # fmt: skip
    new = seen.keys() - self.active
    self.active = set(seen)
    dist: list[dict] = [{} for _ in obs.detections] if new else []
    for i, k in new:
        row = seen[i, k]
        dist[i][k] = float(np.hypot(row[DET_X] - obs.states[i, 0], row[DET_Y] - obs.states[i, 1]))
    return new, dist


def _float_rows(rows, width: int) -> np.ndarray:
    return np.array(rows, dtype=float).reshape(len(rows), width)


def _run(name: str) -> list[Telemetry]:
    scenario, overrides = RUNS[name]
    out: list[Telemetry] = []
    run_inprocess(load(scenario, overrides), 0, telemetry=out.append)
    return out


@pytest.mark.parametrize("name", list(RUNS))
def test_a_run_streams_the_messages_of_the_reference_producers(name, monkeypatch) -> None:
    fast = _run(name)
    with monkeypatch.context() as m:
        m.setattr(tm, "plant_tick", _plant_tick)
        m.setattr(tm, "link_stats", _link_stats)
        m.setattr(tm.DetectionOnsets, "update", _onsets)
        m.setattr(tm, "float_rows", _float_rows)
        reference = _run(name)
    kinds = collections.Counter(
        tm.EVENT_KINDS[int(k)] for msg in fast if msg.stream == "events" for k in msg.values[:, 0]
    )
    assert EVENTS[name] <= set(kinds), kinds
    delays = np.concatenate([msg.values[:, -3] for msg in fast if msg.stream == "bus"])
    assert np.isfinite(delays).any() and np.isnan(delays).any()  # new delays, and none
    assert len(fast) == len(reference)
    assert tm.digest(fast) == tm.digest(reference)
