"""Per-point statistics of a sweep: mean, standard deviation and a 95 % interval.

The interval is Student's t for the mean over the point's seeds,
``mean +/- t_{0.975, n-1} s / sqrt(n)`` (s the sample standard deviation, ddof = 1): exact
for normal run-to-run scatter, close for n >= 10 otherwise; with one seed there is no
interval (NaN). For a metric that cannot be negative (an error, a count, a time:
:data:`formation.sweep.metrics.NON_NEGATIVE`) it is cut at 0: the mean cannot lie below,
so the cut interval covers it as often, and a skewed scatter (one fall among small errors)
no longer reads as a negative rms. Only finished runs (``status == "ok"``) with a finite value count: a
metric a run does not have (no switch, say) is left out and ``n`` says how many had it.

With ``baseline`` (e.g. ``{"controller.motion": "l1"}``), :func:`paired_differences` gives
the same statistics for ``point - baseline point`` paired by seed: with common seeds (the
default) both faced the same noise and faults, so the paired interval is much tighter.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from formation.sweep.metrics import floor_of

LEVEL = 0.95
METHOD = "Student's t interval of the mean over seeds (95 %), cut at 0 for metrics that cannot be negative"
_NON_METRICS = {
    "run_id",
    "point",
    "replicate",
    "seed",
    "controller",
    "status",
    "error",
    "worker",
    "session",
    "overrides",
    "final_state_digest",
    "finished_at",
    "code",
}


def interval(values, floor: float = -math.inf) -> dict[str, float]:
    """n, mean, std and the Student's t 95 % interval of finite ``values``, its low end
    no lower than ``floor`` (the smallest value the metric can take: :func:`floor_of`)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    nan = math.nan
    if n == 0:
        return {"n": 0, "mean": nan, "std": nan, "ci_low": nan, "ci_high": nan}
    mean = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "std": nan, "ci_low": nan, "ci_high": nan}
    std = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.5 + LEVEL / 2, n - 1)) * std / math.sqrt(n)
    return {"n": n, "mean": mean, "std": std, "ci_low": max(mean - half, floor),
            "ci_high": mean + half}  # fmt: skip


def metric_columns(frame, axes: list[str]) -> list[str]:
    """The table's numeric metric columns (not parameters or bookkeeping)."""
    skip = _NON_METRICS | set(axes)
    return [c for c in frame.columns if c not in skip and _numeric(frame[c])]


def _numeric(col) -> bool:
    import pandas as pd

    return pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col)


def aggregate(frame, axes: list[str], metrics: list[str] | None = None):
    """One row per (point, metric): the point's parameters, n, failed, mean, std, interval."""
    import pandas as pd

    metrics = metric_columns(frame, axes) if metrics is None else metrics
    rows: list[dict[str, Any]] = []
    if frame.empty:
        return pd.DataFrame(
            columns=["point", *axes, "metric", "n", "failed", "mean", "std", "ci_low", "ci_high"]
        )
    for point, group in frame.groupby("point", sort=True):
        params = {a: group[a].iloc[0] for a in axes}
        ok = group[group["status"] == "ok"]
        failed = int((group["status"] != "ok").sum())
        for m in metrics:
            stats = interval(ok[m], floor_of(m)) if m in ok else interval([])
            rows.append({"point": point, **params, "metric": m, "failed": failed, **stats})
    out = pd.DataFrame(rows)
    return out[["point", *axes, "metric", "n", "failed", "mean", "std", "ci_low", "ci_high"]]


def paired_differences(frame, axes: list[str], baseline: dict[str, Any], metrics: list[str]):
    """``metric(point) - metric(baseline point)``, paired by replicate, per point.

    The baseline point of a point is the one with the same values on every other axis and
    the baseline's values on the baseline axes.
    """
    import pandas as pd

    cols = ["point", *axes, "metric", "n", "mean", "std", "ci_low", "ci_high"]
    ok = frame[frame["status"] == "ok"]
    if ok.empty or not baseline:
        return pd.DataFrame(columns=cols)
    others = [a for a in axes if a not in baseline]
    is_base = np.logical_and.reduce([ok[a] == v for a, v in baseline.items()])
    base = ok[is_base]
    rows = []
    for point, group in ok[~is_base].groupby("point", sort=True):
        first = group.iloc[0]
        match = base
        for a in others:
            match = match[match[a] == first[a]]
        if match.empty:
            continue
        merged = group.merge(match, on="replicate", suffixes=("", "__base"))
        for m in metrics:
            if m not in merged or f"{m}__base" not in merged:
                continue
            stats = interval(merged[m].to_numpy(float) - merged[f"{m}__base"].to_numpy(float))
            rows.append({"point": point, **{a: first[a] for a in axes}, "metric": m, **stats})
    return pd.DataFrame(rows, columns=cols)
