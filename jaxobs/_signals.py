"""Ctrl-C without crashes: SIGINT deferred to safe points, and a test hook that sends signals.

Why: a ``KeyboardInterrupt`` raised while XLA compiles (the compile runs on an XLA worker thread,
the main thread waits for it) unwinds the main thread at once; the interpreter then exits and
tears down the XLA client while the worker thread still uses it, and the process segfaults
(``xla::ifrt::SingleDeviceSharding::Create`` on a freed device, seen in the EKF (continuous-
discrete) stage, whose compile takes seconds). Inside ``deferred_sigint()`` the first Ctrl-C only
sets a flag; ``check_interrupt()`` raises ``KeyboardInterrupt`` at the next safe point (between
stages, between chunks of seeds), when no XLA work is in flight. A second Ctrl-C ends the process
at once with ``os._exit(130)`` (after removing the run's staging folder), which skips the
teardown that crashes; files are written by rename, so nothing half-written is left in place.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import threading

#: Test hook: "POINT:SIGNAL[:DELAY]" (e.g. "estimator EKF (continuous-discrete):INT:0.5",
#: "figure file:KILL") makes ``signal_hook(POINT)`` send SIGNAL to this process (after DELAY
#: seconds, from a timer thread, so that it lands inside the work). Read by ``jaxobs.study``.
HOOK_ENV = "JAXOBS_TEST_SIGNAL"

_state = {"requested": False, "active": False}
#: folders removed before a forced exit (a run's staging folder; see ``remove_on_forced_exit``)
_scratch: set[str] = set()


def remove_on_forced_exit(path, *, keep: bool = True) -> None:
    """Register (``keep=True``) or forget a scratch folder to remove if a second Ctrl-C ends the
    process at once."""
    (_scratch.add if keep else _scratch.discard)(str(path))


def _handler(signum, frame):
    if _state["requested"]:
        sys.stderr.write("\ninterrupted again: stopping now\n")
        sys.stderr.flush()
        sys.stdout.flush()
        for path in list(_scratch):
            shutil.rmtree(path, ignore_errors=True)
        os._exit(130)
    _state["requested"] = True
    sys.stderr.write("\ninterrupt: stopping after the current step (Ctrl-C again to stop now)\n")
    sys.stderr.flush()


@contextlib.contextmanager
def deferred_sigint():
    """Within the block a first SIGINT is only recorded (see ``check_interrupt``)."""
    if threading.current_thread() is not threading.main_thread() or _state["active"]:
        yield  # signal handlers can only be set from the main thread
        return
    previous = signal.signal(signal.SIGINT, _handler)
    _state.update(requested=False, active=True)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _state.update(requested=False, active=False)


def check_interrupt() -> None:
    """Raise ``KeyboardInterrupt`` if a SIGINT arrived inside ``deferred_sigint()``."""
    if _state["requested"]:
        raise KeyboardInterrupt


def signal_hook(point: str) -> None:
    """Send the signal that ``$JAXOBS_TEST_SIGNAL`` names for ``point`` (tests only)."""
    spec = os.environ.get(HOOK_ENV)
    if not spec:
        return
    parts = spec.split(":")
    delay = parts.pop() if parts[-1].replace(".", "", 1).isdigit() else None
    name = parts.pop()
    if ":".join(parts) != point:
        return
    sig = getattr(signal, f"SIG{name.upper()}")
    if delay is None:
        os.kill(os.getpid(), sig)
    else:
        threading.Timer(float(delay), os.kill, (os.getpid(), sig)).start()
