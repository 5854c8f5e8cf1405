"""Publishing in the communication process: telemetry batches from the shared ring, status at
~5 Hz, events.

One thread (:class:`Publisher`) wakes every ``batch_s`` (10 ms: a sample waits at most that long
for its batch, which keeps sample-to-host latency under the 20 ms goal), copies the rows the
real-time process wrote since its last visit out of the shared ring (target/shm.py), packs them as
one columnar batch (protocol v1) and hands the bytes to ``put_telemetry``. The loop never waits for
it: if the publisher falls behind by more than the ring (16 s at 1 kHz) the oldest rows are lost,
counted in ``lost`` and visible as a seq gap.
The ``put_*`` callables are zenoh publishers' ``put`` in the daemon (protocol/streams.py: they never
block on a slow subscriber) and plain functions in tests. The thread runs at normal scheduling
(SCHED_OTHER, nice -10 by default), as the whole communication process does (README.md, Architecture): on a
busy machine, at nice 0, it was measured publishing 200-600 ms late (every host sees that gap; the
recorder still gets every sample); SCHED_FIFO 1 brought that to 12-154 ms, but nothing of that
process runs real-time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from hsa_rig.protocol.codec import encode
from hsa_rig.protocol.messages import encode_telemetry, make_event
from hsa_rig.target.commands import Event
from hsa_rig.target.control.registry import telemetry_layout
from hsa_rig.target.rtlink import EventQueue
from hsa_rig.target.shm import Shm

log = logging.getLogger("hsa.target.telemetry")



class Publisher:
    """Batches telemetry from the shared ring, publishes status and events, in the communication
    process. ``events`` is the ordered event queue (target/rtlink.py) fed by the real-time process
    and by this process's threads; ``on_fault(event)`` is called for every fault event (the daemon
    writes the black box there)."""

    def __init__(self, shm: Shm, events: EventQueue, rig_id: str, put_telemetry: Callable[[bytes], None],
                 put_status: Callable[[bytes], None], put_event: Callable[[bytes], None],
                 status: Callable[[], dict], batch_s: float = 0.01, status_s: float = 0.2,
                 on_fault: Callable[[Event], None] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.shm = shm
        self.events = events
        self.rig_id = rig_id
        self.fields = telemetry_layout().fields  # once: building the layout takes ~3 ms
        self.put_telemetry, self.put_status, self.put_event = put_telemetry, put_status, put_event
        self.status = status
        self.batch_s, self.status_s = batch_s, status_s
        self.on_fault = on_fault
        self.clock = clock or (lambda: 0.0)
        self.tail = 0
        self.lost = 0
        self.batches = 0
        self.event_seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def emit(self, kind: str, text: str, **extra) -> None:
        """An event of this process (commands, liveliness), in order with the loop's."""
        self.events.put(Event(self.clock(), kind, text, extra.pop("fault", None), extra))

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
            block, self.tail, lost = self.shm.read_rows(self.tail, max_rows=1000)
            if lost:
                self.lost += lost
                log.warning("telemetry: %d samples overwritten before publication", lost)
            if len(block) == 0:
                return
            try:
                self.put_telemetry(encode_telemetry(self.rig_id, block, self.fields))
                self.batches += 1
            except Exception:
                log.exception("telemetry put failed")
            if len(block) < 1000:
                return

    def _flush_events(self) -> None:
        for e in self.events.drain():
            msg = make_event(self.event_seq, e.t, e.kind, e.text, **e.fields())
            self.event_seq += 1
            log.info("event %s: %s", e.kind, e.text)
            try:
                self.put_event(encode(msg))
            except Exception:
                log.exception("event put failed")
            if e.kind == "fault" and self.on_fault is not None:
                try:
                    self.on_fault(e)
                except Exception:
                    log.exception("fault handler failed")

    def publish_status(self) -> None:
        try:
            self.put_status(encode(self.status()))
        except Exception:
            log.exception("status put failed")

    def _run(self) -> None:
        next_t = time.monotonic()
        next_status = next_t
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
        self.flush()
        self.publish_status()
