"""A host that runs a sine and then only holds its operator session:
``python running_host.py ENDPOINT RIG DURATION_S [OPERATOR]``.

It loads a sine of 10 mm at 1 Hz lasting DURATION_S (0.25 s fade-in), arms, starts, prints
``running`` once the rig is RUNNING and sleeps until it is killed, its operator token held all the
while. OPERATOR: its identity (default: host/client.py default_operator). Started by
:func:`start_running_host` for tests/integration/test_host_faults.py and
tests/integration/test_one_operator.py, which kill it.
"""

from __future__ import annotations

import subprocess
import sys
import time


def main() -> None:
    from hsa_rig.host.client import RigClient

    endpoint, rig, duration = sys.argv[1], sys.argv[2], float(sys.argv[3])
    operator: str | bool = sys.argv[4] if len(sys.argv) > 4 else True
    c = RigClient(endpoint, rig=rig, timeout=3.0, operator=operator)
    c.set_trajectory(spec={"type": "sine", "amplitude": 0.01, "frequency": 1.0, "duration": duration,
                           "fade_in": 0.25})
    c.arm()
    c.start()
    c.wait_state("RUNNING", timeout=3.0)
    print("running", flush=True)
    time.sleep(120)


def start_running_host(endpoint: str, rig: str, duration: float,
                       operator: str | None = None) -> subprocess.Popen:
    """This host in its own process, returned once it says ``running`` (the rig is RUNNING); a host
    that ends before fails the test with its stderr. The caller kills it."""
    p = subprocess.Popen([sys.executable, __file__, endpoint, rig, str(duration),
                          *([operator] if operator else [])],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if line.strip() != "running":
        p.kill()
        _, err = p.communicate(timeout=10)
        raise AssertionError(f"the running host said {line!r}, not 'running': {err}")
    return p


if __name__ == "__main__":
    main()
