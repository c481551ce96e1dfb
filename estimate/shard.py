"""Sharding a fleet of sensors over estimator processes: `microforce estimate --shard I/N`.

Each shard receives only the adc frames of the sensors it owns (one subscription each,
`ShardInbox`) and learns which sensors there are from short glances at every sensor's adc
keys. A sensor's owner is the live shard with the highest score for it (rendezvous hashing:
score = a hash of the sensor id and the shard's index), so the shares need no per-sensor
configuration, are the same in every shard without any exchange beyond which shards are
alive (their liveliness tokens), and are stable: when a shard disappears only its own
sensors move, each to its next choice, and when it comes back the same ones return. A
sensor a shard gains starts afresh there (a new filter from its next frame); one it gives
up is forgotten."""

from __future__ import annotations

import functools
import hashlib
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import zenoh

from microforce.bus import keys
from microforce.bus.errors import ConfigError
from microforce.bus.node import Node

log = logging.getLogger("microforce")
MAX_SHARDS = 64
MAX_SEEN = 100_000
"""Sensors whose ownership is cached (past that the cache starts again: it is only a cache)."""
GLANCE_EVERY_SECS = 1.0
"""How often a shard looks at every sensor's adc keys for sensors it has not seen."""
GLANCE_SECS = 0.1
"""How long each glance lasts (it sees every sensor that sends a frame meanwhile)."""
GLANCE_RING = 4096
"""The most adc samples a glance holds between two looks at them (`GLANCE_LOOK_SECS`): past
that the oldest go (their keys are seen again in the next glance)."""
GLANCE_LOOK_SECS = 0.02
SENSOR_DEPTH = 32
"""Each owned sensor's FIFO of adc samples (a full one holds back its BLOCK publisher)."""
SWEEP_SECS = 0.001
"""The main thread sweeps its sensors' FIFOs (a ``try_recv`` each) at most once in this time
unless the last sweep filled a batch: a frame waits at most this long, and a sweep's cost
is shared by the frames that gathered meanwhile."""
IDLE_NONE_SECS = 0.2
"""How long it waits while it owns no sensor (a glance's keys wake it)."""


def parse_shard(text: str) -> tuple[int, int]:
    """``I/N`` (0 <= I < N <= MAX_SHARDS) as (I, N); ConfigError otherwise."""
    index, sep, count = text.partition("/")
    try:
        if not sep:
            raise ValueError
        i, n = int(index), int(count)
    except ValueError:
        raise ConfigError(f"--shard must be I/N (e.g. 0/2), got {text!r}") from None
    if not (1 <= n <= MAX_SHARDS and 0 <= i < n):
        raise ConfigError(f"--shard {text}: needs 0 <= I < N <= {MAX_SHARDS}")
    return i, n


def score(sensor: str, shard: int) -> int:
    """The rendezvous score of `shard` for `sensor` (the same on every host and run)."""
    digest = hashlib.blake2b(f"{sensor}\x00{shard}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(sensor: str, live: Iterable[int]) -> int | None:
    """The live shard that owns `sensor` (None if no shard is live)."""
    return max(live, key=lambda shard: (score(sensor, shard), -shard), default=None)


@dataclass
class Shard:
    """This process's shard: its index among `count`, the shards it knows to be live (itself
    always), and which sensors it owns (cached; recomputed when the live set changes)."""

    index: int
    count: int
    live: set[int] = field(default_factory=set)
    _owns: dict[str, bool] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.live.add(self.index)

    @property
    def label(self) -> str:
        return f"{self.index}/{self.count}"

    def owns(self, sensor: str) -> bool:
        found = self._owns.get(sensor)
        if found is None:
            if len(self._owns) >= MAX_SEEN:
                self._owns.clear()
            found = self._owns[sensor] = owner(sensor, self.live) == self.index
        return found

    def set_live(self, live: Iterable[int]) -> tuple[list[str], list[str]]:
        """The live shards are now `live` (this one included whatever it says): the sensors
        seen so far that this shard (gained, lost)."""
        new = {s for s in live if 0 <= s < self.count} | {self.index}
        if new == self.live:
            return [], []
        before = dict(self._owns)
        self.live = new
        self._owns.clear()
        gained = [s for s, was in before.items() if not was and self.owns(s)]
        lost = [s for s, was in before.items() if was and not self.owns(s)]
        return gained, lost


class ShardInbox:
    """The adc samples of the sensors a shard owns, received on the main thread: one FIFO
    subscription per sensor (`take`, `give_up`), so the frames of the sensors other shards
    own never reach this process; and a thread that glances at every sensor's adc keys for
    `GLANCE_SECS` every `GLANCE_EVERY_SECS` (a ring channel: only the keys are read, no
    payload, nothing held back) and hands the keys it saw to `on_seen` on the main thread.

    There is no channel that waits on several subscriptions at once without a Python call per
    sample on another thread, so the main thread sweeps the FIFOs with ``try_recv`` and waits
    out the rest of `SWEEP_SECS` (or until posted work or a stop wakes it) when it caught up."""

    def __init__(self, node: Node, on_seen: Callable[[set[str]], None]) -> None:
        self._node = node
        self._session = node.session
        self._on_seen = on_seen
        self._subs: dict[str, zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]] = {}
        self._order: list[zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]] = []
        self._start = 0  # where the next sweep starts (each sensor gets its turn first)
        self._closed = threading.Event()
        self._glancer = threading.Thread(target=self._glance, name="shard glance", daemon=True)
        self._glancer.start()

    def __enter__(self) -> ShardInbox:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def sensors(self) -> set[str]:
        """The sensors subscribed to."""
        return set(self._subs)

    def take(self, sensor: str) -> None:
        """Receive `sensor`'s adc frames (from the next one on)."""
        if sensor in self._subs or self._closed.is_set():
            return
        self._subs[sensor] = self._session.declare_subscriber(
            keys.stream_key(sensor, keys.ADC), zenoh.handlers.FifoChannel(SENSOR_DEPTH)
        )
        self._order = list(self._subs.values())

    def give_up(self, sensor: str) -> None:
        """Receive no more of `sensor`'s frames (those still queued here are dropped)."""
        sub = self._subs.pop(sensor, None)
        if sub is None:
            return
        self._order = list(self._subs.values())
        try:
            sub.undeclare()
        except zenoh.ZError as error:
            log.warning("sensor %s: undeclaring its adc subscription: %s", sensor, error)

    def batches(self, limit: int) -> Iterator[list[zenoh.Sample]]:
        """What has arrived, in lists of up to `limit` samples (each sensor's in order, the
        sensors in turn), until a stop; then what is still queued, and the end."""
        node = self._node
        while True:
            if node.pending():
                node.service()
            if node.stopper.requested:
                break
            started = time.monotonic()
            batch = self._sweep(limit)
            if batch:
                yield batch
            if len(batch) < limit:  # caught up: let the next frames gather
                period = SWEEP_SECS if self._order else IDLE_NONE_SECS
                wait = period - (time.monotonic() - started)
                # Woken early by posted work (a glance's keys, a shard's token) or a stop.
                if wait > 0 and not node.sleep(wait):
                    break
        for _ in range(SENSOR_DEPTH + 1):
            batch = self._sweep(limit)
            if not batch:
                return
            yield batch

    def _sweep(self, limit: int) -> list[zenoh.Sample]:
        order = self._order
        count = len(order)
        batch: list[zenoh.Sample] = []
        if not count:
            return batch
        start = self._start % count
        for k in range(count):
            sub = order[(start + k) % count]
            while len(batch) < limit:
                sample = sub.try_recv()
                if sample is None:
                    break
                batch.append(sample)
            if len(batch) >= limit:
                self._start = start + k + 1
                break
        return batch

    def _glance(self) -> None:
        wildcard = keys.stream_key("*", keys.ADC)
        while not self._closed.is_set():
            seen: set[str] = set()
            try:
                ring = self._session.declare_subscriber(
                    wildcard, zenoh.handlers.RingChannel(GLANCE_RING)
                )
            except zenoh.ZError:  # the session closes
                return
            end = time.monotonic() + GLANCE_SECS
            while not self._closed.wait(GLANCE_LOOK_SECS):
                while (sample := ring.try_recv()) is not None:
                    if len(seen) < MAX_SEEN:
                        seen.add(str(sample.key_expr))
                if time.monotonic() >= end:
                    break
            try:
                ring.undeclare()
            except zenoh.ZError:
                return
            if seen:  # all of them, every time: a sensor given up or forgotten comes back
                self._node.post(functools.partial(self._on_seen, seen))
            self._closed.wait(max(0.0, GLANCE_EVERY_SECS - GLANCE_SECS))

    def close(self) -> None:
        """Stop the glances and undeclare every subscription (before the session closes)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._glancer.join(timeout=5)
        for sensor in list(self._subs):
            self.give_up(sensor)
