"""The logger service: every message under ``adaptlab/<loop>/**`` into one MCAP file.

Messages are decoded from msgpack and written with JSON encoding, one channel per key. Nothing a
publisher sends can stop it (docs/reliability.md, "Logger"):

* a payload that does not decode is still kept (hex, with the reason) on ``_malformed/<key>``;
  one larger than ``MAX_PAYLOAD`` bytes, nested deeper than ``mcap_io.MAX_DEPTH`` or whose JSON
  would be too large is kept as its size and first ``HEAD`` bytes on ``_oversize/<key>``;
* at most ``max_keys`` distinct keys get a channel (``--max-keys``, ``[logger] max_keys``); the
  experiment's own keys always do; messages on further keys are counted, not written;
* the file is flushed at least every ``FLUSH_S`` s, so a SIGKILL loses at most that much
  (``adaptlab recover`` then makes the file complete).

What the log does not hold as sent (oversize, too many keys) is counted per key and reason on
``rejects/logger`` (every ``STATUS_S`` s while there is any, and at the end) and in the final
report, which also gives per-key counts and gaps in the tick sequence.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from services.core import bus, codec
from services.core.experiment import Experiment, publishers
from services.core.keys import MAX_TICK, WRITTEN_EVERY, Keys, is_per_tick, run_tick_limit
from services.core.runtime import Stop, declare_alive, setup_logging
from services.core.topics import TOPICS
from services.logger.mcap_io import LoopTime, McapLog, Unloggable, encode

QUEUE = 16384  # messages; a full queue back-pressures the bus instead of dropping
QUIET_S = 0.2  # at stop: the bus is drained once nothing came for this long
BATCH_BYTES = 8192  # Zenoh batch size of the logger's link (our messages are < 1 KiB)
MAX_KEYS = 4096  # distinct keys (channels) by default: MCAP's ids stop at 65535
MAX_PAYLOAD = 1 << 20  # bytes; a larger payload is kept as its size and head only
MAX_KEY_CHARS = 1024  # a longer key is counted, not given a channel
HEAD = 4096  # bytes of an undecodable or oversize payload kept (as hex)
FLUSH_S = 0.5  # the open chunk is written out at least this often
STATUS_S = 2.0  # rejects/logger at most this often (and at the end)
STATUS_KEYS = 256  # keys named one by one in rejects/logger; the others summed under <loop>/**
KEPT_WHOLE = ("malformed", "not_a_map")  # on _malformed/<key> (up to HEAD bytes): not a loss


class Ticks:
    """Per-key tick bookkeeping in O(1) memory: ticks skipped over (gaps) and ticks that came
    again or out of order, for loop topics that carry one message per tick in order. A tick
    beyond ``limit`` (forged) is counted apart and does not open a gap."""

    def __init__(self, limit: int = MAX_TICK) -> None:
        self.limit = limit
        self.last: dict[str, int] = {}
        self.missing: Counter[str] = Counter()
        self.repeated: Counter[str] = Counter()
        self.odd: Counter[str] = Counter()

    def add(self, key: str, k: Any) -> None:
        if not isinstance(k, int) or isinstance(k, bool):
            return
        if not 0 <= k <= self.limit:
            self.odd[key] += 1
            return
        last = self.last.get(key)
        if last is None or k > last:
            if last is not None:
                self.missing[key] += k - last - 1
            self.last[key] = k
        else:
            self.repeated[key] += 1

    def gaps(self) -> dict[str, int]:
        return dict(self.missing)


def own_keys(exp: Experiment) -> frozenset[str]:
    """The keys the experiment's services publish (services/core/topics.py with its names):
    they always get a channel, however many other keys came first."""
    keys = Keys(exp.loop)
    ctrls = [c.name for c in exp.controllers]
    pre = [exp.precomp.name] if exp.precomp is not None else []
    services = ["plant", "reference", "logger", *(f"controller/{n}" for n in ctrls),
                *(f"precomp/{n}" for n in pre)]
    out = set()
    for t in TOPICS:
        head = t.key.split("/", 1)[0]
        names = services if t.key == "rejects/*" else ctrls if head == "controller" else pre
        out |= {f"{keys.root}/{t.key.replace('*', n)}" for n in names} if "*" in t.key else {
            f"{keys.root}/{t.key}"}
    return frozenset(out)


def _raw_record(reason: str, raw: bytes) -> dict[str, Any]:
    return {"reason": reason, "bytes": len(raw), "raw_hex": raw[:HEAD].hex()}


def to_record(key: str, raw: bytes) -> tuple[str, dict[str, Any], bytes, str]:
    """(channel, message, its JSON, reason) for a payload received on ``key``: the decoded map
    itself (reason ""), or a record of what came on ``_malformed/<key>`` (not msgpack, not a map)
    or ``_oversize/<key>`` (too large, too deep). Never raises: no payload stops the logger."""
    topic, reason = key, ""
    msg: Any = None
    if len(raw) > MAX_PAYLOAD:
        reason = "too_large"
    else:
        try:
            msg = msgpack.unpackb(raw, raw=False, strict_map_key=False)
        except msgpack.StackError:  # nested beyond msgpack's own limit (1024)
            reason = "too_deep"
        except RecursionError:
            reason = "too_deep"
        except MemoryError:
            reason = "too_large"
        except Exception:  # msgpack raises several unrelated types on garbage
            reason = "malformed"
        else:
            if not isinstance(msg, dict):
                reason = "not_a_map"
    if not reason:
        try:
            return topic, msg, encode(msg), ""
        except Unloggable as u:
            reason = u.reason
        except (TypeError, ValueError, RecursionError):  # a key no JSON takes
            reason = "malformed"
    prefix = "_malformed" if reason in KEPT_WHOLE else "_oversize"
    rec = _raw_record(reason, raw)
    return f"{prefix}/{key}", rec, encode(rec), reason


class LoggerService:
    def __init__(self, exp: Experiment, s: zenoh.Session, out: Path, args: argparse.Namespace) -> None:
        self.log = setup_logging("logger", args.verbose)
        self.keys = Keys(exp.loop)
        self.exp = exp
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.mcap = McapLog(out, flush_s=FLUSH_S, publishers=publishers(exp))
        # log_time = the loop's time (a 60 s run spans 60 s in a viewer); publish_time = wall clock
        self.clock = LoopTime(time.time_ns(), exp.ts, exp.duration + 3600.0)
        self.max_keys = max_keys(exp, args)
        self.own = own_keys(exp)
        self.counts: Counter[str] = Counter()
        self.kept: Counter[tuple[str, str]] = Counter()  # (key, reason): on _malformed/, _oversize/
        self.refused: Counter[str] = Counter()  # reason -> messages not written at all
        self.refused_keys: list[str] = []  # the first few keys refused
        self.extra = 0  # channels opened for keys that are not the experiment's own
        self.ticks = Ticks(run_tick_limit(exp.ticks))
        self._status_at = 0.0
        self._status_seen = 0
        self._warned = False
        # remote only, and written into the file directly: delivered to our own subscriber, a put
        # waits for room in the FIFO that only this thread empties (a flood made that a deadlock)
        self.pub_rejects = s.declare_publisher(
            self.keys.rejects("logger"), encoding=zenoh.Encoding(codec.ENCODING), express=True,
            congestion_control=zenoh.CongestionControl.BLOCK, allowed_destination=zenoh.Locality.REMOTE)
        # the receipt a lockstep plant keeps pace with (services/plant/service.py, LOG_WINDOW)
        self.pub_written = s.declare_publisher(
            self.keys.written, encoding=zenoh.Encoding(codec.ENCODING), express=True,
            congestion_control=zenoh.CongestionControl.BLOCK, allowed_destination=zenoh.Locality.REMOTE)
        # A Rust-side FIFO, not a Python callback: Zenoh's receive task then never waits for
        # the GIL. With a callback, a busy writer thread starved it for long enough under load
        # that the link's lease expired and seconds of messages were lost in the reconnect.
        # Each queued Sample pins its receive batch, so main() keeps batches small.
        self.sub = s.declare_subscriber(self.keys.all, zenoh.handlers.FifoChannel(QUEUE))
        self.exp_token = bus.announce(s, exp, "logger")
        self.token = declare_alive(s, self.keys.alive("logger"))

    def _take(self, sample: zenoh.Sample) -> None:
        self.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _admit(self, topic: str) -> bool:
        """Whether ``topic`` has or may open a channel: the experiment's own keys always, another
        while those and the others opened so far stay below ``max_keys``."""
        if self.mcap.has_channel(topic) or topic in self.own:
            return True
        return len(self.own) + self.extra < self.max_keys

    def _refuse(self, key: str, reason: str) -> None:
        self.refused[reason] += 1
        if len(self.refused_keys) < 5:
            self.refused_keys.append(key[:200])
        if not self._warned:
            self._warned = True
            self.log.warning("%s: %s; messages on new keys are counted, not written (max_keys = %d)",
                             key[:200], reason, self.max_keys)

    def write(self, key: str, raw: bytes, now: int) -> None:
        """One payload received on ``key`` at ``now`` (ns): logged, kept or counted, never raised."""
        if len(key) > MAX_KEY_CHARS:
            self._refuse(key, "key_too_long")
        else:
            topic, msg, data, reason = to_record(key, raw)
            if not self._admit(topic):
                self._refuse(key, "too_many_keys")
            else:
                try:
                    self._put(key, topic, msg, data, reason, now)
                except Unloggable as u:  # MCAP's own channel limit (max_keys is below it)
                    self._refuse(key, u.reason)
        if time.monotonic() - self._status_at >= STATUS_S:
            self._publish_rejects()

    def _put(self, key: str, topic: str, msg: dict[str, Any], data: bytes, reason: str, now: int) -> None:
        new = not self.mcap.has_channel(topic) and topic not in self.own
        if reason:
            self.mcap.write_data(topic, data, msg, self.clock.last_ns, now)
            self.kept[(key, reason)] += 1
        else:
            self.mcap.write_data(topic, data, msg, self.clock.of(msg), now)
            self.counts[key] += 1
            if is_per_tick(key.split("/", 2)[-1]):
                self.ticks.add(key, msg.get("k"))
                if key == self.keys.applied:
                    self._receipt(msg.get("k"))
        self.extra += new

    def _receipt(self, k: object) -> None:
        """Every WRITTEN_EVERY ticks of plant/applied, and at the run's last: written up to k."""
        last = self.exp.ticks - 1
        if isinstance(k, int) and 0 <= k <= last and (k % WRITTEN_EVERY == 0 or k == last):
            self.pub_written.put(codec.encode({"k": k, "t": k * self.exp.ts}))

    def rejects(self) -> dict[str, int]:
        """``<key>:<reason>`` -> count of what the log does not hold as sent: payloads kept as a
        head on ``_oversize/`` (per key, for the first ``STATUS_KEYS`` keys) and messages not
        written (per reason, summed over all keys under ``adaptlab/<loop>/**``)."""
        per_key = sorted((kr, n) for kr, n in self.kept.items() if kr[1] not in KEPT_WHOLE)
        got = {f"{k}:{r}": n for (k, r), n in per_key[:STATUS_KEYS]}
        rest = Counter[str]()  # beyond STATUS_KEYS keys (the status stays small), and refused
        for (_, r), n in per_key[STATUS_KEYS:]:
            rest[r] += n
        rest.update(self.refused)
        got.update({f"{self.keys.all}:{r}": n for r, n in sorted(rest.items())})
        return got

    def _publish_rejects(self, final: bool = False) -> None:
        self._status_at = time.monotonic()
        got = self.rejects()
        seen = sum(got.values())
        if not got or (seen == self._status_seen and not final):
            return
        self._status_seen = seen
        k = self.ticks.last.get(self.keys.y, 0)  # the plant's last tick (a forged one is not taken)
        raw = codec.encode({"k": k, "t": k * self.exp.ts, **got})
        self.write(self.keys.rejects("logger"), raw, time.time_ns())  # _status_at: no recursion
        self.pub_rejects.put(raw)

    def run(self) -> int:
        self.log.info("logging %s to %s (at most %d keys, flushed every %.1f s)", self.keys.all,
                      self.out, self.max_keys, FLUSH_S)
        try:
            while True:
                self._take(self.sub.recv())
        except Stop:
            pass
        finally:
            # write what arrived and what is still in flight (until the bus is quiet for
            # QUIET_S), then stop receiving and close: nothing that reached us is dropped
            self._drain()
            self._publish_rejects(final=True)  # and our own last word, into the file too
            self.sub.undeclare()
            self.mcap.close()
            self.token.undeclare()
            self._report()
        return 0

    def _drain(self) -> None:
        quiet_until = time.monotonic() + QUIET_S
        while time.monotonic() < quiet_until:
            if (sample := self.sub.try_recv()) is not None:
                self._take(sample)
                quiet_until = time.monotonic() + QUIET_S
            else:
                time.sleep(0.005)

    def _report(self) -> None:
        gaps = self.ticks.gaps()
        total = sum(self.counts.values())
        self.log.info("wrote %d messages on %d keys to %s (%d channels, %d schemas)", total,
                      len(self.counts), self.out, self.mcap.n_channels, self.mcap.n_schemas)
        others = sorted(k for k in self.counts if k not in self.own)
        for key in sorted(k for k in self.counts if k in self.own) + others[:20]:
            g = gaps.get(key, 0)
            odd = self.ticks.odd.get(key, 0)
            self.log.info("  %-50s %8d%s%s", key.removeprefix(self.keys.root + "/"), self.counts[key],
                          f"  ({g} missing ticks)" if g else "",
                          f"  ({odd} with a tick outside the run)" if odd else "")
        if len(others) > 20:
            self.log.info("  ... and %d more keys (%d messages)", len(others) - 20,
                          sum(self.counts[k] for k in others[20:]))
        kept: Counter[str] = Counter()
        for (_, reason), n in self.kept.items():
            kept[reason] += n
        for reason, n in sorted(kept.items()):
            where = "_malformed/" if reason in KEPT_WHOLE else "_oversize/"
            self.log.warning("  %d payloads %s (kept on %s<key>: size and first %d bytes)", n, reason,
                             where, HEAD)
        if self.refused:
            self.log.warning("  refused (not written): %s; first keys: %s",
                             ", ".join(f"{n} {r}" for r, n in sorted(self.refused.items())),
                             ", ".join(self.refused_keys))


def max_keys(exp: Experiment, args: argparse.Namespace) -> int:
    """``--max-keys``, else the experiment's ``[logger] max_keys``, else ``MAX_KEYS``."""
    table = exp.raw.get("logger")
    n = getattr(args, "max_keys", None) or (table.get("max_keys") if isinstance(table, dict) else None)
    return int(n or MAX_KEYS)  # the loader checked [logger].max_keys (services/core/experiment.py)


def _positive_keys(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"expected an integer from 1 to 65535, got {text!r}")
    return n


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="RUN.mcap",
                   help="output file (default: the experiment's [logger].out, else runs/<loop>.mcap)")
    p.add_argument("--max-keys", type=_positive_keys, default=None, metavar="N",
                   help=f"distinct keys given a channel (default: [logger].max_keys, else {MAX_KEYS}); "
                        "the experiment's own keys always get one; messages on further keys are counted")


def output_path(exp: Experiment, out: str | None) -> Path:
    return Path(out or exp.logger_out or f"runs/{exp.loop}.mcap")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    conf = bus.config_from_args(args, exp.bus)
    # the smaller of the two sides' batch sizes is used: queued samples then pin 8 KiB, not 64
    conf.insert_json5("transport/link/tx/batch_size", str(BATCH_BYTES))
    with bus.session(conf, "logger", args.connect_timeout) as s:
        return LoggerService(exp, s, output_path(exp, args.out), args).run()
