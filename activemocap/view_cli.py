"""``activemocap view``: a Rerun 3D view of one flight, replayed from an MCAP recording or live over Zenoh.

rerun-sdk is optional (``pip install 'activemocap[viewer]'``); without it the command says so in one line.
"""

from __future__ import annotations

import argparse
import importlib.util

MISSING_RERUN = "the viewer needs rerun-sdk: pip install 'activemocap[viewer]' (or pip install rerun-sdk)"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="show a flight in Rerun: replay an MCAP recording or watch a drone live over Zenoh",
        description="A Rerun view of one flight: the fused skeleton (and, in simulation, the true one), the camera as "
                    "a pinhole with its image and the observed and reprojected 2D joints, the drone's trail, the "
                    "candidates coloured by predicted uncertainty with the chosen one marked, the window's forecast "
                    "frames, and time series of the error, the uncertainty, the setpoint speed and the mission state. "
                    "With --save it writes an .rrd file instead of opening a viewer (headless machines).")
    p.add_argument("recording", nargs="?", metavar="FLIGHT.mcap", help="a recording (activemocap record, demo --record, "
                                                                       "daemon.record_mcap, eval --record)")
    p.add_argument("--zenoh", metavar="ENDPOINT", action="append",
                   help="watch live: Zenoh endpoint to connect to (repeatable), instead of a recording")
    p.add_argument("--key-prefix", metavar="PREFIX", help="live: key prefix of the drone (default zenoh.key_prefix)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="live: stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--save", metavar="FILE.rrd", help="write the view to an .rrd file (open it later with `rerun FILE.rrd`)")
    p.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults")
    p.set_defaults(func=run_view)


def run_view(args: argparse.Namespace) -> int:
    from activemocap.cli import CliError

    if (args.recording is None) == (args.zenoh is None):
        raise CliError("give a recording (FLIGHT.mcap) or --zenoh ENDPOINT, not both")
    if args.save is not None and not args.save.endswith(".rrd"):
        raise CliError(f"--save {args.save}: the file name must end in .rrd")
    if importlib.util.find_spec("rerun") is None:
        raise CliError(MISSING_RERUN)
    import rerun as rr

    from activemocap.viewer import FlightView, blueprint

    import os
    from pathlib import Path

    source = args.recording if args.recording is not None else ", ".join(args.zenoh)
    if args.recording is not None and not Path(args.recording).is_file():
        raise CliError(f"{args.recording}: no such file")
    rec = rr.RecordingStream("activemocap", recording_id=None)
    partial = None
    if args.save:
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        partial = f"{args.save}.part"
        rec.save(partial)
    else:
        try:
            rec.spawn()
        except Exception as exc:  # noqa: BLE001 - no display, no viewer binary
            raise CliError(f"cannot start the Rerun viewer ({exc}); on a headless machine use --save FILE.rrd") from None
    rec.send_blueprint(blueprint())
    view = FlightView(rec)
    try:
        if args.recording is not None:
            _replay(args.recording, view)
        else:
            _live(args, view)
        rec.flush()
    except BaseException:
        if partial is not None:
            rec.disconnect()
            Path(partial).unlink(missing_ok=True)
        raise
    if args.save:
        rec.disconnect()
        os.chmod(partial, 0o644)
        os.replace(partial, args.save)
        print(f"activemocap view: {view.logged} messages, {len(view.frames)} frames from {source}")
        print(f"wrote {args.save}")
    return 0


def _replay(path: str, view) -> None:
    from activemocap.cli import CliError
    from service.recording.reader import RecordingError, read_messages

    try:
        for key, msg in read_messages(path):
            view.log(key, msg)
    except RecordingError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{path}: {exc}") from None


def _live(args, view) -> None:
    import signal
    import threading

    import config
    from activemocap.cli import CliError
    from core.messages import Keys, MessageError, decode_any
    from core.zenoh_io import ZenohError, close_quietly, open_session

    try:
        cfg = config.load(args.config)
        keys = Keys(cfg.resolve("zenoh.key_prefix", args.key_prefix))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        session = open_session(connect=list(args.zenoh), mode="client")  # a leaf: the router forwards everything to a client
    except ZenohError as exc:
        raise CliError(str(exc)) from None
    lock = threading.Lock()
    malformed = [0]

    def on_sample(sample) -> None:
        attachment = sample.attachment
        try:
            msg = decode_any(sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes())
        except MessageError:
            malformed[0] += 1
            return
        with lock:
            view.log(str(sample.key_expr), msg)

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sub = session.declare_subscriber(keys.all, on_sample)
    print(f"activemocap view: watching {keys.all} on {', '.join(args.zenoh)}"
          f"{f' for {args.duration:g} s' if args.duration else ' until Ctrl-C'}", flush=True)
    try:
        stop.wait(args.duration if args.duration else None)
    finally:
        try:
            sub.undeclare()
        except Exception:  # noqa: BLE001
            pass
        close_quietly(session)
    if malformed[0]:
        print(f"activemocap view: {malformed[0]} malformed samples dropped")
