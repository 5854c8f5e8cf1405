"""A witness of one CPU's stalls: ``python cpu_witness.py OUT --cpu N [--priority P]
[--period-us US] [--threshold-us US] [--max-s S]``.

Pinned to CPU ``N`` at SCHED_FIFO ``P`` (default 1: above every normal task, below the target's
loop and the emulator), it wakes every ``period-us`` (1000) on absolute deadlines and notes each
wake-up later than ``threshold-us`` (2000) as ``t_due lateness`` (CLOCK_MONOTONIC, s). A task at
SCHED_FIFO 1 waits for no normal task, so a late wake-up is time in which no normal task could run
on that CPU either: the hypervisor took the virtual CPU, or a higher real-time priority or the
kernel held it (tests/integration/test_slow_subscriber.py excuses a gap by what its witnesses saw
on the target's communication CPUs, as it excuses one by the loop's own lateness).

Prints ``ready`` once at that priority with its memory locked (``not permitted`` and exit 3
without the privilege, ``no CPU N`` and exit 2 for a CPU it may not use: then there is no
witness); writes OUT and exits on SIGTERM or after ``max-s`` (60 s), whichever comes first. Its
own cost: a few µs of CPU per period. On a machine where the target's loop shares the CPU (one
CPU), the loop's own cycles above priority 1 read as stalls too: the test's loop excuse covers
those already.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
import time

from hsa_rig.target import rt


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--cpu", type=int, required=True)
    ap.add_argument("--priority", type=int, default=1)
    ap.add_argument("--period-us", type=int, default=1000)
    ap.add_argument("--threshold-us", type=int, default=2000)
    ap.add_argument("--max-s", type=float, default=60.0)
    a = ap.parse_args()
    # the target's own steps (target/rt.py), each "ok" or why not
    if (r := rt.pin_cpu(a.cpu)) != "ok":
        print(f"no CPU {a.cpu}: {r}", flush=True)
        return 2
    # a wake-up held by a page fault would be noted as a stall though the CPU was free: memory
    # locked (later mappings too), the loop's code paths run once before "ready"
    for step in (lambda: rt.sched_fifo(a.priority), rt.mlockall):
        if (r := step()) != "ok":
            print(f"not permitted: {r}", flush=True)
            return 3
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    late: list[tuple[float, float]] = []
    period, threshold = a.period_us * 1e-6, a.threshold_us * 1e-6
    gc.disable()

    def watch(until: float, note: bool) -> None:
        due = time.monotonic()
        while not stop and due < until:
            due += period
            d = due - time.monotonic()
            if d > 0:
                time.sleep(d)
            now = time.monotonic()
            if note and now - due > threshold:
                late.append((due, now - due))
            if now - due > period:  # a stall: the grid starts again from now (no catch-up burst)
                due = now

    watch(time.monotonic() + 0.02, note=False)  # warm-up: the same code paths, nothing noted
    print("ready", flush=True)
    watch(time.monotonic() + a.max_s, note=True)
    with open(a.out, "w") as f:
        f.writelines(f"{t!r} {d!r}\n" for t, d in late)
    return 0


if __name__ == "__main__":
    sys.exit(main())
