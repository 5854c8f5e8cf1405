"""PID position controller, the paper's baseline (Section 3, "1) PID").

    u = kp e + ki int(e) dt + kd d/dt(e) filtered,   e = x_d - y   (m)

The paper prints Kp = 120, Ki = 10, Kd = 0.1 without units; read here as volts per metre of error:
kp in V/m, ki in V/(m s), kd in V s/m (120 V/m: 10 V of valve command at 83 mm of error). It gives
no derivative filter; ``tf`` (s) is a first-order low-pass on the derivative, D(s) = kd s / (tf s + 1),
discretised by backward Euler (stable for any tf >= 0; tf = 0 is the plain backward difference).

Anti-windup: conditional integration (clamping) against the APPLIED command. The integrator step of
a cycle is taken in :meth:`applied` only if the written u was not clamped (differs from the computed
u by less than 1e-3 u_max, above D/A quantisation), or if the step drives u back out of the limit;
the integral (kept in volts) is also bounded to +-u_max.

Bumpless gain changes: the integral is stored in volts (ki enters before the sum), so a ki change is
continuous; on a kp or kd change the integral absorbs the step (I += (kp_old - kp_new) e +
(kd_old - kd_new) de), so u is continuous at the last error, as far as the +-u_max bound of the
integral allows.

A missing sample (``Measurement.fresh`` False: the target holds the last good y): the cycle keeps
the last error and its filtered derivative, and the next fresh difference takes one backward-Euler
step over the periods it spans. Not in the paper. Held as it was, y lags a moving x_d by v_d dt:
the derivative kicked with that and back (two of five CAN runs of exp-40mm-5hz had PID-FF's largest
error 6 cycles after a bad reading: README, CAN). A repeated sample marked good (a stale frame no
check can tell) still reads as the piston standing still for a cycle.
"""

from __future__ import annotations

from collections.abc import Mapping

from hsa_rig.target.control.base import Controller, GainSpec, Measurement, Reference
from hsa_rig.target.control.model import NominalModel


class PID(Controller):
    name = "pid"
    # ranges: kp up to 2e3 V/m is the full valve (10 V) at 5 mm of error; ki up to 1e5 V/(m s), kd up
    # to 10 V s/m (10 V at 1 m/s of error rate); beyond them a PID only bangs the valve
    GAINS = {
        "kp": GainSpec(0.0, 1e4, "V/m", "proportional gain (paper Kp = 120, read as V/m)", tunable=True),
        "ki": GainSpec(0.0, 1e5, "V/(m*s)", "integral gain (paper Ki = 10)", tunable=True),
        "kd": GainSpec(0.0, 10.0, "V*s/m", "derivative gain (paper Kd = 0.1)", tunable=True),
        "tf": GainSpec(0.0, 1.0, "s", "derivative filter time constant (not in the paper)"),
    }
    SIGNALS = ()  # no observer, no surface: every signal column is NaN under the PID

    __slots__ = ("model", "kp", "ki", "kd", "tf", "_ci", "_cd_a", "_cd_b", "integ", "de", "e_prev",
                 "_e", "_u_raw", "_first", "_tol", "_stale")

    def __init__(self, model: NominalModel | None, gains: Mapping[str, float], dt: float,
                 u_max: float) -> None:
        self.model = model  # unused: the PID needs no model; kept for the common constructor
        self.integ = 0.0  # V
        self.de = 0.0  # m/s, filtered error derivative
        self.e_prev = 0.0
        self._e = 0.0
        self._u_raw = 0.0
        self._first = True
        self._stale = 0  # lost samples since the last fresh one
        super().__init__(gains, dt, u_max)
        # clamped = the written u differs from the computed one by more than D/A quantisation
        self._tol = 1e-3 * self.u_max
        self._apply_gains(self.gains, bump=False)

    def _apply_gains(self, new: dict[str, float], bump: bool = True) -> None:
        if bump and hasattr(self, "kp"):
            di = (self.kp - new["kp"]) * self._e + (self.kd - new["kd"]) * self.de
            self.integ = min(self.u_max, max(-self.u_max, self.integ + di))
        self.gains = dict(new)
        self.kp, self.ki, self.kd, self.tf = new["kp"], new["ki"], new["kd"], new["tf"]
        self._ci = self.ki * self.dt
        # backward Euler of tf de' + de = e': de_k = (tf de_{k-1} + (e_k - e_{k-1})) / (tf + dt)
        self._cd_a = self.tf / (self.tf + self.dt)
        self._cd_b = 1.0 / (self.tf + self.dt)

    def reset(self, m: Measurement) -> None:
        self.integ = 0.0
        self.de = 0.0
        self.e_prev = 0.0
        self._e = 0.0
        self._u_raw = 0.0
        self._first = True
        self._stale = 0

    def step(self, m: Measurement, r: Reference) -> float:
        if not m.fresh and not self._first:
            # a lost sample: the last good y is held while x_d moves on, so x_d - y would be off by
            # v_d dt (1.26 mm at exp-40mm-5hz's peak velocity) and the derivative would kick with it
            # and back. The last error and its derivative stand for this cycle instead (not in the
            # paper, which loses no samples; the ESO controllers predict, target/control/eso.py)
            self._stale += 1
            u = self.kp * self._e + self.integ + self.kd * self.de
            self._u_raw = u
            return u
        e = r.x - m.y
        if self._first:  # no previous error yet: no derivative kick at the first cycle
            self.e_prev = e
            self._first = False
        if self._stale:  # backward Euler over the 1 + stale periods the difference spans
            self.de = (self.tf * self.de + (e - self.e_prev)) / (self.tf + (1 + self._stale) * self.dt)
            self._stale = 0
        else:
            self.de = self._cd_a * self.de + self._cd_b * (e - self.e_prev)
        self.e_prev = e
        self._e = e
        u = self.kp * e + self.integ + self.kd * self.de
        self._u_raw = u
        return u

    def applied(self, u: float) -> None:
        di = self._ci * self._e
        over = self._u_raw - u
        if (over > self._tol and di > 0.0) or (over < -self._tol and di < 0.0):
            return  # clamped and the integral would push further into the limit: hold it
        i = self.integ + di
        lim = self.u_max
        self.integ = lim if i > lim else -lim if i < -lim else i

    def signal_values(self) -> tuple[float, ...]:
        return ()
