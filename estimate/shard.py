"""Sharding a fleet of sensors over estimator processes: `microforce estimate --shard I/N`.

Every shard sees every sensor's adc frames and keeps those it owns. A sensor's owner is the
live shard with the highest score for it (rendezvous hashing: score = a hash of the sensor
id and the shard's index), so the shares need no per-sensor configuration, are the same in
every shard without any exchange beyond which shards are alive (their liveliness tokens),
and are stable: when a shard disappears only its own sensors move, each to its next choice,
and when it comes back the same ones return. A sensor a shard gains starts afresh there (a
new filter from its next frame); one it gives up is forgotten.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field

from microforce.bus.errors import ConfigError

MAX_SHARDS = 64
MAX_SEEN = 100_000
"""Sensors whose ownership is cached (past that the cache starts again: it is only a cache)."""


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
