"""The logger service: every message under ``adaptlab/<loop>/**`` into one MCAP file.

Messages are decoded from msgpack and written with JSON encoding, one channel per key. A payload
that does not decode is still kept (hex, with the reason) on ``_malformed/<key>``, so nothing that
crossed the bus is lost. At the end it prints per-key counts and gaps in the tick sequence.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from services.core import bus, codec
from services.core.experiment import Experiment
from services.core.keys import Keys, is_per_tick
from services.core.runtime import Stop, declare_alive, setup_logging
from services.logger.mcap_io import LoopTime, McapLog

QUEUE = 16384  # messages; a full queue back-pressures the bus instead of dropping
QUIET_S = 0.2  # at stop: the bus is drained once nothing came for this long
BATCH_BYTES = 8192  # Zenoh batch size of the logger's link (our messages are < 1 KiB)
# keys that are not one message per tick (no gap bookkeeping)


class Ticks:
    """Per-key tick bookkeeping in O(1) memory: ticks skipped over (gaps) and ticks that came
    again or out of order, for loop topics that carry one message per tick in order."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.missing: Counter[str] = Counter()
        self.repeated: Counter[str] = Counter()

    def add(self, key: str, k: Any) -> None:
        if not isinstance(k, int) or isinstance(k, bool):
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


class LoggerService:
    def __init__(self, exp: Experiment, s: zenoh.Session, out: Path, args: argparse.Namespace) -> None:
        self.log = setup_logging("logger", args.verbose)
        self.keys = Keys(exp.loop)
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.mcap = McapLog(out)
        # log_time = the loop's time (a 60 s run spans 60 s in a viewer); publish_time = wall clock
        self.clock = LoopTime(time.time_ns(), exp.ts, exp.duration + 3600.0)
        self.counts: Counter[str] = Counter()
        self.malformed: Counter[str] = Counter()
        self.ticks = Ticks()
        # A Rust-side FIFO, not a Python callback: Zenoh's receive task then never waits for
        # the GIL. With a callback, a busy writer thread starved it for long enough under load
        # that the link's lease expired and seconds of messages were lost in the reconnect.
        # Each queued Sample pins its receive batch, so main() keeps batches small.
        self.sub = s.declare_subscriber(self.keys.all, zenoh.handlers.FifoChannel(QUEUE))
        self.token = declare_alive(s, self.keys.alive("logger"))

    def _take(self, sample: zenoh.Sample) -> None:
        self._write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _drain(self) -> None:
        while (sample := self.sub.try_recv()) is not None:
            self._take(sample)

    def _write(self, key: str, raw: bytes, now: int) -> None:
        try:
            msg = codec.decode_any(raw)
        except codec.Reject as r:
            self.malformed[key] += 1
            self.mcap.write(f"_malformed/{key}", {"reason": r.reason, "raw_hex": raw[:4096].hex()},
                            self.clock.last_ns, now)
            return
        self.counts[key] += 1
        if is_per_tick(key.split("/", 2)[-1]):
            self.ticks.add(key, msg.get("k"))
        self.mcap.write(key, msg, self.clock.of(msg), now)

    def run(self) -> int:
        self.log.info("logging %s to %s", self.keys.all, self.out)
        try:
            while True:
                self._take(self.sub.recv())
        except Stop:
            pass
        finally:
            # write what arrived and what is still in flight (until the bus is quiet for
            # QUIET_S), then stop receiving and close: nothing that reached us is dropped
            quiet_until = time.monotonic() + QUIET_S
            while time.monotonic() < quiet_until:
                if (sample := self.sub.try_recv()) is not None:
                    self._take(sample)
                    quiet_until = time.monotonic() + QUIET_S
                else:
                    time.sleep(0.005)
            self.sub.undeclare()
            self.mcap.close()
            self.token.undeclare()
            self._report()
        return 0

    def _report(self) -> None:
        gaps = self.ticks.gaps()
        total = sum(self.counts.values())
        self.log.info("wrote %d messages on %d keys to %s", total, len(self.counts), self.out)
        for key in sorted(self.counts):
            g = gaps.get(key, 0)
            self.log.info("  %-50s %8d%s", key.removeprefix(self.keys.root + "/"), self.counts[key],
                          f"  ({g} missing ticks)" if g else "")
        for key, n in sorted(self.malformed.items()):
            self.log.warning("  %s: %d malformed payloads (kept on _malformed/)", key, n)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="RUN.mcap",
                   help="output file (default: the experiment's [logger].out, else runs/<loop>.mcap)")


def output_path(exp: Experiment, out: str | None) -> Path:
    return Path(out or exp.logger_out or f"runs/{exp.loop}.mcap")


def main(exp: Experiment, args: argparse.Namespace) -> int:
    conf = bus.config_from_args(args, exp.bus)
    # the smaller of the two sides' batch sizes is used: queued samples then pin 8 KiB, not 64
    conf.insert_json5("transport/link/tx/batch_size", str(BATCH_BYTES))
    with bus.session(conf, "logger", args.connect_timeout) as s:
        return LoggerService(exp, s, output_path(exp, args.out), args).run()
