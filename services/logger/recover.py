"""``adaptlab recover RUN.mcap -o OUT.mcap``: a complete copy of a log its writer could not close.

A logger killed without warning (SIGKILL, power, OOM) leaves a file with every chunk it flushed
(it flushes at least every 0.5 s, services/logger/service.py) but no summary section, so readers that seek
(the mcap package's make_reader, Foxglove, Lichtblick) refuse it. This reads it
sequentially, as far as its records are complete, and writes the same schemas, channels and
messages (data, log and publish times, sequence numbers unchanged) into a new file that ends
with a summary and a footer. A complete file is copied the same way.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from services.core.errors import NotALog
from services.logger.mcap_io import COMPRESSION, LIBRARY, TRUNCATED, Ending, open_log


def recover(src: str | Path, dst: str | Path) -> tuple[Ending, int]:
    """Copy every complete record of ``src`` into a complete MCAP file ``dst``; returns where
    ``src`` ends and the number of channels written."""
    ends, n_channels = join([src], dst)
    return ends[0], n_channels


def join(srcs: list[str | Path], dst: str | Path) -> tuple[list[Ending], int]:
    """Every complete record of ``srcs``, in order, as one complete MCAP file ``dst`` (the parts
    a logger restarted by ``up`` wrote: services/supervisor.py). A topic is one channel however
    many parts declare it. Returns where each source ends and the number of channels written."""
    dst = Path(dst)
    paths = [Path(p) for p in srcs]
    for src in paths:
        if dst.exists() and dst.resolve() == src.resolve():
            raise NotALog(f"{dst}: the output would overwrite the file being recovered")
    ends: list[Ending] = []
    schema_ids: dict[tuple[str, str, bytes], int] = {}
    channel_ids: dict[tuple[str, str, int], int] = {}
    try:
        with open(dst, "wb") as out:
            w = Writer(out, compression=COMPRESSION)
            w.start(profile="", library=LIBRARY)
            for src in paths:
                ends.append(_copy(src, w, schema_ids, channel_ids))
            w.finish()
    except BaseException:  # a source that is no MCAP file: no half-written output left behind
        dst.unlink(missing_ok=True)
        raise
    return ends, len(channel_ids)


def _copy(src: Path, w: Writer, schema_ids: dict[tuple[str, str, bytes], int],
          channel_ids: dict[tuple[str, str, int], int]) -> Ending:
    end = Ending()
    schemas: dict[int, int] = {0: 0}  # id in src -> id in dst (0: no schema)
    channels: dict[int, int] = {}
    plant_y: set[int] = set()  # channels whose messages say the plant's tick
    with open_log(src) as f:
        end.size = src.stat().st_size
        try:
            for rec in StreamReader(f).records:
                end.end_byte = f.tell()
                if isinstance(rec, Schema) and rec.id not in schemas:
                    key = (rec.name, rec.encoding, bytes(rec.data))
                    if key not in schema_ids:
                        schema_ids[key] = w.register_schema(rec.name, rec.encoding, rec.data)
                    schemas[rec.id] = schema_ids[key]
                elif isinstance(rec, Channel) and rec.id not in channels:
                    ckey = (rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0))
                    if ckey not in channel_ids:
                        channel_ids[ckey] = w.register_channel(rec.topic, rec.message_encoding,
                                                               ckey[2], rec.metadata)
                    channels[rec.id] = channel_ids[ckey]
                    if rec.topic.endswith("/plant/y"):
                        plant_y.add(rec.id)
                elif isinstance(rec, Message):
                    end.messages += 1
                    cid = channels.get(rec.channel_id)
                    if cid is None:
                        end.skipped += 1  # a message of a channel never declared
                        continue
                    w.add_message(channel_id=cid, log_time=rec.log_time, data=rec.data,
                                  publish_time=rec.publish_time, sequence=rec.sequence)
                    if rec.channel_id in plant_y:
                        _track(end, rec.data)
                elif isinstance(rec, Attachment):
                    w.add_attachment(create_time=rec.create_time, log_time=rec.log_time, name=rec.name,
                                     media_type=rec.media_type, data=rec.data)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Footer):
                    end.complete = True
        except TRUNCATED as exc:
            end.complete = False
            end.cause = f"{type(exc).__name__}: {exc}".rstrip(": ")
    if not end.complete and not end.cause:
        end.cause = "no footer"
    return end


def _track(end: Ending, data: bytes) -> None:
    try:
        m = json.loads(data)
    except (ValueError, RecursionError):
        return
    if isinstance(m, dict):
        end.see(m)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="adaptlab recover", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mcap", metavar="RUN.mcap", help="a log, complete or cut short")
    p.add_argument("-o", "--out", metavar="OUT.mcap",
                   help="the complete copy (default: RUN.recovered.mcap beside it)")
    args = p.parse_args(argv)
    src = Path(args.mcap)
    dst = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    try:
        end, n_channels = recover(src, dst)
    except NotALog as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"adaptlab recover: {dst}: {exc.strerror}", file=sys.stderr)
        return 2
    state = "was complete" if end.complete else end.note().split(" (")[0]
    print(f"{src}: {state}", file=sys.stderr)
    print(f"{dst}: {end.messages - end.skipped} messages on {n_channels} channels, complete "
          "(summary and footer)")
    return 0
