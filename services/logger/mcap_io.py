"""MCAP file format for adaptlab logs: JSON messages, one channel per bus key.

Encoding contract (what readers of our files can rely on):

* every channel has ``message_encoding="json"`` and a ``jsonschema`` schema: the topic's
  declared fields (services/core/topics.py, ``required`` listed, numbers nullable) plus, for
  topics open to algorithm-specific fields, those of its first message; messages are written
  whatever their fields (the schema describes, it does not filter);
* JSON has no NaN/Infinity, so non-finite floats (anywhere, also nested) are written as
  ``null`` and read back as ``None`` (``topic_arrays`` turns them into ``nan``);
* bytes are written as latin-1 strings, non-str map keys as their ``str()``;
* per-channel ``sequence`` numbers start at 1 (0 means "unset" in MCAP).
"""

from __future__ import annotations

import json
import math
import struct
import threading
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.core.errors import NotALog
from services.core.topics import json_schema

# what a file cut short (logger killed mid-chunk) raises while being read sequentially
_TRUNCATED: tuple[type[Exception], ...] = (McapError, EOFError, struct.error)
try:  # zstd is what Foxglove/Lichtblick handle best; fall back to raw if absent
    import zstandard

    _COMPRESSION = CompressionType.ZSTD
    _TRUNCATED += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - depends on the environment
    _COMPRESSION = CompressionType.NONE

_PROFILE = ""  # no ROS profile: plain JSON messages
_LIBRARY = "adaptlab-logger"


def _sanitize(value: Any) -> Any:
    """Slow path: make ``value`` strictly JSON-encodable (NaN/inf -> None, bytes -> str)."""
    if isinstance(value, float):  # also numpy.float64
        return value if math.isfinite(value) else None
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, Mapping):
        return {str(k) if not isinstance(k, str) else k: _sanitize(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_sanitize(v) for v in value]
    if isinstance(value, bytes | bytearray):
        return bytes(value).decode("latin-1")
    if isinstance(value, np.generic):
        return _sanitize(value.item())
    if isinstance(value, np.ndarray):
        return _sanitize(value.tolist())
    return str(value)  # last resort: never lose the message


def encode(msg: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes; the sanitizing pass only runs when the fast path refuses."""
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):
        return json.dumps(_sanitize(msg), separators=(",", ":"), allow_nan=False).encode()


class LoopTime:
    """The log_time of a message: the loop's own time ``t`` (virtual in lockstep and simulate)
    after a fixed base, so a viewer's timeline spans the run's duration in every mode; the
    publish_time keeps the wall clock where there is one (docs/topics.md). A message without ``t``
    takes ``k * ts``, else the last loop time logged; a ``t`` outside ``[0, horizon]`` (forged or
    garbled) takes the last one too, so one message cannot stretch the timeline."""

    def __init__(self, base_ns: int, ts: float, horizon_s: float) -> None:
        self.base_ns = int(base_ns)
        self.ts = ts
        self.horizon_s = horizon_s
        self.last_ns = self.base_ns

    def of(self, msg: Mapping[str, Any]) -> int:
        t = msg.get("t")
        if not _real(t):
            k = msg.get("k")
            t = k * self.ts if isinstance(k, int) and not isinstance(k, bool) else None
        if t is not None and 0.0 <= t <= self.horizon_s:
            self.last_ns = self.base_ns + round(t * 1e9)
        return self.last_ns


def _real(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


class McapLog:
    """Append-only MCAP writer keyed by bus key. Thread-safe (one lock around each write)."""

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION)
        self._writer.start(profile=_PROFILE, library=_LIBRARY)
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._lock = threading.Lock()
        self._closed = False

    def _channel(self, key: str, msg: Mapping[str, Any]) -> int:
        parts = key.split("/", 2)
        rest = parts[2] if len(parts) == 3 and parts[0] == "adaptlab" else key
        schema = json.dumps(json_schema(rest, dict(msg)), separators=(",", ":")).encode()
        sid = self._writer.register_schema(name=key, encoding="jsonschema", data=schema)
        cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid)
        self._channels[key] = cid
        self._seq[cid] = 0
        return cid

    def write(
        self,
        key: str,
        msg: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message on channel ``key`` (created on first use)."""
        data = encode(msg)  # outside the lock: pure CPU work
        with self._lock:
            if self._closed:
                raise ValueError(f"McapLog {self.path} is closed")
            cid = self._channels.get(key)
            if cid is None:
                cid = self._channel(key, msg)
            seq = self._seq[cid] + 1
            self._seq[cid] = seq
            self._writer.add_message(
                channel_id=cid,
                log_time=int(log_time_ns),
                data=data,
                publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                sequence=seq,
            )

    def flush(self) -> None:
        """Close the current chunk and flush it, so a crash loses at most what came after."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


MAGIC = b"\x89MCAP0\r\n"


def read_mcap(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """topic -> decoded messages, in file (= write) order.

    Reads sequentially, so a file cut short by a crash (no summary section) still yields
    every message in its complete chunks.
    """
    topics: dict[int, str] = {}
    out: dict[str, list[dict[str, Any]]] = {}
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise NotALog(f"{path}: cannot read: {exc.strerror}") from None
    if head != MAGIC:
        raise NotALog(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    out[topics[record.channel_id]].append(json.loads(record.data))
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                    out.setdefault(record.topic, [])
        except _TRUNCATED:
            pass  # truncated tail: keep what was complete
    return out
