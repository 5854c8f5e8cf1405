"""Feasibility check: can the rig produce a trajectory's stroke, force and flow? (issue 2, item 6)

The trajectory (with its fade-in, if given) is sampled at >= 1 kHz (default 10 kHz) and, per sample,
the nominal plant of Eqs. 1-3 is inverted:

- stroke: |x| against ``rig.limits.position``;
- force (Eq. 1): F = m a + B v, plus the stated worst case of rig.sim's unmodelled forces: Coulomb +
  Stribeck friction (coulomb_friction + stribeck_friction) against the motion, and the external load
  |load_force| + load_force_amplitude in the direction that hurts; required load pressure
  p_L = F / A against ``rig.limits.load_pressure_fraction * p_s``;
- flow (Eq. 2): Q = A v + C_t p_L + V_t / (4 beta) dp_L/dt, with dp_L/dt = (m j + B a) / A (the load's
  own rate, 2 pi f_load * amplitude, added as a worst case), and the valve fraction of Eq. 3,
  |Q| / (k_t u_max sqrt(p_s - sign(Q) p_L)) (inf where p_L leaves no pressure drop), against
  ``rig.limits.valve_fraction``.

An endless trajectory is checked over ``horizon`` seconds (default 10 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hsa_rig.drivers.config import RigConfig
from hsa_rig.target.control.trajectory import Points, Trajectory, fade_in

AT_ZERO_M = 1e-3  # m: a check from a start closer to 0 than this is a check "from rest at 0"


class InfeasibleTrajectory(ValueError):
    """The rig cannot follow the trajectory; the message gives the numbers."""


@dataclass(frozen=True)
class FeasibilityReport:
    rig: str
    trajectory: str
    duration: float  # s, span checked
    samples: int
    peak_position: float  # m
    peak_velocity: float  # m/s
    peak_acceleration: float  # m/s^2
    peak_force: float  # N, incl. the stated load and friction
    peak_motion_pressure: float  # Pa, (m a + B v) / A alone
    peak_load_pressure: float  # Pa, incl. load and friction
    peak_flow: float  # m^3/s
    peak_valve_fraction: float  # of the valve's capacity at u_max (inf: no pressure drop left)
    position_limit: float  # m
    pressure_limit: float  # Pa
    valve_limit: float  # fraction
    supply_pressure: float  # Pa
    x0: float = 0.0  # m, where the fade-in starts (the position the check starts from)
    # a points trajectory's largest |x| among its samples and that sample's time (NaN otherwise): a
    # sample beyond the position limit is refused even where the run never reaches it (a file shorter
    # than its fade-in)
    point_peak: float = math.nan  # m
    point_peak_t: float = math.nan  # s

    @property
    def position_margin(self) -> float:
        """1 - peak / limit: > 0 inside the limit."""
        return 1.0 - self.peak_position / self.position_limit

    @property
    def pressure_margin(self) -> float:
        return 1.0 - self.peak_load_pressure / self.pressure_limit

    @property
    def valve_margin(self) -> float:
        return 1.0 - self.peak_valve_fraction / self.valve_limit

    @property
    def ok(self) -> bool:
        return self.position_margin >= 0.0 and self.pressure_margin >= 0.0 and self.valve_margin >= 0.0 \
            and not self.point_peak > self.position_limit

    def problems(self) -> list[str]:
        out = []
        if self.point_peak > self.position_limit:
            out.append(f"a point lies beyond the position limit: x = {self.point_peak * 1e3:.1f} mm at t = "
                       f"{self.point_peak_t:g} s > {self.position_limit * 1e3:g} mm")
        if self.position_margin < 0.0:
            out.append(f"stroke {self.peak_position * 1e3:.1f} mm > limit {self.position_limit * 1e3:.1f} mm")
        if self.pressure_margin < 0.0:
            out.append(f"load pressure {self.peak_load_pressure / 1e6:.1f} MPa > "
                       f"{self.pressure_limit / 1e6:.1f} MPa allowed "
                       f"({self.pressure_limit / self.supply_pressure * 100:.0f} % of p_s "
                       f"{self.supply_pressure / 1e6:.1f} MPa)")
        if self.valve_margin < 0.0:
            if math.isinf(self.peak_valve_fraction):
                out.append("valve flow: no pressure drop left to drive it (p_L reaches p_s)")
            else:
                out.append(f"valve flow {self.peak_valve_fraction * 100:.0f} % of capacity > "
                           f"{self.valve_limit * 100:.0f} % allowed")
        return out

    def message(self) -> str:
        vf = "inf" if math.isinf(self.peak_valve_fraction) else f"{self.peak_valve_fraction * 100:.1f} %"
        head = (f"{self.trajectory} on rig {self.rig}: "
                + ("feasible" if self.ok else "INFEASIBLE: " + "; ".join(self.problems())))
        return (f"{head}\n"
                f"  stroke    {self.peak_position * 1e3:8.2f} mm      "
                f"limit {self.position_limit * 1e3:.1f} mm\n"
                f"  velocity  {self.peak_velocity:8.3f} m/s\n"
                f"  accel.    {self.peak_acceleration:8.1f} m/s^2\n"
                f"  force     {self.peak_force / 1e3:8.2f} kN      (with stated load and friction)\n"
                f"  p_L       {self.peak_load_pressure / 1e6:8.2f} MPa     "
                f"limit {self.pressure_limit / 1e6:.2f} MPa"
                f" (motion alone {self.peak_motion_pressure / 1e6:.2f} MPa)\n"
                f"  flow      {self.peak_flow * 6e4:8.2f} L/min\n"
                f"  valve     {vf:>8}         limit {self.valve_limit * 100:.0f} % of capacity at "
                f"u_max\n"
                f"  checked {self.duration:g} s at {self.samples} samples"
                + ("\n(the points are joined by a clamped cubic spline, which can swing beyond them between "
                   "samples: add points where it does)" if self._spline_swings() else ""))

    def _spline_swings(self) -> bool:
        """A refused points trajectory, checked from rest at 0, whose peak lies beyond every sample:
        the spline between the samples made it (from elsewhere, the start explains the peak)."""
        return not self.ok and abs(self.x0) < AT_ZERO_M and self.peak_position > self.point_peak + 1e-6

    def raise_if_infeasible(self) -> FeasibilityReport:
        if not self.ok:
            raise InfeasibleTrajectory(self.message())
        return self


def check(traj: Trajectory, rig: RigConfig, *, fade: float | None = None, x0: float = 0.0,
          rate: float = 10_000.0, horizon: float = 10.0) -> FeasibilityReport:
    """Sample ``traj`` at ``rate`` Hz (>= 1 kHz) and compare its needs with ``rig``'s capacity.

    ``fade``: fade-in duration applied from ``x0`` as the cycle does (None: the trajectory's own
    ``fade_in`` attribute, 0 if absent; 0: none).
    """
    if not rate >= 1000.0:
        raise ValueError(f"feasibility: sample rate must be >= 1000 Hz, got {rate!r}")
    f = getattr(traj, "fade_in", 0.0) if fade is None else float(fade)
    tr = fade_in(traj, f, x0) if f > 0.0 else traj
    span = traj.duration if math.isfinite(traj.duration) else float(horizon)
    n = max(2, int(math.ceil(span * rate)) + 1)
    p = rig.plant
    sim = rig.sim
    m, A, B = p.mass, p.piston_area, p.viscous_friction
    ct, vt, beta, kt, ps = p.leakage, p.total_volume, p.bulk_modulus, p.flow_gain, p.supply_pressure
    fric = sim.coulomb_friction + sim.stribeck_friction
    load = abs(sim.load_force) + sim.load_force_amplitude
    load_rate = sim.load_force_amplitude * 2.0 * math.pi * sim.load_force_frequency
    cap = kt * rig.valve.u_max
    px = pv = pa = pf = pm = pp = pq = pvf = 0.0
    for i in range(n):
        t = span * i / (n - 1)
        r = tr.eval(t)
        x, v, a, j = r.x, r.v, r.a, r.j
        fm = m * a + B * v
        sg_v = 1.0 if v > 0.0 else -1.0 if v < 0.0 else 0.0
        f_tot = fm + fric * sg_v
        sg_f = 1.0 if f_tot >= 0.0 else -1.0
        f_tot += sg_f * load  # the external load in the direction that needs more pressure
        pl = f_tot / A
        dpl = (m * j + B * a) / A
        dpl += (1.0 if dpl >= 0.0 else -1.0) * load_rate / A
        q = A * v + ct * pl + vt / (4.0 * beta) * dpl
        drop = ps - pl if q >= 0.0 else ps + pl
        if q == 0.0:
            vf = 0.0
        else:
            vf = abs(q) / (cap * math.sqrt(drop)) if drop > 0.0 else math.inf
        px = max(px, abs(x))
        pv = max(pv, abs(v))
        pa = max(pa, abs(a))
        pf = max(pf, abs(f_tot))
        pm = max(pm, abs(fm) / A)
        pp = max(pp, abs(pl))
        pq = max(pq, abs(q))
        pvf = max(pvf, vf)
    pt_peak = pt_t = math.nan
    if isinstance(traj, Points):
        k = max(range(len(traj.x)), key=lambda i: abs(traj.x[i]))
        pt_peak, pt_t = abs(float(traj.x[k])), float(traj.t[k])
    return FeasibilityReport(
        rig=rig.name, trajectory=getattr(traj, "name", "") or type(traj).__name__, duration=span, samples=n,
        peak_position=px, peak_velocity=pv, peak_acceleration=pa, peak_force=pf, peak_motion_pressure=pm,
        peak_load_pressure=pp, peak_flow=pq, peak_valve_fraction=pvf, position_limit=rig.limits.position,
        pressure_limit=rig.limits.load_pressure_fraction * ps, valve_limit=rig.limits.valve_fraction,
        supply_pressure=ps, x0=float(x0), point_peak=pt_peak, point_peak_t=pt_t)
