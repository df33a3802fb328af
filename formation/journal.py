"""An agent's protocol samples appended to a file as they are made: a killed process keeps them.

The launcher reads the journal of an agent incarnation that never sent its report (a crash
scheduled by the run kills it with SIGKILL).

It is written at protocol ticks, so a killed life's counters (ticks run, messages per
link, shares discarded) are those of its last protocol tick: up to ``formation_every`` - 1
ticks short of the same life's in the in-process run (found by a tester: 391 ticks against
400). Its samples, the history and the final states are exact, which is what the modes'
equality is about; writing the journal every control tick would cost a write per tick.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bus.faults import link_name, link_summary
from formation.history import AgentSample
from formation.reports import AgentReport, sample_row

if TYPE_CHECKING:
    from formation.loop import AgentLoop


class Journal:
    """An agent's protocol samples appended as they are made: a killed process keeps them.

    Each line is a JSON :class:`~formation.reports.AgentReport` of everything so
    far except the delays, which are appended as they come (the file stays
    small and a reader needs only the last line plus the delay lines). A line's
    links hold their counts only (in the order of ``bus.faults.COUNTS``): the reader
    summarises the delays it gathered, which a writer would sort again at every protocol
    tick (a run's length squared in all).
    """

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._marks: dict[str, int] = {}

    def write(self, loop: AgentLoop, tick: int, counters: dict[str, int]) -> None:
        """One protocol tick's line; ``counters``: the life's counters as its report would
        give them (AgentLoop.counter_values), so that a killed life's match a finished one's."""
        s = loop.samples[-1]
        new_delays = {}
        links = {}
        for lk, st in sorted(loop.injector.all_stats().items()):
            name = link_name(lk)
            links[name] = st.counts()
            start = self._marks.get(name, 0)
            if len(st.delays) > start:
                new_delays[name] = list(st.delays[start:])
                self._marks[name] = len(st.delays)
        line = {
            "tick": tick,
            "sample": sample_row(s),
            "switches": [[w.t, w.from_formation, w.to_formation] for w in loop.agent.switches],
            "links": links,
            "delays": new_delays,
            "counters": counters,
            "incarnation": loop.incarnation,
            "joined_tick": loop.joined_tick,
        }  # fmt: skip
        os.write(self._fd, (json.dumps(line) + "\n").encode())


def read_journal(path: Path, agent: int) -> AgentReport | None:
    """The report of a killed agent incarnation from its journal (None if it wrote nothing)."""
    from formation.reports import ReportError, sample_from_row

    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    samples: list[AgentSample] = []
    delays: dict[str, list[float]] = {}
    last: dict[str, Any] | None = None  # the last whole line
    for text in lines:
        try:
            line = json.loads(text)
            samples.append(sample_from_row(line["sample"], str(path)))
        except (json.JSONDecodeError, KeyError, TypeError, ReportError):
            continue  # a line cut by the kill
        for name, values in line["delays"].items():
            delays.setdefault(name, []).extend(values)
        last = line
    if last is None:
        return None
    links = {name: link_summary(counts, delays.get(name, ()))
             for name, counts in last["links"].items()}  # fmt: skip
    return AgentReport(agent, last["incarnation"], last["joined_tick"], samples,
                       [tuple(w) for w in last["switches"]], links, delays,
                       last["counters"])  # fmt: skip
