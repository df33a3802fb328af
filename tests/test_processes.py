"""The distributed runtime: real processes over real Zenoh on 127.0.0.1.

Every run here starts a plant process and one process per agent through the
launcher, which stops them all whatever happens; a fixture checks after every
test that none is left.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from agents.protocol import ENUMERATE_UP_TO
from bus import keys
from bus.procs import Child, start_router_on_a_free_port
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.launcher import Launcher, LaunchError, LaunchOptions, run_processes, scenario_args
from formation.result import interruption_of
from formation.scenario import load


def _children_of(pid: int) -> list[tuple[int, str]]:
    out = []
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{p}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append((int(p), cmd))
    return out


@pytest.fixture(autouse=True)
def no_child_outlives_the_test():
    yield
    left = [cmd for _, cmd in _children_of(os.getpid()) if "formation.cli" in cmd]
    assert left == []


def paper(seconds: float, **overrides):
    return load("paper", {"scenario.duration_s": seconds, **overrides})


def run(sc, seed=0, **kw):
    opts = LaunchOptions(scenario_args(sc), seed, **{k: v for k, v in kw.items()
                                                     if k in ("router", "child_extra", "record", "record_path")})  # fmt: skip
    hooks = {k: v for k, v in kw.items() if k in ("on_started", "on_session")}
    result = run_processes(sc, opts, **hooks)
    codes = result.extra["processes"]["exit_codes"]
    assert codes and all(c is not None for c in codes.values())
    return result


def digest(result):
    return summary_mod.state_digest(result.final_states)


def why_not_equal(result) -> str:
    """What a distributed run that differs from the in-process run says about itself."""
    lives = [{k: v for k, v in life.items() if k in ("agent", "incarnation", "joined_tick",
             "share_waits", "share_misses", "stale_readings", "no_reading", "shares_discarded")}
             for life in result.extra["agent_lives"]]  # fmt: skip
    bus = result.extra["bus"]
    return (f"membership {result.extra['membership']}; deadline misses "
            f"{bus.get('deadline_misses')}; agent lives {lives}")  # fmt: skip


def test_lockstep_processes_equal_inprocess_bit_for_bit():
    sc = paper(6.0)
    result = run(sc, seed=3)
    ref = run_inprocess(sc, 3)
    assert digest(result) == digest(ref), why_not_equal(result)
    assert result.extra["bus"]["deadline_misses"] == 0
    assert result.extra["bus"]["malformed"] == 0
    codes = result.extra["processes"]["exit_codes"]
    assert codes == {"plant": 0, "agent/0": 0, "agent/1": 0, "agent/2": 0}
    s = summary_mod.build(sc, result, "processes", 3)
    r = summary_mod.build(sc, ref, "inprocess", 3)
    assert s["formation_error_m"] == r["formation_error_m"]
    # every process said what it ran, the same as this one: one code for the run
    assert set(s["codes"]) == {"plant", "agent/0", "agent/1", "agent/2"} and r["codes"] == {}
    assert s["code"] == r["code"] and not s["code"].startswith("mixed")


def test_a_target_that_waits_for_the_team_keeps_the_modes_equal():
    """The schedule delay D travels in the shares (agents/pace.py): the processes run ends
    on the in-process run's digest, and the target did wait."""
    sc = paper(4.0, **{"target.pace_lag_m": [0.5, 2.0]})  # the start's lags slow it
    result = run(sc)
    ref = run_inprocess(sc, 0)
    assert ref.history.arrays()["behind"][-1] > 0.5
    assert digest(result) == digest(ref), why_not_equal(result)
    assert result.history.arrays()["behind"][-1] == ref.history.arrays()["behind"][-1]


def test_a_team_large_enough_for_scipys_assignment_keeps_every_agent():
    """Eight robots: the assignment uses scipy (agents.protocol.ENUMERATE_UP_TO). Imported at
    the first protocol tick, every agent of the team missed the plant's deadline and was
    counted gone for the whole run; the import now happens before READY."""
    n = ENUMERATE_UP_TO + 1
    sc = paper(0.5, **{"robots": [], "team.count": n, "obstacles": []})
    result = run(sc)
    assert result.extra["membership"] == []
    assert result.extra["bus"]["deadline_misses"] == 0
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)


def test_the_recorder_gets_the_scenario_the_run_got(tmp_path):
    """--set overrides reach the recorder process too: it once got the bare file, and the
    recording of a 4-robot team had the paper's 3 robots in its views and its map."""
    from dashboards.report import read_recording

    sc = paper(0.5, **{"robots": [], "team.count": 4, "obstacles": []})
    path = tmp_path / "run.rrd"
    result = run(sc, record_path=str(path))
    assert result.extra["recording"]["complete"]
    info = read_recording(path).info()
    assert info["n_robots"] == 4 and info["duration_s"] == 0.5


def test_faults_on_every_channel_bite_are_measured_and_keep_the_modes_equal():
    sc = paper(6.0, **{
        "faults.seed": 11,
        "faults.sensor": {"loss": 0.2, "delay_ms": 5.0},
        "faults.command": {"loss": 0.1, "delay_ms": 10.0, "jitter_ms": 4.0},
        "faults.share": {"loss": 0.3, "delay_ms": 100.0, "duplicate": 0.05},
    })  # fmt: skip
    result = run(sc)
    ref = run_inprocess(sc, 0)
    assert digest(result) == digest(ref), why_not_equal(
        result
    )  # the same seeded faults, applied by the same code
    ch = result.extra["bus"]["channels"]
    n = sc.ticks
    assert ch["sensor"]["sent"] == 3 * n and ch["command"]["sent"] == 3 * n
    for name, loss in (("sensor", 0.2), ("command", 0.1), ("share", 0.3)):
        assert ch[name]["dropped"] / ch[name]["sent"] == pytest.approx(loss, abs=0.04), name
    assert ch["sensor"]["median_s"] == pytest.approx(0.005, abs=1e-9)  # one tick late
    assert ch["share"]["median_s"] == pytest.approx(0.1, abs=1e-9)
    assert 0.010 <= ch["command"]["median_s"] <= 0.015  # 10 +- 4 ms, on the tick grid
    quiet = run_inprocess(paper(6.0), 0)
    assert digest(ref) != digest(quiet)  # and the faults changed the run


def test_a_crashed_agent_really_dies_comes_back_and_the_team_reforms(tmp_path):
    sc = paper(7.0, **{"faults.crashes": [{"agent": 1, "at_s": 2.5, "down_s": 2.0}]})
    result = run(sc, record=True, record_path=str(tmp_path / "run.rrd"))
    rec = result.extra["recording"]
    # Both lives' telemetry is in the recording; the killed one never said what it sent.
    assert rec["complete"] and rec["unchecked"] == ["agent/1"], rec["missing"]
    assert rec["rows_received"] > rec["rows_sent"]
    pids = result.extra["processes"]["pids"]["agent/1"]
    assert len(pids) == 2 and pids[0] != pids[1]  # killed and started again
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["fallen"] == 0  # the firmware held it upright while it was down
    kinds = [(e["kind"], e["agent"]) for e in s["membership"]]
    assert kinds == [("crash", 1), ("restart", 1)]
    h = result.history.arrays()
    t, team = h["t"], h["team_size"]
    down = (t > 3.0) & (t < 4.5)
    assert (team[down][:, [0, 2]] == 2).all()  # the survivors re-formed without it
    assert (team[down][:, 1] == 0).all()
    assert (team[t > 5.5] == 3).all()  # and with it once it was back
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)
    # The killed life's counters come from its journal: the same names as a finished life's.
    first, *rest = s["agent_lives"]
    assert all(set(life) == set(first) for life in rest)
    assert "overridden_commands" in first and "predicted_ticks" in first
    # each life is a process of its own: the restarted one reported its code; the killed one
    # never reported (its counters are its journal's), so it claims nothing
    assert set(s["codes"]) == {"plant", "agent/0", "agent/1#1", "agent/2"}


def test_a_scheduled_pause_does_not_slow_the_run_and_is_accounted_for():
    # 2 s: longer than the link lease (1 s), so the stopped process loses its links; one
    # tick after a protocol tick, so that its share of that tick may not be flushed yet
    sc = paper(6.0, **{"faults.pauses": [{"agent": 2, "at_s": 2.005, "pause_s": 2.0}]})
    t0 = time.perf_counter()
    result = run(sc)
    wall = time.perf_counter() - t0
    s = summary_mod.build(sc, result, "processes", 0)
    assert [(e["kind"], e["agent"], e["t"]) for e in s["membership"]] == [
        ("pause", 2, 2.005), ("resume", 2, 4.005)
    ]  # fmt: skip
    assert s["fallen"] == 0 and s["bus"]["deadline_misses"] == 0
    assert wall < 120  # it ran at its pace (a crawl would take many minutes)
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)


def test_a_pause_to_the_end_of_the_run_is_accounted_for_as_a_frozen_life(tmp_path):
    """A pause that lasts past the end is allowed (the agent stays frozen to the end). The
    launcher waited 10 s for the frozen agent's report and 10 s for it to exit, took the
    wall time after the first wait, and the recording called the frozen agent's streams
    unexpected (INCOMPLETE)."""
    sc = paper(3.0, **{"faults.pauses": [{"agent": 2, "at_s": 2.0, "pause_s": 5.0}]})
    path = tmp_path / "run.rrd"
    result = run(sc, record_path=str(path))
    rec = result.extra["recording"]
    assert rec["complete"], rec  # the frozen life is not checked, as a killed one is not
    lives = [life for life in result.extra["agent_lives"] if life["agent"] == 2]
    assert lives and lives[-1]["ticks"] > 0  # its journal stands for its report
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)


def test_an_agent_frozen_from_outside_does_not_hang_the_run():
    sc = paper(12.0)
    frozen = {}

    def freeze(session, run_id):
        def act():
            me = os.getpid()
            agent = next(p for p, cmd in _children_of(me) if "agent" in cmd and "--id 1" in cmd)
            frozen["pid"] = agent
            os.kill(agent, signal.SIGSTOP)
            time.sleep(3.0)  # the fault under test: a 3 s freeze, not synchronisation
            os.kill(agent, signal.SIGCONT)

        threading.Thread(target=act, daemon=True).start()

    result = run(sc, on_started=freeze)
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["ticks"] == sc.ticks and s["fallen"] == 0
    kinds = [e["kind"] for e in s["membership"] if e["agent"] == 1]
    assert "gone" in kinds  # seen gone through liveliness, not waited for


def test_malformed_messages_on_every_key_are_counted_and_ignored():
    sc = paper(3.0)

    def inject(session, run_id):
        for key in (
            keys.sensor(run_id, 0),
            keys.command(run_id, 1),
            keys.share(run_id, 2),
            keys.control(run_id, "launcher"),
            keys.control(run_id, "plant"),
        ):
            session.put(key, b"\x00garbage")

    result = run(sc, on_started=inject)
    bus = result.extra["bus"]
    # sensor/0: agent 0; command/1: the plant; share/2: the three agents (all listen on
    # share/*); control/launcher: the plant, three agents and the launcher (control/*);
    # control/plant: the launcher.
    assert bus["malformed"] == 1 + 1 + 3 + 5 + 1
    assert bus["malformed_at_launcher"] == 2
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(
        result
    )  # and nothing else changed


def test_two_runs_at_once_do_not_see_each_other():
    sc = paper(3.0)
    out = {}

    def go(seed):
        out[seed] = run(sc, seed=seed)

    threads = [threading.Thread(target=go, args=(s,)) for s in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=240)
    assert len(out) == 2
    for seed, result in out.items():
        assert digest(result) == digest(run_inprocess(sc, seed)), why_not_equal(result)
        assert result.extra["bus"]["malformed"] == 0


def test_a_hub_port_taken_before_the_launcher_listens_is_picked_anew(monkeypatch):
    # What made two runs at once fail now and then: the port the launcher picked was free
    # when picked and taken (here by a listening socket) when its session opened.
    import socket

    import formation.launcher as launcher_mod

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        first = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        monkeypatch.setattr(launcher_mod, "loopback_endpoint", lambda secure: first)
        sc = paper(1.0)
        result = run(sc)
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)


def test_client_mode_through_a_router():
    sc = paper(3.0)
    router, endpoint = start_router_on_a_free_port()
    try:
        result = run(sc, router=endpoint)
    finally:
        router.stop()
    assert digest(result) == digest(run_inprocess(sc, 0)), why_not_equal(result)


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_ctrl_c_stops_every_child_and_writes_the_partial_summary(tmp_path):
    """As `timeout -s INT` does it: SIGINT to the launcher, then to its whole process group
    (a terminal's Ctrl-C is the second alone). The plant stops where it is and reports the
    ticks run; it once went on ticking, and the run printed only "interrupted"."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation.cli", "run", "paper", "--duration", "300",
         "--out", str(out), "--no-record"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        kids: list[tuple[int, str]] = []
        plant = None
        while time.monotonic() < deadline and proc.poll() is None:
            kids = _children_of(proc.pid)
            plant = next((p for p, cmd in kids if " plant " in cmd), None)
            # Start-up (imports, the bus) costs the plant about a second of CPU: 3 s is ticks.
            if len(kids) >= 4 and plant is not None and _cpu_seconds(plant) > 3.0:
                break
            time.sleep(0.1)  # polling /proc for children that appear; no event to wait on
        assert plant is not None and len(kids) >= 4, proc.communicate()
        os.kill(proc.pid, signal.SIGINT)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("formation run: interrupted at tick ") and "partial summary" in last
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and 0 < s["ticks"] < 60000
    assert f"interrupted at tick {s['ticks']} " in last and s["interrupted"] in last
    assert (out / "history.npz").exists()
    for pid, _ in kids:
        assert (
            not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        )


def _interrupt_when(tick: int, act):
    """A progress callback that calls ``act`` once the plant reported ``tick``."""
    done = []

    def progress(k: int, _ticks: int) -> None:
        if k >= tick and not done:
            done.append(k)
            act()

    return progress


def _raise_interrupt() -> None:
    raise KeyboardInterrupt


def test_ctrl_c_of_the_launcher_alone_stops_the_plant_where_it_is():
    """SIGINT to the launcher only (`kill -INT`): its STOP "interrupted" reaches the plant,
    which reports the ticks it ran; the launcher once waited 3 s for a plant that never
    looked at it, and had no partial result."""
    sc = paper(60.0)
    opts = LaunchOptions(scenario_args(sc), 0)
    with pytest.raises(KeyboardInterrupt) as exc:
        run_processes(sc, opts, progress=_interrupt_when(400, _raise_interrupt))
    stop = interruption_of(exc.value)
    assert stop is not None and stop.partial is not None, stop
    ticks = stop.partial.ticks
    assert 400 <= ticks < sc.ticks and stop.partial.extra["complete"] is False
    assert stop.account == f"interrupted at tick {ticks} (t = {ticks * 0.005:.2f} s)"
    codes = stop.partial.extra["processes"]["exit_codes"]
    assert codes["plant"] == 0 and all(c is not None for c in codes.values()), codes
    s = summary_mod.build(sc, stop.partial, "processes", 0)
    assert s["complete"] is False and s["ticks"] == ticks


def test_ctrl_c_of_the_plant_alone_ends_the_run_with_a_partial_result():
    """A plant interrupted on its own (its terminal's Ctrl-C) reports the ticks it ran; the
    launcher ends the run with that partial result instead of calling it complete."""
    sc = paper(60.0)
    launcher = Launcher(sc, LaunchOptions(scenario_args(sc), 0))

    def sigint_the_plant() -> None:
        launcher.children[keys.PLANT].signal(signal.SIGINT)

    launcher.progress = _interrupt_when(400, sigint_the_plant)
    with pytest.raises(KeyboardInterrupt) as exc:
        launcher.run()
    stop = interruption_of(exc.value)
    assert stop is not None and stop.partial is not None, stop
    ticks = stop.partial.ticks
    assert 400 <= ticks < sc.ticks
    assert stop.account == f"the plant was interrupted at tick {ticks} (t = {ticks * 0.005:.2f} s)"
    assert stop.partial.extra["processes"]["exit_codes"]["plant"] == 130
    assert "plant: interrupted at tick" in launcher.children[keys.PLANT].tail()


def _by_hand(endpoint: str, run_id: str, plant: list[str], agent: list[str]) -> list[Child]:
    """A plant and three agents started as by hand (each with its own flags)."""
    common = ["paper", "--duration", "2", "--run-id", run_id, "--router", endpoint]
    cli = [sys.executable, "-m", "formation.cli"]
    out = [Child([*cli, "plant", *common, *plant])]
    out += [Child([*cli, "agent", *common, "--id", str(i), *agent]) for i in range(3)]
    return out


def _attach(endpoint: str, run_id: str) -> LaunchError:
    sc = paper(2.0)
    opts = LaunchOptions(scenario_args(sc), 0, router=endpoint, spawn=False, run_id=run_id)
    with pytest.raises(LaunchError) as err:
        run_processes(sc, opts)
    return err.value


def _refused_attach(run_id: str, plant: list[str], agent: list[str]):
    """Processes started by hand with these flags, through a router, and a launcher that
    attaches to them and refuses: (its error, the processes' exit codes, the processes)."""
    router, endpoint = start_router_on_a_free_port()
    procs: list[Child] = []
    try:
        procs = _by_hand(endpoint, run_id, plant, agent)
        err = _attach(endpoint, run_id)
        codes = [c.proc.wait(timeout=30) for c in procs]
    finally:
        for c in procs:
            c.stop()
        router.stop()
    return err, codes, procs


def test_attach_refuses_hand_started_processes_that_run_another_scenario():
    """The processes' READY says what they resolved: a plant given --share-loss alone (share
    faults act at the receiving agents: it did nothing, while the summary said it did) and
    agents given --controller pid (the summary said l1, the digest was PID's) are refused,
    named, before START; they hear why and stop."""
    err, codes, procs = _refused_attach("byhand2", ["--share-loss", "0.5"], ["--controller", "pid"])
    assert str(err) == (
        "plant runs a different scenario than the launcher: faults.channels.share.loss 0.5 vs "
        "the launcher's 0.0; agent/0, agent/1, agent/2 run a different scenario than the "
        "launcher: controller pid vs the launcher's l1, agents.*.motion.controller pid vs the "
        "launcher's l1 (every process of a run needs the same scenario and flags)"
    )
    assert codes == [3, 3, 3, 3]
    assert all("the launcher stopped the run before START: failed: plant runs" in c.tail(1)
               for c in procs)  # fmt: skip


def test_attach_refuses_a_plant_with_scheduled_crashes_and_the_plant_stops():
    """A plant started by hand with --crash under --attach: the launcher once failed with a
    KeyError traceback when the plant asked it to kill an agent it had not started, and the
    plant then waited two minutes for the answer; now refused before START, in one line."""
    err, codes, _ = _refused_attach("byhand3", ["--crash", "1@1"], [])
    assert str(err) == ("plant has scheduled crashes or pauses, which need the launcher to start "
                        "the processes (not --attach)")  # fmt: skip
    assert codes == [3, 3, 3, 3]


def test_the_real_time_clock_paces_the_run_by_the_wall_clock():
    sc = paper(2.0, **{"runtime.clock": "realtime"})
    result = run(sc)
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["ticks"] == sc.ticks
    # Paced, never ahead of the wall clock (lock-step runs this team at several times it).
    assert s["wall_time_s"] >= 0.95 * sc.duration
    assert s["real_time_factor"] <= 1.05
    assert result.extra["bus"]["channels"]["command"]["delivered"] > 0.5 * 3 * sc.ticks


def test_hand_started_processes_through_a_router_are_coordinated_by_attach(tmp_path):
    """The README's by-hand deployment: a router, the plant and each agent started on their
    own, then `formation run --attach` with the same run id; lock-step, so the result is the
    in-process run's bit for bit."""
    router, endpoint = start_router_on_a_free_port()
    common = ["paper", "--duration", "2", "--run-id", "byhand1", "--router", endpoint]
    cli = [sys.executable, "-m", "formation.cli"]
    children = []
    try:
        children.append(subprocess.Popen([*cli, "plant", *common], stderr=subprocess.PIPE))
        for i in range(3):
            children.append(
                subprocess.Popen([*cli, "agent", *common, "--id", str(i)], stderr=subprocess.PIPE)
            )
        out = tmp_path / "run"
        launcher = subprocess.run(
            [*cli, "run", *common, "--attach", "--no-record", "--out", str(out)],
            capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert launcher.returncode == 0, launcher.stderr
        codes = [c.wait(timeout=30) for c in children]
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
                c.wait()
        router.stop()
    assert codes == [0, 0, 0, 0]
    s = json.loads((out / "summary.json").read_text())
    sc = paper(2.0)
    assert s["ticks"] == sc.ticks and s["mode"] == "processes"
    assert s["final_state_digest"] == digest(run_inprocess(sc, 0))


def test_a_default_formation_run_records_to_the_end(tmp_path):
    """`formation run` with no flags but a short duration: processes, lock-step, and the
    recorder process writing a complete recording into the run folder."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "formation.cli", "run", "--duration", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "processes" and s["scenario"] == "paper" and s["ticks"] == 200
    assert s["recording"]["complete"] is True
    assert s["recording"]["path"] == str((out / "recording.rrd").resolve())
    assert (out / "recording.rrd").stat().st_size > 10_000
    assert "(complete)" in proc.stdout
    assert {p.name for p in out.iterdir()} >= {"history.npz", "trajectories.png"}
