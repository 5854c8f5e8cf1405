"""A host that reads telemetry too slowly: ``python slow_subscriber.py ENDPOINT RIG OUT [SLEEP_S]``.

Its callback sleeps ``SLEEP_S`` (default 0.1 s) per batch on zenoh's receive thread (``indirect=False``,
so nothing buffers in this process beyond zenoh's own receive buffer) and appends each batch's
``seq0 n`` to OUT (flushed, so the file is complete up to the last batch when the process is killed).
Its socket receive buffer is 8 KiB, as a host behind a slow link would have: the congestion reaches
the target within seconds instead of after the ~30 MB loopback lets a socket buffer. Used by
tests/integration/test_slow_subscriber.py; runs until killed.
"""

from __future__ import annotations

import sys
import time


def main() -> None:
    import zenoh
    from hsa_rig.protocol import keys
    from hsa_rig.protocol.messages import decode_telemetry
    from hsa_rig.protocol.session import session_config

    endpoint, rig, out = sys.argv[1:4]
    sleep_s = float(sys.argv[4]) if len(sys.argv) > 4 else 0.1
    session = zenoh.open(session_config(connect=endpoint, overrides=["transport/link/tcp/so_rcvbuf=8192"]))
    f = open(out, "a", buffering=1)  # noqa: SIM115 - open until the process is killed

    def on_sample(sample: zenoh.Sample) -> None:
        b = decode_telemetry(sample.payload.to_bytes())
        f.write(f"{b.seq0} {b.n}\n")
        time.sleep(sleep_s)

    session.declare_subscriber(keys.telemetry(rig), zenoh.handlers.Callback(on_sample, None, indirect=False))
    print("subscribed", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__":
    main()
