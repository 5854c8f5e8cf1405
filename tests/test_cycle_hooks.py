"""The Cycle calls the HAL's lifecycle hooks: activate on arm (a refusal is bad_state, nothing
changed), deactivate on disarm and on every trip; close is the owner's (rtproc, rtlink)."""
import cycles
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.hal import State
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.testing import FaultyHAL
from hsa_rig.target.commands import Arm, Disarm, Estop
from hsa_rig.target.control import make_controller
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety

RIG = load_rig("bench")


def test_cycle_calls_the_lifecycle_hooks() -> None:
    f = FaultyHAL(SimBackend(RIG))
    c = Cycle(f, make_controller("pid", RIG, "bench", RIG.dt), Safety(RIG), RIG.dt)
    c.step()
    f.fail_activate("drive did not enable")
    r = c.apply(Arm())
    assert not r.ok and r.code == "bad_state" and "drive did not enable" in r.message
    assert c.mode == Mode.IDLE and f.state is State.INACTIVE and f.u == 0.0
    f.fail_activate(None)
    f.calls.clear()
    cycles.arm(c)
    assert f.calls == ["activate"] and f.state is State.ACTIVE
    c.step()
    cycles.must(c, Disarm())
    assert f.calls == ["activate", "null", "deactivate"] and f.state is State.INACTIVE
    c.step()
    cycles.arm(c)
    cycles.must(c, Estop())
    assert f.calls[-3:] == ["activate", "null", "deactivate"] and f.state is State.INACTIVE
    cycles.reset(c)
    c.step()
    cycles.arm(c)
    for _ in range(int(RIG.loop.stale_max)):  # a trip from inside step (stale_sensor) deactivates too
        f.bad_readings(1)
        c.step()
    assert c.mode == Mode.FAULT and c.fault == "stale_sensor" and f.state is State.INACTIVE
    assert f.calls[-2:] == ["null", "deactivate"]
