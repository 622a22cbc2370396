"""MCAP file format for adaptlab logs: JSON messages, one channel per bus key.

Encoding contract (what readers of our files can rely on):

* every channel has ``message_encoding="json"`` and a ``jsonschema`` schema: the topic's
  declared fields (services/core/topics.py, ``required`` listed, each one type string as the
  viewers' parseJsonSchema.ts requires: a number is "number" and its non-finite values null); for a topic
  open to algorithm-specific fields, the fields its algorithm declares (required too) when the
  writer was told which algorithm publishes on the key (``publishers``: the logger and
  ``simulate`` know the experiment), and the other fields of its first message as they come (at
  most ``SCHEMA_FIELDS`` of them); messages are written whatever their fields (the schema
  describes, it does not filter); channels whose schemas are the same bytes share one schema record;
* JSON has no NaN/Infinity, so non-finite floats (anywhere, also nested) are written as
  ``null`` and read back as ``None`` (``topic_arrays`` turns them into ``nan``);
* ints are exact JSON integers in the range msgpack carries (int64 and uint64; beyond 2^53 a
  JavaScript viewer rounds them, Python reads them exactly); a wider Python int (only a local
  caller can make one) is written as its decimal string;
* bytes are written as latin-1 strings, non-str map keys as their ``str()``;
* a message nested deeper than ``MAX_DEPTH``, with more than ``MAX_VALUES`` values or whose
  JSON exceeds ``MAX_JSON_BYTES`` is refused (``Unloggable``, with a reason the logger counts);
* per-channel ``sequence`` numbers start at 1 (0 means "unset" in MCAP);
* at most ``MAX_CHANNELS`` channels (MCAP's channel and schema ids are 16-bit).

A file the logger could not close (killed) has no summary section; ``scan_mcap`` reads it
sequentially and says where it ends, and ``services/logger/recover.py`` rewrites it complete.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.algorithms.registry import Entry
from services.core.errors import NotALog
from services.core.keys import MAX_TICK
from services.core.topics import json_schema, topic_of

# what a file cut short (logger killed mid-chunk) raises while being read sequentially
TRUNCATED: tuple[type[Exception], ...] = (McapError, EOFError, struct.error, ValueError)
try:  # zstd is what Foxglove/Lichtblick handle best; fall back to raw if absent
    import zstandard

    COMPRESSION = CompressionType.ZSTD
    TRUNCATED += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - depends on the environment
    COMPRESSION = CompressionType.NONE

_PROFILE = ""  # no ROS profile: plain JSON messages
LIBRARY = "adaptlab-logger"

MAX_DEPTH = 32  # nesting levels of maps/lists (our topics are flat; msgpack itself stops at 1024)
MAX_VALUES = 100_000  # values in one message
MAX_JSON_BYTES = 4 << 20  # one message's JSON
MAX_CHANNELS = 65535  # MCAP channel and schema ids are uint16 (0 is no schema)
SCHEMA_FIELDS = 64  # undeclared fields of the first message a schema lists
SCHEMA_NAME_CHARS = 128  # longer field names are not listed in a schema
INT_MIN, INT_MAX = -(2**63), 2**64 - 1  # what msgpack carries; JSON integers in this range
_SEQ_MAX = 2**32 - 1  # MCAP sequence numbers are uint32
_TIME_MAX = 2**64 - 1  # and times uint64 ns


class Unloggable(ValueError):
    """A message that cannot be written as it is; ``reason`` is a short label for counting."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _big_int(v: int) -> str:
    try:
        return str(v)
    except ValueError:  # more digits than Python converts (sys.get_int_max_str_digits)
        return f"<int of {v.bit_length()} bits>"


def _key(k: Any) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, int) and not isinstance(k, bool):
        return _big_int(k)
    return str(k)


def to_json(value: Any, max_depth: int = MAX_DEPTH, max_values: int = MAX_VALUES) -> Any:
    """``value`` as strictly JSON-encodable data (NaN/inf -> None, bytes -> str, ints beyond
    64 bits -> decimal strings), or ``Unloggable`` if it nests deeper than ``max_depth`` or holds
    more than ``max_values`` values (bounded recursion: no input reaches Python's limit)."""
    budget = [max_values]

    def conv(v: Any, depth: int) -> Any:
        budget[0] -= 1
        if budget[0] < 0:
            raise Unloggable("too_large", f"more than {max_values} values")
        if v is None or isinstance(v, bool | str):
            return v
        if isinstance(v, int):
            return v if INT_MIN <= v <= INT_MAX else _big_int(v)
        if isinstance(v, float):  # also numpy.float64
            return v if math.isfinite(v) else None
        if isinstance(v, Mapping | list | tuple):
            if depth >= max_depth:
                raise Unloggable("too_deep", f"nested deeper than {max_depth}")
            if isinstance(v, Mapping):
                return {_key(k): conv(x, depth + 1) for k, x in v.items()}
            return [conv(x, depth + 1) for x in v]
        if isinstance(v, bytes | bytearray):
            return bytes(v).decode("latin-1")
        if isinstance(v, np.generic):
            return conv(v.item(), depth)
        if isinstance(v, np.ndarray):
            return conv(v.tolist(), depth)
        return str(v)  # last resort (a msgpack ExtType or Timestamp): never lose the message

    return conv(value, 0)


def _flat(msg: Any) -> bool:
    """Whether ``msg`` is a map of str keys to plain scalars (every loop message): the fast path."""
    if type(msg) is not dict:
        return False
    for k, v in msg.items():
        t = type(v)
        if type(k) is not str or not (t is float or t is str or t is bool or v is None
                                      or (t is int and INT_MIN <= v <= INT_MAX)):
            return False
    return True


def encode(msg: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes; ``Unloggable`` for what ``to_json`` refuses or beyond
    ``MAX_JSON_BYTES``. The bounded conversion only runs when the fast path refuses."""
    data = None
    if _flat(msg):  # with orjson 2.3 µs a message, json.dumps alone 3.8 (docs/benchmarks.md, "Logger cost")
        try:
            data = orjson.dumps(msg)  # NaN and inf as null, as to_json writes them
        except orjson.JSONEncodeError:  # a str no UTF-8 holds (a lone surrogate)
            data = None
    if data is None:
        data = json.dumps(to_json(msg), separators=(",", ":"), allow_nan=False).encode()
    if len(data) > MAX_JSON_BYTES:
        raise Unloggable("too_large", f"{len(data)} bytes of JSON")
    return data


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
            t = k * self.ts if isinstance(k, int) and not isinstance(k, bool) and abs(k) <= MAX_TICK else None
        if t is not None and 0.0 <= t <= self.horizon_s:
            self.last_ns = self.base_ns + round(t * 1e9)
        return self.last_ns


def _real(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def schema_of(key: str, msg: Mapping[str, Any], publisher: Entry | None = None) -> tuple[str, bytes]:
    """(name, data) of the JSON schema of channel ``key`` whose first message is ``msg`` and whose
    open fields ``publisher`` (the algorithm's registry entry, if known) declares: the name is
    the declared topic (``adaptlab/controller/*/state``), so channels of one shape have the same
    bytes and share one schema record."""
    parts = key.split("/", 2)
    rest = parts[2] if len(parts) == 3 and parts[0] == "adaptlab" else key
    first = {_key(k): v for k, v in islice(msg.items(), SCHEMA_FIELDS)
             if len(_key(k)) <= SCHEMA_NAME_CHARS}
    t = topic_of(rest)
    name = (f"adaptlab/{t.key}" if t is not None else
            key.split("/", 1)[0] if key.startswith(("_malformed/", "_oversize/")) else "adaptlab/undeclared")
    declared = () if publisher is None else publisher.fields_of(publisher.bands_in(msg))
    return name, json.dumps(json_schema(rest, first, declared), separators=(",", ":")).encode()


class McapLog:
    """Append-only MCAP writer keyed by bus key. Thread-safe (one lock around each write).

    With ``flush_s``, a thread closes the open chunk and flushes the file at least that often
    while messages come, so a process killed without warning loses at most the last ``flush_s``
    seconds of what it was given (the file then lacks its summary: ``scan_mcap``, ``recover``).
    ``publishers`` (key -> registry entry, ``experiment.publishers(exp)``) types the open fields of
    those keys' schemas.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, flush_s: float | None = None,
                 publishers: Mapping[str, Entry] | None = None) -> None:
        self.path = Path(path)
        self.publishers = dict(publishers or {})
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSION)
        self._writer.start(profile=_PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._seq: dict[int, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._unflushed = 0
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if flush_s is not None:
            self._flusher = threading.Thread(target=self._flush_every, args=(flush_s,),
                                             name="mcap-flush", daemon=True)
            self._flusher.start()

    @property
    def n_channels(self) -> int:
        return len(self._channels)

    @property
    def n_schemas(self) -> int:
        return len(self._schemas)

    def has_channel(self, key: str) -> bool:
        return key in self._channels

    def _channel(self, key: str, msg: Mapping[str, Any]) -> int:
        if len(self._channels) >= MAX_CHANNELS:
            raise Unloggable("too_many_keys", f"MCAP holds at most {MAX_CHANNELS} channels")
        name, schema = schema_of(key, msg, self.publishers.get(key))
        sid = self._schemas.get((name, schema))
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=schema)
            self._schemas[(name, schema)] = sid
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
        """Append one message on channel ``key`` (created on first use); ``Unloggable`` (nothing
        written) for a message ``encode`` refuses or a channel beyond ``MAX_CHANNELS``."""
        self.write_data(key, encode(msg), msg, log_time_ns, publish_time_ns)  # encode: no lock

    def write_data(
        self,
        key: str,
        data: bytes,
        msg: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append the already encoded ``data`` (``encode(msg)``); ``msg`` shapes a new channel's schema."""
        log_time = min(max(int(log_time_ns), 0), _TIME_MAX)
        pub_time = log_time if publish_time_ns is None else min(max(int(publish_time_ns), 0), _TIME_MAX)
        with self._lock:
            if self._closed:
                raise ValueError(f"McapLog {self.path} is closed")
            cid = self._channels.get(key)
            if cid is None:
                cid = self._channel(key, msg)
            seq = self._seq[cid] % _SEQ_MAX + 1
            self._seq[cid] = seq
            self._writer.add_message(channel_id=cid, log_time=log_time, data=data,
                                     publish_time=pub_time, sequence=seq)
            self._unflushed += 1

    def flush(self) -> None:
        """Close the current chunk and flush it, so a crash loses at most what came after."""
        with self._lock:
            if not self._closed and self._unflushed:
                self._writer.flush()
                self._unflushed = 0

    def _flush_every(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.flush()

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        self._stop.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join()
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


@dataclass
class Ending:
    """How far a sequential read of a log got. ``complete``: the footer and closing magic were
    read (the writer closed the file); otherwise the file was cut short and holds what its
    complete chunks hold: ``messages`` of them, up to ``end_byte`` of ``size`` bytes."""

    size: int = 0
    end_byte: int = 0  # where the last record read completely ends
    complete: bool = False
    messages: int = 0  # messages read (decoded or not)
    skipped: int = 0  # of them, not a JSON object on a known channel (not returned)
    last_k: int | None = None  # the last plant tick read (plant/y, in file order)
    last_t: float | None = None  # its t (s)
    cause: str = ""  # what stopped the read of a cut file

    def see(self, y: Mapping[str, Any]) -> None:
        """Take a plant/y message read in file order (a forged tick is not taken)."""
        k, t = y.get("k"), y.get("t")
        if isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= MAX_TICK:
            self.last_k, self.last_t = k, (float(t) if _real(t) else None)

    def note(self) -> str:
        """One line on where a cut file ends ("" for a complete one)."""
        if self.complete:
            return ""
        at = ("no plant tick" if self.last_k is None else f"tick {self.last_k}"
              + ("" if self.last_t is None else f" / t = {self.last_t:.3f} s"))
        cut = (f"; its last {self.size - self.end_byte} bytes are a record cut short"
               if self.size > self.end_byte else "")
        return (f"truncated after {at}: {self.messages} messages recovered (no summary section: the "
                f"logger did not close the file{cut}; `adaptlab recover` writes a complete copy)")


def open_log(path: str | Path) -> Any:
    """``path`` opened for reading, or ``NotALog`` (no such file, not an MCAP file)."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - the caller closes it
    except OSError as exc:
        raise NotALog(f"{path}: cannot read: {exc.strerror}") from None
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise NotALog(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    f.seek(0)
    return f


def scan_mcap(path: str | Path) -> tuple[dict[str, list[dict[str, Any]]], Ending]:
    """(topic -> decoded messages in file (= write) order, where the file ends).

    Reads sequentially, so a file cut short by a crash (no summary section) still yields
    every message in its complete chunks; messages that are not JSON objects (another writer's)
    are skipped and counted.
    """
    topics: dict[int, str] = {}
    out: dict[str, list[dict[str, Any]]] = {}
    end = Ending()
    with open_log(path) as f:
        end.size = Path(path).stat().st_size
        try:
            for record in StreamReader(f).records:
                end.end_byte = f.tell()
                if isinstance(record, Message):
                    end.messages += 1
                    topic = topics.get(record.channel_id)
                    try:
                        m = json.loads(record.data)
                    except (ValueError, RecursionError):
                        m = None
                    if topic is None or not isinstance(m, dict):
                        end.skipped += 1
                        continue
                    out[topic].append(m)
                    if topic.endswith("/plant/y"):
                        end.see(m)
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                    out.setdefault(record.topic, [])
                elif isinstance(record, Footer):
                    end.complete = True
        except TRUNCATED as exc:  # truncated tail: keep what was complete
            end.complete = False
            end.cause = f"{type(exc).__name__}: {exc}".rstrip(": ")
    if not end.complete and not end.cause:
        end.cause = "no footer"
    return out, end


def read_mcap(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """topic -> decoded messages, in file (= write) order (``scan_mcap`` without the ending)."""
    return scan_mcap(path)[0]
