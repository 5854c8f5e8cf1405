"""Per-frame cost of CAN frame I/O on udp_multicast: python-can's own bus against drivers/can/leanudp.py.

Two buses on one multicast group in a private network namespace (tests/canenv.py; root): one sends
``--frames`` classic 8-byte frames (default 200, inside the socket's receive buffer), the other
then receives them all without waiting; each side timed with time.perf_counter, per frame. Done
for python-can's recv/send (``[can] io = "python-can"``) and for the lean path (``io = "auto"``),
alternating, ``--rounds`` times (default 20); prints the median and the range over the rounds of
the per-frame receive and send costs, and their ratio. The lean receive includes its kernel stamp
and the msgpack decode, python-can's its validated ``can.Message``. Runs in ~5 s.

    sudo .venv/bin/python bench/bench_can_io.py [--frames 200] [--rounds 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import canenv  # noqa: E402  (tests/canenv.py: the private namespace)
from hsa_rig.drivers.can.bus import open_bus, parse_can_config  # noqa: E402


def _round(tx, rx, n: int, lean: bool) -> tuple[float, float]:
    while rx.recv(0.0) is not None:
        pass
    while tx.recv(0.0) is not None:  # (its own frames come back too)
        pass
    t = time.perf_counter()
    if lean:
        for i in range(n):
            tx.send_frame(0x182, bytes([i & 0xFF] * 8), 1e-3)
    else:
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x182, data=bytes([i & 0xFF] * 8), is_extended_id=False),
                    timeout=1e-3)
    send = (time.perf_counter() - t) / n
    time.sleep(0.01)
    got = 0
    t = time.perf_counter()
    while rx.recv(0.0) is not None:
        got += 1
    recv = (time.perf_counter() - t) / max(got, 1)
    if got != n:
        raise SystemExit(f"received {got} of {n} frames: lower --frames (the socket's buffer)")
    return send, recv


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per round (default 200)")
    ap.add_argument("--rounds", type=int, default=20, help="rounds per path (default 20)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args()
    if not 1 <= a.frames <= 1000 or not 1 <= a.rounds <= 1000:
        ap.error("--frames and --rounds must be in [1, 1000]")
    res: dict[str, dict[str, list[float]]] = {"python-can": {"send": [], "recv": []},
                                             "lean": {"send": [], "recv": []}}
    with canenv.UdpNetns() as tr:
        buses = {}
        with tr.inside():
            for io in ("python-can", "auto"):
                cfg = parse_can_config({**tr.can_cfg(), "io": io})
                pair = (open_bus(cfg, [], "bench"), open_bus(cfg, [], "bench"))
                buses["lean" if io == "auto" else io] = pair
        try:
            for _ in range(a.rounds):
                for name, (tx, rx) in buses.items():
                    s, r = _round(tx, rx, a.frames, name == "lean")
                    res[name]["send"].append(s * 1e6)
                    res[name]["recv"].append(r * 1e6)
        finally:
            for tx, rx in buses.values():
                tx.shutdown()
                rx.shutdown()
    out = {name: {k: {"median_us": statistics.median(v), "min_us": min(v), "max_us": max(v)}
                  for k, v in d.items()} for name, d in res.items()}
    for k in ("send", "recv"):
        out[f"{k}_ratio"] = out["python-can"][k]["median_us"] / out["lean"][k]["median_us"]
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"== CAN frame I/O on udp_multicast, {a.frames} frames x {a.rounds} rounds per path "
          f"(per frame, median [range] over the rounds) ==")
    for name in ("python-can", "lean"):
        d = out[name]
        print(f"{name:>10}: receive {d['recv']['median_us']:.1f} us [{d['recv']['min_us']:.1f}-"
              f"{d['recv']['max_us']:.1f}], send {d['send']['median_us']:.1f} us "
              f"[{d['send']['min_us']:.1f}-{d['send']['max_us']:.1f}]")
    print(f"python-can / lean: receive {out['recv_ratio']:.2f}x, send {out['send_ratio']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
