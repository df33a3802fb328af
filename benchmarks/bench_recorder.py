"""The Rerun recorder's cost (a benchmark, not a test).

Prints, for the paper scenario (90 s simulated unless ``--duration``), all
measured in this one run, interleaved when ``--repeat`` > 1 (the minimum of
each kind counts):

* unrecorded: ``run_inprocess`` alone;
* telemetry to a list: the producers' cost (``formation/telemetry.py``),
  no recorder at all;
* recorded, off-core: ``record_run_inprocess`` (what ``formation run
  --record`` does): a recorder child process fed through a pipe, so Rerun's
  encoding runs on another core; the whole call, child start-up and the
  file's footer included;
* recorded in the same process: a :class:`dashboards.recorder.Recorder` as
  the sink directly (the way before the pipe), for comparison;
* the CPU seconds of the simulation's process (less noisy than wall time on
  a shared machine) for each, and of the recorder child (as its report says);
* closing the recording: from the end of the pipe to the child's report (its
  last batches logged, the file's footer written);
* the .rrd size and whether the recording is complete;
* the recorder's throughput on the captured telemetry fed as fast as
  possible, with coalescing (the default) and with one call per batch.

Run: ``.venv/bin/python benchmarks/bench_recorder.py [--duration 90] [--repeat 3]``.

``--digest`` prints instead a sha256 of every telemetry message of five runs (paper 40 s;
paper with loss, delay, jitter and duplicates on every channel; paper with a crash, a
pause and a partition; ``dense_field``; ``crossing``), in order: run it with each
checkout's ``PYTHONPATH`` to show that a change keeps the recording's content.
``--child SPAN`` measures instead the recorder child alone: its CPU (as it reports it) for
the run's telemetry fed through a :class:`dashboards.pipe_recorder.PipeRecorder` evenly over
SPAN wall seconds (a run's pace; 0: at once), coalescing by rows (the default without a
viewer) and over 0.2 s (a viewer's), and a child that only starts (imports Rerun) and exits.
``--compare A.rrd B.rrd`` says which entities of two recordings differ (their rows as
sets, NaN equal to NaN; their static components), leaving out the recording's start time
and, in ``scenario/info``, the run id and the scenario file's path: two recordings of the
same run made by two checkouts should show none (their chunks differ: coalescing follows
the wall clock).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from dashboards import commands, pipe_recorder
from dashboards.commands import record_run_inprocess
from dashboards.recorder import Recorder
from formation import telemetry as tm
from formation.inprocess import run_inprocess
from formation.scenario import load


def timed(fn):
    """(wall s, result); the CPU seconds of this process are appended to ``CPU`` (a shared
    machine makes wall time noisy, CPU time less so)."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t0
    CPU.append(time.process_time() - c0)
    return wall, out


CPU: list[float] = []
CLOSES: list[float] = []  # wall s of each PipeRecorder.close: ending the pipe to the report


class TimedPipeRecorder(pipe_recorder.PipeRecorder):
    def close(self, timeout: float = 120.0):
        t0 = time.perf_counter()
        try:
            return super().close(timeout)
        finally:
            CLOSES.append(time.perf_counter() - t0)


commands.PipeRecorder = TimedPipeRecorder  # type: ignore[misc]  # what record_run_inprocess uses

# -- --digest: the recording's content --------------------------------------------------------
DIGEST_RUNS = {
    "paper 40 s": ("paper", {"scenario.duration_s": 40.0}),
    "paper, link faults": ("paper", {
        "scenario.duration_s": 30.0, "faults.channels": ["share", "sensor", "command"],
        "faults.loss": 0.1, "faults.delay_ms": 20.0, "faults.jitter_ms": 10.0,
        "faults.duplicate": 0.05}),
    "paper, process faults": ("paper", {
        "scenario.duration_s": 30.0, "faults.crashes": [{"agent": 1, "at_s": 8.0, "down_s": 3.0}],
        "faults.pauses": [{"agent": 2, "at_s": 15.0, "pause_s": 2.0}],
        "faults.partitions": [{"links": "all", "start_s": 20.0, "end_s": 22.0}]}),
    "dense_field 30 s": ("dense_field", {"scenario.duration_s": 30.0}),
    "crossing 30 s": ("crossing", {"scenario.duration_s": 30.0}),
}  # fmt: skip


def print_digests() -> None:
    for name, (scenario, overrides) in DIGEST_RUNS.items():
        msgs: list = []
        run_inprocess(load(scenario, overrides), 0, telemetry=msgs.append)
        rows = sum(len(m.ticks) for m in msgs)
        print(f"{name:22s} {len(msgs):5d} batches {rows:7d} rows  sha256 {tm.digest(msgs)}")


def same_process(sc, path: Path) -> None:
    rec = Recorder.for_scenario(path, sc, "bench-same-process")
    try:
        run_inprocess(sc, 0, telemetry=rec.on_telemetry)
    finally:
        rec.close()


def feed(msgs, path: Path, scenario, **kw) -> dict:
    """Log ``msgs`` as fast as they come; the time includes closing (flush + footer)."""
    t0 = time.perf_counter()
    rec = Recorder.for_scenario(path, scenario, "bench-feed", **kw)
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


def child_cpu(msgs: list, sc, path: Path, span: float, coalesce_s: float | None) -> tuple:
    """(the recorder child's CPU s as it reports it, closing wall s), ``msgs``
    fed through a PipeRecorder evenly over ``span`` wall seconds."""
    rec = pipe_recorder.PipeRecorder(path, sc, "bench-child", coalesce_s=coalesce_s)
    t0 = time.perf_counter()
    for k, m in enumerate(msgs):
        wait = t0 + span * k / len(msgs) - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        rec(m)
    t1 = time.perf_counter()
    report = rec.close()
    closing = time.perf_counter() - t1
    assert report is not None, "the recorder child died"
    rec._proc.wait()  # reaped here, not by close's thread: start_only_cpu counts the reaped
    return report.cpu_s, closing


def start_only_cpu() -> float:
    """CPU s of a recorder child that starts (imports Rerun) and finds no header."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    child = pipe_recorder.RecorderChild()
    os.close(child.fd)
    child.taken = True
    child.proc.communicate()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def print_child(sc, span: float, repeat: int) -> None:
    msgs: list = []
    run_inprocess(sc, 0, telemetry=msgs.append)
    rows = sum(len(m.ticks) for m in msgs)
    print(f"recorder child, {len(msgs)} batches, {rows} rows fed over {span:g} s "
          f"(min of {repeat}, interleaved):")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench_child_") as tmp:
        got: dict[str, list] = {"by rows": [], "0.2 s": [], "start only": []}
        for _ in range(max(1, repeat)):
            got["by rows"].append(child_cpu(msgs, sc, Path(tmp) / "r.rrd", span, None))
            got["0.2 s"].append(child_cpu(msgs, sc, Path(tmp) / "c.rrd", span, 0.2))
            got["start only"].append((start_only_cpu(), 0.0))
    for name, runs in got.items():
        cpu, close = min(c for c, _ in runs), min(w for _, w in runs)
        print(
            f"  {name:10s} child CPU {cpu:.3f} s"
            + (f", closing {close * 1e3:.0f} ms" if close else "")
        )


def compare_recordings(a: Path, b: Path) -> list[str]:
    """The entities of two recordings that differ (see the module docstring)."""
    from dashboards.report import read_recording

    ra, rb = read_recording(a), read_recording(b)
    out = [f"{e} (in one only)" for e in sorted(set(ra.entities) ^ set(rb.entities))]
    for name in sorted(set(ra.entities) & set(rb.entities) - {"__properties"}):
        ea, eb = ra.entities[name], rb.entities[name]
        if _rows(ea) != _rows(eb) or _static(name, ea.static) != _static(name, eb.static):
            out.append(name)
    return out


def _rows(entity) -> tuple[list[str], list[str]]:
    table = entity.table
    if table is None:
        return [], []
    columns = [table[c].to_pylist() for c in table.column_names]
    return table.column_names, sorted(repr(row) for row in zip(*columns, strict=True))


def _static(name: str, static: dict) -> str:
    if name == "scenario/info":  # the run's own: its id, where its scenario file was
        info = json.loads(static["TextDocument:text"][0])
        static = {**static, "TextDocument:text": {k: v for k, v in info.items()
                                                  if k not in ("run_id", "scenario_file")}}  # fmt: skip
    return repr(sorted(static.items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=90.0, help="simulated seconds")
    ap.add_argument("--controller", default="l1")
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs of each kind, interleaved; the minimum counts"
    )
    ap.add_argument("--digest", action="store_true",
                    help="print the digests of five runs' telemetry instead (see above)")  # fmt: skip
    ap.add_argument("--compare", nargs=2, type=Path, metavar="RRD",
                    help="say which entities of two recordings differ instead (see above)")  # fmt: skip
    ap.add_argument("--child", type=float, default=None, metavar="SPAN",
                    help="measure the recorder child alone instead (see above)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.child is not None:
        sc = load("paper", {"scenario.duration_s": args.duration})
        print_child(sc, args.child, args.repeat)
        return 0
    if args.digest:
        print_digests()
        return 0
    if args.compare:
        differ = compare_recordings(*args.compare)
        print(
            "the same rows and static components" if not differ else "differ: " + ", ".join(differ)
        )
        return 1 if differ else 0
    sc = load("paper", {"scenario.duration_s": args.duration, "controller.motion": args.controller})
    tmp = Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    rrd = tmp / "recorded.rrd"

    warm = load("paper", {"scenario.duration_s": 1.0, "controller.motion": args.controller})
    run_inprocess(warm, 0)  # imports, caches: not part of any figure
    record_run_inprocess(warm, 0, tmp / "warm.rrd")
    same_process(warm, tmp / "warm_same.rrd")
    CLOSES.clear()
    plain, tel, rec, same = [], [], [], []
    cpu: dict[str, list[float]] = {"plain": [], "tel": [], "rec": [], "same": []}
    children: list[float] = []
    for _ in range(max(1, args.repeat)):
        plain.append(timed(lambda: run_inprocess(sc, 0))[0])
        cpu["plain"].append(CPU[-1])
        captured: list = []
        sink = captured.append
        tel.append(timed(lambda sink=sink: run_inprocess(sc, 0, telemetry=sink))[0])
        cpu["tel"].append(CPU[-1])
        t, (result, counts) = timed(lambda: record_run_inprocess(sc, 0, rrd))
        rec.append(t)
        cpu["rec"].append(CPU[-1])
        children.append(result.extra["recording"]["recorder"]["cpu_s"])
        same.append(timed(lambda: same_process(sc, tmp / "same.rrd"))[0])
        cpu["same"].append(CPU[-1])
    t_plain, t_tel, t_rec, t_same = min(plain), min(tel), min(rec), min(same)
    own = {k: min(v) for k, v in cpu.items()}  # this process's CPU s
    child = min(children)  # the recorder child's CPU s, as it reported
    close = min(CLOSES)
    info = result.extra["recording"]

    runs = f", min of {args.repeat} interleaved runs each" if args.repeat > 1 else ""
    print(
        f"paper scenario, {args.controller}, {args.duration:g} s simulated, {sc.ticks} ticks{runs}"
    )
    print(f"  unrecorded run               {t_plain:6.2f} s")
    print(f"  telemetry to a list          {t_tel:6.2f} s  ({t_tel / t_plain:.2f}x: producing it)")
    print(f"  recorded, off-core (pipe)    {t_rec:6.2f} s  ({t_rec / t_plain:.2f}x)  <- slowdown")
    print(f"  recorded, same process       {t_same:6.2f} s  ({t_same / t_plain:.2f}x)  (before)")
    print(f"  recording: {info['file_bytes'] / 1e6:.1f} MB, complete={info['complete']}, "
          f"{info['rows_received']} rows")  # fmt: skip
    print(f"  CPU of the simulation's process: unrecorded {own['plain']:.2f} s, telemetry to a "
          f"list {own['tel'] / own['plain']:.2f}x, off-core {own['rec'] / own['plain']:.2f}x "
          f"(+ {child:.2f} s in the recorder child), same process "
          f"{own['same'] / own['plain']:.2f}x")  # fmt: skip
    print(f"  of which the pipe recorder's sink and feeder thread: {info['sink_cpu_s']:.3f} s "
          f"({info['sink_cpu_s'] / own['plain']:.1%} of the unrecorded run's CPU)")  # fmt: skip
    print(f"  closing (end of pipe to the child's report, the file finalised): {close * 1e3:.0f} ms "
          f"({close / t_plain:.1%} of the unrecorded run)")  # fmt: skip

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
                "recorded_same_process_s": round(t_same, 3),
                "recorded_ratio": round(t_rec / t_plain, 3),
                "same_process_ratio": round(t_same / t_plain, 3),
                "cpu_s": {k: round(v, 3) for k, v in own.items()},
                "cpu_ratio_offcore": round(own["rec"] / own["plain"], 3),
                "cpu_ratio_same_process": round(own["same"] / own["plain"], 3),
                "recorder_child_cpu_s": round(child, 3),
                "close_s": round(close, 4),
                "pipe_sink_cpu_s": info["sink_cpu_s"],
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
