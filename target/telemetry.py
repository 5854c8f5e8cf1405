"""Off-loop publishing: telemetry batches from the loop's ring, status at ~5 Hz, events.

One thread (:class:`Publisher`) wakes every ``batch_s`` (10 ms: a sample waits at most that long
for its batch, which keeps sample-to-host latency under the 20 ms goal), copies the rows the loop wrote since
its last visit out of the preallocated ring, packs them as one columnar batch (protocol v1) and hands
the bytes to ``put_telemetry``. The loop never waits for it: if the publisher falls behind by more
than the ring (16 s at 1 kHz) the oldest rows are lost, counted in ``lost`` and visible as a seq gap.
The ``put_*`` callables are zenoh publishers' ``put`` in the daemon and plain functions in tests.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from collections.abc import Callable

from hsa_rig.protocol.codec import encode
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from hsa_rig.protocol.messages import INT_FIELDS, SCHEMA_VERSION, make_event
from hsa_rig.target.loop import Loop

log = logging.getLogger("hsa.target.telemetry")

_INT_COLS = [i for i, f in enumerate(TELEMETRY_FIELDS) if f in INT_FIELDS]


def batch_payload(rig_id: str, block) -> bytes:
    """Pack a (n, len(TELEMETRY_FIELDS) [+ 1]) float block into a protocol v1 telemetry batch; an extra
    last column becomes the optional top-level ``t_mono`` list."""
    cols = {}
    for i, f in enumerate(TELEMETRY_FIELDS):
        col = block[:, i]
        cols[f] = col.astype("int64").tolist() if i in _INT_COLS else col.tolist()
    seq0 = int(block[0, 0]) if len(block) else 0
    msg = {"v": SCHEMA_VERSION, "rig": rig_id, "seq0": seq0, "n": len(block), "fields": cols}
    if block.shape[1] > len(TELEMETRY_FIELDS):  # the ring's cycle-start times (see protocol: t_mono)
        msg["t_mono"] = block[:, len(TELEMETRY_FIELDS)].tolist()
    return encode(msg)


class Publisher:
    """Batches telemetry, publishes status and events, off the loop's path."""

    def __init__(self, loop: Loop, rig_id: str, put_telemetry: Callable[[bytes], None],
                 put_status: Callable[[bytes], None], put_event: Callable[[bytes], None],
                 status: Callable[[], dict], batch_s: float = 0.01, status_s: float = 0.2,
                 gc_every_s: float = 1.0) -> None:
        self.loop = loop
        self.rig_id = rig_id
        self.put_telemetry, self.put_status, self.put_event = put_telemetry, put_status, put_event
        self.status = status
        self.batch_s, self.status_s, self.gc_every_s = batch_s, status_s, gc_every_s
        self.tail = 0
        self.lost = 0
        self.batches = 0
        self.event_seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # events from any thread (commands, liveliness); loop events come through loop.events
    def emit(self, kind: str, text: str, **extra) -> None:
        # the loop's own queue, so that events keep the order in which they happened
        self.loop.events.put((self.loop.cycle.t, kind, text, extra))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="hsa-publisher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop after a final flush of telemetry and events."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def flush(self) -> None:
        self._flush_telemetry()
        self._flush_events()

    def _flush_telemetry(self) -> None:
        while True:
            block, self.tail, lost = self.loop.ring.read(self.tail, max_rows=1000)
            if lost:
                self.lost += lost
                log.warning("telemetry: %d samples overwritten before publication", lost)
            if len(block) == 0:
                return
            try:
                self.put_telemetry(batch_payload(self.rig_id, block))
                self.batches += 1
            except Exception:
                log.exception("telemetry put failed")
            if len(block) < 1000:
                return

    def _event(self, t: float, kind: str, text: str, **extra) -> None:
        """Publish one event; ``t`` is when it happened on the cycle clock."""
        msg = make_event(self.event_seq, t, kind, text, **extra)
        self.event_seq += 1
        log.info("event %s: %s", kind, text)
        try:
            self.put_event(encode(msg))
        except Exception:
            log.exception("event put failed")

    def _flush_events(self) -> None:
        q = self.loop.events
        while True:
            try:
                e = q.get_nowait()
            except queue.Empty:
                break
            kind, text = e[1], e[2]
            extra = e[3] if len(e) > 3 else ({"fault": text.split(":", 1)[0]} if kind == "fault" else {})
            self._event(e[0], kind, text, **extra)

    def publish_status(self) -> None:
        try:
            self.put_status(encode(self.status()))
        except Exception:
            log.exception("status put failed")

    def _run(self) -> None:
        next_t = time.monotonic()
        next_status = next_t
        next_gc = next_t + self.gc_every_s
        while not self._stop.is_set():
            next_t += self.batch_s
            d = next_t - time.monotonic()
            if d > 0:
                self._stop.wait(d)
            else:
                next_t = time.monotonic()
            self._flush_events()
            self._flush_telemetry()
            now = time.monotonic()
            if now >= next_status:
                next_status = now + self.status_s
                self.publish_status()
            if now >= next_gc and not gc.isenabled():
                # the loop froze the collector; young garbage is collected here, off the loop (a
                # gen-0 pass over a few hundred objects takes tens of microseconds)
                next_gc = now + self.gc_every_s
                gc.collect(0)
        self.flush()
        self.publish_status()
