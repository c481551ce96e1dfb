"""What a process costs, read from Linux's /proc: resident memory and CPU time, for benches.

No dependency (psutil would do the same): `/proc/PID/status` gives VmRSS and VmHWM (peak),
`/proc/PID/stat` the user and system CPU ticks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

_TICK_SECS = 1.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Usage:
    """One process at one moment: resident and peak memory, CPU time so far."""

    rss_bytes: int
    peak_rss_bytes: int
    cpu_secs: float


def usage(pid: int) -> Usage | None:
    """The process's usage now, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as handle:
            status = handle.read()
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as handle:
            stat = handle.read()
    except OSError:
        return None
    fields = {}
    for line in status.splitlines():
        name, _, value = line.partition(":")
        fields[name] = value.strip()
    # The command name (field 2) may hold spaces: the numbers start after its ')'.
    numbers = stat[stat.rindex(")") + 2 :].split()
    user_ticks, system_ticks = int(numbers[11]), int(numbers[12])
    return Usage(
        rss_bytes=_kib(fields.get("VmRSS", "0 kB")),
        peak_rss_bytes=_kib(fields.get("VmHWM", "0 kB")),
        cpu_secs=(user_ticks + system_ticks) * _TICK_SECS,
    )


def _kib(text: str) -> int:
    return int(text.split(maxsplit=1)[0]) * 1024
