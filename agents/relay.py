"""What a robot knows of the other robots: relayed rows and its neighbours' own shares.

Every share carries the sender's rows (RELAY_COLUMNS) of every robot it knows of, so at a
protocol tick a robot of a team of n merges about (neighbours x n) rows
(:meth:`RelayTable.merge`, RobotAgent.receive) and reads its n records several times (the
team view of eq. 4-9, the safety filter's robots, the rows it relays itself). This module
keeps them by robot id in lists of rows (tuples), typed, so that the compiled build runs
these loops in C: the team as a dict of tuples of tuples rebuilt at each tick, with the
column indices looked up as another module's globals, cost 0.5 M instructions per robot
and protocol tick at n = 50 (docs/speed.md, "Scale").

:meth:`RelayTable.view` is what RobotAgent.records was, in the same order and with the same
numbers: a robot's freshest record is its own share if that is at least as new as what was
relayed of it, else the newest row relayed (of two rows of one time the first kept).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

from bus.messages import REL_FALLEN, REL_ID, REL_T, REL_VX, REL_VY, REL_X, REL_Y

if TYPE_CHECKING:
    from bus.messages import NeighbourShare

Row = tuple[float, ...]  # RELAY_COLUMNS: id, t, x, y, vx, vy, fallen
Record = tuple[float, tuple[float, float], tuple[float, float], bool]  # t, position, v, fallen
# A robot heard of, for the safety filter (SafeMotion.objects): id, x, y (its record
# extrapolated to now), vx, vy, boxed (its own share said it is boxed in). A tuple: a small
# class cost more (1.1 k instructions to make one, its allocation counted by the GC).
Heard = tuple[int, float, float, float, float, bool]

# bus.messages' REL_* as literals: in a compiled module a name imported from an interpreted
# one is a dictionary look-up at each use (three per merged row).
_ID: Final = 0
_T: Final = 1
_X: Final = 2
_Y: Final = 3
_VX: Final = 4
_VY: Final = 5
_FALLEN: Final = 6
assert (REL_ID, REL_T, REL_X, REL_Y, REL_VX, REL_VY, REL_FALLEN) == (0, 1, 2, 3, 4, 5, 6)


# Beyond this relative margin of reach**2, the sum of squares decides math.hypot(dx, dy)
# against reach: it is within a few units in the last place (1e-15) of hypot's square.
_MARGIN: Final = 1e-9
_NORMAL: Final = 1e-290  # a reach**2 below this (subnormal: no such precision): hypot decides


def _side(dx: float, dy: float, reach: float) -> int:
    """1 if ``math.hypot(dx, dy) > reach`` for sure from the sum of squares, -1 if ``<``
    for sure, 0 where hypot must decide (within the margin, or not a number)."""
    d2, r2 = dx * dx + dy * dy, reach * reach
    if r2 >= _NORMAL and reach > 0.0:
        if d2 > r2 * (1.0 + _MARGIN):
            return 1
        if d2 < r2 * (1.0 - _MARGIN):
            return -1
    return 0


def within(dx: float, dy: float, reach: float) -> bool:
    """``math.hypot(dx, dy) <= reach``, the same answer; hypot (a Python call from compiled
    code) only where the sum of squares is within the margin (or not a number)."""
    side = _side(dx, dy, reach)
    return side < 0 if side != 0 else math.hypot(dx, dy) <= reach


def beyond(dx: float, dy: float, reach: float) -> bool:
    """``math.hypot(dx, dy) > reach``, the same answer (NaN too: both are False), as
    :func:`within`."""
    side = _side(dx, dy, reach)
    return side > 0 if side != 0 else math.hypot(dx, dy) > reach


def share_row(j: int, s: NeighbourShare) -> Row:
    """Robot ``j``'s own share as a relay row."""
    return (float(j), s.t, s.position[0], s.position[1], s.velocity[0], s.velocity[1],
            float(s.fallen))  # fmt: skip


class RelayTable:
    """The newest row relayed of each other robot (by id), and the order in which they were
    first relayed (the order the agent's records kept as a dict: the safety filter takes
    the robots in it)."""

    def __init__(self, me: int, n: int) -> None:
        self.me = me
        self.rows: list[Row | None] = [None] * n
        self.order: list[int] = []

    def merge(self, known: tuple[Row, ...]) -> None:
        """Keep each row of ``known`` that is newer than the one kept of its robot."""
        rows, me = self.rows, self.me
        for row in known:  # O(team) per share: the hot loop of a large team
            k = int(row[_ID])
            if k == me:
                continue
            if k >= len(rows):  # ids are 0..n-1 (bus.messages validates them): not in a run
                rows.extend([None] * (k + 1 - len(rows)))
            elif k < 0:
                raise ValueError(f"relay row of robot {k}")
            old = rows[k]
            if old is None:
                rows[k] = row
                self.order.append(k)
            elif row[_T] > old[_T]:
                rows[k] = row

    def forget(self, k: int) -> None:
        """Drop what was relayed of robot ``k``."""
        if 0 <= k < len(self.rows) and self.rows[k] is not None:
            self.rows[k] = None
            self.order.remove(k)

    def view(self, latest: dict[int, NeighbourShare]) -> TeamRecords:
        """The freshest record of every other robot: its own share in ``latest`` where that
        is at least as new as the row relayed of it."""
        rows = self.rows.copy()
        order = self.order.copy()
        boxed: set[int] = set()
        n = len(rows)
        for j, s in latest.items():
            if j >= n:  # (ids are 0..n-1: not in a run)
                rows.extend([None] * (j + 1 - n))
                n = len(rows)
            r = rows[j]
            if r is None:
                order.append(j)
            elif not s.t >= r[_T]:  # (not <: the same choice for a NaN time)
                continue
            rows[j] = share_row(j, s)
            if s.boxed:
                boxed.add(j)
        return TeamRecords(rows, order, boxed)


class TeamRecords:
    """One protocol tick's records (:meth:`RelayTable.view`): ``rows`` by id (None: not
    known), ``order`` the ids as the records were ordered, ``boxed`` the robots whose own
    share of that time said they are boxed in (NeighbourShare.boxed)."""

    def __init__(self, rows: list[Row | None], order: list[int], boxed: set[int]) -> None:
        self.rows = rows
        self.order = order
        self.boxed = boxed

    def known(self) -> tuple[Row, ...]:
        """The rows to relay (NeighbourShare.known), by id."""
        return tuple([r for r in self.rows if r is not None])

    def records(self) -> dict[int, Record]:
        """{id: (t, position, velocity, fallen)} in :attr:`order`."""
        rows, out = self.rows, {}
        for j in self.order:
            r = rows[j]
            assert r is not None
            out[j] = (r[_T], (r[_X], r[_Y]), (r[_VX], r[_VY]), r[_FALLEN] != 0.0)
        return out

    def n_fallen(self, members: frozenset[int]) -> int:
        """Fallen members among the robots known of."""
        n = 0
        for j, r in enumerate(self.rows):
            if r is not None and r[_FALLEN] != 0.0 and j in members:
                n += 1
        return n

    def team(
        self,
        me: int,
        t: float,
        position: tuple[float, float],
        members: frozenset[int],
        stale: float,
        rng2: float,
        adjacency: tuple[float, ...],
    ) -> tuple[list[int], list[tuple[float, float]], list[float]]:
        """RobotAgent._team_view: ids, positions (extrapolated to ``t``) and a_ij of the
        member robots heard of within ``stale`` s and upright, ``me`` first, by id; a_ij is
        0 beyond the graph's range (``rng2``: its square)."""
        ids, pos, a_row = [me], [position], [0.0]
        x0, y0 = position
        for j, r in enumerate(self.rows):
            if r is None:
                continue
            age = t - r[_T]
            if age > stale or r[_FALLEN] != 0.0 or j not in members:
                continue
            px, py = r[_X] + r[_VX] * age, r[_Y] + r[_VY] * age
            ids.append(j)
            pos.append((px, py))
            # d ** 2 is pow(d, 2.0) (float_pow), and so is math.pow(d, 2.0): compiled, the
            # latter runs in C, where ** went through the generic power of two objects.
            near = math.pow(px - x0, 2.0) + math.pow(py - y0, 2.0) <= rng2
            a_row.append(adjacency[j] if near else 0.0)
        return ids, pos, a_row

    def heard(self, t: float, members: frozenset[int], stale: float) -> list[Heard]:
        """The robots of SafeMotion.plan: the member robots heard of within ``stale`` s
        and upright, extrapolated to ``t``, in :attr:`order`."""
        rows, boxed = self.rows, self.boxed
        out = []
        for j in self.order:
            r = rows[j]
            assert r is not None
            age = t - r[_T]
            if age <= stale and r[_FALLEN] == 0.0 and j in members:
                vx, vy = r[_VX], r[_VY]
                out.append((j, r[_X] + vx * age, r[_Y] + vy * age, vx, vy, j in boxed))
        return out
