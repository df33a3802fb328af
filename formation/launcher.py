"""``formation run --mode processes``: one process for the plant, one per agent.

The launcher is the hub of the peer-to-peer bus (it listens on one loopback port; every
child connects to it and gossip meshes the rest), or, with ``--router``/``[bus] mode =
"client"``, every process is a client of a Zenoh router. It declares its own liveliness
(children stop when it disappears; on Linux they also get SIGTERM from the kernel when it
dies), waits until every child is alive and READY (a start-up timeout names who is missing
and its last words), starts the run, carries out the scheduled process faults the plant asks
for (SIGKILL and restart, SIGSTOP and SIGCONT), watches progress (a run that stops moving
for ``watchdog_s`` is ended with an account of who it was waiting for), collects the typed
reports, and stops every child on success, on failure and on Ctrl-C.

A run whose processes resolved another scenario than its own (their READY says,
:mod:`formation.same_scenario`) is refused before START; the recording's path and the
credentials' roles are checked before anything starts; a refused or failed run tells its
processes (STOP "failed: ...": those started by hand stop too). On Ctrl-C the plant reports
the ticks it ran: the run ends with a partial result (``formation.result.interrupted``).
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import AliveWatcher, declare_alive
from bus.messages import Control, ControlKind, ControlParts, MessageError, RunBounds, encode
from bus.procs import Child
from bus.session import publisher, wait_matched
from bus.topology import client_config, hub_config, loopback_endpoint, open_hub, tuning_of
from formation import nodes
from formation.journal import read_journal
from formation.placement import PLACED_BY_FLAGS, RunPlace, run_place
from formation.reports import AgentReport, PlantReport, ReportError, parse_report, rejected
from formation.reports import tick_errors as tick_errors  # where it was
from formation.result import RunResult, assemble, interrupted
from formation.same_scenario import fingerprint, mismatch, mismatch_line, resolved_form
from formation.same_scenario import scenario_args as scenario_args  # where it was
from formation.scenario import Scenario

log = logging.getLogger("formation.launcher")


class LaunchError(RuntimeError):
    """A distributed run that could not complete; the message says why in one line."""


@dataclass
class LaunchOptions:
    """How ``formation run`` starts a distributed run (from the CLI's flags)."""

    scenario_args: list[str]  # passed to every child: scenario path and --set overrides
    seed: int
    clock: str | None = None  # None: the scenario's own (runtime.clock)
    router: str | None = None  # client mode through this router endpoint
    record: bool = False
    child_extra: dict[str, list[str]] = field(default_factory=dict)  # role -> extra args
    python: str = sys.executable
    spawn: bool = True  # False: coordinate processes started elsewhere (containers, by hand)
    run_id: str | None = None
    record_path: str | None = None  # a recorder process writes the run's Rerun recording here
    view: bool = False  # ... and streams it to a viewer too
    work_dir: str | None = None  # agents' journals go here (default: a temporary folder)
    secure: bool = False  # mutual TLS + access control with per-run credentials (docs/security.md)
    credentials: str | None = None  # an existing credentials folder (else made for the run)
    credentials_dir: str | None = None  # where this run's credentials are made
    place: RunPlace | None = None  # decided already (run_place of these flags); None: here


class Launcher:
    """One distributed run: the children, the bus hub, the control traffic."""

    def __init__(self, scenario: Scenario, opts: LaunchOptions,
                 progress: Callable[[int, int], None] | None = None) -> None:  # fmt: skip
        self.scenario = sc = scenario
        self.opts = opts
        self.progress = progress
        self.rt = sc.runtime
        if opts.record_path:  # before anything starts: one line naming the flag
            from dashboards.rrd import RecordingPathError, check_writable

            try:
                check_writable(opts.record_path)
            except RecordingPathError as exc:
                raise LaunchError(f"--record {exc}") from None
        self.form = resolved_form(sc, opts.seed)  # what every process must run (READY says)
        self.fingerprint = fingerprint(self.form)
        self.mismatched: dict[str, str] = {}  # role -> how its scenario differs
        self.started = False  # START sent
        # The flags, then the environment, then [bus] (formation.placement).
        self.place = place = opts.place or run_place(
            sc.bus, router=opts.router, secure=opts.secure, credentials=opts.credentials,
            run_id=opts.run_id)  # fmt: skip
        # Credentials given are for one run (their credentials.json says which): without
        # --run-id that is the run; a --run-id naming another is refused below, both named.
        self.run_id = opts.run_id or place.credentials_run or keys.new_run_id()
        self.secure = secure = place.secure
        tuning = tuning_of(sc.bus)
        self.router = router = place.router
        hub = place.hub
        self.hub_picked = not router and not hub  # another port if it is taken (open_hub)
        if router:
            self.own_cfg = client_config(router, secure=secure, **tuning)
            self.bus_args = ["--router", router]
        else:
            hub = hub or loopback_endpoint(secure=secure)
            self.own_cfg = hub_config(hub, secure=secure, **tuning)
            self.bus_args = ["--connect", hub]
        self.children: dict[str, Child] = {}
        self.retired: list[tuple[str, Child]] = []  # killed or replaced incarnations
        self.frozen: set[str] = set()  # paused (SIGSTOP) and not resumed: they cannot report
        self.pids: dict[str, list[int]] = {}
        self.incarnation = [0] * sc.n_agents
        self._tmp = None
        if opts.work_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="formation-")
            self.work = Path(self._tmp.name)
        else:
            self.work = Path(opts.work_dir)
        if secure:
            self.credentials = self._credentials()
            self.own_cfg = self.own_cfg.with_credentials(
                self.credentials, keys.LAUNCHER, run_id=self.run_id
            )
            self.bus_args += ["--credentials", self.credentials]
        self.reports: dict[tuple[str, int], PlantReport | AgentReport] = {}
        self.bad_reports: list[str] = []
        self.report_parts = ControlParts()  # reports longer than one control message
        self.journals: dict[tuple[int, int], Path] = {}
        self.last_progress = (0, time.monotonic(), "")

    def _credentials(self) -> str:
        """The run's credentials folder: the one given, or a new one with a key per role."""
        from bus.security import RunCredentials, team_roles

        if self.place.credentials:
            self._check_roles(self.place.credentials)
            return self.place.credentials
        base = Path(self.opts.credentials_dir) if self.opts.credentials_dir else self.work
        roles = team_roles(self.scenario.n_agents, recorder=bool(self.opts.record_path))
        return str(RunCredentials.create(base / "credentials", self.run_id, roles).folder)

    def _check_roles(self, folder: str) -> None:
        """Given credentials hold a role for every process this launcher starts."""
        from bus.security import RunCredentials

        need = [*self.roles(), *([keys.RECORDER] if self.opts.record_path else [])]
        missing = [r for r in need if r not in RunCredentials.load(folder).roles]
        if missing and self.opts.spawn:
            hint = " (the run records: --no-record, or credentials made with --recorder)"
            raise LaunchError(f"--credentials {folder}: no {', '.join(missing)} role"
                              + (hint if keys.RECORDER in missing else ""))  # fmt: skip

    # -- children ------------------------------------------------------------------
    def _argv(self, role: str, incarnation: int = 0, joined: int = 0,
              peers: list[int] | None = None) -> list[str]:  # fmt: skip
        o = self.opts
        base = [o.python, "-m", "formation.cli"]
        # The clock asked for, or the scenario's: a child refuses a --clock that its --set
        # runtime.clock contradicts (that one would win and the summary say the other).
        clock = o.clock or self.scenario.runtime.clock
        common = [*o.scenario_args, "--run-id", self.run_id, "--seed", str(o.seed),
                  "--clock", clock, *self.bus_args]  # fmt: skip
        if o.record or o.record_path:  # a recorder with nothing to record would be a trap
            common.append("--publish-telemetry")
        extra = o.child_extra.get(role, [])
        if role == keys.PLANT:
            return [*base, "plant", *common, *extra]
        i = int(role.split("/")[1])
        journal = self.work / f"agent-{i}.{incarnation}.jsonl"
        self.journals[(i, incarnation)] = journal
        argv = [*base, "agent", *common, "--id", str(i), "--journal", str(journal), *extra]
        if incarnation:
            argv += ["--incarnation", str(incarnation), "--joined-tick", str(joined),
                     "--peers", ",".join(map(str, peers or []))]  # fmt: skip
        return argv

    def _spawn(self, role: str, argv: list[str]) -> Child:
        child = Child(argv, unset=PLACED_BY_FLAGS)
        self.children[role] = child
        self.pids.setdefault(role, []).append(child.pid)
        return child

    def roles(self) -> list[str]:
        return [keys.PLANT, *(keys.agent_role(i) for i in range(self.scenario.n_agents))]

    # -- the run ----------------------------------------------------------------------
    def run(
        self, on_session: Callable | None = None, on_started: Callable | None = None
    ) -> RunResult:
        """The whole run: spawn, START, the plant's progress, the reports, STOP; every child
        stopped however it ends. ``on_session``/``on_started``: hooks for tests (a session
        of the launcher's, its run id)."""
        sc, opts = self.scenario, self.opts
        if not opts.spawn and (sc.fault_config.crashes or sc.fault_config.pauses):
            raise LaunchError("scheduled crashes and pauses need the launcher to start the "
                              "processes (not --attach)")  # fmt: skip
        attached = None
        start = time.perf_counter()
        t_start = start
        wall = 0.0
        stopped: KeyboardInterrupt | None = None
        account = ""
        # exact_threads=False: a process that launches several runs keeps its first Zenoh
        # runtime; the run's processes get the run's threads (bus/runtime.py).
        session, self.own_cfg = open_hub(self.own_cfg, self.hub_picked, exact_threads=False)
        if self.own_cfg.listen and self.hub_picked:  # the children connect where it listens
            self.bus_args[self.bus_args.index("--connect") + 1] = self.own_cfg.listen[0]
        with session:
            self.control: Fifo[Control] = Fifo()
            sub = Subscription(session, keys.any_control(self.run_id), self.control.sink,
                               bounds=RunBounds(sc.n_agents, sc.ticks))  # fmt: skip
            self.watcher = AliveWatcher(session, self.run_id)
            token = declare_alive(session, self.run_id, keys.LAUNCHER)
            self.pub = publisher(session, keys.control(self.run_id, keys.LAUNCHER))
            try:
                if on_session is not None:
                    attached = on_session(session, self.run_id)
                t_start = self._start_everyone()
                if on_started is not None:
                    on_started(session, self.run_id)
                self._until_plant_done()
                self._send(ControlKind.STOP, sc.ticks, nodes.STOP_FINISH)
                self._collect_agents(timeout=10.0)
                self._send(ControlKind.STOP, sc.ticks, nodes.STOP_EXIT)
                wall = time.perf_counter() - t_start
                self._let_exit(timeout=10.0)
            except KeyboardInterrupt as exc:
                stopped = exc
                account = ("the plant was " if exc.args == ("plant",) else "") + self._interrupted()
                wall = time.perf_counter() - t_start
            except Exception as exc:
                # Processes started by hand hear why and stop, as the launcher's own do.
                why = exc if isinstance(exc, LaunchError) else f"{type(exc).__name__}: {exc}"
                self._send(ControlKind.STOP, self.last_progress[0], f"{nodes.STOP_FAILED}: {why}")
                if not opts.spawn:  # they exit on it: the time it needs to get there (a close
                    self.watcher.wait_gone(self.roles(), 2.0)  # does not flush)
                raise
            finally:
                malformed_here = sub.snapshot()
                if attached is not None:
                    attached.close()
                codes = self._stop_all()
                sub.close()
                self.watcher.close()
                token.undeclare()
        if stopped is not None:
            partial = None
            if (keys.PLANT, 0) in self.reports:
                partial = self._assemble(wall)
                partial.extra["complete"] = False
                partial.extra["processes"] = {"run_id": self.run_id, "exit_codes": codes,
                                              "pids": self.pids, **self._security()}  # fmt: skip
                self._add_recording(partial)
            if self._tmp is not None:
                self._tmp.cleanup()
            raise interrupted(stopped, partial, account) from None
        result = self._assemble(wall)
        self._add_recording(result)
        result.extra["bus"]["malformed_at_launcher"] = malformed_here["rejected"]
        result.extra["bus"]["malformed"] += malformed_here["rejected"]
        result.extra["processes"] = {
            "run_id": self.run_id, "exit_codes": codes, "pids": self.pids,
            "startup_s": t_start - start, "router": self.router, "bad_reports": self.bad_reports,
            "tick_errors": self._tick_errors(), **self._security(),
        }  # fmt: skip
        if self._tmp is not None:
            self._tmp.cleanup()
        return result

    def _add_recording(self, result: RunResult) -> None:
        """The summary's ``recording`` section, if this launcher started the recorder: one
        definition of complete for every mode (dashboards.recording), from the recorder's
        report or, if it died, from its file; a life killed or frozen before its report (a
        scheduled crash, a pause to the end) is not checked (what it sent is unknown)."""
        from dashboards.recording import RecorderReport, recording_summary

        child = self.children.get(keys.RECORDER)
        if child is not None and self.opts.record_path:  # started with a path
            section = recording_summary(
                self.opts.record_path, result.extra.get("telemetry_sent", {}),
                RecorderReport.from_output(child.output), exit_code=child.proc.returncode,
                unchecked={role for role, _ in self.retired} | self.frozen)  # fmt: skip
            # its run id, as in process: formation report pairs the summary with its recording
            result.extra["recording"] = {"run_id": self.run_id, **section}

    def _security(self) -> dict[str, Any]:
        """The summary's account of secure mode: on or off, the folder, what asked for it. No
        folder for credentials made in the run's temporary folder (no ``work_dir``, e.g. a
        sweep's run): they are removed with it, and a path to nothing would mislead."""
        folder = self.credentials if self.secure else None
        if folder is not None and self._tmp is not None and Path(folder).is_relative_to(self.work):
            folder = None
        return {"secure": self.secure, "credentials": folder,
                "secure_by": list(self.place.asked_by)}  # fmt: skip

    def _tick_errors(self) -> dict[str, str]:
        return tick_errors(
            {r: c.output for r, c in self.children.items() if r.startswith("agent/")}
        )

    def _start_everyone(self) -> float:
        """Spawn the processes (unless attached), wait for every READY, send START; its time."""
        opts, rt = self.opts, self.rt
        if opts.record_path and opts.spawn:
            self.children[keys.RECORDER] = self._start_recorder(opts.record_path)
        if opts.spawn:
            for role in self.roles():
                self._spawn(role, self._argv(role))
        self._wait_ready(set(self.roles()), rt.startup_timeout_s)
        if not wait_matched(self.pub, rt.startup_timeout_s):
            raise LaunchError("no process listens to the launcher")
        # A recorder starved past its link lease (a loaded machine, TLS handshakes) relinks:
        # the run starts once the bus sees it again, or it would miss the first batches.
        if keys.RECORDER in self.children and not self.watcher.wait_alive(
            [keys.RECORDER], rt.startup_timeout_s
        ):
            raise LaunchError(f"the recorder is not on the bus: {self._last_words(keys.RECORDER)}")
        t_start = time.perf_counter()
        self.started = True
        self._send(ControlKind.START)
        self.last_progress = (0, time.monotonic(), "")  # the watchdog counts from START
        return t_start

    def _interrupted(self, timeout: float = 20.0) -> str:
        """Ctrl-C: tell every process, take the plant's report of the ticks it ran and the
        agents' that come; the account names the tick it stopped at. A second Ctrl-C: now."""
        tick = self.last_progress[0]
        restore = nodes.patient_sigint()  # timeout -s INT signals us twice: one Ctrl-C
        try:
            self._send(ControlKind.STOP, tick, nodes.STOP_INTERRUPTED)
            deadline = time.monotonic() + timeout
            while self.started and (keys.PLANT, 0) not in self.reports:
                msg = self.control.wait_for(lambda c: c.kind == ControlKind.DONE, 0.2)
                if msg is not None:
                    self._take_report(msg)
                elif time.monotonic() > deadline or self._plant_gone():
                    break
            if (keys.PLANT, 0) in self.reports:
                self._collect_agents(timeout=3.0)
                self._send(ControlKind.STOP, tick, nodes.STOP_EXIT)
                self._let_exit(timeout=3.0)
        except KeyboardInterrupt:
            pass  # a second Ctrl-C: stop now
        finally:
            restore()
        plant = self.reports.get((keys.PLANT, 0))
        if isinstance(plant, PlantReport):
            tick = plant.ticks
        return f"interrupted at tick {tick} (t = {tick * self.scenario.control_period:.2f} s)"

    def _plant_gone(self) -> bool:
        """The plant's process exited (ours) or its token is gone (attached)."""
        plant = self.children.get(keys.PLANT)
        if plant is not None:
            return plant.proc.poll() is not None
        return self.watcher.gone_for(keys.PLANT) > nodes.LAUNCHER_GRACE_S

    def _send(self, kind: ControlKind, tick: int = 0, text: str = "") -> None:
        self.pub.put(encode(Control(kind, keys.control_sender_id(keys.LAUNCHER), tick, text)))

    def _start_recorder(self, path: str) -> Child:
        """The recorder process writing ``path``, subscribed (READY) before the run starts so
        it misses nothing."""
        o = self.opts
        argv = [o.python, "-m", "formation.cli", "record", *o.scenario_args,
                "--run-id", self.run_id, "--out", str(Path(path).resolve()), *self.bus_args]  # fmt: skip
        argv += ["--view"] if o.view else []
        child = Child(argv, unset=PLACED_BY_FLAGS)
        try:
            child.wait_line("READY recorder", self.rt.startup_timeout_s)
        except Exception:  # noqa: BLE001 - any failure to start is one line: its own words
            child.stop()
            said = [line.strip() for line in child.output if line.strip()]
            why = said[-1] if said else "it said nothing"
            state = f"exited {child.proc.returncode}" if child.proc.returncode else "not ready"
            raise LaunchError(f"the recorder did not start ({state}): {why[:300]}") from None
        return child

    def _wait_ready(self, roles: set[str], timeout: float) -> None:
        want = {self._sender_id(r): r for r in roles}
        ready: set[str] = set()
        deadline = time.monotonic() + timeout
        while set(want.values()) - ready:
            left = deadline - time.monotonic()
            msg = self.control.wait_for(
                lambda c: c.kind == ControlKind.READY, max(0.0, min(left, 0.2))
            )
            if msg is not None:
                if msg.sender in want:
                    why = mismatch(msg.text, self.form, self.fingerprint, self.opts.spawn)
                    if why:
                        self.mismatched[want[msg.sender]] = why
                    ready.add(want[msg.sender])
                if not set(want.values()) - ready and self.mismatched:
                    raise LaunchError(mismatch_line(self.mismatched, self.roles()))
                continue
            self._check_children_alive("during start-up")
            if left <= 0:
                if self.mismatched:
                    raise LaunchError(mismatch_line(self.mismatched, self.roles()))
                missing = sorted(set(want.values()) - ready)
                words = "; ".join(f"{r}: {w}" for r in missing if (w := self._last_words(r)))
                raise LaunchError(f"start-up timeout after {timeout:g} s: not ready: "
                                  f"{', '.join(missing)}" + (f" ({words})" if words else ""))  # fmt: skip

    @staticmethod
    def _sender_id(role: str) -> int:
        return keys.control_sender_id(role if role == keys.PLANT else int(role.split("/")[1]))

    def _last_words(self, role: str) -> str:
        child = self.children.get(role)
        if child is None:
            return ""
        alive = "running" if child.proc.poll() is None else f"exited {child.proc.returncode}"
        tail = child.last_lines()
        return f"{alive}{', said: ' + tail if tail else ', said nothing'}"

    def _check_children_alive(self, when: str) -> None:
        for role, child in self.children.items():
            if role == keys.RECORDER:
                continue
            if child.proc.poll() is not None:
                raise LaunchError(f"{role} exited {when} {child.exit_account()}")

    def _until_plant_done(self) -> None:
        """Serve the plant (progress, process faults) and take reports until it is done."""
        plant = self.children.get(keys.PLANT)
        while True:
            msg = self.control.get(timeout=0.25)
            if msg is None:
                if plant is not None and plant.proc.poll() is not None:
                    raise LaunchError(f"plant exited before it finished {plant.exit_account()}")
                if plant is None and self.watcher.gone_for(keys.PLANT) > nodes.LAUNCHER_GRACE_S:
                    raise LaunchError("the plant is gone (its liveliness token disappeared)")
                self._watchdog()
                continue
            if msg.kind == ControlKind.PROGRESS and msg.sender == self._sender_id(keys.PLANT):
                self.last_progress = (msg.tick, time.monotonic(), msg.text)
                if self.progress is not None:
                    self.progress(msg.tick, self.scenario.ticks)
            elif msg.kind == ControlKind.FAULT and msg.sender == self._sender_id(keys.PLANT):
                self._process_fault(msg)
                self.last_progress = (msg.tick, time.monotonic(), "")
            elif msg.kind == ControlKind.DONE:
                rep = self._take_report(msg)
                if isinstance(rep, PlantReport) and rep.ticks < self.scenario.ticks:
                    raise KeyboardInterrupt("plant")  # its own Ctrl-C: the run ends as ours
                if isinstance(rep, PlantReport):
                    return
            self._watchdog()

    def _watchdog(self) -> None:
        tick, when, _ = self.last_progress
        idle = time.monotonic() - when
        if idle > self.rt.watchdog_s:
            alive = self.watcher.alive()
            missing = [r for r in self.roles() if r not in alive]
            raise LaunchError(
                f"watchdog: no progress for {idle:.0f} s at tick {tick}; "
                + (f"not alive: {', '.join(missing)}" if missing else "every process is alive")
            )

    def _take_report(self, part: Control) -> PlantReport | AgentReport | None:
        try:
            msg = self.report_parts.add(part)
            if msg is None:  # more parts to come
                return None
            rep = parse_report(msg.text, self.scenario.n_agents)
        except (MessageError, ReportError) as exc:
            self.bad_reports.append(f"from sender {part.sender}: {exc}")
            log.warning("launcher: refused a report from sender %s: %s", part.sender, exc)
            return None
        expected = self._sender_id(keys.PLANT if isinstance(rep, PlantReport) else rep.role)
        if msg.sender != expected:
            self.bad_reports.append(f"sender {msg.sender} sent a report for {rep.role}")
            return None
        inc = getattr(rep, "incarnation", 0)
        self.reports[(rep.role, inc)] = rep
        return rep

    def _process_fault(self, msg: Control) -> None:
        """Kill, restart, stop or continue an agent's process, then confirm to the plant."""
        try:
            req = json.loads(msg.text)
            i, action = int(req["agent"]), req["action"]
        except (ValueError, TypeError, KeyError):
            raise LaunchError(f"the plant asked for a process fault it did not spell out: "
                              f"{msg.text[:80]!r}") from None  # fmt: skip
        role = keys.agent_role(i)
        child = self.children.get(role)
        if child is None:  # attached (refused at READY), or an agent the run has not
            raise LaunchError(f"the plant asked to {action} {role}, a process this launcher "
                              "did not start (scheduled crashes and pauses need the launcher "
                              "to start the processes)")  # fmt: skip
        self.frozen.discard(role)
        if action == "kill":
            child.kill()
            self.retired.append((role, child))
        elif action == "restart":
            self.incarnation[i] = int(req["incarnation"])
            argv = self._argv(role, self.incarnation[i], int(req["tick"]), list(req["peers"]))
            self._spawn(role, argv)
            self._wait_ready({role}, self.rt.startup_timeout_s)
        elif action == "stop":
            child.signal(signal.SIGSTOP)
            self.frozen.add(role)
        elif action == "cont":
            child.signal(signal.SIGCONT)
        else:
            raise LaunchError(f"the plant asked for an unknown process fault {action!r}")
        self._send(ControlKind.FAULT, msg.tick, msg.text)

    def _collect_agents(self, timeout: float) -> None:
        """The reports of every agent incarnation still running (a frozen one's journal
        stands for it, as a killed one's does)."""
        want = {(keys.agent_role(i), self.incarnation[i]) for i in range(self.scenario.n_agents)
                if keys.agent_role(i) not in self.frozen}  # fmt: skip
        deadline = time.monotonic() + timeout
        while want - set(self.reports):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            msg = self.control.wait_for(lambda c: c.kind == ControlKind.DONE, min(left, 0.2))
            if msg is not None:
                self._take_report(msg)
                continue
            # A dead agent will not report: stop waiting for it.
            want = {(r, k) for r, k in want
                    if r not in self.children or self.children[r].proc.poll() is None}  # fmt: skip

    def _let_exit(self, timeout: float) -> None:
        """Give the children the chance to exit by themselves after "exit"."""
        deadline = time.monotonic() + timeout
        for role, child in self.children.items():
            if role in self.frozen:  # cannot: _stop_all resumes and ends it
                continue
            try:
                child.proc.wait(max(0.0, deadline - time.monotonic()))
            except Exception:  # noqa: BLE001 - still running: _stop_all will end it
                pass

    def _stop_all(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for _, child in self.retired:
            child.stop()
        for role, child in self.children.items():
            codes[role] = child.stop()
        return codes

    def _assemble(self, wall: float) -> RunResult:
        sc = self.scenario
        plant = self.reports.get((keys.PLANT, 0))
        if not isinstance(plant, PlantReport):  # None: the plant's key holds only its report
            raise LaunchError("the plant sent no valid report")
        agents: list[AgentReport] = []
        for i in range(sc.n_agents):
            for inc in range(self.incarnation[i] + 1):
                rep = self.reports.get((keys.agent_role(i), inc))
                if rep is None and (i, inc) in self.journals:
                    rep = read_journal(self.journals[(i, inc)], i)  # killed: what it wrote
                if isinstance(rep, AgentReport):  # not None: an agent's key holds only its reports
                    agents.append(rep)
        result = assemble(sc, plant, agents, wall)
        result.extra["bus"].update(
            deadline_misses=sum(plant.deadline_misses.values()),
            command_deadline_misses={str(k): v for k, v in plant.deadline_misses.items()},
            share_deadline_misses={r.role: r.counters.get("share_misses", 0) for r in agents},
            malformed=rejected(plant.receive) + sum(rejected(r.receive) for r in agents),
        )
        return result


def run_processes(
    scenario: Scenario,
    opts: LaunchOptions,
    progress: Callable[[int, int], None] | None = None,
    on_session: Callable | None = None,
    on_started: Callable | None = None,
) -> RunResult:
    """Run the scenario as separate processes; returns what the summary needs.

    ``on_session(session, run_id)`` runs once the bus is up (the recorder
    attaches there) and may return an object with ``close()``;
    ``on_started(session, run_id)`` runs right after START (tests inject there).
    """
    return Launcher(scenario, opts, progress).run(on_session, on_started)
