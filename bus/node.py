"""A microforce process on the bus: one lifecycle and one receive loop for every process.

Every process shell has the same shape, as short as a zenoh-python example::

    def run(config: EstimateConfig) -> int:
        with Node("estimate", config.zenoh, sensors=[config.sensor]) as node:
            inbox = node.inbox(keys.stream_key(config.sensor, keys.ADC))
            node.serve_control(config.sensor, on_command)      # answered on this thread
            node.every(0.5, refresh_info)                        # run on this thread
            node.running()
            for sample in inbox:                                 # ends at a stop, drained
                ...
        return 0

`Node` owns the stop signals (`Stopper`), the Zenoh session, the liveliness token, the
status board and its publisher, and closes them in one order: stop receiving, answer what is
still open, the final status (``finished``, ``stopped`` or ``failed``), a flush (so that the
tail of the data and that status reach the router), then the session.

`Inbox` is the one receive loop. Its main subscription is received on the process's main
thread, blocking in the FIFO's ``recv()``: the one hand-over between the network and the
code that handles a sample is that FIFO, from Zenoh's receiving thread to this one, with no
queue, timer or poll of ours in between (a derived frame is published by the thread that
received its input; docs/latency.md measures what each hop costs). Everything else that
must run on the main thread (queries, commands, replies to our own queries, timers, a stop
request) wakes that ``recv()`` with an empty sample put on a key of the subscription and
marked by its attachment, with ``SESSION_LOCAL`` destination: it never leaves this session
and is never handed to the loop. A ticker wakes it at least every `TICK_SECS` while no
sample comes, so every wait is bounded and Ctrl-C is honoured, without spinning. A stop ends
the iteration after the samples already received have been handed over: nothing received is
dropped by a stop.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.control import ControlCall, call_from_query
from microforce.bus.messages import FINAL_STATES
from microforce.bus.process import Stopper, StopRequested, liveliness_token, short_slice
from microforce.bus.session import FLUSH_SECS, ZenohOptions, flush, open_session
from microforce.bus.status import FORGET_SECS, StatusBoard, StatusPublisher

log = logging.getLogger("microforce")

JOIN_SECS = 5.0
"""How long a closing node waits for each of its threads (they end with the session)."""
TICK_SECS = 0.2
"""The longest a receive loop waits without looking at its timers and a stop request."""
STATUS_FLUSH_SECS = 2.0
"""How long a process that published only status waits for its last one to reach the
router (a process that published data waits `FLUSH_SECS`, its tail may be queued)."""
WAKE_MARK = b"microforce-wake"
SHORT_WAIT_SECS = 0.02
"""`Node.sleep`: the longest wait made as a plain sleep, not on an event (see there)."""
DATA_GRACE_SECS = 0.05
"""A timer that comes due while data samples flow (one handed over within this long) waits
for the receive loop to come round after the sample it handles, instead of being woken for
at once (see `Node._tick`)."""


@dataclass
class _Timer:
    period_secs: float
    work: Callable[[], None]
    due: float


class Node:
    """One process on the bus; a context manager that opens and closes it in one order."""

    def __init__(
        self,
        process: str,
        options: ZenohOptions,
        *,
        sensors: Iterable[str] = (),
        status_interval_secs: float = 1.0,
        live_path: bool = False,
    ) -> None:
        self.process = process
        self.live_path = live_path
        """A process on the live path (acquire, a one-sensor estimator): its threads ask for
        a short scheduler slice before the session starts Zenoh's (`process.short_slice`)."""
        self.short_slice = False
        self.options = options
        self.board = StatusBoard(process)
        for sensor in sensors:
            if sensor != "*":
                self.board.sensor(sensor)  # reported from the start, before any data
                self.board.pinned.add(sensor)
        self.stopper = Stopper()
        self.status_interval_secs = status_interval_secs
        self._stack = ExitStack()
        self._session: zenoh.Session | None = None
        self._status: StatusPublisher | None = None
        self._posted: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._timers: list[_Timer] = []
        self._next_due = float("inf")
        self.handed_at = 0.0  # monotonic time an inbox last handed a data sample over
        self._kick = threading.Event()  # wakes `sleep` (a node with no inbox)
        self._inboxes: list[Inbox] = []
        self._calls: list[ControlCall] = []
        self._published_data = False
        self._ticker: threading.Thread | None = None
        self._forwarders: list[threading.Thread] = []
        self._closing = threading.Event()

    # --- lifecycle -------------------------------------------------------------------------
    def __enter__(self) -> Node:
        self.stopper.install()
        self.stopper.on_request(self._wake)
        try:
            if self.live_path:
                self.short_slice = short_slice()
                self.board.info["short_slice"] = self.short_slice
            self._session = self._stack.enter_context(open_session(self.options))
            self._stack.enter_context(liveliness_token(self._session, self.process))
            self._status = StatusPublisher(
                self._session, self.board, interval_secs=self.status_interval_secs
            )
            self._status.start()
        except BaseException:
            self._stack.close()
            self.stopper.restore()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        failed = exc is not None and not isinstance(exc, StopRequested | KeyboardInterrupt)
        try:
            self._closing.set()
            if self._ticker is not None:
                # Joined before the session closes: a wake-up put racing the close, on a
                # thread the interpreter then tears down, is how a process aborts at exit.
                self._ticker.join(timeout=5)
            for inbox in self._inboxes:
                inbox.close()  # stop taking data first: a full FIFO would hold close() back
            for call in self._calls:
                if not call.answered:
                    call.refuse(f"the {self.process} is stopping")
            if failed:
                self.board.state = "failed"
            elif self.board.state not in FINAL_STATES:
                self.board.state = "stopped" if self.stopper.requested else "finished"
            if self._status is not None:
                self._status.close()  # the last status, with the final state
            if self._session is not None:
                flush(
                    self._session,
                    timeout_secs=FLUSH_SECS if self._published_data else STATUS_FLUSH_SECS,
                )
        finally:
            self._stack.close()
            # Every thread of ours that waits in Zenoh ends once the session is closed; they
            # are joined before the interpreter finalizes (a thread still inside Zenoh then
            # is killed mid-call, and the process aborts: "FATAL: exception not rethrown").
            for thread in (self._ticker, *self._forwarders):
                if thread is not None:
                    thread.join(timeout=JOIN_SECS)
            self.stopper.restore()

    def forward(
        self, name: str, receive: Callable[[], Any], deliver: Callable[[Any], None]
    ) -> None:
        """A thread that hands each item `receive()` returns to `deliver` (on that thread),
        until `receive` raises ZError (its channel closed with the session or the query);
        joined when the node closes."""

        def run() -> None:
            while True:
                try:
                    item = receive()
                except zenoh.ZError:
                    return
                deliver(item)

        thread = threading.Thread(target=run, name=f"{self.process} {name}", daemon=True)
        self._forwarders.append(thread)
        thread.start()

    @property
    def session(self) -> zenoh.Session:
        assert self._session is not None, "the node is not open"
        return self._session

    def running(self) -> None:
        """The process has started its work: say so now (status ``running``).

        On the live path, everything made so far (imports, the model, the filter's design)
        is moved out of the garbage collector's sight (`gc.freeze`): a full collection of
        that heap (~70 k objects) stopped the process for 20-170 ms on the 2-core
        development machine; after the freeze it looks only at what was made since."""
        if self.live_path:
            gc.collect()
            gc.freeze()
        self.board.state = "running"
        if self._status is not None:
            self._status.publish_soon()

    def finish(self, state: str = "finished") -> None:
        """The process's work is done (its final status will say `state`)."""
        self.board.state = state

    # --- declarations ----------------------------------------------------------------------
    def publisher(
        self, sensor: str, stream: keys.Stream, *, key_prefix: str = "", express: bool = False
    ) -> zenoh.Publisher:
        """A data publisher with the stream's QoS (`express`: the live path of one sensor,
        see `keys.declare_stream_publisher`); the node flushes its tail at close. (Never
        undeclared before the session closes: the undeclaration would overtake frames still
        queued for a slow subscriber, and the router would drop them.)"""
        self._published_data = True
        return keys.declare_stream_publisher(
            self.session, sensor, stream, key_prefix=key_prefix, express=express
        )

    def declared_data(self) -> None:
        """This node publishes data through publishers of its own making: flush it at close."""
        self._published_data = True

    def inbox(self, key_expr: str, *, depth: int = 256, ring: bool = False) -> Inbox:
        """The receive loop on `key_expr`: a FIFO of `depth` samples (a full one slows the
        BLOCK publishers: nothing is lost), or with `ring` a ring that keeps the newest."""
        inbox = Inbox(self, key_expr, depth=depth, ring=ring)
        self._inboxes.append(inbox)
        if self._ticker is None:
            self._ticker = threading.Thread(target=self._tick, name="wake", daemon=True)
            self._ticker.start()
        return inbox

    def serve(self, key_expr: str, on_query: Callable[[zenoh.Query], None]) -> None:
        """A queryable whose queries `on_query` answers on the main thread."""

        queryable = self.session.declare_queryable(key_expr, zenoh.handlers.FifoChannel(64))
        self.forward(
            f"queries {key_expr}",
            queryable.recv,
            lambda query: self.post(lambda: on_query(query)),
        )

    def serve_control(self, sensor: str, on_call: Callable[[ControlCall], None]) -> None:
        """Take commands for `sensor` ('*': every sensor) on this process's control key.
        `on_call` runs on the main thread; it answers the call at once or keeps it and
        answers later; a call still open at the stop is refused."""

        def handle(query: zenoh.Query) -> None:
            call = call_from_query(query, self.process, sensor)
            if call is None:
                return  # malformed: refused already
            self._calls = [c for c in self._calls if not c.answered]
            self._calls.append(call)
            on_call(call)

        self.serve(keys.control_key(sensor, self.process), handle)

    def get(
        self,
        selector: str,
        on_reply: Callable[[zenoh.Reply], None],
        *,
        timeout_secs: float,
    ) -> None:
        """Query `selector` without waiting; each reply is handed to `on_reply` on the main
        thread as it comes."""

        replies = self.session.get(selector, zenoh.handlers.FifoChannel(256), timeout=timeout_secs)
        self.forward(
            f"replies {selector}", replies.recv, lambda reply: self.post(lambda: on_reply(reply))
        )

    # --- work on the main thread -----------------------------------------------------------
    def post(self, work: Callable[[], None]) -> None:
        """Run `work` on the main thread soon (from any thread); wakes the main thread."""
        self._posted.put(work)
        self._wake()

    def every(self, period_secs: float, work: Callable[[], None]) -> None:
        """Run `work` on the main thread about every `period_secs`."""
        due = time.monotonic() + period_secs
        self._timers.append(_Timer(period_secs, work, due))
        self._next_due = min(self._next_due, due)

    def forget_idle_sensors(
        self,
        forget: Callable[[str], None] = lambda _sensor: None,
        *,
        idle_secs: float = FORGET_SECS,
    ) -> None:
        """Forget, about every minute, each sensor that sent nothing for `idle_secs` (those
        not named on the command line): `forget(sensor)` drops the process's own state of
        it, then its status goes (logged). Bounds what a long-running wildcard process holds
        to the sensors that are there."""

        def sweep() -> None:
            for sensor in self.board.idle_sensors(idle_secs):
                forget(sensor)
                self.board.forget(sensor)
                log.warning(
                    "sensor %s: nothing for %.0f s: forgotten (its state and status dropped; "
                    "it starts afresh if it comes back)",
                    sensor,
                    idle_secs,
                )

        self.every(min(60.0, idle_secs / 4), sweep)

    def service(self) -> None:
        """Run what was posted and the timers that are due (main thread; cheap when idle)."""
        while not self._posted.empty():
            self._posted.get_nowait()()
        if self._timers and time.monotonic() >= self._next_due:
            now = time.monotonic()
            for timer in self._timers:
                if now >= timer.due:
                    timer.work()
                    timer.due = max(timer.due + timer.period_secs, now)
            self._next_due = min(t.due for t in self._timers)

    def pending(self) -> bool:
        """Whether posted work or a due timer is waiting for `service`."""
        return not self._posted.empty() or time.monotonic() >= self._next_due

    def sleep(self, secs: float) -> bool:
        """Wait up to `secs` on the main thread, doing posted work and timers meanwhile;
        False if a stop was requested (then within `SHORT_WAIT_SECS`).

        A wait of up to `SHORT_WAIT_SECS` is a plain ``time.sleep`` (a pacing loop's wait for
        its next frame: ~10-15 µs of CPU less per wait than an Event's, measured loaded on 2
        cores); posted work and a stop request wait for its end. A longer one waits on an
        event that they set."""
        end = time.monotonic() + max(0.0, secs)
        while not self.stopper.requested:
            self.service()
            now = time.monotonic()
            if now >= end:
                break
            wait = min(end, self._next_due) - now
            if wait <= SHORT_WAIT_SECS:
                time.sleep(wait)
                continue
            self._kick.clear()
            if self.pending():
                continue
            self._kick.wait(wait)
        self.service()
        return not self.stopper.requested

    def _wake(self) -> None:
        self._kick.set()
        for inbox in self._inboxes:
            inbox.wake()

    def _tick(self) -> None:
        signalled = None  # the due time the main thread was last woken for
        while not self._closing.is_set():
            due = self._next_due
            # A due time already signalled is the main thread's to run (it may be busy, or
            # not scheduled yet): wake it again only a tick later. Waking it at once, again
            # and again, spun this thread, filled the inbox with wake-ups and held the GIL
            # from the main thread for whole switch intervals (5 ms late adc frames).
            wait = TICK_SECS if due == signalled else max(0.0, due - time.monotonic())
            if self._closing.wait(min(TICK_SECS, wait)):
                return
            now = time.monotonic()
            flowing = now - self.handed_at < DATA_GRACE_SECS
            if now >= self._next_due:
                if (
                    self._next_due != signalled
                    and flowing
                    and now - self._next_due < DATA_GRACE_SECS
                ):
                    # Data flows: the receive loop runs the timer when it comes round after
                    # the sample it handles, in the gap before the next one. Woken now, it
                    # would run it at any point of that gap, and a frame arriving meanwhile
                    # would wait for a status refresh (0.1-0.4 ms of the main thread).
                    self._closing.wait(DATA_GRACE_SECS / 5)
                    continue
                signalled = self._next_due
            elif flowing:
                # Nothing due (the main thread may have run it since `due` was read): samples
                # bring the loop round to its timers and a stop request without a wake-up.
                continue
            for inbox in self._inboxes:
                inbox.wake()


def is_wake(sample: zenoh.Sample) -> bool:
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == WAKE_MARK


class Inbox:
    """The samples of one subscription (and `also` others), received on the main thread."""

    def __init__(self, node: Node, key_expr: str, *, depth: int, ring: bool) -> None:
        self._node = node
        self._session = node.session
        self.key_expr = key_expr
        self.depth = depth
        handler: (
            zenoh.handlers.RingChannel[zenoh.Sample] | zenoh.handlers.FifoChannel[zenoh.Sample]
        ) = zenoh.handlers.RingChannel(depth) if ring else zenoh.handlers.FifoChannel(depth)
        self._sub = self._session.declare_subscriber(key_expr, handler)
        self._others: list[Any] = []
        self._wake_key = keys.wake_key(key_expr)
        self._extra: queue.Queue[zenoh.Sample] = queue.Queue(maxsize=depth)
        self._waiting = False  # the main thread is (about to be) blocked in recv()
        self._consumer: int | None = None  # the thread that iterates (the main thread)
        self._closed = threading.Event()

    def also(self, key_expr: str) -> None:
        """Receive `key_expr` too: its samples come through a forwarding thread (bounded:
        a full inbox blocks it, which slows BLOCK publishers), for subscriptions whose
        latency does not matter."""

        def hand_over(sample: zenoh.Sample) -> None:
            while not self._closed.is_set():
                try:
                    self._extra.put(sample, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if self._waiting:
                self.wake()

        sub = self._session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(self.depth))
        self._others.append(sub)
        self._node.forward(f"samples {key_expr}", sub.recv, hand_over)

    def wake(self) -> None:
        """End the main thread's wait in ``recv()`` (from another thread; no-op otherwise).

        Only while the main thread waits: a local put is delivered into our own FIFO by the
        putting thread, and would block on a full one. A waiting main thread has emptied
        it; a busy one (or a signal handler running on it) needs no wake-up and must never
        block on its own queue."""
        if self._closed.is_set() or not self._waiting or threading.get_ident() == self._consumer:
            return
        # A put fails only while the session closes: then nobody is left to wake.
        with contextlib.suppress(zenoh.ZError):
            keys.put_wake(self._session, self._wake_key, WAKE_MARK)

    def __iter__(self) -> Iterator[zenoh.Sample]:
        """Every sample, in arrival order per subscription, until a stop; then the samples
        already received, and the end."""
        node = self._node
        stopper = node.stopper
        sub = self._sub
        extra = self._extra
        self._consumer = threading.get_ident()
        while True:
            if node.pending():
                node.service()
            while not extra.empty():
                yield extra.get_nowait()
            if stopper.requested or self._closed.is_set():
                yield from self._drain()
                return
            self._waiting = True
            if node.pending() or not extra.empty() or stopper.requested:
                self._waiting = False
                continue
            try:
                sample = sub.recv()
            except zenoh.ZError:  # the subscription is gone (the session closes)
                self._waiting = False
                return
            self._waiting = False
            if sample.attachment is not None and is_wake(sample):
                continue
            node.handed_at = time.monotonic()
            yield sample

    def batches(self, limit: int) -> Iterator[list[zenoh.Sample]]:
        """The same samples in lists of up to `limit` (what had arrived together), for
        consumers whose cost per call matters more than the latency of one sample."""
        batch: list[zenoh.Sample] = []
        sub = self._sub
        for sample in self:
            batch.append(sample)
            while len(batch) < limit:
                more = sub.try_recv()
                if more is None:
                    break
                if not is_wake(more):
                    batch.append(more)
            yield batch
            batch = []

    def _drain(self) -> Iterator[zenoh.Sample]:
        for _ in range(self.depth + 1):
            try:
                sample = self._sub.try_recv()
            except zenoh.ZError:
                break
            if sample is None:
                break
            if not is_wake(sample):
                yield sample
        while not self._extra.empty():
            yield self._extra.get_nowait()

    def close(self) -> None:
        """Stop receiving: undeclare the main subscription (the main thread is no longer in
        its ``recv()``); the forwarded ones end with the session (undeclaring a
        subscription a thread is waiting on fails). What is still queued is dropped."""
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._sub.undeclare()
        except zenoh.ZError as error:
            log.warning("undeclaring %s: %s", self.key_expr, error)
