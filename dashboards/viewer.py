"""Finding, or starting, a Rerun viewer to stream a run to.

Trap (rerun-sdk 0.41): ``rr.spawn`` without a display, or a gRPC sink with
nothing listening, stalls logging for seconds and drops data. So a recorder
only connects to a viewer that already listens on the port, or spawns one
when there is a display (and waits until it listens); otherwise it records
to the file alone and says why (:func:`viewer_plan`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

VIEWER_PORT = 9876


def viewer_url(port: int = VIEWER_PORT) -> str:
    """The gRPC proxy address of a local viewer."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def viewer_listening(port: int = VIEWER_PORT, host: str = "127.0.0.1") -> bool:
    """True if something accepts TCP connections on the viewer's gRPC port."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
        return True
    return False


def has_display() -> bool:
    """A display a spawned viewer could open a window on."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str | None:
    """The ``rerun`` CLI/viewer next to this Python, else on PATH."""
    local = Path(sys.executable).parent / "rerun"
    return str(local) if local.exists() else shutil.which("rerun")


def viewer_plan(port: int = VIEWER_PORT) -> tuple[str, str]:
    """``("connect", url)`` to a running viewer, ``("spawn", url)``, or ``("none", why)``."""
    if viewer_listening(port):
        return "connect", viewer_url(port)
    if not has_display():
        why = "no display (DISPLAY/WAYLAND_DISPLAY unset)"
    elif rerun_executable() is None:
        why = "no rerun viewer binary"
    else:
        return "spawn", viewer_url(port)
    return "none", f"{why} and no viewer listening on 127.0.0.1:{port}"


def spawn_viewer(port: int = VIEWER_PORT, timeout: float = 10.0) -> bool:
    """Start the Rerun viewer (detached) and wait until it listens; False if it never does.

    Not ``rr.spawn``: that looks for ``rerun`` on PATH only, and a gRPC sink
    pointed at a viewer that is not there stalls logging.
    """
    exe = rerun_executable()
    if exe is None:
        return False
    subprocess.Popen(
        [exe, "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the viewer outlives the run
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:  # polls a TCP port: there is nothing to wait on
        if viewer_listening(port):
            return True
        time.sleep(0.1)
    return False


def open_in_viewer(path: Path, blueprint: Path | None = None) -> None:
    """Open a recording (and a blueprint file) in a detached viewer process."""
    exe = rerun_executable()
    if exe is None:
        raise FileNotFoundError("the rerun viewer is not installed")
    argv = [exe, str(path)] + ([str(blueprint)] if blueprint is not None else [])
    subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the viewer outlives this command
    )
