"""Rerun columns built straight from numpy arrays, for ``RecordingStream.send_columns``.

Rerun's archetype ``columns()`` helpers convert through Python lists; these
wrap ready Arrow arrays in the public ``ComponentColumn`` / ``TimeColumnLike``
protocols instead, so a batch of a thousand rows costs a few array copies.
Every temporal row carries both timelines of :mod:`dashboards.blueprint`:
``tick`` (sequence) and ``sim_time`` (duration, nanoseconds).
"""

from __future__ import annotations

import functools

import numpy as np
import pyarrow as pa
import rerun as rr

from dashboards.paths import TICK, TIME

VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
STRIPS = pa.list_(pa.field("item", VEC2, nullable=False))
D_SCALARS = rr.Scalars.descriptor_scalars()
D_POSITIONS = rr.Points2D.descriptor_positions()
D_ORIGINS = rr.Arrows2D.descriptor_origins()
D_VECTORS = rr.Arrows2D.descriptor_vectors()
D_STRIPS = rr.LineStrips2D.descriptor_strips()


class ArrowBatch:
    """A ``ComponentBatchLike`` over a ready Arrow array."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


class ArrowIndex:
    """A ``TimeColumnLike`` over a ready Arrow array."""

    __slots__ = ("_name", "_array")

    def __init__(self, name: str, array: pa.Array) -> None:
        self._name, self._array = name, array

    def timeline_name(self) -> str:
        return self._name

    def as_arrow_array(self) -> pa.Array:
        return self._array


def indexes(ticks: np.ndarray, times: np.ndarray) -> list[ArrowIndex]:
    """The ``tick`` and ``sim_time`` index columns of rows at ``ticks`` / ``times`` (s)."""
    ns = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64)
    return [
        ArrowIndex(TICK, pa.array(np.asarray(ticks, dtype=np.int64))),
        ArrowIndex(TIME, pa.array(ns.view("timedelta64[ns]"))),
    ]


@functools.lru_cache(maxsize=512)
def offsets(n: int, k: int = 1) -> pa.Array:
    """List offsets of ``n`` rows of ``k`` items each."""
    return pa.array(np.arange(0, n * k + 1, k, dtype=np.int32))


def scalars(values: np.ndarray) -> rr.ComponentColumn:
    """Rows of k scalars (one series each): shape (n,) or (n, k); +-inf becomes a gap."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    n, k = v.shape
    v = np.where(np.isfinite(v), v, np.nan).ravel()  # +-inf (no obstacle in range) -> gap
    return rr.ComponentColumn(D_SCALARS, ArrowBatch(pa.array(v)), offsets=offsets(n, k))


def vec2_array(xy: np.ndarray) -> pa.Array:
    """(n, 2) as an Arrow array of 2D float32 vectors."""
    flat = np.ascontiguousarray(xy, dtype=np.float32).ravel()
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=VEC2)


def vec2(descriptor: rr.ComponentDescriptor, xy: np.ndarray) -> rr.ComponentColumn:
    """One 2D vector per row (positions, arrow origins or vectors)."""
    return rr.ComponentColumn(descriptor, ArrowBatch(vec2_array(xy)), offsets=offsets(len(xy)))


def strip(*rows: np.ndarray) -> rr.ComponentColumn:
    """One line strip per row, row k through the points ``rows[k]`` (each (m, 2))."""
    ends = np.cumsum([0] + [len(p) for p in rows], dtype=np.int32)
    strips = pa.ListArray.from_arrays(pa.array(ends), vec2_array(np.concatenate(rows)), type=STRIPS)
    return rr.ComponentColumn(D_STRIPS, ArrowBatch(strips), offsets=offsets(len(rows)))


def circle(x: float, y: float, r: float, n: int = 72) -> np.ndarray:
    """``n + 1`` points around the circle of radius ``r`` at (x, y), closed."""
    a = np.linspace(0, 2 * np.pi, n + 1)
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)
