"""Reference trajectories x_d(t) with analytic derivatives up to the third (Eq. 21 needs x_d''').

Every trajectory has ``duration`` (s, ``math.inf`` for an endless one) and ``eval(t) -> Reference``
(x, v, a, j in m, m/s, m/s^2, m/s^3), t in seconds from the trajectory's start. Types:

- :class:`Sine`, :class:`MultiSine` (sum of amplitude/frequency/phase components plus an offset);
- :class:`SmoothStep`: 7th-order polynomial, C3 (velocity, acceleration, jerk zero at both ends);
- :class:`RampHold`: piecewise-linear waypoints (ramps and holds) whose corners are smoothed by
  blending the velocity steps with the C3 smoothstep over ``corner`` seconds (x is C4);
- :class:`Points`: samples (a points file read by :func:`read_points_csv`, or arrays) interpolated
  by a CUBIC spline with zero end velocity (clamped), solved by the tridiagonal (Thomas) algorithm:
  x, v, a are continuous, the third derivative is piecewise constant and jumps at the knots (it is
  continuous only if the data are a cubic). Outside the samples it holds the end values.

:func:`fade_in` blends a trajectory in from a hold position with a C3 smoothstep weight, so a rig
never starts with a velocity jump. :func:`load_trajectory` reads presets from
``configs/trajectories/<name>.toml`` (or a TOML/CSV path).
"""

from __future__ import annotations

import bisect
import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from hsa_rig.drivers.config import UNITS, ConfigError, load_toml, parse_quantity, resolve_preset
from hsa_rig.protocol.messages import MAX_POINTS as WIRE_MAX_POINTS
from hsa_rig.target.control.base import Reference

TWO_PI = 2.0 * math.pi


class Trajectory(Protocol):
    duration: float

    def eval(self, t: float) -> Reference: ...


# --- the C3 smoothstep ---------------------------------------------------------------------------


def smoothstep7(tau: float) -> tuple[float, float, float, float]:
    """S(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its derivatives d/dtau 1..3.

    S(0) = 0, S(1) = 1, S', S'', S''' zero at both ends: C3 when held constant outside [0, 1].
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    s = t4 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau)))
    d1 = t3 * (140.0 + tau * (-420.0 + tau * (420.0 - 140.0 * tau)))
    d2 = t2 * (420.0 + tau * (-1680.0 + tau * (2100.0 - 840.0 * tau)))
    d3 = tau * (840.0 + tau * (-5040.0 + tau * (8400.0 - 4200.0 * tau)))
    return s, d1, d2, d3


def _smoothstep7_integral(tau: float) -> float:
    """int_0^tau S; for tau >= 1 it is tau - 1/2 (S is symmetric about (1/2, 1/2))."""
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return tau - 0.5
    return tau ** 5 * (7.0 + tau * (-14.0 + tau * (10.0 - 2.5 * tau)))


# --- types ---------------------------------------------------------------------------------------


class Sine:
    """x = offset + amplitude sin(2 pi f t + phase)."""

    __slots__ = ("amplitude", "frequency", "phase", "offset", "duration", "fade_in", "name")

    def __init__(self, amplitude: float, frequency: float, phase: float = 0.0, offset: float = 0.0,
                 duration: float = math.inf) -> None:
        self.amplitude, self.frequency, self.phase = float(amplitude), float(frequency), float(phase)
        self.offset, self.duration = float(offset), float(duration)
        self.fade_in = 0.0
        self.name = ""

    def eval(self, t: float) -> Reference:
        w = TWO_PI * self.frequency
        ph = w * t + self.phase
        s, c = math.sin(ph), math.cos(ph)
        a = self.amplitude
        return Reference(self.offset + a * s, a * w * c, -a * w * w * s, -a * w * w * w * c)


class MultiSine:
    """x = offset + sum_i A_i sin(2 pi f_i t + phi_i)."""

    __slots__ = ("components", "offset", "duration", "fade_in", "name", "_c")

    def __init__(self, components: Iterable[tuple[float, float, float]], offset: float = 0.0,
                 duration: float = math.inf) -> None:
        self.components = [(float(a), float(f), float(p)) for a, f, p in components]
        if not self.components:
            raise ValueError("MultiSine needs at least one component")
        self.offset, self.duration = float(offset), float(duration)
        self.fade_in = 0.0
        self.name = ""
        self._c = tuple((a, TWO_PI * f, p) for a, f, p in self.components)

    def eval(self, t: float) -> Reference:
        x = self.offset
        v = acc = j = 0.0
        for a, w, p in self._c:
            ph = w * t + p
            s, c = math.sin(ph), math.cos(ph)
            aw = a * w
            x += a * s
            v += aw * c
            aw2 = aw * w
            acc -= aw2 * s
            j -= aw2 * w * c
        return Reference(x, v, acc, j)


class SmoothStep:
    """From x0 to x1 over ``rise`` seconds starting at ``start``; C3 (7th-order polynomial)."""

    __slots__ = ("x0", "x1", "start", "rise", "duration", "fade_in", "name")

    def __init__(self, x0: float, x1: float, rise: float, start: float = 0.0,
                 duration: float | None = None) -> None:
        if not rise > 0.0:
            raise ValueError(f"SmoothStep: rise time must be > 0, got {rise!r}")
        self.x0, self.x1, self.rise, self.start = float(x0), float(x1), float(rise), float(start)
        self.duration = float(start + rise) if duration is None else float(duration)
        self.fade_in = 0.0
        self.name = ""

    def eval(self, t: float) -> Reference:
        h = self.x1 - self.x0
        T = self.rise
        s, d1, d2, d3 = smoothstep7((t - self.start) / T)
        return Reference(self.x0 + h * s, h * d1 / T, h * d2 / (T * T), h * d3 / (T * T * T))


class RampHold:
    """Piecewise-linear through waypoints (t_i, x_i), each corner smoothed over ``corner`` seconds.

    The velocity of the polyline steps by dv_i at t_i; each step is replaced by dv_i S((t - t_i)/c + 1/2)
    (S the C3 smoothstep), so x is C4 and, outside the corner windows, exactly on the polyline. Holds
    are segments with equal x. Before t_0 and after the last point (plus c/2) x is held.
    """

    __slots__ = ("t", "x", "corner", "duration", "fade_in", "name", "_knots")

    def __init__(self, t: Sequence[float], x: Sequence[float], corner: float) -> None:
        tt = [float(v) for v in t]
        xx = [float(v) for v in x]
        if len(tt) != len(xx) or len(tt) < 2:
            raise ValueError("RampHold: t and x need the same length, >= 2 waypoints")
        if any(b <= a for a, b in zip(tt, tt[1:], strict=False)):
            raise ValueError("RampHold: t (waypoint times) must increase strictly")
        c = float(corner)
        gaps = [b - a for a, b in zip(tt, tt[1:], strict=False)]
        if not (c > 0.0 and c <= min(gaps)):
            raise ValueError(f"RampHold: corner {c:g} s must be > 0 and <= the shortest segment "
                             f"{min(gaps):g} s")
        self.t, self.x, self.corner = tt, xx, c
        slopes = [0.0] + [(xx[i + 1] - xx[i]) / gaps[i] for i in range(len(gaps))] + [0.0]
        self._knots = tuple((tt[i], slopes[i + 1] - slopes[i]) for i in range(len(tt)))
        self.duration = tt[-1] + 0.5 * c
        self.fade_in = 0.0
        self.name = ""

    def eval(self, t: float) -> Reference:
        c = self.corner
        x = self.x[0]
        v = acc = j = 0.0
        for tk, dv in self._knots:
            tau = (t - tk) / c + 0.5
            if tau <= 0.0:
                break  # knots are sorted: the rest start later
            s, d1, d2, _ = smoothstep7(tau)
            x += dv * c * _smoothstep7_integral(tau)
            v += dv * s
            acc += dv * d1 / c
            j += dv * d2 / (c * c)
        return Reference(x, v, acc, j)


class Points:
    """Cubic spline through samples (t_i, x_i), clamped (zero velocity at both ends).

    x, v, a continuous (C2); the third derivative is constant on each interval and jumps at knots.
    Outside [t_0, t_n] the end values are held with v = a = j = 0.
    """

    __slots__ = ("t", "x", "duration", "fade_in", "name", "_t", "_coef", "_k")

    def __init__(self, t: Sequence[float], x: Sequence[float], duration: float | None = None) -> None:
        tt = np.asarray(t, dtype=float).ravel()
        xx = np.asarray(x, dtype=float).ravel()
        if tt.shape != xx.shape or tt.size < 2:
            raise ValueError("Points: t and x need the same length, >= 2 samples")
        if not (np.all(np.isfinite(tt)) and np.all(np.isfinite(xx))):
            raise ValueError("Points: samples must be finite")
        if np.any(np.diff(tt) <= 0.0):
            raise ValueError("Points: t (sample times) must increase strictly")
        self.t, self.x = tt, xx
        m = _clamped_spline_second_derivatives(tt, xx)
        h = np.diff(tt)
        # on [t_i, t_i+1], with u = t - t_i: x = a + b u + c u^2 + d u^3
        a = xx[:-1]
        b = (xx[1:] - xx[:-1]) / h - h * (2.0 * m[:-1] + m[1:]) / 6.0
        c = m[:-1] / 2.0
        d = (m[1:] - m[:-1]) / (6.0 * h)
        self._t = tt.tolist()
        self._coef = list(zip(a.tolist(), b.tolist(), c.tolist(), d.tolist(), strict=True))
        self._k = 0
        self.duration = float(tt[-1]) if duration is None else float(duration)
        self.fade_in = 0.0
        self.name = ""

    def eval(self, t: float) -> Reference:
        ts = self._t
        if t <= ts[0]:
            return Reference(float(self.x[0]), 0.0, 0.0, 0.0)
        if t >= ts[-1]:
            return Reference(float(self.x[-1]), 0.0, 0.0, 0.0)
        k = self._k  # the cycle asks for increasing t: try the last interval first
        if not (ts[k] <= t < ts[k + 1]):
            k = bisect.bisect_right(ts, t) - 1
            self._k = k
        a, b, c, d = self._coef[k]
        u = t - ts[k]
        return Reference(a + u * (b + u * (c + u * d)), b + u * (2.0 * c + 3.0 * d * u),
                         2.0 * c + 6.0 * d * u, 6.0 * d)

    @classmethod
    def from_csv(cls, path: str | os.PathLike, duration: float | None = None) -> Points:
        """A points file (see :func:`read_points_csv`) as a trajectory named after the file."""
        t, x = read_points_csv(path)
        try:
            traj = cls(t, x, duration)
        except ValueError as exc:  # read_points_csv checked what Points checks: not reached
            raise ConfigError(f"{path}: {exc}") from None
        traj.name = Path(path).stem
        return traj


# --- the points file: one reader for every command ------------------------------------------------

MAX_POINTS = WIRE_MAX_POINTS  # per file: what a trajectory request can carry (protocol/messages.py)
_COLUMN_DIMS = {"t": "time", "x": "length"}


def _column(name: str, where: str) -> tuple[str, float]:
    """Header cell -> (column, factor to SI): ``t`` / ``x`` (SI: s, m) or ``t_<unit>`` / ``x_<unit>``."""
    base, _, unit = name.partition("_")
    if base not in _COLUMN_DIMS:
        raise ConfigError(f"{where}: column {name!r}: unknown (the columns are t and x, optionally with a "
                          f"unit: t_ms, x_mm, ...)")
    table = UNITS[_COLUMN_DIMS[base]]
    if not unit:
        return base, 1.0
    if unit not in table:
        raise ConfigError(f"{where}: column {name!r}: {unit!r} is not a {_COLUMN_DIMS[base]} unit "
                          f"(use one of: {', '.join(table)})")
    return base, table[unit]


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def read_points_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a points file: ``(t, x)`` arrays in SI (s, m). The one reader of every command
    (``hsa-host trajectory set``, ``run``, ``sim``, ``check``, ``tune``, a TOML ``file = ...``).

    Format (comma-separated, UTF-8):

    - lines starting with ``#`` are comments; blank lines are refused, except at the end of the file;
    - an optional header row names the columns, in any order: ``t`` (s) and ``x`` (m), or with a unit
      suffix from drivers/config.py's UNITS: ``t_s``, ``t_ms``, ``t_us``; ``x_m``, ``x_cm``, ``x_mm``,
      ``x_um``. Without a header the columns are ``t, x`` in SI. No other column is accepted;
    - every row has one value per column, finite numbers, ``t`` strictly increasing;
    - 2 to :data:`MAX_POINTS` rows.

    Every refusal is a ConfigError naming the file and the line (1-based, comments counted).
    """
    where = str(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: cannot read: {exc}") from None
    while lines and not lines[-1].strip():
        lines.pop()  # trailing blank lines: the end of the file, not a blank row
    cols: list[tuple[str, float]] | None = None
    t = np.empty(min(len(lines), MAX_POINTS + 1))
    x = np.empty_like(t)
    n = 0
    prev_line = 0
    for lineno, row in zip(range(1, len(lines) + 1), csv.reader(lines), strict=True):
        raw = lines[lineno - 1]
        at = f"{where}: line {lineno}"
        if raw.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in row]
        if not raw.strip() or not any(cells):
            raise ConfigError(f"{at}: blank row (remove it, or start it with '#')")
        if cols is None:
            numeric = [_is_number(c) for c in cells]
            if any(numeric) and not all(numeric):
                raise ConfigError(f"{at}: {raw.strip()!r} is neither a header (column names t, x) nor a row "
                                  "of numbers")
            if not any(numeric):  # the header
                cols = [_column(c, at) for c in cells]
                names = [c for c, _ in cols]
                for c in names:
                    if names.count(c) > 1:
                        raise ConfigError(f"{at}: header {','.join(cells)}: column {c} appears twice")
                for c in _COLUMN_DIMS:
                    if c not in names:
                        raise ConfigError(f"{at}: header {','.join(cells)}: missing column {c!r}")
                continue
            cols = [("t", 1.0), ("x", 1.0)]
        if len(cells) != len(cols):
            raise ConfigError(f"{at}: {len(cells)} value(s), expected {len(cols)} "
                              f"({', '.join(c for c, _ in cols)})")
        if n >= MAX_POINTS:
            raise ConfigError(f"{at}: more than {MAX_POINTS} points (the limit of a points file)")
        vals = {}
        for (c, k), cell in zip(cols, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise ConfigError(f"{at}: {c} = {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise ConfigError(f"{at}: {c} = {cell!r} is not finite")
            vals[c] = v * k
        if n and not vals["t"] > t[n - 1]:
            raise ConfigError(f"{at}: t = {vals['t']:g} s is not after {t[n - 1]:g} s (line {prev_line}): "
                              "t must increase strictly")
        t[n], x[n] = vals["t"], vals["x"]
        n += 1
        prev_line = lineno
    if n < 2:
        raise ConfigError(f"{where}: {n} point(s); a points trajectory needs at least 2")
    return t[:n].copy(), x[:n].copy()


def _clamped_spline_second_derivatives(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Second derivatives at the knots of the cubic spline with x'(t_0) = x'(t_n) = 0 (Thomas)."""
    n = t.size
    h = np.diff(t)
    sub = np.zeros(n)
    diag = np.zeros(n)
    sup = np.zeros(n)
    rhs = np.zeros(n)
    slope = np.diff(x) / h
    diag[0], sup[0], rhs[0] = h[0] / 3.0, h[0] / 6.0, slope[0]
    diag[-1], sub[-1], rhs[-1] = h[-1] / 3.0, h[-1] / 6.0, -slope[-1]
    sub[1:-1] = h[:-1] / 6.0
    diag[1:-1] = (h[:-1] + h[1:]) / 3.0
    sup[1:-1] = h[1:] / 6.0
    rhs[1:-1] = slope[1:] - slope[:-1]
    # Thomas algorithm (diagonally dominant, no pivoting needed)
    cp = np.zeros(n)
    dp = np.zeros(n)
    cp[0] = sup[0] / diag[0]
    dp[0] = rhs[0] / diag[0]
    for i in range(1, n):
        den = diag[i] - sub[i] * cp[i - 1]
        cp[i] = sup[i] / den
        dp[i] = (rhs[i] - sub[i] * dp[i - 1]) / den
    m = np.zeros(n)
    m[-1] = dp[-1]
    for i in range(n - 2, -1, -1):
        m[i] = dp[i] - cp[i] * m[i + 1]
    return m


class FadeIn:
    """r(t) = w(t) traj(t) + (1 - w(t)) x0, w = S(t / T) the C3 smoothstep (derivatives by the
    product rule), so r starts at x0 with v = a = j = 0 and equals traj(t) from t = T on."""

    __slots__ = ("inner", "T", "x0", "duration", "fade_in", "name")

    def __init__(self, inner: Trajectory, duration: float, x0: float) -> None:
        if not (duration > 0.0 and math.isfinite(duration)):
            raise ValueError(f"fade_in: duration must be finite and > 0, got {duration!r}")
        self.inner, self.T, self.x0 = inner, float(duration), float(x0)
        self.duration = inner.duration
        self.fade_in = 0.0  # already applied
        self.name = getattr(inner, "name", "")

    def eval(self, t: float) -> Reference:
        r = self.inner.eval(t)
        T = self.T
        if t >= T:
            return r
        w, w1, w2, w3 = smoothstep7(t / T)
        w1 /= T
        w2 /= T * T
        w3 /= T * T * T
        dx = r.x - self.x0
        return Reference(self.x0 + w * dx,
                         w1 * dx + w * r.v,
                         w2 * dx + 2.0 * w1 * r.v + w * r.a,
                         w3 * dx + 3.0 * w2 * r.v + 3.0 * w1 * r.a + w * r.j)


def fade_in(traj: Trajectory, duration: float, x0: float) -> Trajectory:
    """Blend ``traj`` in from the hold position ``x0`` over ``duration`` s (C3); 0 returns traj."""
    if duration == 0.0:
        return traj
    return FadeIn(traj, duration, x0)


# --- presets -------------------------------------------------------------------------------------

_COMMON_KEYS = {"type", "name", "description", "duration", "fade_in"}
_TYPE_KEYS = {
    "sine": {"amplitude", "frequency", "phase", "offset"},
    "multisine": {"components", "offset"},
    "smoothstep": {"from", "to", "rise", "start"},
    "ramphold": {"t", "x", "corner"},
    "points": {"file", "t", "x"},
}


# A bare number is read in SI (m). Beyond this it is no position of a servo-hydraulic test actuator
# (strokes are tens to hundreds of mm): the writer meant mm, as a rig config's bare numbers are
# checked against their key's range (drivers/config.py). With a unit any value goes to the check.
BARE_LENGTH_MAX_M = 2.0


def _si(value: Any, dim: str, where: str) -> float:
    x = parse_quantity(value, dim, where)
    if dim == "length" and not isinstance(value, str | bool) and abs(x) > BARE_LENGTH_MAX_M:
        raise ConfigError(f"{where} = {value:g}: a bare number is read in SI, {x:g} m, beyond any "
                          f"actuator's stroke (a bare length is at most {BARE_LENGTH_MAX_M:g} m); write "
                          f'the unit (e.g. "{value:g} mm")')
    return x


def _q(raw: Mapping[str, Any], key: str, dim: str, where: str, default: float | None = None) -> float:
    if key not in raw:
        if default is None:
            raise ConfigError(f"{where}{key}: missing required key ({dim})")
        return default
    return _si(raw[key], dim, f"{where}{key}")


def _phase(raw: Mapping[str, Any], where: str) -> float:
    p = raw.get("phase", 0.0)
    if isinstance(p, bool) or not isinstance(p, int | float) or not math.isfinite(p):
        raise ConfigError(f"{where}phase: expected a finite number in radians, got {p!r}")
    return float(p)


def _duration(raw: Mapping[str, Any], where: str, default: float) -> float:
    d = raw.get("duration")
    if d is None:
        return default
    if isinstance(d, str) and d.strip().lower() == "inf":
        return math.inf
    x = parse_quantity(d, "time", f"{where}duration")
    if not x > 0.0:
        raise ConfigError(f"{where}duration: must be > 0, got {x:g} s")
    return x


def _qlist(raw: Mapping[str, Any], key: str, dim: str, where: str) -> list[float]:
    v = raw.get(key)
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where}{key}: expected a non-empty list ({dim})")
    return [_si(e, dim, f"{where}{key}[{i}]") for i, e in enumerate(v)]


def trajectory_from_dict(raw: Mapping[str, Any], source: str = "<dict>", base_dir: Path | None = None
                         ) -> Trajectory:
    """Build a trajectory from a preset table (see :func:`load_trajectory`). ConfigError names the key."""
    where = f"{source}:"
    w = f"{source}: "  # prefix of every key in messages
    kind = raw.get("type")
    if kind not in _TYPE_KEYS:
        raise ConfigError(f"{where} type: expected one of {', '.join(_TYPE_KEYS)}, got {kind!r}")
    unknown = sorted(set(raw) - _COMMON_KEYS - _TYPE_KEYS[kind])
    if unknown:
        raise ConfigError(f"{where} {unknown[0]}: unknown key for type {kind!r} "
                          f"(known: {', '.join(sorted(_COMMON_KEYS | _TYPE_KEYS[kind]))})")
    fade = _q(raw, "fade_in", "time", w, 0.0)
    if fade < 0.0:
        raise ConfigError(f"{w}fade_in: must be >= 0, got {fade:g} s")
    try:
        traj: Any
        if kind == "sine":
            traj = Sine(_q(raw, "amplitude", "length", w), _q(raw, "frequency", "frequency", w),
                        _phase(raw, w), _q(raw, "offset", "length", w, 0.0), _duration(raw, w, math.inf))
        elif kind == "multisine":
            comps = raw.get("components")
            if not isinstance(comps, list) or not comps:
                raise ConfigError(f"{w}components: expected a non-empty array of tables")
            cs = []
            for i, c in enumerate(comps):
                wc = f"{w}components[{i}]."
                if not isinstance(c, dict):
                    raise ConfigError(f"{wc[:-1]}: expected a table")
                bad = sorted(set(c) - {"amplitude", "frequency", "phase"})
                if bad:
                    raise ConfigError(f"{wc}{bad[0]}: unknown key (known: amplitude, frequency, phase)")
                cs.append((_q(c, "amplitude", "length", wc), _q(c, "frequency", "frequency", wc),
                           _phase(c, wc)))
            traj = MultiSine(cs, _q(raw, "offset", "length", w, 0.0), _duration(raw, w, math.inf))
        elif kind == "smoothstep":
            rise = _q(raw, "rise", "time", w)
            if not rise > 0.0:
                raise ConfigError(f"{w}rise: must be > 0, got {rise:g} s")
            start = _q(raw, "start", "time", w, 0.0)
            traj = SmoothStep(_q(raw, "from", "length", w, 0.0), _q(raw, "to", "length", w), rise, start,
                              _duration(raw, w, start + rise))
        elif kind == "ramphold":
            traj = RampHold(_qlist(raw, "t", "time", w), _qlist(raw, "x", "length", w),
                            _q(raw, "corner", "time", w))
            if "duration" in raw:
                traj.duration = _duration(raw, w, traj.duration)
        else:  # points
            if "file" in raw:
                if "t" in raw or "x" in raw:
                    raise ConfigError(f"{w}file: give either file or t/x arrays, not both")
                f = Path(str(raw["file"]))
                if not f.is_absolute() and base_dir is not None:
                    f = base_dir / f
                if not f.is_file():
                    raise ConfigError(f"{w}file: not found: {f}")
                traj = Points.from_csv(f)
            else:
                traj = Points(_qlist(raw, "t", "time", w), _qlist(raw, "x", "length", w))
            if "duration" in raw:
                traj.duration = _duration(raw, w, traj.duration)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: {exc}") from None
    traj.fade_in = fade
    traj.name = str(raw.get("name", Path(source).stem))
    return traj


def load_trajectory(name_or_path: str | os.PathLike) -> Trajectory:
    """A preset ``configs/trajectories/<name>.toml``, a TOML path, or a points file ``.csv``
    (:func:`read_points_csv`: header names in any order, units s and m or ``t_ms``, ``x_mm``...).

    TOML keys: ``type`` (sine, multisine, smoothstep, ramphold, points), ``duration`` (e.g. "2 s",
    or "inf"), ``fade_in`` (e.g. "0.25 s", exposed as ``traj.fade_in``), and per type: sine
    ``amplitude, frequency, phase (rad), offset``; multisine ``offset`` and ``[[components]]`` with
    ``amplitude, frequency, phase``; smoothstep ``from, to, rise, start``; ramphold ``t, x`` (lists)
    and ``corner``; points ``file`` (CSV, relative to the TOML) or ``t, x``. Values are SI numbers or
    unit strings ("60 mm", "10 Hz"). Invalid input raises ConfigError naming the key.
    """
    s = str(name_or_path)
    if s.endswith(".csv"):
        p = Path(s)
        if not p.is_file():
            raise ConfigError(f"trajectories: file not found: {s}")
        return Points.from_csv(p)
    path = resolve_preset("trajectories", name_or_path)
    return trajectory_from_dict(load_toml(path), str(path), path.parent)
