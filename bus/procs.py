"""Start and stop bus processes safely (tests, launchers, benchmarks).

Children are started with :mod:`subprocess`, never forked from a process
that has opened Zenoh (a forked child hangs in its own ``zenoh.open``). A
child signals readiness by printing a line (``READY`` by default); a reader
thread keeps its stdout drained so it never blocks on a full pipe, and the
parent waits for that line with a timeout instead of sleeping.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

ROOT = Path(__file__).resolve().parent.parent
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the kernel sends SIGTERM to this child when its parent dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass  # not Linux: the liveliness watch of the launcher still ends the child


class ChildError(RuntimeError):
    """A child process that failed to start or become ready."""


class Child:
    """A subprocess with line-buffered stdout collected by a thread.

    Use as a context manager: leaving it stops the process whatever happens. It gets this
    process's environment without the variables in ``unset``, then ``env`` over it.
    """

    def __init__(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
        die_with_parent: bool = True,
        unset: Collection[str] = (),
    ) -> None:
        full_env = {k: v for k, v in os.environ.items() if k not in unset}  # then ``env``
        # Children import bus/ and friends from the project root.
        full_env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(ROOT), full_env.get("PYTHONPATH", "")) if p
        )
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env.update(env or {})
        self.argv = list(argv)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.output: list[str] = []
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=full_env,
            cwd=str(cwd or ROOT),
            preexec_fn=_die_with_parent if die_with_parent and sys.platform == "linux" else None,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)  # EOF

    def wait_line(self, prefix: str = "READY", timeout: float = 10.0) -> str:
        """Wait for a stdout line starting with ``prefix``; raise on EOF or timeout."""
        try:
            while True:
                line = self.lines.get(timeout=timeout)
                if line is None:
                    raise ChildError(f"{self.argv} exited before {prefix!r}: {self.tail()}")
                if line.startswith(prefix):
                    return line
        except queue.Empty:
            raise ChildError(
                f"{self.argv}: no {prefix!r} within {timeout} s: {self.tail()}"
            ) from None

    def tail(self, n: int = 20) -> str:
        """The last ``n`` lines printed, for error messages."""
        return "\n".join(self.output[-n:])

    def last_lines(self, n: int = 3) -> str:
        """The last ``n`` non-empty lines printed, on one line."""
        return " | ".join(line.strip() for line in self.output[-n:] if line.strip())

    def exit_account(self) -> str:
        """How it ended, for a one-line error: ``(code -9, SIGKILL): its last words``."""
        code = self.proc.returncode
        how = f"code {code}"
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                how += f", {signal.Signals(-code).name}"
        tail = self.last_lines()
        return f"({how}): {tail}" if tail else f"({how}) and said nothing"

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child if it still runs."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def kill(self, timeout: float = 5.0) -> int:
        """SIGKILL the child and wait for it; its exit code."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout)
        return self.proc.returncode

    def stop(self, timeout: float = 5.0) -> int:
        """Terminate (then kill) the child; return its exit code."""
        if self.proc.poll() is None:
            self.signal(signal.SIGCONT)  # a stopped child cannot act on SIGTERM
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self._reader.join(timeout)
        return self.proc.returncode

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def python_child(code: str, *args: str, env: Mapping[str, str] | None = None) -> Child:
    """Run ``python -c code args...`` with the project importable."""
    return Child([sys.executable, "-c", code, *args], env=env)


def module_child(module: str, *args: str, env: Mapping[str, str] | None = None) -> Child:
    """Run ``python -m module args...`` with the project importable."""
    return Child([sys.executable, "-m", module, *args], env=env)


def start_router(listen_endpoint: str, timeout: float = 10.0, lease_ms: int = 1000) -> Child:
    """A Zenoh router process on ``listen_endpoint``, ready when returned."""
    child = module_child("formation.cli", "router", listen_endpoint, "--lease-ms", str(lease_ms))
    try:
        child.wait_line("READY", timeout)
    except BaseException:
        child.stop()
        raise
    return child


def start_router_on_a_free_port(attempts: int = 5, **kw: Any) -> tuple[Child, str]:
    """A router (:func:`start_router`) on a loopback port picked here, and its endpoint.

    A port that was free when picked can be taken before the router listens (any
    outgoing connection's source port comes from the same range): another is picked.
    """
    from bus.topology import loopback_endpoint  # topology imports the session, not procs

    for attempt in range(attempts):
        endpoint = loopback_endpoint()
        try:
            return start_router(endpoint, **kw), endpoint
        except ChildError as exc:
            if "taken by another process" not in str(exc) or attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")
