"""A host that subscribes to telemetry in a process of its own, as a second host would:
``python slow_subscriber.py ENDPOINT RIG OUT [--sleep S] [--rcvbuf BYTES] [--nice N]``.

Each batch appends ``seq0 n t_last arrival`` to OUT (``t_last``: the target's time of its last
sample, s; ``arrival``: CLOCK_MONOTONIC, s, when the callback ran; flushed, so the file is complete
up to the last batch when the process is killed). The callback runs on zenoh's receive thread
(``indirect=False``, so nothing buffers in this process beyond zenoh's own receive buffer).

- The slow host (tests/integration/test_slow_subscriber.py): ``--sleep 0.1`` per batch and an 8 KiB
  socket receive buffer (``--rcvbuf 8192``), as a host behind a slow link would have: the congestion
  reaches the target within seconds instead of after the ~30 MB loopback lets a socket buffer.
- The healthy host beside it: no sleep, default buffers, ``--nice -10``: the same share of a busy
  CPU as the target's communication process (target/daemon.py ``COMMS_NICE``), so that what its
  arrival times show is what the target delivered, not this process's wait for a CPU beside the
  CPU-bound processes a loaded test run adds. Its start-up objects are frozen out of the garbage
  collector's reach, as the target's are.

Prints ``subscribed`` once the subscriber is declared; runs until killed.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("rig")
    ap.add_argument("out")
    ap.add_argument("--sleep", type=float, default=0.0, help="s to sleep in the callback per batch")
    ap.add_argument("--rcvbuf", type=int, default=0, help="socket receive buffer, bytes (0: the kernel's)")
    ap.add_argument("--nice", type=int, default=0, help="this process's nice (0: as is)")
    a = ap.parse_args()
    if a.nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, a.nice)  # the threads zenoh starts below inherit it
        except PermissionError:
            print(f"nice {a.nice}: not permitted, running at {os.getpriority(os.PRIO_PROCESS, 0)}",
                  file=sys.stderr, flush=True)

    import zenoh
    from hsa_rig.protocol import keys
    from hsa_rig.protocol.messages import decode_telemetry
    from hsa_rig.protocol.session import session_config

    overrides = [f"transport/link/tcp/so_rcvbuf={a.rcvbuf}"] if a.rcvbuf else []
    session = zenoh.open(session_config(connect=a.endpoint, overrides=overrides))
    f = open(a.out, "a", buffering=1)  # noqa: SIM115 - open until the process is killed

    def on_sample(sample: zenoh.Sample) -> None:
        arrival = time.monotonic()
        b = decode_telemetry(sample.payload.to_bytes())
        f.write(f"{b.seq0} {b.n} {float(b.fields['t'][-1])!r} {arrival!r}\n")
        if a.sleep:
            time.sleep(a.sleep)

    handler = zenoh.handlers.Callback(on_sample, None, indirect=False)
    session.declare_subscriber(keys.telemetry(a.rig), handler)
    # as the target's communication process does (target/rt.py freeze_startup_gc): a full collection
    # of what importing and opening zenoh made would hold the callback for milliseconds
    gc.collect()
    gc.freeze()
    print("subscribed", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__":
    main()
