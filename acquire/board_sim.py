"""A simulated ADC board on a pseudo-terminal: ``python -m microforce.acquire.board_sim``.

It samples the simulated sensor (acquire.frontend, the same scenario flags as `acquire`) at
the model's rate on the host's monotonic clock and streams it in either board protocol
(docs/serial-protocol.md) on a pty, reachable at a stable symlink (``--link``) that it
re-points whenever it re-creates the pty. Like a USB CDC board it sends only while a host has
the port open; its sample counter runs regardless. For tests and for trying the serial
source without hardware::

    python -m microforce.acquire.board_sim --link /tmp/mf-board --protocol binary &
    microforce acquire --source serial --port /tmp/mf-board --protocol binary \\
        --scale v_in=2.384185791015625e-06 --scale v_out=0.00030517578125

Faults, each at a time on the board's clock (seconds after a host first opened the port),
repeatable:
``--jump T:N`` drops N samples at T (an overrun: the counter jumps by N), ``--corrupt T``
flips a byte of the packet (or a digit of the line) holding the sample at T, ``--unplug
T:SECS`` closes the pty at T, removes the link, and re-creates both SECS later (the board
keeps sampling meanwhile: the host sees the outage as a gap of exactly that many samples).

The binary protocol carries ADC counts: v_in is a 24-bit converter over ±20 V
(``V_IN_VOLTS_PER_COUNT``), v_out a 16-bit one over ±10 V (``V_OUT_VOLTS_PER_COUNT``), the
simulator's own ADCs, so ``--scale`` with those values gives back its volts bit for bit.

One JSON object per line on stdout says what happened (``start`` with ``t0_ns``, the host's
wall time of sample 0, ``open``, ``connected``, ``jump``, ``corrupt``, ``unplug``,
``stop``), so a test can tell which samples were sent when.
"""

from __future__ import annotations

import array
import errno
import fcntl
import json
import math
import os
import select
import sys
import termios
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.acquire.frontend import Adc, FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.acquire.serialproto import (
    MAX_PACKET_SAMPLES,
    PROTOCOLS,
    STATUS_V_IN_RAIL,
    STATUS_V_OUT_RAIL,
    encode_lines,
    encode_packet,
)
from microforce.bus.cli import parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.model import load_model
from microforce.bus.process import Stopper, run_main

V_IN_ADC = Adc(24, 20.0)
V_OUT_ADC = Adc(16, 10.0)
V_IN_VOLTS_PER_COUNT = V_IN_ADC.step_v  # 2.384185791015625e-06
V_OUT_VOLTS_PER_COUNT = V_OUT_ADC.step_v  # 0.00030517578125
GENERATE_FRAMES = 40
"""Frames of 250 samples simulated per refill (0.4 s at 25 kHz)."""


@dataclass(frozen=True)
class BoardConfig:
    link: Path
    protocol: str = "binary"
    front_end: FrontEndConfig = field(default_factory=FrontEndConfig)
    packet_samples: int = 25
    decimals: int = 6
    duration_secs: float | None = None
    jumps: tuple[tuple[float, int], ...] = ()
    corrupts: tuple[float, ...] = ()
    unplugs: tuple[tuple[float, float], ...] = ()
    reset_counter_on_replug: bool = False
    buffer_ms: float = 1000.0
    clock_ppm: float = 0.0
    counter_start: int = 0

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"--protocol must be line or binary, got {self.protocol!r}")
        if not 1 <= self.packet_samples <= MAX_PACKET_SAMPLES:
            raise ConfigError(f"--packet-samples must be 1..{MAX_PACKET_SAMPLES}")
        if not 0 <= self.decimals <= 17:
            raise ConfigError("--decimals must be 0..17")
        if self.duration_secs is not None and not self.duration_secs > 0:
            raise ConfigError("--duration must be positive")
        if not 1 <= self.buffer_ms <= 60_000:
            raise ConfigError("--buffer-ms must be in 1..60000")
        if not abs(self.clock_ppm) < 1e4:
            raise ConfigError("--clock-ppm must be within ±10000")
        if not 0 <= self.counter_start < 1 << 32:
            raise ConfigError("--counter-start must be a u32")
        if not self.link.parent.is_dir():
            raise ConfigError(f"--link {self.link}: directory {self.link.parent} does not exist")
        if self.link.exists() and not self.link.is_symlink():
            raise ConfigError(f"--link {self.link}: exists and is not a symlink; will not replace")

    @property
    def period_s(self) -> float:
        return self.front_end.model.period_s * (1 + self.clock_ppm * 1e-6)

    def sample(self, t_secs: float) -> int:
        return round(t_secs / self.front_end.model.period_s)


def _pair(flag: str, text: str, kind: type) -> tuple[float, Any]:
    at, sep, value = text.partition(":")
    try:
        if not sep:
            raise ValueError
        pair = (float(at), kind(value))
    except ValueError:
        raise ConfigError(f"{flag} {text!r}: expected T:{kind.__name__.upper()}") from None
    if not (math.isfinite(pair[0]) and pair[0] >= 0 and pair[1] > 0):
        raise ConfigError(f"{flag} {text!r}: both must be positive")
    return pair


def parse_args(argv: list[str] | None) -> BoardConfig:
    parser = parser_for("board_sim", "a simulated ADC board on a pseudo-terminal")
    parser.add_argument("--link", type=Path, required=True, help="the stable path of the port")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="binary")
    parser.add_argument("--packet-samples", type=int, default=25, help="binary: samples/packet")
    parser.add_argument("--decimals", type=int, default=6, help="line: decimals of the volts")
    parser.add_argument("--duration", type=float, default=None, metavar="SECS")
    parser.add_argument("--model", type=Path, default=None, metavar="MODEL.toml")
    parser.add_argument("--voltage", default="zero", metavar="PROFILE")
    parser.add_argument("--force", default="zero", metavar="PROFILE")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--noise-scale", type=float, default=1.0)
    parser.add_argument("--jump", action="append", default=[], metavar="T:N")
    parser.add_argument("--corrupt", action="append", default=[], type=float, metavar="T")
    parser.add_argument("--unplug", action="append", default=[], metavar="T:SECS")
    parser.add_argument(
        "--reset-counter-on-replug",
        action="store_true",
        help="after an unplug the counter starts again at 0 (a board powered by USB)",
    )
    parser.add_argument("--buffer-ms", type=float, default=1000.0, help="the board's send buffer")
    parser.add_argument("--clock-ppm", type=float, default=0.0, help="the board's crystal error")
    parser.add_argument("--counter-start", type=int, default=0)
    args = parser.parse_args(argv)
    model = load_model(args.model)
    front_end = FrontEndConfig(
        model=model,
        voltage=parse_profile(args.voltage),
        force=parse_profile(args.force),
        seed=args.seed,
        noise_scale=args.noise_scale,
        vout_adc=V_OUT_ADC,
        vin_adc=V_IN_ADC,
    )
    return BoardConfig(
        link=args.link,
        protocol=args.protocol,
        front_end=front_end,
        packet_samples=args.packet_samples,
        decimals=args.decimals,
        duration_secs=args.duration,
        jumps=tuple(_pair("--jump", j, int) for j in args.jump),
        corrupts=tuple(args.corrupt),
        unplugs=tuple(_pair("--unplug", u, float) for u in args.unplug),
        reset_counter_on_replug=args.reset_counter_on_replug,
        buffer_ms=args.buffer_ms,
        clock_ppm=args.clock_ppm,
        counter_start=args.counter_start,
    )


class Signal:
    """The simulated sensor's ADC codes, generated in blocks as they are needed."""

    def __init__(self, config: FrontEndConfig) -> None:
        self._front = FrontEnd(config)
        self._in = np.empty(0, dtype=np.int64)
        self._out = np.empty(0, dtype=np.int64)
        self.first = 0  # sample number of self._in[0]

    def take(self, start: int, stop: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Codes of samples start..stop-1 (start never goes back)."""
        drop = start - self.first
        self._in, self._out, self.first = self._in[drop:], self._out[drop:], start
        while self._in.shape[0] < stop - start:
            adc_in, adc_out = [], []
            for adc, _truth in self._front.next_block(GENERATE_FRAMES):
                adc_in.append(adc.channels["v_in_v"])
                adc_out.append(adc.channels["v_out_v"])
            new_in = np.rint(np.concatenate(adc_in) / V_IN_VOLTS_PER_COUNT).astype(np.int64)
            new_out = np.rint(np.concatenate(adc_out) / V_OUT_VOLTS_PER_COUNT).astype(np.int64)
            self._in = np.concatenate([self._in, new_in])
            self._out = np.concatenate([self._out, new_out])
        n = stop - start
        return self._in[:n], self._out[:n]


def _rails(codes: npt.NDArray[np.int64], adc: Adc) -> npt.NDArray[np.bool_]:
    low, high = -(2 ** (adc.bits - 1)), 2 ** (adc.bits - 1) - 1
    on_rail: npt.NDArray[np.bool_] = (codes <= low) | (codes >= high)
    return on_rail


class Pty:
    """A pseudo-terminal whose slave is reachable at a stable symlink."""

    def __init__(self, link: Path) -> None:
        self.link = link
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation: bytes pass as they are
        self.name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        self.master = master
        self._poll = select.poll()
        self._poll.register(master, select.POLLHUP)
        temporary = link.with_name(f".{link.name}.{os.getpid()}")
        if temporary.is_symlink():
            temporary.unlink()
        os.symlink(self.name, temporary)
        os.replace(temporary, link)  # atomic: a reader sees the old target or the new one

    def host_connected(self) -> bool:
        """Whether a host holds the port open (no hang-up on the master)."""
        return not any(event & select.POLLHUP for _fd, event in self._poll.poll(0))

    def unread(self) -> int:
        """Bytes the host has not read yet (the slave's input queue)."""
        try:
            fd = os.open(self.name, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return 0
        try:
            count = array.array("i", [0])
            fcntl.ioctl(fd, termios.FIONREAD, count)
            return int(count[0])
        finally:
            os.close(fd)

    def write(self, data: bytes | bytearray) -> int:
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0
        except OSError as error:
            if error.errno == errno.EIO:  # the host closed it between poll and write
                return 0
            raise

    def close(self) -> None:
        if self.link.is_symlink() and os.readlink(self.link) == self.name:
            self.link.unlink()
        os.close(self.master)


def nap(stopper: Stopper, seconds: float) -> None:
    """Sleep up to `seconds`, returning within 50 ms of a stop request.

    Plain time.sleep, not Stopper.sleep: a signal that lands while the main thread holds
    threading.Event's internal lock (inside Event.wait) deadlocks the handler's Event.set(),
    and this loop sleeps 200 times a second.
    """
    end = time.monotonic() + seconds
    while not stopper.requested:
        left = end - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(left, 0.05))


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


class Board:
    """The board's loop: sample on time, frame the samples, send them while a host listens."""

    def __init__(self, config: BoardConfig) -> None:
        self.config = config
        self.signal = Signal(config.front_end)
        self.counter_base = config.counter_start  # counter = sample + base (mod 2^32)
        self.next_sample = 0
        self.sent = 0
        self.unsent = 0  # sampled while no host listened (or the port was unplugged)
        self.overrun = 0  # dropped because the host did not read fast enough
        self.max_lag_s = 0.0
        self.dropped = 0  # --jump
        self.pending = bytearray()
        rate = 1 / config.front_end.model.period_s
        per_sample = 8 + 14 / config.packet_samples if config.protocol == "binary" else 20
        self.buffer_bytes = max(4096, round(config.buffer_ms * 1e-3 * rate * per_sample))
        # Faults are placed when a host first opens the port (their times count from then).
        self.jumps: list[tuple[int, int]] = []
        self.corrupts: list[int] = []
        self.unplugs: list[tuple[int, float]] = []
        self.faults_placed = False
        self.connected = False

    def _bytes(self, start: int, stop: int) -> list[tuple[int, int, bytes]]:
        """(first sample, n, bytes) for samples start..stop-1, in units of up to
        --packet-samples (a packet, or as many lines), cut where a --jump starts or ends so a
        jump drops exactly its samples."""
        v_in, v_out = self.signal.take(start, stop)
        edges = set(range(0, stop - start, self.config.packet_samples))
        for k, m in self.jumps:
            edges.update(e - start for e in (k, k + m) if start < e < stop)
        bounds = sorted(edges)
        corrupt = [k for k in self.corrupts if start <= k < stop]
        line = self.config.protocol == "line"
        if line:
            volts_in, volts_out = v_in * V_IN_VOLTS_PER_COUNT, v_out * V_OUT_VOLTS_PER_COUNT
        else:
            rail_in, rail_out = _rails(v_in, V_IN_ADC), _rails(v_out, V_OUT_ADC)
        out = []
        for a, b in zip(bounds, [*bounds[1:], stop - start], strict=True):
            spoiled = [k - start - a for k in corrupt if start + a <= k < start + b]
            if line:
                data = encode_lines(volts_in[a:b], volts_out[a:b], decimals=self.config.decimals)
                for i in spoiled:
                    data = _spoil_line(data, i)
                    emit("corrupt", sample=start + a + i)
            else:
                status = (STATUS_V_IN_RAIL if rail_in[a:b].any() else 0) | (
                    STATUS_V_OUT_RAIL if rail_out[a:b].any() else 0
                )
                data = encode_packet(
                    start + a + self.counter_base, v_in[a:b], v_out[a:b], status=status
                )
                if spoiled:
                    flipped = bytearray(data)
                    flipped[14] ^= 0xFF  # a sample byte: the CRC catches it
                    data = bytes(flipped)
                    emit("corrupt", sample=start + a)
            out.append((start + a, b - a, data))
        return out

    def _send(self, pty: Pty, units: list[tuple[int, int, bytes]]) -> None:
        for first, n, data in units:
            jump = next(((k, m) for k, m in self.jumps if k <= first < k + m), None)
            if jump is not None:
                self.dropped += n
                continue
            if not self.connected:
                self.unsent += n
                continue
            if len(self.pending) + len(data) > self.buffer_bytes:
                self.overrun += n
                continue
            self.pending += data
            self.sent += n
        if self.pending:
            del self.pending[: pty.write(self.pending)]

    def run(self, stopper: Stopper) -> None:
        config = self.config
        period = config.period_s
        total = None if config.duration_secs is None else config.sample(config.duration_secs)
        unit = config.packet_samples if config.protocol == "binary" else 1
        pty = Pty(config.link)
        start = time.monotonic()
        emit(
            "start",
            t0_ns=time.time_ns(),
            period_ns=config.front_end.model.period_ns,
            clock_ppm=config.clock_ppm,
            protocol=config.protocol,
            counter_start=config.counter_start,
            v_in_volts_per_count=V_IN_VOLTS_PER_COUNT,
            v_out_volts_per_count=V_OUT_VOLTS_PER_COUNT,
        )
        emit("open", link=str(config.link), pty=pty.name)
        try:
            while not stopper.requested and (total is None or self.next_sample < total):
                # Samples acquired by now, in whole packets (all of them at the end).
                due = math.floor((time.monotonic() - start) / period) + 1
                # How far behind its own sample clock the simulator is (a starved process is
                # no hardware-timed board: its bytes leave late, which the host sees as a
                # slow crystal).
                self.max_lag_s = max(self.max_lag_s, (due - self.next_sample) * period)
                target = self.next_sample + (due - self.next_sample) // unit * unit
                if total is not None and due >= total:
                    target = total
                if self.unplugs and self.unplugs[0][0] < target:
                    target = max(self.unplugs[0][0], self.next_sample)
                self._track_host(pty)
                if target > self.next_sample:
                    self._send(pty, self._bytes(self.next_sample, target))
                    self.next_sample = target
                if self.unplugs and self.next_sample >= self.unplugs[0][0]:
                    pty = self._unplug(pty, self.unplugs.pop(0)[1], stopper)
                    continue
                nap(stopper, min(unit * period, 0.005))
            self._drain(pty, stopper)
        finally:
            pty.close()
            emit(
                "stop",
                samples=self.next_sample,
                sent=self.sent,
                unsent=self.unsent,
                overrun=self.overrun,
                max_lag_ms=round(self.max_lag_s * 1e3, 3),
                dropped=self.dropped,
            )

    def _track_host(self, pty: Pty) -> None:
        connected = pty.host_connected()
        if connected != self.connected:
            self.connected = connected
            self.pending.clear()
            emit(
                "connected" if connected else "disconnected",
                sample=self.next_sample,
                counter=(self.next_sample + self.counter_base) % (1 << 32),
            )
            if connected and not self.faults_placed:
                self._place_faults()

    def _place_faults(self) -> None:
        config, here = self.config, self.next_sample
        self.faults_placed = True
        self.jumps = sorted((here + config.sample(t), n) for t, n in config.jumps)
        self.corrupts = sorted(here + config.sample(t) for t in config.corrupts)
        self.unplugs = sorted((here + config.sample(t), secs) for t, secs in config.unplugs)
        for k, m in self.jumps:
            emit("jump", sample=k, samples=m)
        for k in self.corrupts:
            emit("corrupt_planned", sample=k)
        for k, secs in self.unplugs:
            emit("unplug_planned", sample=k, secs=secs)

    def _drain(self, pty: Pty, stopper: Stopper) -> None:
        """Let the host read what is queued before the pty closes (bounded: 5 s)."""
        end = time.monotonic() + 5.0
        while time.monotonic() < end and pty.host_connected() and not stopper.requested:
            if self.pending:
                del self.pending[: pty.write(self.pending)]
            elif not pty.unread():
                return
            nap(stopper, 0.005)

    def _unplug(self, pty: Pty, secs: float, stopper: Stopper) -> Pty:
        emit("unplug", sample=self.next_sample, secs=secs)
        self.pending.clear()
        pty.close()
        self.connected = False
        # The board keeps sampling while unplugged: those samples are never sent.
        nap(stopper, secs)
        pty = Pty(self.config.link)
        if self.config.reset_counter_on_replug:
            self.counter_base = -self.next_sample
        emit("open", link=str(self.config.link), pty=pty.name)
        return pty


def _spoil_line(text: bytes, index: int) -> bytes:
    """Line `index` of `text` with a digit replaced by 'x' (never a newline: one bad line,
    one lost slot)."""
    lines = text.split(b"\n")
    line = lines[index]
    digits = [i for i, c in enumerate(line) if chr(c).isdigit()]
    position = digits[len(digits) // 2]
    lines[index] = line[:position] + b"x" + line[position + 1 :]
    return b"\n".join(lines)


def run(config: BoardConfig) -> int:
    stopper = Stopper().install()
    try:
        Board(config).run(stopper)
    finally:
        stopper.restore()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("board_sim", lambda: run(parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
