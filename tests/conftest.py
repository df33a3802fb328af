"""Test-session set-up shared by every test module."""

from __future__ import annotations

import signal

# The tests that send SIGINT (Ctrl-C) to a run they start expect Python's KeyboardInterrupt in
# it. A process started with SIGINT ignored passes SIG_IGN on to every child, and Python then
# installs no handler: a CI job started in the background by a non-interactive shell is such
# a process. A handler (not SIG_IGN) here means the children start with the default again.
signal.signal(signal.SIGINT, signal.default_int_handler)
