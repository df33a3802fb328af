"""The Rerun recorder's cost (a benchmark, not a test).

Prints, for the paper scenario (90 s simulated unless ``--duration``):

* the slowdown of a recorded in-process run against an unrecorded one (one
  run each, same process) and, to tell the costs apart, a run whose
  telemetry goes to a sink that drops it (what producing telemetry costs,
  outside the recorder);
* the .rrd size and whether every batch sent was logged;
* the recorder's throughput on the captured telemetry fed as fast as
  possible (rows and samples = rows x columns per second, ``send_columns``
  calls), with coalescing (the default) and with one call per batch.

Run: ``.venv/bin/python benchmarks/bench_recorder.py [--duration 90]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dashboards.commands import record_run_inprocess  # noqa: E402
from dashboards.recorder import Recorder  # noqa: E402
from formation.inprocess import run_inprocess  # noqa: E402
from formation.scenario import load  # noqa: E402


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def feed(msgs, path: Path, scenario, **kw) -> dict:
    """Log ``msgs`` as fast as they come; the time includes closing (flush + footer)."""
    t0 = time.perf_counter()
    rec = Recorder(path, scenario, "bench-feed", **kw)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m in msgs:
        rec.on_telemetry(m)
    rec.close()
    dt = time.perf_counter() - t0
    rows = sum(len(m.ticks) for m in msgs)
    samples = sum(m.values.size for m in msgs)
    return {
        "batches": len(msgs),
        "rows": rows,
        "samples": samples,
        "seconds": round(dt, 3),
        "init_s": round(t_init, 3),
        "rows_per_s": round(rows / dt),
        "samples_per_s": round(samples / dt),
        "batches_per_s": round(len(msgs) / dt),
        "send_columns_calls": rec.sends,
        "mb": round(path.stat().st_size / 1e6, 2),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=90.0, help="simulated seconds")
    ap.add_argument("--controller", default="l1")
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs of each kind, interleaved; the minimum counts"
    )
    args = ap.parse_args(argv)
    sc = dataclasses.replace(load("paper").with_controller(args.controller), duration=args.duration)
    tmp = Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    rrd = tmp / "recorded.rrd"

    warm = dataclasses.replace(sc, duration=1.0)  # imports, caches: not part of any figure
    run_inprocess(warm, 0)
    record_run_inprocess(warm, 0, tmp / "warm.rrd")
    plain, tel, rec = [], [], []
    for _ in range(max(1, args.repeat)):
        plain.append(timed(lambda: run_inprocess(sc, 0))[0])
        captured: list = []
        sink = captured.append
        tel.append(timed(lambda sink=sink: run_inprocess(sc, 0, telemetry=sink))[0])
        t, (result, counts) = timed(lambda: record_run_inprocess(sc, 0, rrd))
        rec.append(t)
    t_plain, t_tel, t_rec = min(plain), min(tel), min(rec)
    info = result.extra["recording"]

    runs = f", min of {args.repeat} interleaved runs each" if args.repeat > 1 else ""
    print(
        f"paper scenario, {args.controller}, {args.duration:g} s simulated, {sc.ticks} ticks{runs}"
    )
    print(f"  unrecorded run               {t_plain:6.2f} s")
    print(f"  telemetry to a list          {t_tel:6.2f} s  ({t_tel / t_plain:.2f}x: producing it)")
    print(f"  recorded run (.rrd)          {t_rec:6.2f} s  ({t_rec / t_plain:.2f}x)  <- slowdown")
    print(f"  recording: {info['file_bytes'] / 1e6:.1f} MB, complete={info['complete']}, "
          f"{sum(c['rows'] for per in counts.values() for c in per.values())} rows")  # fmt: skip

    fast = feed(captured, tmp / "feed_coalesced.rrd", sc)
    each = feed(captured, tmp / "feed_each.rrd", sc, coalesce_s=0)
    for name, r in (("coalesced (default)", fast), ("one call per batch", each)):
        print(f"  throughput, {name:20s} {r['rows_per_s']:>9,} rows/s  {r['samples_per_s']:>10,} "
              f"samples/s  {r['batches_per_s']:>6,} batches/s  {r['send_columns_calls']:>6} calls  "
              f"{r['mb']:.1f} MB")  # fmt: skip
    print(
        json.dumps(
            {
                "duration_s": args.duration,
                "plain_s": round(t_plain, 3),
                "telemetry_only_s": round(t_tel, 3),
                "recorded_s": round(t_rec, 3),
                "slowdown": round(t_rec / t_plain, 3),
                "file_mb": round(info["file_bytes"] / 1e6, 2),
                "complete": info["complete"],
                "throughput_coalesced": fast,
                "throughput_each_batch": each,
            }
        )
    )
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
