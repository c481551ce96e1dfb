"""The sensor model: cantilever dynamics, gauge chain and noise, loaded from a TOML file.

One model describes one sensor (docs/model-file.md). The cantilever is linear
time-invariant, discrete at ``period_s``::

    x(k+1) = A x(k) + B u(k),   u = V + (k1/k2) F    (force enters as an equivalent voltage)
    δ(k)   = C x(k)                                  (C includes k2: metres per state)

and the gauge chain reads δ through a first-order low-pass (``lowpass_hz``; 0 = none)::

    y(k+1) = a y(k) + (1 - a) δ(k),   a = exp(-2π f_c T_s)
    Vout(k) = volts_per_m (y(k) + v(k)) + offset_v,   v ~ N(0, measurement_var_m2)

The simulator (acquire) and the estimator (estimate) build their state space from the same
`Model`, so a matched-model run is matched exactly.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from microforce.bus.errors import ModelError

SCHEMA = "microforce.model.v1"
Matrix = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Resonance:
    """The dominant (least damped) complex pole pair, as a continuous-time mode."""

    frequency_hz: float
    damping_ratio: float


@dataclass(frozen=True, eq=False)
class Model:
    """A sensor: cantilever (A, B, C), gains, gauge chain, noise and force-mode tuning."""

    A: Matrix
    B: Matrix
    C: Matrix
    period_s: float
    k1_m_per_n: float
    k2_m_per_v: float
    volts_per_m: float
    lowpass_hz: float
    measurement_var_m2: float
    input_var_v2: float
    random_walk_n2_per_sample: float = 1e-10
    offset_v: float = 0.0
    offset_n: float = 0.0
    name: str = "unnamed"
    description: str = ""
    source: str = "<memory>"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        A = np.array(self.A, dtype=np.float64)
        n = A.shape[0] if A.ndim == 2 else 0
        if A.ndim != 2 or A.shape != (n, n) or n == 0:
            raise ModelError(f"{self.source}: A must be a square matrix, got shape {A.shape}")
        B = np.array(self.B, dtype=np.float64).reshape(-1, 1) if np.size(self.B) else None
        if B is None or B.shape != (n, 1):
            raise ModelError(f"{self.source}: B must have {n} rows (one per state of A)")
        C = np.array(self.C, dtype=np.float64).reshape(1, -1)
        if C.shape != (1, n):
            raise ModelError(f"{self.source}: C must have {n} columns (one per state of A)")
        for name, matrix in (("A", A), ("B", B), ("C", C)):
            if not np.all(np.isfinite(matrix)):
                raise ModelError(f"{self.source}: {name} has non-finite entries")
        positive = {
            "sampling.period_s": self.period_s,
            "cantilever.k1_m_per_n": self.k1_m_per_n,
            "cantilever.k2_m_per_v": self.k2_m_per_v,
            "gauge.volts_per_m": self.volts_per_m,
            "noise.measurement_var_m2": self.measurement_var_m2,
            "noise.input_var_v2": self.input_var_v2,
            "force.random_walk_n2_per_sample": self.random_walk_n2_per_sample,
        }
        for key, value in positive.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ModelError(f"{self.source}: {key} must be a positive number, got {value!r}")
        for key, value in (("gauge.offset_v", self.offset_v), ("force.offset_n", self.offset_n)):
            if not math.isfinite(value):
                raise ModelError(f"{self.source}: {key} must be finite, got {value!r}")
        nyquist_hz = 0.5 / self.period_s
        if not (0 <= self.lowpass_hz < nyquist_hz):
            raise ModelError(
                f"{self.source}: gauge.lowpass_hz must be 0 (none) or below Nyquist "
                f"{nyquist_hz:g} Hz, got {self.lowpass_hz!r}"
            )
        radius = float(np.max(np.abs(np.linalg.eigvals(A))))
        if radius >= 1.0:
            raise ModelError(
                f"{self.source}: the cantilever model is unstable (spectral radius of A "
                f"{radius:.6f} >= 1)"
            )
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)

    # --- derived facts -------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def period_ns(self) -> int:
        return round(self.period_s * 1e9)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period_s

    @property
    def volts_per_newton(self) -> float:
        """Equivalent actuator voltage of one newton at the tip: k1/k2."""
        return self.k1_m_per_n / self.k2_m_per_v

    @property
    def static_gain_m_per_v(self) -> float:
        """δ/V at DC: C (I - A)⁻¹ B."""
        n = self.n_states
        return float((self.C @ np.linalg.solve(np.eye(n) - self.A, self.B))[0, 0])

    @property
    def lowpass_pole(self) -> float:
        """a = exp(-2π f_c T_s) of the gauge chain's low-pass (0 when there is none)."""
        if self.lowpass_hz == 0:
            return 0.0
        return math.exp(-2 * math.pi * self.lowpass_hz * self.period_s)

    def poles(self) -> npt.NDArray[np.complex128]:
        return np.asarray(np.linalg.eigvals(self.A), dtype=np.complex128)

    def resonance(self) -> Resonance:
        """The least damped complex pole pair as frequency (Hz) and damping ratio."""
        return dominant_resonance(self.poles(), self.period_s)

    def measured_plant(self) -> tuple[Matrix, Matrix, Matrix, Matrix]:
        """(A, B, C_meas, C_defl) of cantilever + gauge low-pass, in metres.

        The state is [x; y] (y the low-pass output, omitted when lowpass_hz is 0); input
        u = V + (k1/k2) F; C_meas y reads the measured deflection (before the measurement
        noise), C_defl the true deflection δ = C x.
        """
        n = self.n_states
        if self.lowpass_hz == 0:
            return self.A, self.B, self.C, self.C
        a = self.lowpass_pole
        A = np.zeros((n + 1, n + 1))
        A[:n, :n] = self.A
        A[n, :n] = (1 - a) * self.C[0]
        A[n, n] = a
        B = np.vstack([self.B, [[0.0]]])
        C_meas = np.zeros((1, n + 1))
        C_meas[0, n] = 1.0
        C_defl = np.hstack([self.C, [[0.0]]])
        return A, B, C_meas, C_defl

    def transfer_function(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(numerator, denominator) of δ/u = C (zI - A)⁻¹ B, descending powers of z."""
        from scipy import signal

        num, den = signal.ss2tf(self.A, self.B, self.C, np.zeros((1, 1)))
        return np.asarray(num[0], dtype=np.float64), np.asarray(den, dtype=np.float64)

    # --- variants ------------------------------------------------------------------------
    def with_mismatch(
        self,
        *,
        gain_factor: float = 1.0,
        resonance_factor: float = 1.0,
        damping_factor: float = 1.0,
    ) -> Model:
        """This model with its static gain, resonance frequency and damping ratio scaled.

        The dominant pole pair moves (natural frequency × resonance_factor, damping ratio ×
        damping_factor), the other poles and the zeros stay, and the numerator is rescaled so
        that the static gain is the original × gain_factor.
        """
        for label, value in (
            ("gain", gain_factor),
            ("resonance", resonance_factor),
            ("damping", damping_factor),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ModelError(f"mismatch {label} factor must be positive, got {value!r}")
        if (gain_factor, resonance_factor, damping_factor) == (1.0, 1.0, 1.0):
            return self
        num, den = self.transfer_function()
        poles = np.asarray(np.roots(den), dtype=np.complex128)
        index = _dominant_index(poles)
        s = np.log(poles[index]) / self.period_s
        wn, zeta = abs(s), -s.real / abs(s)
        wn2, zeta2 = wn * resonance_factor, min(zeta * damping_factor, 0.999)
        s2 = complex(-zeta2 * wn2, wn2 * math.sqrt(1 - zeta2**2))
        p2 = np.exp(s2 * self.period_s)
        others = [p for i, p in enumerate(poles) if i != index and not _is_conj(p, poles[index])]
        new_den = np.real(np.poly([p2, np.conj(p2), *others]))
        gain = self.static_gain_m_per_v * gain_factor
        new_num = num * (gain / (np.polyval(num, 1.0) / np.polyval(new_den, 1.0)))
        A, B, C = canonical_state_space(new_num, new_den)
        return replace(self, A=A, B=B, C=C, name=f"{self.name}+mismatch")

    def with_values(self, **changes: Any) -> Model:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The model as the nested mapping of the TOML file (state-space form)."""
        res = self.resonance() if np.any(np.abs(self.poles().imag) > 0) else None
        return {
            "schema": SCHEMA,
            "name": self.name,
            "description": self.description,
            "sampling": {"period_s": self.period_s},
            "cantilever": {
                "A": self.A.tolist(),
                "B": self.B[:, 0].tolist(),
                "C": self.C[0].tolist(),
                "k1_m_per_n": self.k1_m_per_n,
                "k2_m_per_v": self.k2_m_per_v,
            },
            "gauge": {
                "volts_per_m": self.volts_per_m,
                "lowpass_hz": self.lowpass_hz,
                "offset_v": self.offset_v,
            },
            "noise": {
                "measurement_var_m2": self.measurement_var_m2,
                "input_var_v2": self.input_var_v2,
            },
            "force": {
                "random_walk_n2_per_sample": self.random_walk_n2_per_sample,
                "offset_n": self.offset_n,
            },
            "derived": {
                "static_gain_m_per_v": self.static_gain_m_per_v,
                "resonance_hz": res.frequency_hz if res else None,
                "damping_ratio": res.damping_ratio if res else None,
            },
            **({"extra": self.extra} if self.extra else {}),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    def to_toml(self) -> str:
        data = self.to_dict()
        data.pop("derived")
        return dumps_toml(data)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml(), encoding="utf-8")


def dominant_resonance(poles: npt.NDArray[np.complex128], period_s: float) -> Resonance:
    """Resonance (Hz) and damping ratio of the least damped complex pole pair."""
    index = _dominant_index(poles)
    s = np.log(complex(poles[index])) / period_s
    return Resonance(
        frequency_hz=float(abs(s) / (2 * math.pi)), damping_ratio=float(-s.real / abs(s))
    )


def _dominant_index(poles: npt.NDArray[np.complex128]) -> int:
    complex_idx = [i for i, p in enumerate(poles) if p.imag > 1e-12]
    if not complex_idx:
        raise ModelError("the model has no complex pole pair: no resonance to describe")
    return max(complex_idx, key=lambda i: abs(poles[i]))


def _is_conj(p: complex, q: complex) -> bool:
    return bool(abs(p - np.conj(q)) < 1e-9 * max(1.0, abs(q)))


def canonical_state_space(
    numerator: npt.ArrayLike, denominator: npt.ArrayLike
) -> tuple[Matrix, Matrix, Matrix]:
    """Controllable canonical form of num/den (descending powers, strictly proper)."""
    num = np.atleast_1d(np.asarray(numerator, dtype=np.float64))
    den = np.atleast_1d(np.asarray(denominator, dtype=np.float64))
    if den.ndim != 1 or den.size < 2 or den[0] == 0:
        raise ModelError("denominator must have at least 2 coefficients, leading one non-zero")
    num, den = num / den[0], den / den[0]
    n = den.size - 1
    if num.size > n:
        if np.any(num[: num.size - n] != 0):
            raise ModelError("the transfer function must be strictly proper (no feedthrough)")
        num = num[num.size - n :]
    num = np.concatenate([np.zeros(n - num.size), num])
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1] = -den[1:][::-1]
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    C = num[::-1].reshape(1, n)
    return A, B, C


def _get(table: dict[str, Any], key: str, source: str, section: str) -> Any:
    if key not in table:
        raise ModelError(f"{source}: missing {section}.{key}")
    return table[key]


def _number(value: Any, where: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ModelError(f"{source}: {where} must be a number, got {value!r}")
    return float(value)


def model_from_dict(data: dict[str, Any], source: str = "<dict>") -> Model:
    """Build and validate a Model from the nested mapping of a model file."""
    schema = data.get("schema", SCHEMA)
    if schema != SCHEMA:
        raise ModelError(f"{source}: schema {schema!r} is not {SCHEMA!r}")
    sections = {}
    for section in ("sampling", "cantilever", "gauge", "noise"):
        table = data.get(section)
        if not isinstance(table, dict):
            raise ModelError(f"{source}: missing [{section}] table")
        sections[section] = table
    force = data.get("force", {})
    if not isinstance(force, dict):
        raise ModelError(f"{source}: [force] must be a table")
    cant = sections["cantilever"]
    k2 = _number(_get(cant, "k2_m_per_v", source, "cantilever"), "cantilever.k2_m_per_v", source)
    try:
        if "A" in cant:
            A = np.array(_get(cant, "A", source, "cantilever"), dtype=np.float64)
            B = np.array(_get(cant, "B", source, "cantilever"), dtype=np.float64)
            C = np.array(_get(cant, "C", source, "cantilever"), dtype=np.float64)
        elif "numerator" in cant:
            num = np.array(_get(cant, "numerator", source, "cantilever"), dtype=np.float64)
            den = np.array(_get(cant, "denominator", source, "cantilever"), dtype=np.float64)
            A, B, C = canonical_state_space(num, den)
            C = C * k2  # the file's G(z) is dimensionless; δ = k2 G u
        else:
            raise ModelError(
                f"{source}: [cantilever] needs either A, B, C or numerator, denominator"
            )
    except (TypeError, ValueError) as error:
        if isinstance(error, ModelError):
            raise ModelError(f"{source}: {error}") from error
        raise ModelError(f"{source}: [cantilever] matrices are malformed: {error}") from error

    def num_of(section: str, key: str, default: float | None = None) -> float:
        table = force if section == "force" else sections[section]
        if key not in table and default is not None:
            return default
        return _number(_get(table, key, source, section), f"{section}.{key}", source)

    known = {"schema", "name", "description", "sampling", "cantilever", "gauge", "noise"}
    extra = {k: v for k, v in data.items() if k not in known | {"force", "derived", "extra"}}
    if extra:
        raise ModelError(f"{source}: unknown top-level keys {sorted(extra)}")
    return Model(
        A=A,
        B=B,
        C=C,
        period_s=num_of("sampling", "period_s"),
        k1_m_per_n=num_of("cantilever", "k1_m_per_n"),
        k2_m_per_v=k2,
        volts_per_m=num_of("gauge", "volts_per_m"),
        lowpass_hz=num_of("gauge", "lowpass_hz", 0.0),
        offset_v=num_of("gauge", "offset_v", 0.0),
        measurement_var_m2=num_of("noise", "measurement_var_m2"),
        input_var_v2=num_of("noise", "input_var_v2"),
        random_walk_n2_per_sample=num_of("force", "random_walk_n2_per_sample", 1e-10),
        offset_n=num_of("force", "offset_n", 0.0),
        name=str(data.get("name", "unnamed")),
        description=str(data.get("description", "")),
        source=source,
        extra=dict(data.get("extra", {})),
    )


def load_model(path: str | Path | None = None) -> Model:
    """Load and validate a model file; None loads the paper's sensor (the default)."""
    if path is None:
        text = resources.files("microforce.bus").joinpath("models/paper.toml").read_text("utf-8")
        source = "paper.toml"
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as error:
            raise ModelError(f"{source}: cannot read model file: {error.strerror}") from error
        except UnicodeDecodeError as error:  # found by tests/fuzz: not text at all
            raise ModelError(f"{source}: not a valid TOML model file: {error}") from error
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ModelError(f"{source}: not a valid TOML model file: {error}") from error
    return model_from_dict(data, source)


def model_from_json(text: str | bytes, source: str = "<json>") -> Model:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ModelError(f"{source}: not JSON: {error}") from error
    if not isinstance(data, dict):
        raise ModelError(f"{source}: a model must be a JSON object")
    return model_from_dict(data, source)


def paper_model() -> Model:
    """The paper's sensor, as shipped in bus/models/paper.toml."""
    return load_model(None)


# --- a small TOML writer (tomllib only reads) ---------------------------------------------
def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ModelError(f"cannot write non-finite number {value!r} to a model file")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if value is None:
        raise ModelError("cannot write None to a model file")
    raise ModelError(f"cannot write {type(value).__name__} to a model file")


def dumps_toml(data: dict[str, Any]) -> str:
    """Serialise a two-level mapping (top-level keys, then [tables]) as TOML."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, table in data.items():
        if isinstance(table, dict):
            lines.append("")
            lines.append(f"[{key}]")
            for k, v in table.items():
                if isinstance(v, dict):
                    raise ModelError(f"nested table {key}.{k} is not supported")
                if v is not None:
                    lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"
