"""[faults]: the bus's faults per channel and per link, partitions, crashes and pauses
(bus/faults.py, docs/faults.md), read into a frozen :class:`bus.faults.FaultConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from bus.faults import (
    CHANNELS,
    JITTER_KINDS,
    PERFECT,
    Burst,
    Crash,
    FaultConfig,
    Link,
    LinkFaults,
    Partition,
    Pause,
    channel_of,
    first_tick,
    link,
    link_name,
)
from formation.config import Table, in_range, non_negative, one_of, positive, probability
from formation.scenario.sections.base import MAX_SEED, known_keys

# -- [faults] --------------------------------------------------------------------------------
_LINK_KEYS = ("loss", "delay_ms", "jitter_ms", "jitter", "duplicate", "reorder", "reorder_ms",
              "burst")  # fmt: skip
MAX_DELAY_MS = 60_000.0  # a minute: a longer delay is a lost message
_BURST_KEYS = ("p_good_to_bad", "p_bad_to_good", "loss_in_good", "loss_in_bad")
_FAULTS_KEYS = ("seed", "channels", *CHANNELS, "links", "partitions", "crashes", "pauses",
                *_LINK_KEYS)  # fmt: skip


def _read_link_faults(t: Table, base: LinkFaults) -> LinkFaults:
    """The link keys of ``t`` over ``base`` (keys absent keep base's value)."""
    changes: dict[str, Any] = {}  # LinkFaults' fields, for replace()
    for key, attr in (("loss", "loss"), ("duplicate", "duplicate"), ("reorder", "reorder")):
        if t.has(key):
            changes[attr] = t.number(key, check=probability)
    for key, attr in (("delay_ms", "delay_s"), ("jitter_ms", "jitter_s"),
                      ("reorder_ms", "reorder_delay_s")):  # fmt: skip
        if t.has(key):
            changes[attr] = t.number(key, check=in_range(0.0, MAX_DELAY_MS)) / 1000.0
    if t.has("jitter"):
        changes["jitter"] = t.get("jitter", str, check=one_of(JITTER_KINDS))
    if t.has("burst"):
        b = known_keys(t.table("burst"), _BURST_KEYS)
        changes["burst"] = Burst(
            p_good_to_bad=b.number("p_good_to_bad", required=True, check=probability),
            p_bad_to_good=b.number("p_bad_to_good", required=True, check=probability),
            loss_in_good=b.number("loss_in_good", 0.0, probability),
            loss_in_bad=b.number("loss_in_bad", 1.0, probability),
        )
        b.done()
    for key in _LINK_KEYS:
        t.used.add(key)
    return replace(base, **changes)


def _endpoint(t: Table, key: str, n_agents: int) -> str:
    value = t.get(key, (int, str), required=True)
    if isinstance(value, str) and value != "plant":
        raise t.fail(key, f'must be an agent id or "plant", got {value!r}')
    if isinstance(value, int) and not 0 <= value < n_agents:
        raise t.fail(key, f"agent id must be in 0..{n_agents - 1}, got {value}")
    return str(value)


def _check_link(t: Table, lk: tuple[str, str], key: str = "dst") -> None:
    """A link from an endpoint to itself carries nothing: refused, naming ``key``."""
    if lk[0] == lk[1]:
        raise t.fail(key, f"a link from {lk[0]} to itself")


def read_faults(t: Table, n_agents: int, duration_s: float, period: float) -> FaultConfig:
    """[faults]: per-channel defaults, per-link overrides, partitions, crashes and pauses.

    ``[faults]``'s own link keys are the defaults of the channels it lists in
    ``channels`` (default ["share"]); ``[faults.sensor]``, ``[faults.command]``
    and ``[faults.share]`` override them per channel (a channel not listed
    starts perfect); ``[[faults.links]]`` override one link over its channel's
    default. A fault that would act on nothing is refused (docs/scenario.md).
    """
    known_keys(t, _FAULTS_KEYS)
    seed = t.get("seed", int, None, in_range(0, MAX_SEED))
    channels = t.get("channels", list, ["share"])
    if not all(c in CHANNELS for c in channels) or len(set(channels)) != len(channels):
        raise t.fail(
            "channels", f"must be distinct names from {', '.join(CHANNELS)}, got {channels!r}"
        )
    top = _read_link_faults(t, PERFECT)
    per_channel: dict[str, LinkFaults] = {}
    for c in CHANNELS:
        base = top if c in channels else PERFECT
        if t.has(c):
            ct = known_keys(t.table(c), _LINK_KEYS)
            if not ct.data:
                keeps = "[faults]'s faults" if c in channels else "no faults"
                raise ct.fail_here(f"an empty table sets nothing (the {c} channel keeps {keeps})")
            per_channel[c] = _read_link_faults(ct, base)
            ct.done()
        else:
            t.used.add(c)
            per_channel[c] = base
    _defaults_act_on_a_channel(t, channels)
    links = _read_links(t.tables("links"), per_channel, n_agents)
    _modifiers_act(t, channels, per_channel, links)
    end = _End(duration_s, period)
    partitions = [_read_partition(pt, n_agents, end) for pt in t.tables("partitions")]
    crashes = [_read_crash(ct, n_agents, end) for ct in t.tables("crashes")]
    pauses = [_read_pause(pt, n_agents, end) for pt in t.tables("pauses")]
    _no_overlap(t, crashes, pauses)
    t.done()
    return FaultConfig(seed, per_channel, links, tuple(partitions), tuple(crashes), tuple(pauses))


def _defaults_act_on_a_channel(t: Table, channels: list[str]) -> None:
    """[faults]'s own link keys are the defaults of ``channels``: refused when they would
    act on no channel (an empty list, or every listed channel sets the key itself), and an
    explicit ``channels`` is refused when [faults] sets no link key for it to carry."""
    given = [k for k in _LINK_KEYS if t.has(k)]
    if given and not channels:
        keys = ", ".join(f"faults.{k}" for k in given)
        raise t.fail("channels", f"empty, so {keys} would act on no channel: list the channels "
                     f"({', '.join(CHANNELS)}), or set faults.<channel>.{given[0]}")  # fmt: skip
    if t.has("channels") and not given:
        raise t.fail("channels", "lists the channels [faults]'s own link keys act on, but "
                     f"[faults] sets none ({', '.join(_LINK_KEYS)})")  # fmt: skip
    for k in given:
        own = [c for c in channels if isinstance(t.data.get(c), dict) and k in t.data[c]]
        if own == channels:
            where = ", ".join(f"faults.{c}.{k}" for c in own)
            raise t.fail(k, f"overridden on every channel it acts on ({where}): it does nothing")


# A key that only shapes another one: it does nothing while that one is 0 everywhere it acts.
_MODIFIES = (("jitter", "jitter_ms", lambda f: f.jitter_s > 0),
             ("reorder_ms", "reorder", lambda f: f.reorder > 0))  # fmt: skip


def _modifiers_act(t: Table, channels: list[str], per_channel: dict[str, LinkFaults],
                   links: dict[Link, LinkFaults]) -> None:  # fmt: skip
    """``jitter`` (the kind) without a jitter, ``reorder_ms`` without a reorder probability,
    where the key acts: refused, naming the table. A channel's table acts on the channel and
    its links; [faults]'s own on the listed channels that do not set the key themselves; a
    link's on the link."""

    def acts(channel: str, active) -> bool:
        return active(per_channel[channel]) or any(
            active(f) for lk, f in links.items() if channel_of(lk) == channel
        )

    for key, needs, active in _MODIFIES:
        for lt in t.tables("links"):
            lk = link(str(lt.data["src"]), str(lt.data["dst"]))
            if key in lt.data and not active(links[lk]):
                raise lt.fail(key, f"does nothing without {needs} on link {link_name(lk)}")
        for c in CHANNELS:
            ct = t.data.get(c)
            if isinstance(ct, dict) and key in ct and not acts(c, active):
                raise t.table(c).fail(key, f"does nothing without {needs} on the {c} channel")
        inherit = [
            c for c in channels if not (isinstance(t.data.get(c), dict) and key in t.data[c])
        ]
        if key in t.data and inherit and not any(acts(c, active) for c in inherit):
            raise t.fail(key, f"does nothing without {needs} on the channels it acts on "
                         f"({', '.join(inherit)})")  # fmt: skip


@dataclass(frozen=True)
class _End:
    """The run's end, for scheduled faults: the last tick is the last chance to start one."""

    duration_s: float
    period: float

    @property
    def ticks(self) -> int:
        return round(self.duration_s / self.period)

    def check_start(self, t: Table, key: str, what: str) -> float:
        """``t[key]``, a time >= 0 at which ``what`` starts, refused unless it starts on one
        of the run's ticks (a later one is never carried out: formation.loop.schedule)."""
        at = t.number(key, required=True, check=non_negative)
        if first_tick(at, self.period) >= self.ticks:
            last = (self.ticks - 1) * self.period
            raise t.fail(key, f"{at:g} s is after the run's last tick at {last:g} s "
                         f"(scenario.duration_s = {self.duration_s:g} s): the {what} would "
                         "never happen")  # fmt: skip
        return at


def _read_links(
    tables: list[Table], per_channel: dict[str, LinkFaults], n_agents: int
) -> dict[Link, LinkFaults]:
    """[[faults.links]]: one link's faults over its channel's default."""
    links: dict[Link, LinkFaults] = {}
    for lt in tables:
        known_keys(lt, ("src", "dst", *_LINK_KEYS))
        lk = link(_endpoint(lt, "src", n_agents), _endpoint(lt, "dst", n_agents))
        _check_link(lt, lk)
        if lk in links:
            raise lt.fail("src", f"link {link_name(lk)} given twice")
        if not any(lt.has(k) for k in _LINK_KEYS):
            raise lt.fail_here(f"link {link_name(lk)} sets no link key ({', '.join(_LINK_KEYS)}):"
                               f" it keeps the {channel_of(lk)} channel's faults")  # fmt: skip
        links[lk] = _read_link_faults(lt, per_channel[channel_of(lk)])
        lt.done()
    return links


def _partition_end(pt: Table, value: Any, n_agents: int) -> int | str:
    """One end of a cut link: "plant" or an agent id."""
    if isinstance(value, bool) or not (
        value == "plant" or (isinstance(value, int) and 0 <= value < n_agents)
    ):
        raise pt.fail("links", f'{value!r} is not "plant" or an agent id in 0..{n_agents - 1}')
    return value


def _read_partition(pt: Table, n_agents: int, run: _End) -> Partition:
    """[[faults.partitions]]: ``links`` = "all" (every link of ``channels``) or [src, dst] pairs.
    One that starts after the run is refused; one that ends after it cuts to the end."""
    known_keys(pt, ("links", "channels", "start_s", "end_s"))
    start = run.check_start(pt, "start_s", "partition")
    end = pt.number("end_s", required=True)
    if not end > start:
        raise pt.fail("end_s", f"must be > start_s ({start}), got {end}")
    cut = pt.get("links", (str, list), required=True)
    channels = pt.get("channels", list, ["share"])
    if not all(c in CHANNELS for c in channels):
        raise pt.fail("channels", f"must be names from {', '.join(CHANNELS)}, got {channels!r}")
    if cut == "all" and not channels:
        raise pt.fail("channels", 'empty, so links = "all" would cut no link: list the channels '
                      f"({', '.join(CHANNELS)})")  # fmt: skip
    if cut == "all":
        pt.done()
        return Partition(start, end, None, frozenset(channels))
    if not (isinstance(cut, list) and cut):
        raise pt.fail("links", f'must be "all" or a list of [src, dst] pairs, got {cut!r}')
    if pt.has("channels"):  # a listed link names its own channel: channels would do nothing
        raise pt.fail("channels", 'only with links = "all" (a listed link is on its own channel)')
    pairs = set()
    for pair in cut:
        if not (isinstance(pair, list) and len(pair) == 2):
            raise pt.fail("links", f'must be "all" or a list of [src, dst] pairs, got {pair!r}')
        src, dst = (_partition_end(pt, e, n_agents) for e in pair)
        lk = link(src, dst)
        _check_link(pt, lk, "links")  # cutting it would cut nothing: no message goes on it
        pairs.add(lk)
    pt.done()
    return Partition(start, end, frozenset(pairs))


def _read_crash(ct: Table, n_agents: int, run: _End) -> Crash:
    """[[faults.crashes]]: an agent's process killed at ``at_s``, restarted after ``down_s``
    (a restart after the run's end never happens: the agent stays down to the end)."""
    known_keys(ct, ("agent", "at_s", "down_s"))
    agent = ct.get("agent", int, required=True, check=in_range(0, n_agents - 1))
    at = run.check_start(ct, "at_s", "crash")
    down = ct.number("down_s", None, positive)
    ct.done()
    return Crash(agent, at, down)


def _read_pause(pt: Table, n_agents: int, run: _End) -> Pause:
    """[[faults.pauses]]: an agent's process stopped (SIGSTOP) for ``pause_s``; one that
    ends after the run's end freezes the agent to the end (it is not resumed)."""
    known_keys(pt, ("agent", "at_s", "pause_s"))
    agent = pt.get("agent", int, required=True, check=in_range(0, n_agents - 1))
    at = run.check_start(pt, "at_s", "pause")
    pause = Pause(agent, at, pt.number("pause_s", required=True, check=positive))
    pt.done()
    return pause


def _no_overlap(t: Table, crashes: list[Crash], pauses: list[Pause]) -> None:
    """One process fault at a time per agent: windows must not overlap."""
    windows: dict[int, list[tuple[float, float, str]]] = {}
    for c in crashes:
        end = math.inf if c.down_s is None else c.at_s + c.down_s
        windows.setdefault(c.agent, []).append((c.at_s, end, "crash"))
    for p in pauses:
        windows.setdefault(p.agent, []).append((p.at_s, p.at_s + p.pause_s, "pause"))
    for agent, ws in windows.items():
        ws.sort()
        for (a0, a1, ka), (b0, _, kb) in zip(ws, ws[1:]):
            if b0 < a1:
                raise t.fail("crashes" if "crash" in (ka, kb) else "pauses",
                             f"agent {agent}: a {kb} at {b0:g} s overlaps a {ka} from {a0:g} s")  # fmt: skip
