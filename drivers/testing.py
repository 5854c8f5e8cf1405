"""A fault-injecting HAL for tests: any backend, with the faults a real rig's I/O shows.

:class:`FaultyHAL` wraps a backend (usually a :class:`drivers.sim.backend.SimBackend`, so the plant
runs on under the faults) and passes everything through, except what the test has armed:

* lost samples: ``drop_every=n`` (every n-th reading, as a late CAN frame) or :meth:`bad_readings`
  (the next n): ok=False, the last good values held (NaN before the first), the plant stepped all
  the same;
* non-finite samples: :meth:`nonfinite_readings` (the backend marks them not ok);
* stuck values: :meth:`stick` (readings stay ok but repeat the values of the moment: a frozen A/D
  that a plausibility check, not the frame check, has to find) until :meth:`unstick`;
* I/O errors: :meth:`fail_reads` / :meth:`fail_writes` (the next n calls raise HALError with a
  given text), :meth:`fail_activate` (activate refuses), :meth:`fail_null` (null's send fails:
  counted, never raised, and the valve reported as not nulled by ``nulled``).

It is a :class:`drivers.hal.HALBase`, so the shared rules (closed -> HALError, clamp, non-finite
command -> 0 V, non-finite reading -> not ok) hold for it as for every backend, and ``calls`` records
the lifecycle hooks in the order they reached it (``configure``, ``activate``, ``deactivate``,
``null``, ``close``) for tests of who calls what when.
"""

from __future__ import annotations

import math

from hsa_rig.drivers.hal import HAL, Clock, HALBase, HALError, Reading


class FaultyHAL(HALBase):
    """``inner``: the backend to wrap (it gets configure/activate/deactivate/close passed on)."""

    kind = "faulty"

    def __init__(self, inner: HAL, *, drop_every: int | None = None) -> None:
        if drop_every is not None and (isinstance(drop_every, bool) or not isinstance(drop_every, int)
                                       or drop_every < 2):
            raise ValueError(f"FaultyHAL: drop_every must be an integer >= 2, got {drop_every!r}")
        super().__init__()
        self.inner = inner
        self.valve, self.position = inner.valve, inner.position
        self.p_load, self.p_supply = inner.p_load, inner.p_supply
        if hasattr(inner, "truth"):
            self.truth = inner.truth  # the Cycle's telemetry looks for it
        self.drop_every = drop_every
        self.calls: list[str] = []
        self.n_reads = 0
        self.dropped = 0
        self._bad = 0
        self._bad_text = ""
        self._nan = 0
        self._read_err: list[str] = []
        self._write_err: list[str] = []
        self._activate_err: str | None = None
        self._null_err: str | None = None
        self._stuck: Reading | None = None
        self._sticking = False
        self._held: Reading | None = None
        self.nulled = True  # the valve has had null since the last non-zero write

    # --- arming faults ---------------------------------------------------------------------------

    def bad_readings(self, n: int = 1, fault: str = "injected: frame missing") -> None:
        """The next ``n`` readings are lost: ok=False with ``fault``, last good values held."""
        self._bad, self._bad_text = int(n), fault

    def nonfinite_readings(self, n: int = 1) -> None:
        """The next ``n`` readings carry NaN position (marked not ok by HALBase)."""
        self._nan = int(n)

    def stick(self) -> None:
        """From the next reading on, the values repeat that reading's, still marked ok."""
        self._sticking, self._stuck = True, None

    def unstick(self) -> None:
        self._sticking, self._stuck = False, None

    def fail_reads(self, n: int = 1, text: str = "injected: receive failed (interface gone)") -> None:
        self._read_err = [text] * int(n)

    def fail_writes(self, n: int = 1, text: str = "injected: send failed (interface gone)") -> None:
        self._write_err = [text] * int(n)

    def fail_activate(self, text: str | None = "injected: drive did not enable") -> None:
        """``activate`` raises HALError(text) until called with None."""
        self._activate_err = text

    def fail_null(self, text: str | None = "injected: null command not sent") -> None:
        """``null``'s send fails (counted as null_failed) until called with None."""
        self._null_err = text

    # --- HALBase hooks ---------------------------------------------------------------------------

    def _read(self, t: float) -> Reading:
        if self._read_err:
            raise HALError(self._read_err.pop())
        r = self.inner.read(t)  # the plant and the sensor noise run on whatever is injected
        self.n_reads += 1
        if self._nan:
            self._nan -= 1
            return Reading(t, math.nan, r.p_load, r.p_supply)
        lost = self._bad > 0 or (self.drop_every is not None and self.n_reads % self.drop_every == 0)
        if lost:
            if self._bad > 0:
                self._bad -= 1
            self.dropped += 1
            h = self._held or Reading(t, math.nan, math.nan, math.nan)  # nothing good to hold yet
            return Reading(t, h.position, h.p_load, h.p_supply, ok=False,
                           fault=self._bad_text or "injected: frame missing")
        if self._sticking and r.ok:
            if self._stuck is None:
                self._stuck = r
            s = self._stuck
            return Reading(t, s.position, s.p_load, s.p_supply)
        if r.ok:
            self._held = r
        return r

    def _write(self, u: float, t: float) -> float:
        if self._write_err:
            raise HALError(self._write_err.pop())
        w = self.inner.write(u, t)
        if w != 0.0:
            self.nulled = False
        return w

    def _advance(self, dt: float) -> None:
        self.inner.advance(dt)

    def _null(self) -> None:
        self.calls.append("null")
        if self._null_err is not None:
            raise HALError(self._null_err)
        self.inner.null()
        self.nulled = True

    def _configure(self, clock: Clock) -> None:
        self.calls.append("configure")
        self.inner.configure(clock)

    def _activate(self) -> None:
        self.calls.append("activate")
        if self._activate_err is not None:
            raise HALError(self._activate_err)
        self.inner.activate()

    def _deactivate(self) -> None:
        self.calls.append("deactivate")
        self.inner.deactivate()

    def _close(self) -> None:
        self.calls.append("close")
        self.inner.close()

    @property
    def u(self) -> float:
        """The wrapped backend's D/A output (sim backend), V."""
        return self.inner.u
