"""Sessions for the visualiser's tests and benchmark, made from the real simulator, and
`read_rrd`, which reads a saved recording back.

adc and truth frames come from `acquire.frontend.FrontEnd` (the simulated sensor). The
deflection and force frames are a *stand-in* estimate (truth plus seeded white noise of a
stated σ, with that σ as the reported uncertainty), so the visualiser can be exercised
without the estimator; they carry the seq and times of the adc frame they belong to, as the
estimator's do. Nothing here is a filter.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microforce.acquire.frontend import FrontEnd, FrontEndConfig
from microforce.acquire.profiles import parse_profile
from microforce.bus import keys
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.messages import Status, StreamStatus

STANDIN_SIGMA_M = 1e-8
STANDIN_SIGMA_N = 3e-5


@dataclass(frozen=True)
class FrameSet:
    """The four frames of one sensor for one block of samples."""

    adc: Frame
    truth: Frame
    deflection: Frame
    force: Frame

    def items(self) -> list[tuple[str, Frame]]:
        return [
            ("adc", self.adc),
            ("truth", self.truth),
            ("deflection", self.deflection),
            ("force", self.force),
        ]


class StandInSession:
    """Yields FrameSets of one simulated sensor; everything seeded."""

    def __init__(
        self,
        sensor: str = "s1",
        *,
        seed: int = 1,
        start_ns: int = 1_700_000_000_000_000_000,
        voltage: str = "step:15@0.05",
        force: str = "zero",
        frame_samples: int = 250,
    ) -> None:
        self.front = FrontEnd(
            FrontEndConfig(
                sensor=sensor,
                voltage=parse_profile(voltage),
                force=parse_profile(force),
                frame_samples=frame_samples,
                seed=seed,
            ),
            start_ns=start_ns,
        )
        self.rng = np.random.default_rng(seed + 1000)

    def next(self) -> FrameSet:
        adc, truth = self.front.next_frames()
        n = truth.n_samples
        deflection = Frame(
            sensor=adc.sensor,
            seq=adc.seq,
            t0_ns=adc.t0_ns,
            period_ns=adc.period_ns,
            channels={
                "deflection_m": truth.channels["deflection_m"]
                + STANDIN_SIGMA_M * self.rng.standard_normal(n),
                "sigma_m": np.full(n, STANDIN_SIGMA_M),
            },
        )
        force = Frame(
            sensor=adc.sensor,
            seq=adc.seq,
            t0_ns=adc.t0_ns,
            period_ns=adc.period_ns,
            channels={
                "force_n": truth.channels["force_n"]
                + STANDIN_SIGMA_N * self.rng.standard_normal(n),
                "sigma_n": np.full(n, STANDIN_SIGMA_N),
            },
        )
        return FrameSet(adc, truth, deflection, force)


def write_session(
    path: Path,
    *,
    duration_secs: float,
    sensors: tuple[str, ...] = ("s1",),
    seed: int = 1,
    voltage: str = "step:15@0.05",
    force: str = "zero",
) -> list[FrameSet]:
    """A finished MCAP of `duration_secs` per sensor (4 streams + 1 Hz acquire status).

    Returns every FrameSet written (tests compare against them).
    """
    from microforce.record.writer import SessionWriter

    sessions = [
        StandInSession(s, seed=seed + i, voltage=voltage, force=force)
        for i, s in enumerate(sensors)
    ]
    n_frames = round(duration_secs / 0.01)
    written: list[FrameSet] = []
    with SessionWriter(path) as writer:
        for k in range(n_frames):
            for session in sessions:
                frames = session.next()
                written.append(frames)
                received_ns = frames.adc.t0_ns + frames.adc.duration_ns
                for stream, frame in frames.items():
                    writer.write_frame(
                        keys.stream_key(frame.sensor, stream),
                        encode_frame(frame),
                        log_time_ns=received_ns,
                        frame=frame,
                    )
                if k % 100 == 99:
                    status = Status(
                        process="acquire",
                        sensor=frames.adc.sensor,
                        host="stand-in",
                        pid=1,
                        time_ns=received_ns,
                        uptime_s=(k + 1) * frames.adc.duration_ns / 1e9,
                        state="running",
                        streams={
                            "adc": StreamStatus(
                                direction="out",
                                frames=k + 1,
                                rate_hz=25000.0,
                                last_seq=frames.adc.seq,
                            )
                        },
                    )
                    writer.write_json(
                        keys.status_key(frames.adc.sensor, "acquire"),
                        status.to_json(),
                        log_time_ns=received_ns,
                    )
    return written


@dataclass
class RrdContents:
    """What an .rrd holds, per entity: scalar samples, bar charts, texts (read back)."""

    scalars: dict[str, tuple[np.ndarray, np.ndarray]]  # entity -> (t_ns int64, values)
    bars: dict[str, int]  # entity -> number of bar charts logged on the timeline
    texts: dict[str, list[str]]  # entity -> every text document, static first, then by time


def read_rrd(path: Path) -> RrdContents:
    """Read a saved recording back with `rerun.chunk.RrdReader` (entity paths without '/')."""
    from rerun.chunk import RrdReader

    times: dict[str, list[np.ndarray]] = {}
    values: dict[str, list[np.ndarray]] = {}
    bars: dict[str, int] = {}
    timed_texts: dict[str, list[tuple[int, str]]] = {}
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" in names and "acquisition_time" in names:
            times.setdefault(entity, []).append(
                np.asarray(batch.column("acquisition_time").cast("int64"))
            )
            values.setdefault(entity, []).append(
                batch.column("Scalars:scalars").flatten().to_numpy()
            )
        if "BarChart:values" in names and not chunk.is_static:
            bars[entity] = bars.get(entity, 0) + batch.num_rows
        if "TextDocument:text" in names:
            documents = [str(t) for t in batch.column("TextDocument:text").flatten().to_pylist()]
            if "acquisition_time" in names:
                stamps = [
                    int(t) for t in np.asarray(batch.column("acquisition_time").cast("int64"))
                ]
            else:  # static
                stamps = [-(1 << 63)] * len(documents)
            timed_texts.setdefault(entity, []).extend(zip(stamps, documents, strict=True))
    scalars = {}
    for entity, parts in times.items():
        t = np.concatenate(parts)
        v = np.concatenate(values[entity])
        order = np.argsort(t, kind="stable")
        scalars[entity] = (t[order], v[order])
    texts = {
        entity: [text for _t, text in sorted(items, key=lambda item: item[0])]
        for entity, items in timed_texts.items()
    }
    return RrdContents(scalars, bars, texts)
