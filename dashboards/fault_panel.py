"""The faults figure of ``formation report``: what was injected, per channel, link and process.

:func:`link_marks` reads what one link got from a summary's ``faults``
section (:func:`bus.faults.describe`: per channel defaults, per link
overrides, partitions by channel or by link, crashes, pauses), as
:meth:`bus.faults.FaultConfig.for_link` and :meth:`bus.faults.Partition.cuts`
apply them; :func:`fault_rows` makes one row of the links of a channel that
got the same faults (a row of its own for a link that got others) and one
per agent whose process crashed or paused; :func:`draw_faults` draws the
figure: the formation error against the partitions, the rows with what was
configured and what the receivers measured, and the dropped fraction over
time when the run was recorded.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bus.faults import CHANNELS, channel_of
from dashboards.figures import colour, footnote, no_data, plt

PROCESS = "process"  # a fault row of an agent's process (crashes, pauses), not of a link
CUT_COLOUR, LOSS_COLOUR, DELAY_COLOUR, DOWN_COLOUR = "tab:red", "tab:orange", "tab:purple", "0.3"


@dataclass(frozen=True)
class FaultRow:
    """What was injected on one row of the faults panel: one link, the links of a channel
    that got the same faults, or an agent's process. ``cuts`` are the partitions' windows and
    ``down`` the process faults' (start, end, what), clipped to the run; ``sent``, ``dropped``
    and ``partitioned`` are measured (summed over ``links``; None: not measured)."""

    label: str
    channel: str  # sensor, command, share, or PROCESS
    links: tuple[str, ...] = ()
    loss: float = 0.0  # independent loss probability
    burst_loss: float = 0.0  # the Gilbert-Elliott chain's long-run loss
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.0
    cuts: tuple[tuple[float, float], ...] = ()
    down: tuple[tuple[float, float, str], ...] = ()
    sent: int | None = None
    dropped: int | None = None
    partitioned: int | None = None

    def faults(self) -> tuple:
        """What was configured (rows with equal faults are one row)."""
        return (self.loss, self.burst_loss, self.delay_s, self.jitter_s, self.jitter,
                self.duplicate, self.reorder, self.reorder_delay_s, self.cuts, self.down)  # fmt: skip

    def configured(self) -> str:
        """The injected faults in words ("no faults" for a perfect link)."""
        out = [f"loss {_pct(self.loss)}"] if self.loss else []
        if self.burst_loss:
            out.append(f"burst loss ~{_pct(self.burst_loss)}")
        if self.delay_s:
            out.append(f"delay {_ms(self.delay_s)}")
        if self.jitter_s:
            sd = "sd " if self.jitter == "normal" else "±"
            out.append(f"jitter {sd}{_ms(self.jitter_s)}")
        if self.duplicate:
            out.append(f"duplicate {_pct(self.duplicate)}")
        if self.reorder:
            out.append(f"reorder {_pct(self.reorder)} (+{_ms(self.reorder_delay_s)})")
        out += [f"cut {_s(a)}-{_s(b)} s" for a, b in self.cuts]
        out += [f"{what} {_s(a)}-{_s(b)} s" for a, b, what in self.down]
        return ", ".join(out) or "no faults"

    def measured(self) -> str:
        if not self.sent:
            return ""
        out = f"dropped {self.dropped or 0}/{self.sent}"
        return out + (f" ({self.partitioned} in partitions)" if self.partitioned else "")


def _pct(p: float) -> str:
    return f"{p:.0%}" if p >= 0.01 else f"{p:.2%}"


def _ms(s: float) -> str:
    return f"{s * 1e3:.3g} ms"


def _s(t: float) -> str:
    return f"{t:.3g}"


def _clip(start: float, end: float, t_end: float) -> tuple[float, float] | None:
    """``[start, end)`` within the run ``[0, t_end]``; None when it never came."""
    a, b = max(0.0, float(start)), min(float(end), float(t_end))
    return (a, b) if a < b else None


def partition_cuts(p: Mapping[str, Any], link: str | None, channel: str) -> bool:
    """Whether partition ``p`` (:func:`bus.faults.describe`'s form) cuts ``link`` ("src->dst"
    on ``channel``; None: any link of ``channel`` not named by a partition): ``links = "all"``
    cuts every link of its ``channels`` (default: share) and no other; a list, the links in it."""
    if p.get("links") in ("all", None):
        return channel in (p.get("channels") or ["share"])
    return link is not None and link.split("->") in [list(k) for k in p.get("links") or ()]


def partition_text(p: Mapping[str, Any]) -> str:
    """Which links a partition cuts, in words."""
    if p.get("links") in ("all", None):
        return f"every {'/'.join(p.get('channels') or ['share'])} link"
    return ", ".join(f"{s}->{d}" for s, d in p.get("links") or ())


def _burst_loss(b: Mapping[str, Any] | None) -> float:
    if not b:
        return 0.0
    total = b["p_good_to_bad"] + b["p_bad_to_good"]
    bad = 0.0 if total == 0 else b["p_good_to_bad"] / total
    return bad * b.get("loss_in_bad", 1.0) + (1 - bad) * b.get("loss_in_good", 0.0)


def link_marks(faults: Mapping[str, Any], link: str | None, t_end: float,
               measured: Mapping[str, Any] | None = None, channel: str = "") -> FaultRow:  # fmt: skip
    """What was injected on ``link`` ("src->dst") by ``faults`` (a summary's ``faults``
    section): its own faults if it has an override, else its channel's
    (:meth:`bus.faults.FaultConfig.for_link`), the windows of the partitions that cut it
    (clipped to the run ``[0, t_end]``), and what its receiver measured (``measured``: the
    summary's ``bus.links[link]``). ``link=None``: any link of ``channel`` without faults
    of its own."""
    if link is not None:
        src, dst = link.split("->")
        channel = channel_of((src, dst))
    own = (faults.get("links") or {}).get(link) if link is not None else None
    lf = own if own is not None else (faults.get("channels") or {}).get(channel) or {}
    cuts = {_clip(p["start_s"], p["end_s"], t_end) for p in faults.get("partitions") or ()
            if partition_cuts(p, link, channel)}  # fmt: skip
    st = measured or {}
    reorder = float(lf.get("reorder", 0.0))
    return FaultRow(
        link or f"{channel}: every link", channel, (link,) if link else (),
        loss=float(lf.get("loss", 0.0)), burst_loss=_burst_loss(lf.get("burst")),
        delay_s=float(lf.get("delay_s", 0.0)), jitter_s=float(lf.get("jitter_s", 0.0)),
        jitter=lf.get("jitter", "uniform"), duplicate=float(lf.get("duplicate", 0.0)),
        reorder=reorder, reorder_delay_s=float(lf.get("reorder_delay_s", 0.0)) if reorder else 0.0,
        cuts=tuple(sorted(c for c in cuts if c is not None)),
        sent=st.get("sent"), dropped=st.get("dropped"), partitioned=st.get("partitioned"),
    )  # fmt: skip


def _merged(rows: list[FaultRow], label: str) -> FaultRow:
    """One row for links with the same faults; what was measured summed."""

    def total(key: str) -> int | None:
        got = [getattr(r, key) for r in rows if getattr(r, key) is not None]
        return sum(got) if got else None

    return replace(rows[0], label=label, links=tuple(lk for r in rows for lk in r.links),
                   sent=total("sent"), dropped=total("dropped"),
                   partitioned=total("partitioned"))  # fmt: skip


def _process_rows(faults: Mapping[str, Any], t_end: float) -> tuple[list[FaultRow], list[str]]:
    """A row per agent whose process crashed or paused in the run; notes on those after it."""
    down: dict[int, list[tuple[float, float, str]]] = {}
    notes = []
    for what, key, length, done in (("crash", "crashes", "down_s", "crashed"),
                                    ("pause", "pauses", "pause_s", "paused")):  # fmt: skip
        for f in faults.get(key) or ():
            span = f.get(length)
            window = _clip(f["at_s"], t_end if span is None else f["at_s"] + span, t_end)
            if window is None:
                notes.append(f"{what} of agent {f['agent']} at {_s(f['at_s'])} s: after the "
                             f"run's end ({_s(t_end)} s)")  # fmt: skip
            else:
                down.setdefault(int(f["agent"]), []).append((*window, done))
    rows = [FaultRow(f"agent {a}", PROCESS, down=tuple(sorted(w))) for a, w in sorted(down.items())]
    return rows, notes


def fault_rows(faults: Mapping[str, Any], links: Iterable[str], t_end: float,
               measured: Mapping[str, Any] | None = None) -> tuple[list[FaultRow], list[str]]:  # fmt: skip
    """The faults panel's rows and notes.

    Per channel, the links (``links``, "src->dst") that got the same faults are one row
    ("share: all 42 links"), a link that got others (an override, a partition of its own)
    a row of its own; a channel none of whose links is known gets one row if it had faults
    ("share: every link"). Then a row per agent whose process crashed or paused. The notes
    name the faults set for after the run's end ``t_end``: they never came.
    """
    measured = measured or {}
    per_link = [link_marks(faults, lk, t_end, measured.get(lk)) for lk in sorted(set(links))]
    rows: list[FaultRow] = []
    for channel in CHANNELS:
        mine = [r for r in per_link if r.channel == channel]
        if not mine:
            anyone = link_marks(faults, None, t_end, channel=channel)
            rows += [anyone] if anyone.configured() != "no faults" else []
            continue
        groups: dict[tuple, list[FaultRow]] = {}
        for r in mine:
            groups.setdefault(r.faults(), []).append(r)
        for group in sorted(groups.values(), key=lambda g: (-len(g), g[0].label)):
            if len(group) == 1:  # a link of its own (or the channel's only one)
                rows.append(group[0])
            else:
                every = "all " if len(group) == len(mine) else ""
                rows.append(_merged(group, f"{channel}: {every}{len(group)} links"))
    notes = [f"partition {_s(p['start_s'])}-{_s(p['end_s'])} s of {partition_text(p)}: after "
             f"the run's end ({_s(t_end)} s)" for p in faults.get("partitions") or ()
             if _clip(p["start_s"], p["end_s"], t_end) is None]  # fmt: skip
    process, late = _process_rows(faults, t_end)
    return rows + process, notes + late


def plot_fault_rows(ax, rows: list[FaultRow], t_end: float) -> list:
    """One row per :class:`FaultRow`, top to bottom: partitions' cuts (red, full height),
    loss (orange band) and delay, jitter, duplicates or reordering (purple band) over the
    run, a process down (grey); what was configured and what was measured written right of
    the axes. Returns the legend's handles of those colours."""
    from matplotlib.patches import Patch

    span = [(0.0, max(float(t_end), 1e-9))]
    for y, r in enumerate(rows):
        if r.cuts:
            ax.broken_barh([(a, b - a) for a, b in r.cuts], (y - 0.4, 0.8), color=CUT_COLOUR,
                           alpha=0.6)  # fmt: skip
        if r.down:
            ax.broken_barh([(a, b - a) for a, b, _ in r.down], (y - 0.4, 0.8), color=DOWN_COLOUR,
                           alpha=0.6)  # fmt: skip
        if r.loss or r.burst_loss:
            ax.broken_barh(span, (y - 0.3, 0.25), color=LOSS_COLOUR, alpha=0.6)
        if r.delay_s or r.jitter_s or r.duplicate or r.reorder:
            ax.broken_barh(span, (y + 0.05, 0.25), color=DELAY_COLOUR, alpha=0.5)
        text = r.configured() + (f"; {r.measured()}" if r.measured() else "")
        ax.annotate(text, (1.0, y), xycoords=("axes fraction", "data"), xytext=(4, 0),
                    textcoords="offset points", va="center", fontsize=7)  # fmt: skip
    ax.set_yticks(range(len(rows)), [r.label for r in rows], fontsize=7)
    ax.set_ylim(len(rows) - 0.5, -0.5)  # the first row on top
    if not rows:
        no_data(ax, "no faults configured")
    return [Patch(color=c, alpha=0.6, label=n) for c, n in (
        (CUT_COLOUR, "link cut (partition)"), (LOSS_COLOUR, "loss"),
        (DELAY_COLOUR, "delay, jitter, duplicates, reordering"), (DOWN_COLOUR, "process down"))]  # fmt: skip


Series = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # link -> t, sent, dropped so far


def drop_fraction(row: FaultRow, series: Series) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, dropped / sent so far) summed over the row's links; None if none was recorded."""
    have = [series[lk] for lk in row.links if lk in series]
    if not have:
        return None
    t = np.unique(np.concatenate([s[0] for s in have]))
    sent, dropped = np.zeros(len(t)), np.zeros(len(t))
    for ts, se, dr in have:  # each link's counts as they stood at every time of the union
        k = np.searchsorted(ts, t, side="right") - 1
        sent += np.where(k >= 0, np.nan_to_num(se[np.maximum(k, 0)]), 0.0)
        dropped += np.where(k >= 0, np.nan_to_num(dr[np.maximum(k, 0)]), 0.0)
    return t, np.divide(dropped, sent, out=np.full(len(t), np.nan), where=sent > 0)


def draw_faults(path: Path, title: str, t: np.ndarray, e: np.ndarray, switches: list[dict],
                faults: Mapping[str, Any], rows: list[FaultRow], t_end: float,
                series: Series | None = None, notes: Sequence[str] = ()) -> Path:  # fmt: skip
    """The faults figure at ``path``: the team error ``e(t)`` against the partitions and the
    processes down, the rows (:func:`plot_fault_rows`), the dropped fraction per row over time
    if ``series`` has the rows' links, ``notes`` under it."""
    drops = {r.label: got for r in rows if (got := drop_fraction(r, series or {})) is not None}
    panels = 3 if drops else 2
    fig, axes = plt.subplots(
        panels, 1, figsize=(12, 3.6 + 0.3 * max(3, len(rows)) + 2.2 * (panels - 2)), sharex=True,
        gridspec_kw={"height_ratios": [2, max(1.0, 0.3 * len(rows))] + [1.5] * (panels - 2)},
    )  # fmt: skip
    ax = axes[0]
    ax.plot(t, e, color="tab:blue", lw=1.2, label="team error")
    for k, p in enumerate(faults.get("partitions") or ()):
        window = _clip(p["start_s"], p["end_s"], t_end)
        if window is not None:
            ax.axvspan(*window, color=CUT_COLOUR, alpha=0.12 + 0.08 * (k % 2),
                       label=f"partition: {partition_text(p)}")  # fmt: skip
    for r in rows:
        for k, (a, b, what) in enumerate(r.down):
            ax.axvspan(a, b, color=DOWN_COLOUR, alpha=0.15,
                       label=f"{r.label} {what}" if not k else None)  # fmt: skip
    for s in switches:
        ax.axvline(s["t"], color="0.4", ls="--", lw=0.7)
    if not np.isfinite(e).any():
        no_data(ax, "no formation error in this run (empty)")
    ax.set_ylabel("formation error (m)")
    ax.set_title(f"Formation error against injected faults, {title}")
    ax.grid(alpha=0.3)
    top = axes[0]
    ax = axes[1]
    keys = plot_fault_rows(ax, rows, t_end)
    top.legend(handles=top.get_legend_handles_labels()[0] + keys, fontsize=7, loc="upper left",
               bbox_to_anchor=(1.01, 1.0))  # fmt: skip
    ax.set_title("injected per channel, link and process (right: configured; measured at the "
                 "receivers)", fontsize=9)  # fmt: skip
    ax.grid(alpha=0.3, axis="x")
    ax.set_xlim(0, max(t_end, 1e-9))
    if drops:
        ax = axes[2]
        for k, (name, (ts, frac)) in enumerate(drops.items()):
            ax.plot(ts, frac, lw=1, color=colour(k), label=name)
        ax.set_ylabel("dropped / sent so far")
        ax.legend(fontsize=6, ncol=3)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout(rect=(0, footnote(fig, list(notes)), 1, 1))
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
