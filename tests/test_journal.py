"""formation/journal.py: a killed agent's journal gives the report its life would have sent."""

from __future__ import annotations

import json

from formation.inprocess import Team
from formation.journal import Journal, read_journal
from formation.scenario import load


def test_a_journal_read_back_is_the_report_at_its_last_protocol_tick(tmp_path) -> None:
    # Delayed, jittered and lossy shares: every link has counts and delays to carry.
    sc = load("paper", {"scenario.duration_s": 1.0, "faults.share.delay_ms": 10.0,
                        "faults.share.jitter_ms": 5.0, "faults.share.loss": 0.2})  # fmt: skip
    team = Team(sc, 0, None)
    journal = Journal(tmp_path / "agent-1.0.jsonl")
    loop = team.loops[1]
    for k in range(sc.ticks - 3):  # the run goes on past the last line, as a kill cuts it
        team.tick(k)
        if k % sc.formation_every == 0:
            journal.write(loop, k, loop.counter_values(share_waits=0))
            report = loop.report(share_waits=0)
    got = read_journal(tmp_path / "agent-1.0.jsonl", 1)
    assert got is not None
    assert got.links == report.links and got.delays == report.delays
    assert any(v["median_s"] for v in got.links.values())  # delays summarised, not just counts
    assert got.counters == report.counters
    assert [s.tick for s in got.samples] == [s.tick for s in report.samples]
    assert json.loads(got.to_json()) == json.loads(report.to_json())  # all of it, in any order
