"""``activemocap record``: record every key of one drone from Zenoh into an MCAP file (Foxglove, docs/viewer.md)."""

from __future__ import annotations

import argparse
import math
import time

PROGRESS_POLL_S = 0.5
"""How often the recording's progress is updated, seconds."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="record one drone's Zenoh traffic to an MCAP file (open it in Foxglove or `activemocap view`)",
        description="Subscribe to every key of one drone ({prefix}/**) and write an MCAP file: one JSON channel per "
                    "key with the message's JSON schema, camera frames as foxglove.CompressedImage, and Foxglove "
                    "well-known channels (transforms, poses, skeleton and candidate scenes) derived from them. "
                    "Stops after --duration seconds or on Ctrl-C / SIGTERM, then prints what it wrote.")
    p.add_argument("--zenoh", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default zenoh.connect)")
    p.add_argument("--key-prefix", metavar="PREFIX", help="key prefix of the drone (default zenoh.key_prefix)")
    p.add_argument("--out", metavar="FLIGHT.mcap", required=True, help="the MCAP file to write")
    p.add_argument("--duration", type=float, metavar="S", default=0.0, help="stop after S seconds (default 0: until stopped)")
    p.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    p.set_defaults(func=run_record)


def run_record(args: argparse.Namespace) -> int:
    import signal
    import threading

    import config
    from activemocap.cli import CliError
    from core.messages import Keys
    from core.progress import Progress
    from service.recording.mcap_file import BackgroundRecorder, McapRecorder
    from service.recording.zenoh_recorder import ZenohRecorder
    from core.zenoh_io import ZenohError, close_quietly, open_session

    if args.duration < 0:
        raise CliError("--duration must be >= 0")
    if not args.out.endswith(".mcap"):
        raise CliError(f"--out {args.out}: the file name must end in .mcap")
    try:
        cfg = config.load(args.config)
        connect = cfg.resolve("zenoh.connect", args.zenoh)
        keys = Keys(cfg.resolve("zenoh.key_prefix", args.key_prefix))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        session = open_session(connect=list(connect), mode="client")  # a leaf: the router forwards everything to a client
    except ZenohError as exc:
        raise CliError(str(exc)) from None
    try:
        try:
            recorder = BackgroundRecorder(McapRecorder(args.out, keys.prefix))
        except OSError as exc:
            raise CliError(f"--out {args.out}: {exc}") from None
        zr = ZenohRecorder(session, keys, recorder)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        print(f"activemocap record: recording {keys.all} from {', '.join(connect)} into {args.out}"
              f"{f' for {args.duration:g} s' if args.duration else ' until Ctrl-C'}", flush=True)
        started = time.monotonic()
        with Progress(0, counted="samples recorded") as progress:
            record_until(stop, args.duration or math.inf, lambda: (zr.total, len(zr.received)), progress)
        path = zr.close()
        counts = recorder.recorder.counts
        print(f"activemocap record: {zr.total} samples in {time.monotonic() - started:.1f} s "
              f"({recorder.malformed} malformed dropped) on {len(zr.received)} keys", flush=True)
        for key in sorted(zr.received):
            print(f"  {key}: {counts.get(key, 0) or counts.get(key + '/metadata', 0)}")
        print(f"wrote {path}")
    finally:
        close_quietly(session)
    return 0


def record_until(stop, duration_s: float, counts, progress, poll_s: float = PROGRESS_POLL_S) -> None:
    """Wait until ``stop`` (a threading.Event) is set or ``duration_s`` (s) have passed, reporting ``counts()``
    (samples recorded, keys heard) to ``progress`` every ``poll_s``."""
    end_s = time.monotonic() + duration_s
    while (left_s := end_s - time.monotonic()) > 0 and not stop.wait(min(poll_s, left_s)):
        samples, keys = counts()
        progress.update(samples, f"{keys} key{'' if keys == 1 else 's'} heard")
