"""The distributed runtime: real processes over real Zenoh on 127.0.0.1.

Every run here starts a plant process and one process per agent through the
launcher, which stops them all whatever happens; each test checks that none
is left.
"""

import dataclasses
import os
import threading

import numpy as np
import pytest

from bus import keys
from bus.procs import start_router
from bus.session import free_tcp_port, loopback_endpoint
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.launcher import LaunchOptions, run_processes
from formation.scenario import SCENARIO_DIR, load

PAPER = str(SCENARIO_DIR / "paper.toml")


def short(seconds=5.0, **faults):
    sc = load(PAPER)
    sc = dataclasses.replace(sc, duration=seconds)
    if faults:
        fc = sc.fault_config
        sc = dataclasses.replace(sc, fault_config=dataclasses.replace(fc, **faults))
    return sc


def argv_for(sc, extra=()):
    """Children read the scenario file; the duration is passed as a temp file."""
    return [sc.source, *extra]


@pytest.fixture
def scenario_file(tmp_path):
    def make(seconds, extra_toml=""):
        text = open(PAPER).read().replace("duration_s = 90.0", f"duration_s = {seconds}")
        p = tmp_path / f"s{seconds}.toml"
        p.write_text(text + "\n" + extra_toml)
        return str(p)

    return make


def assert_all_stopped(result):
    codes = result.extra["processes"]["exit_codes"]
    assert codes and all(c is not None for c in codes.values())


def run(path, seed=0, **kw):
    sc = load(path)
    opts = LaunchOptions(
        [path], seed, **{k: v for k, v in kw.items() if k in ("router", "child_extra")}
    )
    hooks = {k: v for k, v in kw.items() if k in ("on_started", "on_session")}
    result = run_processes(sc, opts, **hooks)
    assert_all_stopped(result)
    return sc, result


def digest(result):
    return summary_mod.state_digest(result.final_states)


def test_lockstep_processes_equal_inprocess_bit_for_bit(scenario_file):
    path = scenario_file(6.0)
    sc, result = run(path, seed=3)
    ref = run_inprocess(sc, 3)
    assert digest(result) == digest(ref)
    np.testing.assert_array_equal(result.final_states, ref.final_states)
    assert result.extra["bus"]["deadline_misses"] == 0
    assert result.extra["bus"]["malformed"] == 0
    codes = result.extra["processes"]["exit_codes"]
    assert codes == {"plant": 0, "agent/0": 0, "agent/1": 0, "agent/2": 0}


def test_lossy_delayed_run_completes_and_measures_what_was_injected(scenario_file):
    path = scenario_file(8.0, "[faults]\nseed = 11\nloss = 0.3\ndelay_ms = 100.0\n")
    sc, result = run(path)
    bus = result.extra["bus"]
    tot = bus["total"]
    assert tot["sent"] == 6 * (sc.ticks // sc.agents[0].formation_every)  # 3 robots, 6 links
    loss = tot["dropped"] / tot["sent"]
    assert loss == pytest.approx(0.3, abs=0.05)
    for link in bus["links"].values():
        assert link["median_s"] == pytest.approx(0.1, abs=1e-6)  # measured at the receiver
    ref = run_inprocess(sc, 0)  # faults are seeded: the in-process run drops the same ones
    assert digest(result) == digest(ref)


def test_partition_heals_and_the_formation_recovers(scenario_file):
    path = scenario_file(
        25.0, '[faults]\n[[faults.partitions]]\nstart_s = 4.0\nend_s = 9.0\nlinks = "all"\n'
    )
    sc, result = run(path)
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["bus"]["total"]["partitioned"] == 6 * int(5.0 / sc.formation_period)
    assert s["collisions"] == 0 and s["fallen"] == 0
    assert s["formation_error_m"]["final"] < 0.2  # re-formed after the cut


def test_killed_agent_is_seen_gone_and_the_run_still_ends_with_an_account(scenario_file):
    path = scenario_file(8.0)
    sc, result = run(path, child_extra={"agent/2": ["--fail-at-tick", "400"]})
    procs = result.extra["processes"]
    assert procs["exit_codes"]["agent/2"] == 17
    assert "agent/2" in procs["agents_gone"]
    assert 1.9 <= procs["agents_gone"]["agent/2"] <= 3.0  # tick 400 = 2.0 s
    s = summary_mod.build(sc, result, "processes", 0)
    assert s["fallen"] >= 1  # no brain, no torque: robot 2 falls and becomes an obstacle
    assert s["ticks"] == sc.ticks


def test_malformed_messages_on_every_key_are_counted_and_ignored(scenario_file):
    path = scenario_file(6.0)

    def inject(session, run_id):
        for key in (
            keys.sensor(run_id, 0),
            keys.command(run_id, 1),
            keys.share(run_id, 2),
            keys.control(run_id, "launcher"),
            keys.control(run_id, "plant"),
        ):
            session.put(key, b"\x00garbage")

    sc, result = run(path, on_started=inject)
    bus = result.extra["bus"]
    # sensor/0: agent 0; command/1: the plant; share/2: the three agents (all listen on
    # share/*); control/launcher: the plant, three agents and the launcher (control/*);
    # control/plant: the launcher.
    assert bus["malformed"] == 1 + 1 + 3 + 5 + 1
    assert digest(result) == digest(run_inprocess(sc, 0))  # and nothing else changed


def test_two_runs_at_once_do_not_see_each_other(scenario_file):
    path = scenario_file(5.0)
    out = {}

    def go(seed):
        out[seed] = run(path, seed=seed)

    threads = [threading.Thread(target=go, args=(s,)) for s in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=240)
    for seed, (sc, result) in out.items():
        assert digest(result) == digest(run_inprocess(sc, seed))
        assert result.extra["bus"]["malformed"] == 0
    assert len(out) == 2


def test_client_mode_through_a_router(scenario_file):
    path = scenario_file(4.0)
    endpoint = loopback_endpoint(free_tcp_port())
    router = start_router(endpoint)
    try:
        sc, result = run(path, router=endpoint)
    finally:
        router.stop()
    assert digest(result) == digest(run_inprocess(sc, 0))


def test_no_child_outlives_the_runs():
    mine = str(os.getpid())
    left = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = f.read().rsplit(")", 1)[1].split()[1]
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if ppid == mine and "formation.cli" in cmd:
            left.append(cmd)
    assert left == []


def _children_of(pid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(p))
            except OSError:
                pass
    return out


def test_ctrl_c_stops_every_child(scenario_file, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    path = scenario_file(60.0)
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation.cli", "run", path, "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        kids: list[int] = []
        while len(kids) < 4 and time.monotonic() < deadline:  # plant + 3 agents started
            kids = _children_of(proc.pid)
            if proc.poll() is not None:
                break
        assert len(kids) >= 4, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1]
    for pid in kids:
        assert (
            not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        )
