"""Injected faults reach the recording: one event per fault, bus counters per link."""

import pytest

from dashboards.commands import record_run_inprocess
from dashboards.paths import Paths
from dashboards.report import read_recording
from formation.scenario import load


@pytest.fixture(scope="module")
def faulty(tmp_path_factory):
    sc = load("paper", {
        "scenario.duration_s": 6.0,
        "faults.seed": 5,
        "faults.loss": 0.2,
        "faults.duplicate": 0.05,
        "faults.partitions": [{"links": "all", "start_s": 2.0, "end_s": 3.0}],
    })  # fmt: skip
    path = tmp_path_factory.mktemp("rec") / "faulty.rrd"
    result, _ = record_run_inprocess(sc, 0, path)
    return sc, result, read_recording(path)


def test_every_injected_fault_is_an_event(faulty):
    _, result, rec = faulty
    tot = result.extra["bus"]["total"]
    texts = rec.entity(Paths.event("fault")).texts()
    lost = sum("fault: loss" in t for t in texts)
    cut = sum("fault: partition on share" in t for t in texts)
    dup = sum("fault: duplicate" in t for t in texts)
    assert cut == tot["partitioned"] == 6 * 20  # 1 s of 20 Hz shares on 6 links
    assert lost + cut == tot["dropped"] and lost > 0
    assert dup == tot["duplicated"] > 0
    edges = [t for t in texts if "partition 0 start" in t or "partition 0 end" in t]
    assert len(edges) == 2


def test_bus_counters_per_link_are_recorded(faulty):
    _, result, rec = faulty
    links = {k: v for k, v in result.extra["bus"]["links"].items() if "plant" not in k}
    assert len(links) == 6  # the share links; the sensor and command links are perfect here
    assert len({p.split("/")[3] for p in rec.under(f"{Paths.BUS}/share")}) == 6


def test_faults_after_the_last_protocol_tick_are_events_too():
    """Faults are logged at protocol ticks; the shares lost on the ticks after the last one
    were counted in the summary, not logged (3 of 109 here): the run's end logs them."""
    from formation.inprocess import run_inprocess

    out = []
    sc = load("paper", {"scenario.duration_s": 3.0, "faults.share.loss": 0.3, "faults.seed": 5})
    result = run_inprocess(sc, 1, telemetry=out.append)
    events = sum(m.text.count("fault: ") for m in out if m.stream == "events")
    assert events == result.extra["bus"]["total"]["dropped"] > 0
