"""MCAP recording of a rig's telemetry, status and events, and reading it back (even a cut file).

File layout (JSON message encoding, one jsonschema per channel, so Foxglove opens it as is):

- ``/hsa/<rig>/telemetry``: one message per 1 kHz sample, an object with the
  :data:`protocol.fields.TELEMETRY_FIELDS` columns (SI units; each property's schema
  ``description`` names its meaning and unit, :func:`protocol.fields.describe_field`). JSON has
  no NaN: a float that is NaN (a signal this controller or backend does not have, x_d while IDLE)
  is left out of the message, so every present value matches its ``"type": "number"`` schema and
  plots show a gap.
  ``seq``, ``t``, ``state``, ``gains_version`` are always present. ``sequence`` = the sample's ``seq``.
- ``/hsa/<rig>/status``: the target's status map (~5 Hz), as received.
- ``/hsa/<rig>/events``: the target's events (state changes, faults, command outcomes).
- metadata record ``hsa-run`` (written first, so even a cut file has it): rig id, rig name,
  controller, gains, trajectory, fade-in, host version, time base, ``recorded_by`` (the host's
  identity: its certificate's common name when ``secured`` is true, host/client.py); ``hsa-run-end``
  at a clean close. Every ``command`` event names who sent it (``identity``, target/comms.py).

The live Foxglove bridge (host/foxglove_bridge.py) advertises the same channels (:func:`channels`),
messages (:func:`telemetry_columns`, :func:`telemetry_row`, :func:`clean`) and time stamps
(:class:`TargetClock`), so a layout works on both.

Time stamps: ``log_time = publish_time = round(wall0 * 1e9) + round(t * 1e9)`` ns, where ``t`` is
the sample's target cycle time and ``wall0`` the target's wall clock at ``t = 0`` (``status.wall - status.t``
when the recording starts). Without a status (``wall0`` unknown), ``wall0 = 0``: the time stamps are
then ``t`` itself. Either way the ``time_base`` metadata key says which ("target_wall" or
"target_t"), and ``t`` is in every telemetry message.

Crash safety: chunks are small and the writer flushes (closes the chunk in progress and writes it to
the file) every ``flush_interval`` seconds, so a killed recorder loses at most that much. A write that
fails (a full disk: ENOSPC) stops the recording at once: :attr:`Recorder.error` holds the error, the
``add_*`` methods write nothing more, and the file stays readable up to the last flushed chunk.
:func:`read_recording` reads the file sequentially with mcap's stream reader and stops cleanly at
the first record that is cut or damaged, so a file without a footer is still analysable.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hsa_rig.protocol.fields import TELEMETRY_FIELDS, describe_field
from hsa_rig.protocol.strictjson import dumps, plain
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

INT_FIELDS = frozenset({"seq", "state", "gains_version"})
REQUIRED_FIELDS = ("seq", "t", "state", "gains_version")
PROFILE = ""  # no ROS profile: plain JSON channels
TIME_BASES = ("target_wall", "target_t")


def _host_version() -> str:
    try:
        from importlib.metadata import version

        return version("hsa-rig")
    except Exception:  # noqa: BLE001 - not installed: still record
        return "unknown"


def telemetry_schema() -> dict:
    """jsonschema (draft 2020-12) of one telemetry message."""
    props: dict[str, Any] = {}
    for name in TELEMETRY_FIELDS:
        props[name] = {"type": "integer" if name in INT_FIELDS else "number",
                       "description": describe_field(name)}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hsa.Telemetry",
        "description": "one 1 kHz sample of the hsa-rig target, SI units (m, Pa, V, s; us for timing); "
                       "a float field is absent when its value is NaN (not available)",
        "type": "object",
        "properties": props,
        "required": list(REQUIRED_FIELDS),
    }


def status_schema() -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hsa.Status",
        "description": "target status map (protocol v1), as published on hsa/<rig>/status; "
                       "keys whose value is null (no fault, no trajectory) are left out",
        "type": "object",
        "properties": {
            "v": {"type": "integer"}, "rig": {"type": "string"}, "t": {"type": "number"},
            "wall": {"type": "number"}, "state": {"type": "string"},
            "fault": {"type": "string"}, "fault_detail": {"type": "string"},
            "controller": {"type": "string"}, "gains": {"type": "object"},
            "gains_version": {"type": "integer"}, "trajectory": {"type": "object"},
            "seq": {"type": "integer"}, "loop": {"type": "object"}, "hal": {"type": "object"},
            "operators": {"type": "integer"}, "rt": {"type": "object"}, "security": {"type": "object"},
            "control": {"type": ["string", "null"]}, "operator_identities": {"type": "object"},
            "signals": {"type": "object",
                        "description": "newest sample's x_d, y, e (m), u (V), p_L, p_s (Pa)"},
        },
    }


def event_schema() -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "hsa.Event",
        "description": "target event (protocol v1): state change, fault, command outcome or info",
        "type": "object",
        "properties": {
            "v": {"type": "integer"}, "t": {"type": "number"}, "seq": {"type": "integer"},
            "kind": {"type": "string"}, "text": {"type": "string"},
        },
        "required": ["t", "kind", "text"],
    }


def clean(obj: Any) -> Any:
    """The MCAP JSON shape of a value: strict (protocol/strictjson.py: non-finite numbers are null,
    numpy values plain numbers), a map key whose value is null left out (absent = null, so the
    schemas need no type unions)."""
    return plain(obj, drop_null=True)


def topics(rig: str) -> dict[str, str]:
    return {"telemetry": f"/hsa/{rig}/telemetry", "status": f"/hsa/{rig}/status",
            "events": f"/hsa/{rig}/events"}


def channels(rig: str) -> list[tuple[str, str, dict]]:
    """``(kind, topic, jsonschema)`` of each channel, in the order a recording registers them."""
    tp = topics(rig)
    return [("telemetry", tp["telemetry"], telemetry_schema()), ("status", tp["status"], status_schema()),
            ("events", tp["events"], event_schema())]


def telemetry_columns(batch: Mapping[str, Any]) -> tuple[int, list]:
    """``(n, columns)`` of a telemetry batch (protocol v1 columnar map: ``n``, ``fields``), the
    columns in :data:`TELEMETRY_FIELDS` order (a plug-in controller's extra columns are left out).
    ValueError if a column's length is not ``n``."""
    fields = batch["fields"]
    n = int(batch["n"])
    cols = [fields[name] for name in TELEMETRY_FIELDS]
    for c, name in zip(cols, TELEMETRY_FIELDS, strict=True):
        if len(c) != n:
            raise ValueError(f"telemetry batch: field {name!r} has {len(c)} values, n = {n}")
    return n, cols


def telemetry_row(cols: list, i: int) -> dict[str, Any]:
    """Sample ``i`` of :func:`telemetry_columns` as one telemetry message: ints as ints, a NaN or
    infinite float left out (JSON has no NaN)."""
    row = {}
    for name, c in zip(TELEMETRY_FIELDS, cols, strict=True):
        v = c[i]
        if name in INT_FIELDS:
            row[name] = int(v)
        else:
            v = float(v)
            if math.isfinite(v):
                row[name] = v
    return row


class TargetClock:
    """Target time ``t`` (s) to a log time (integer ns): ``round(wall0 * 1e9) + round(t * 1e9)``.

    ``wall0``: the target's wall clock (unix s) at its ``t = 0`` (``status.wall - status.t``), or
    None: the time stamps are then ``t`` itself (:attr:`time_base` says which)."""

    def __init__(self, wall0: float | None) -> None:
        self.wall0 = float(wall0) if wall0 is not None else 0.0
        self.wall0_ns = round(self.wall0 * 1e9)  # integer ns: (wall0 + t) * 1e9 in float loses ~300 ns
        self.time_base = "target_wall" if wall0 is not None else "target_t"

    def ns(self, t: float) -> int:
        return max(0, self.wall0_ns + round(t * 1e9))

    def message_ns(self, msg: Mapping[str, Any]) -> int:
        """Log time of a status or event: from its ``t``; without one, now (or 0 on a ``t`` base)."""
        t = msg.get("t")
        if isinstance(t, int | float) and math.isfinite(t):
            return self.ns(float(t))
        return max(0, round(time.time() * 1e9)) if self.time_base == "target_wall" else 0


class Recorder:
    """Write one recording. Thread-safe: zenoh callbacks may call the ``add_*`` methods concurrently.

    ``wall0``: the target's wall clock (unix s) at its ``t = 0``, or None (time stamps = ``t``).
    An existing file is refused (FileExistsError, nothing written) unless ``overwrite``.
    """

    def __init__(self, path: str | Path, rig: str, *, wall0: float | None = None,
                 metadata: Mapping[str, Any] | None = None, flush_interval: float = 0.2,
                 chunk_size: int = 64 * 1024, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.error: OSError | None = None  # the write that failed; the recording stopped there
        self.flushed_samples = 0  # telemetry samples on disk at the last successful flush (a lower bound)
        self.rig = rig
        self.clock = TargetClock(wall0)
        self.wall0 = self.clock.wall0
        self.time_base = self.clock.time_base
        self.flush_interval = float(flush_interval)
        self._lock = threading.Lock()
        try:  # "xb": refused atomically if the file exists
            self._f = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists (not overwritten)") from None
        try:
            import zstandard  # noqa: F401

            comp = CompressionType.ZSTD
        except ImportError:
            comp = CompressionType.NONE
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile=PROFILE, library=f"hsa-rig host {_host_version()}")
        self._ch: dict[str, int] = {}
        for kind, topic, schema in channels(rig):
            sid = self._w.register_schema(name=schema["title"], encoding="jsonschema",
                                          data=dumps(schema).encode())
            self._ch[kind] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        meta = {"rig": rig, "host_version": _host_version(), "time_base": self.time_base,
                "wall0": repr(self.wall0), "started_unix": repr(time.time())}
        for k, v in (metadata or {}).items():
            meta[k] = v if isinstance(v, str) else dumps(clean(v))
        try:
            self._w.add_metadata("hsa-run", meta)
            self._w.flush()
        except OSError:
            self._f.close()
            raise
        self._last_flush = time.monotonic()
        self.samples = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self.lost = 0  # samples missing between batches (seq gaps)
        self.recovered = 0  # samples that came from the target's cache after this host's link dropped them
        self.gaps: list[tuple[int, int]] = []  # (first missing seq, count)
        self.last_state: int | None = None
        self.closed = False

    def _ns(self, t: float) -> int:
        return self.clock.ns(t)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._w.flush()
            self._last_flush = now
            self.flushed_samples = self.samples

    def _failed(self, exc: OSError) -> None:
        """A write failed: stop writing; close() then closes the file without a footer."""
        if self.error is None:
            self.error = exc

    def add_telemetry(self, batch: Mapping[str, Any], recovered: bool = False) -> int:
        """Write one telemetry batch (protocol v1 columnar map); returns samples written.
        ``recovered``: the batch came from the target's cache, not live (protocol/streams.py); its
        samples are counted in :attr:`recovered` (the seq check treats them as any other)."""
        n, cols = telemetry_columns(batch)
        seqs = cols[0]
        tcol = cols[1]
        try:
            return self._write_telemetry(n, seqs, tcol, cols, recovered)
        except OSError as exc:
            self._failed(exc)
            return 0

    def _write_telemetry(self, n: int, seqs, tcol, cols, recovered: bool = False) -> int:
        with self._lock:
            if self.closed or self.error is not None:
                return 0
            for i in range(n):
                seq = int(seqs[i])
                if self.last_seq is not None and seq != self.last_seq + 1:
                    if seq > self.last_seq + 1:
                        self.gaps.append((self.last_seq + 1, seq - self.last_seq - 1))
                        self.lost += seq - self.last_seq - 1
                    else:  # duplicate or reordered: keep it, but say so
                        self.gaps.append((seq, seq - self.last_seq - 1))
                if self.first_seq is None:
                    self.first_seq = seq
                self.last_seq = seq
                row = telemetry_row(cols, i)
                ns = self._ns(float(tcol[i]))
                self._w.add_message(self._ch["telemetry"], log_time=ns, publish_time=ns,
                                    data=dumps(row, compact=True, clean=False).encode(), sequence=seq)
                self.last_state = row["state"]
            self.samples += n
            if recovered:
                self.recovered += n
            self._maybe_flush()
        return n

    def _add(self, kind: str, msg: Mapping[str, Any]) -> None:
        ns = self.clock.message_ns(msg)
        seq = msg.get("seq", 0)
        with self._lock:
            if self.closed or self.error is not None:
                return
            try:
                self._w.add_message(self._ch[kind], log_time=ns, publish_time=ns,
                                    data=dumps(clean(msg), compact=True, clean=False).encode(),
                                    sequence=int(seq) if isinstance(seq, int) else 0)
                self._maybe_flush()
            except OSError as exc:
                self._failed(exc)

    def add_status(self, status: Mapping[str, Any]) -> None:
        self._add("status", status)

    def add_event(self, event: Mapping[str, Any]) -> None:
        self._add("events", event)

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        with self._lock:
            if not self.closed and self.error is None:
                try:
                    self._w.add_metadata(name, {k: v if isinstance(v, str) else dumps(clean(v))
                                                for k, v in data.items()})
                except OSError as exc:
                    self._failed(exc)

    def close(self, reason: str = "done") -> None:
        """Finish the file (summary and footer). Idempotent. After a failed write the file is only
        closed (what reached the disk stays readable); a failure while finishing sets :attr:`error`."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                if self.error is None:
                    self._w.add_metadata("hsa-run-end", {
                        "reason": reason, "samples": str(self.samples), "lost": str(self.lost),
                        "recovered": str(self.recovered),
                        "first_seq": str(self.first_seq), "last_seq": str(self.last_seq)})
                    self._w.finish()
                    self.flushed_samples = self.samples
            except OSError as exc:
                self._failed(exc)
            try:
                self._f.close()
            except OSError as exc:  # the buffered tail could not be written either
                self._failed(exc)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close("exception" if exc[0] else "done")


# --- reading ---------------------------------------------------------------------------------------


@dataclass
class Recording:
    """A recording read back. ``data``: telemetry columns (float arrays; ``seq``, ``state``,
    ``gains_version`` int64), in file order. ``complete``: the footer was reached; otherwise
    ``truncated_reason`` says where and why reading stopped."""

    path: Path
    data: dict[str, np.ndarray]
    metadata: dict[str, dict[str, str]]
    status: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (first missing seq, count)
    lost: int = 0
    complete: bool = False
    truncated_reason: str = ""
    schemas: dict[str, dict] = field(default_factory=dict)  # topic -> jsonschema

    @property
    def samples(self) -> int:
        return int(self.data["seq"].size)

    def fault(self) -> tuple[str | None, str | None]:
        """(fault, detail) of the first fault this recording shows, else (None, None): from the
        target's status (state FAULT), else its fault event ("<fault>: <detail>"), else a FAULT
        telemetry sample that nothing names."""
        for st in self.status:
            if st.get("state") == "FAULT" and st.get("fault"):
                return str(st["fault"]), str(st.get("fault_detail") or "")
        for ev in self.events:
            if ev.get("kind") == "fault":
                name, _, detail = str(ev.get("text", "")).partition(": ")
                return str(ev.get("fault") or name), detail
        if self.samples and bool((self.data["state"] == 3).any()):
            return "unknown", "the telemetry shows FAULT; no status or event in the file names it"
        return None, None

    @property
    def run(self) -> dict[str, Any]:
        """The ``hsa-run`` metadata with JSON values decoded."""
        out: dict[str, Any] = {}
        for k, v in self.metadata.get("hsa-run", {}).items():
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        return out


def read_recording(path: str | Path) -> Recording:
    """Read a recording (complete, or cut anywhere: no footer, a chunk cut in the middle).

    Sequential (non-seeking) read with mcap's StreamReader and chunk CRC checks; reading stops at
    the first record that is cut or fails its CRC, keeping everything before it.
    Raises ValueError if the file is not an MCAP recording with a telemetry channel at all.
    """
    path = Path(path)
    cols: dict[str, list] = {name: [] for name in TELEMETRY_FIELDS}
    meta: dict[str, dict[str, str]] = {}
    status: list[dict] = []
    events: list[dict] = []
    schemas: dict[int, dict] = {}
    chan_kind: dict[int, str] = {}
    chan_schema: dict[str, dict] = {}
    complete = False
    reason = ""
    with open(path, "rb") as f:
        size = path.stat().st_size
        reader = StreamReader(f, validate_crcs=True, record_size_limit=max(1, size))
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                complete = reader._footer is not None
                break
            except Exception as exc:  # noqa: BLE001 - a cut/damaged file: stop at the damage
                if not cols["seq"] and not chan_kind:
                    raise ValueError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") \
                        from None
                reason = (f"file ends in a cut or damaged record at byte ~{f.tell()} of {size} "
                          f"({type(exc).__name__}{': ' + str(exc) if str(exc) else ''})")
                break
            if isinstance(rec, Schema):
                try:
                    schemas[rec.id] = json.loads(rec.data)
                except ValueError:
                    schemas[rec.id] = {}
            elif isinstance(rec, Channel):
                kind = rec.topic.rsplit("/", 1)[-1]
                if rec.topic.startswith("/hsa/") and kind in ("telemetry", "status", "events"):
                    chan_kind[rec.id] = kind
                    chan_schema[rec.topic] = schemas.get(rec.schema_id, {})
            elif isinstance(rec, Message):
                kind = chan_kind.get(rec.channel_id)
                if kind == "telemetry":
                    row = json.loads(rec.data)
                    for name in TELEMETRY_FIELDS:
                        v = row.get(name)
                        cols[name].append(math.nan if v is None else v)
                elif kind == "status":
                    status.append(json.loads(rec.data))
                elif kind == "events":
                    events.append(json.loads(rec.data))
            elif isinstance(rec, Metadata):
                meta[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                complete = True
    if not any(k == "telemetry" for k in chan_kind.values()):
        raise ValueError(f"{path}: no /hsa/<rig>/telemetry channel (not an hsa-rig recording?)")
    data = {name: np.asarray(cols[name], dtype=np.int64 if name in INT_FIELDS else float)
            for name in TELEMETRY_FIELDS}
    gaps: list[tuple[int, int]] = []
    seq = data["seq"]
    if seq.size > 1:
        d = np.diff(seq)
        for i in np.nonzero(d != 1)[0]:
            gaps.append((int(seq[i] + 1), int(d[i] - 1)))
    lost = int(sum(c for _, c in gaps if c > 0))
    return Recording(path, data, meta, status, events, gaps, lost, complete, reason, chan_schema)


def describe(rec: Recording) -> str:
    """One line a person reads: samples, span, loss, whether the file is complete."""
    n = rec.samples
    span = float(rec.data["t"][-1] - rec.data["t"][0]) if n > 1 else 0.0
    s = f"{rec.path}: {n} samples over {span:.3f} s"
    s += f", {rec.lost} lost in {len(rec.gaps)} gap(s)" if rec.gaps else ", seq contiguous"
    s += ", complete" if rec.complete else f", TRUNCATED ({rec.truncated_reason or 'no footer'})"
    return s
