"""The shape every microforce process shares: logging, stop signals, liveliness, status.

A command's `main(argv)` parses its flags into a frozen config, then calls `run_main`, which
maps errors to one line and an exit code::

    def main(argv=None) -> int:
        return run_main("acquire", lambda: run(parse(argv)))

SIGINT and SIGTERM both set a stop request (`Stopper`); blocking waits done inside
``stopper.waiting()`` are interrupted by it, everything else checks ``stopper.requested``
between frames, so files are finished and sessions closed on the same path either way.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

import zenoh
from threadpoolctl import threadpool_limits

from microforce.bus import keys
from microforce.bus.errors import MicroforceError

log = logging.getLogger("microforce")


class StopRequested(BaseException):
    """Raised inside `Stopper.waiting()` when SIGINT or SIGTERM arrives (not an error)."""


class Stopper:
    """Turns SIGINT and SIGTERM into a stop request, honoured at safe points."""

    def __init__(self) -> None:
        self.requested = False
        self.signal_name: str | None = None
        self._in_wait = False
        self._event = threading.Event()
        self._previous: dict[int, object] = {}
        self._callbacks: list[Callable[[], None]] = []

    def install(self) -> Stopper:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
        self._previous.clear()

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        # A signal handler runs on the main thread between two bytecodes, maybe inside an
        # Event.wait() that holds the event's lock: setting an event (or logging, or putting)
        # from here could wait for that lock for ever. The flag is set here; the rest is done
        # by a short-lived thread.
        first = not self.requested
        self.requested = True
        if first:
            self.signal_name = signal.Signals(signum).name
        threading.Thread(target=self._notify, name="stop", daemon=True).start()
        if self._in_wait:
            raise StopRequested

    def _notify(self) -> None:
        self.request(self.signal_name or "signal")

    def request(self, reason: str = "request") -> None:
        """Ask the process to stop (from a control query, a test or `_handle`'s thread; not
        from a signal handler itself)."""
        if not self._event.is_set():
            self.signal_name = self.signal_name or reason
            log.info("stopping (%s)", self.signal_name)
        self.requested = True
        self._event.set()
        for callback in self._callbacks:
            callback()

    def on_request(self, callback: Callable[[], None]) -> None:
        """Call `callback` (which must not block) whenever a stop is requested."""
        self._callbacks.append(callback)

    @contextmanager
    def waiting(self) -> Iterator[None]:
        """A block whose blocking call may be cut short by a stop signal."""
        self._in_wait = True  # set before the check: no signal can slip between them
        try:
            if self.requested:
                raise StopRequested
            yield
        finally:
            self._in_wait = False

    def sleep(self, seconds: float) -> bool:
        """Sleep up to `seconds`; False if a stop was requested (then return at once)."""
        if seconds > 0:
            self._event.wait(seconds)
        return not self.requested


def configure_logging(process: str, *, verbose: bool = False) -> None:
    """One line per record on stderr, prefixed with the process name."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"microforce {process}: %(levelname)s: %(message)s"))
    root = logging.getLogger("microforce")
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    root.propagate = False


def run_main(process: str, body: Callable[[], int]) -> int:
    """Run a command body; map our errors to a one-line message and their exit status
    (2 for a usage error, 1 for a runtime failure: `microforce.bus.errors`).

    StopRequested and KeyboardInterrupt are a normal stop (status 0). Only this function
    catches broadly, so each error is handled exactly once.
    """
    if not logging.getLogger("microforce").handlers:
        configure_logging(process)
    try:
        return body()
    except (StopRequested, KeyboardInterrupt):
        return 0
    except MicroforceError as error:
        print(f"microforce {process}: error: {error}", file=sys.stderr)
        return error.exit_status
    except BrokenPipeError:  # stdout closed by a pager or `head`: not our error
        return 0


PR_SET_TIMERSLACK = 29
PRECISE_SLACK_NS = 1_000


def precise_timers() -> None:
    """Let this thread's timed waits end within ~1 µs of their deadline, not Linux's
    default 50 µs of timer slack (a pacing loop's waits: `microforce acquire` at 25 kHz).
    A no-op where prctl is not available."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, PRECISE_SLACK_NS, 0, 0, 0)


SHORT_SLICE_NS = 100_000
"""The scheduler slice a live-path process asks for: Linux's shortest (0.1 ms)."""
_SCHED_ATTR = struct.Struct("<IIQiIQQQII")  # struct sched_attr (VER1), linux/sched/types.h


def one_blas_thread() -> threadpool_limits:
    """Limit the BLAS to one thread: called, for the rest of the process; in a `with`, for
    its block. Our products are small or block passes, and on a busy 2-core machine
    OpenBLAS's threads made them 2-50× slower than one thread (the live estimator, offline
    estimate, report)."""
    return threadpool_limits(limits=1, user_api="blas")


_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}


def short_slice(slice_ns: int = SHORT_SLICE_NS) -> bool:
    """Ask the kernel for a short time slice for this thread and the threads it starts next
    (Zenoh's, once the session opens): still normal scheduling (SCHED_OTHER, this nice
    level, the same fair share of the CPU), but on Linux >= 6.12 (EEVDF) a thread with a
    shorter slice has an earlier deadline, so when it wakes on a busy machine it preempts
    the thread running instead of waiting out that thread's slice (on the 2-core development
    machine: a 1 ms sleep's p99 oversleep under two CPU hogs 2.3 ms at the default 1.4 ms
    slice, 0.15-1.5 ms at 0.1 ms). What each process on the live path does (and, like for
    like, the raw hops `bench latency` compares it with). Returns whether the kernel took it
    (older kernels and other systems: no, and nothing changes)."""
    number = _SYS_SCHED_SETATTR.get(os.uname().machine) if sys.platform == "linux" else None
    if number is None:
        return False
    attr = ctypes.create_string_buffer(
        _SCHED_ATTR.pack(_SCHED_ATTR.size, 0, 0, os.getpriority(os.PRIO_PROCESS, 0), 0,
                         slice_ns, 0, 0, 0, 0)
    )  # fmt: skip
    try:
        return int(ctypes.CDLL(None, use_errno=True).syscall(number, 0, attr, 0)) == 0
    except (OSError, AttributeError):
        return False


def host_name() -> str:
    return socket.gethostname()


def has_display() -> bool:
    """Whether a local viewer window could open (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@contextmanager
def liveliness_token(session: zenoh.Session, process: str) -> Iterator[str]:
    """Hold this process's liveliness token (``microforce/_proc/<process>/<host>/<pid>``)."""
    key = keys.liveliness_key(process, host_name(), os.getpid())
    token = session.liveliness().declare_token(key)
    try:
        yield key
    finally:
        token.undeclare()


def stop_child(
    proc: subprocess.Popen[Any], timeout_secs: float = 10.0, *, name: str | None = None
) -> int:
    """Stop a child process by its PID: SIGTERM, wait up to `timeout_secs`, then SIGKILL
    (logged as an error when `name` is given). Returns its exit status; one already gone
    is only reaped."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_secs)
        except subprocess.TimeoutExpired:
            if name is not None:
                log.error(
                    "%s did not stop within %.0f s of SIGTERM; killing it", name, timeout_secs
                )
            proc.kill()
            proc.wait(timeout=5)
    return int(proc.returncode)


class Deadline:
    """A monotonic deadline, for loops that must end in bounded time."""

    def __init__(self, seconds: float | None) -> None:
        self.end = None if seconds is None else time.monotonic() + seconds

    def remaining(self) -> float | None:
        return None if self.end is None else max(0.0, self.end - time.monotonic())

    def expired(self) -> bool:
        return self.end is not None and time.monotonic() >= self.end
