"""How the target publishes telemetry, status and events, and how a host subscribes to them, so that
no subscriber can stall another (issue 9, point 5).

Publishing (target/daemon.py):

- **telemetry** and **events**: zenoh.ext advanced publishers with ``CongestionControl.DROP``,
  express, a sample cache (:data:`TELEMETRY_CACHE` batches, ~10 s at 100 batches/s;
  :data:`EVENTS_CACHE` events) and sample-miss detection with a periodic heartbeat
  (:data:`HEARTBEAT_S`);
- **status**: a plain publisher with ``DROP`` (a snapshot at ~5 Hz: the next one replaces a lost one).

Why DROP. zenoh queues what goes to each link (``transport/link/tx/queue``) and each queue drains
only as fast as its peer reads. With ``BLOCK`` a put waits while the queue of ANY matching
subscriber is full, up to ``congestion_control/block/wait_before_close`` (5 s) before zenoh closes
that link: one subscriber sleeping 100 ms per sample stalled telemetry, status and events for every
host about 5 s at a time (issue 9). With ``DROP`` a full queue drops the message for that link only
(zenoh waits ``wait_before_drop``, 1 ms, the first time, then drops at once while that link stays
congested); the other links' queues are not touched.

Why the cache and the recovery. ``DROP`` drops for a recorder too when its link's queue is full (its
host stalled for longer than the kernel's socket buffers and zenoh's queue hold). The recorder
subscribes with an advanced subscriber with recovery (:func:`subscribe` ``complete=True``): a jump in
the publisher's sequence numbers, or a heartbeat naming a sample it has not had, makes it ask the
publisher's cache for the missing samples; the samples after the gap are held and then delivered in
order. So a recording stays contiguous when its recorder fell behind for less than the cache's
span, and shows a counted gap (host/record.py) when not. Ordinary subscribers (monitor, Foxglove
bridge, scripts) are plain: a slow one loses its own samples and never queries the cache.

The cache's replies are ``DROP`` too, at priority ``DATA_LOW`` and not express. DROP: the cache
answers from one of the target's zenoh receive threads, which also serve every host's commands and
keep-alives; ``BLOCK`` there would hold that thread while the querier's queue is full (a stuck
recorder: up to 5 s). A reply that is dropped leaves a gap the recorder counts. Not express: that
is how a recorder tells a sample that came from the cache (:func:`is_recovered`), live samples are
express. zenoh still sends the one end-of-replies message of each query with the query's own
(blocking) QoS; it is small and waits only for one free batch in that querier's queue.
The heartbeat is zenoh's periodic one, sent with ``DROP`` (its "sporadic" heartbeat uses ``BLOCK``).

zenoh is imported only when a publisher or subscriber is declared.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

TELEMETRY_CACHE = 1000  # batches: ~10 s of telemetry at 100 batches/s (~2 MB at 22 fields)
EVENTS_CACHE = 256  # events
HEARTBEAT_S = 0.5  # s: a lost last sample or event is noticed within this (plus a round trip)
# the target's zenoh settings (before the operator's --zenoh-config items): 16 batches (zenoh's
# maximum; default 2) in each link's queue of DATA messages. An express message is a batch of its own,
# so the default queue holds 20 ms of telemetry: a target send thread held up longer than that (no
# CPU) dropped for every host; 16 hold 160 ms. Allocated lazily, up to 16 x 64 KiB per link.
TARGET_ZENOH = ("transport/link/tx/queue/size/data=16",)


def declare_publisher(session: Any, key: str, *, cache: int) -> Any:
    """An advanced publisher on ``key`` that never blocks on a slow subscriber (module docstring),
    keeping the last ``cache`` samples for recovery. Its ``put(bytes)`` is a zenoh publisher's."""
    import zenoh
    import zenoh.ext as zx

    replies = zx.RepliesConfig(congestion_control=zenoh.CongestionControl.DROP,
                               priority=zenoh.Priority.DATA_LOW, express=False)
    return zx.declare_advanced_publisher(
        session, key, congestion_control=zenoh.CongestionControl.DROP, express=True,
        cache=zx.CacheConfig(cache, replies_config=replies),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=HEARTBEAT_S, sporadic_heartbeat=None))


def declare_status_publisher(session: Any, key: str) -> Any:
    """The status publisher: plain, DROP (a lost snapshot is replaced by the next, ~0.2 s later)."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)


def is_recovered(sample: Any) -> bool:
    """Whether ``sample`` came from a publisher's cache (a recovery reply) rather than live: the
    replies are not express, live samples are (see the module docstring)."""
    return not sample.express


def subscribe(session: Any, key: str, callback: Callable[[Any], None], *, complete: bool = False) -> Any:
    """Declare a subscriber on ``key`` calling ``callback(sample)`` (in a zenoh-python thread).

    ``complete=False``: a plain subscriber (it loses what it cannot keep up with). ``complete=True``:
    an advanced subscriber with recovery from the publisher's cache, heartbeat-driven, delivering
    each publisher's samples in order (the recorder). Returns the subscriber (``undeclare()``)."""
    if not complete:
        return session.declare_subscriber(key, callback)
    import zenoh.ext as zx

    return zx.declare_advanced_subscriber(
        session, key, callback, recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None))
