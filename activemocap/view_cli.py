"""``activemocap view``: a Rerun 3D view of one flight, replayed from an MCAP recording or live over Zenoh.

rerun-sdk is optional (``pip install 'activemocap[viewer]'``); without it the command says so in one line.
"""

from __future__ import annotations

import argparse
import importlib.util

MISSING_RERUN = "the viewer needs rerun-sdk: pip install 'activemocap[viewer]' (or pip install rerun-sdk)"

VIEWER_HOST, VIEWER_PORT = "127.0.0.1", 9876
"""Where a Rerun viewer listens: rerun's default, the one ``rerun`` opens and ``spawn`` connects to."""

HEADLESS_HINT = "on a headless machine use --save FILE.rrd (open it later with `rerun FILE.rrd`)"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="show a flight in Rerun: replay an MCAP recording or watch a drone live over Zenoh",
        description="A Rerun view of one flight: the fused skeleton (and, in simulation, the true one), the camera as "
                    "a pinhole with its image and the observed and reprojected 2D joints, the drone's trail, the "
                    "candidates coloured by predicted uncertainty with the chosen one marked, the window's forecast "
                    "frames, the scene's obstacles with the joints they hid from the camera, the chosen candidate's "
                    "camera, and time series of the error, the uncertainty, the setpoint speed, the hidden joints and "
                    "the mission state. "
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
    from core.arguments import CliError, check_output_file

    if (args.recording is None) == (args.zenoh is None):
        raise CliError("give a recording (FLIGHT.mcap) or --zenoh ENDPOINT, not both")
    if args.save is not None and not args.save.endswith(".rrd"):
        raise CliError(f"--save {args.save}: the file name must end in .rrd")
    check_output_file("--save", args.save)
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
        partial = f"{args.save}.part"
        try:
            rec.save(partial)
        except (RuntimeError, OSError) as exc:
            raise CliError(f"--save {args.save}: cannot write: {_first_line(exc)}") from None
    else:
        _open_viewer(rr, rec)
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


def _open_viewer(rr, rec) -> None:
    """Stream ``rec`` to the Rerun viewer on VIEWER_PORT: the one running there, else a new one.

    Refused at once where no viewer can come up (no display, no ``rerun`` executable): rerun's own
    spawn waits 6 s for a viewer that died without a window, then its connection retries for longer.
    """
    from core.arguments import CliError

    where = f"{VIEWER_HOST}:{VIEWER_PORT}"
    if not _listening(VIEWER_HOST, VIEWER_PORT):
        if not _has_display():
            raise CliError(f"no Rerun viewer is listening on {where} and there is no display to open one "
                           f"(DISPLAY and WAYLAND_DISPLAY are unset); {HEADLESS_HINT}")
        executable = _viewer_executable()
        if executable is None:
            raise CliError(f"no Rerun viewer is listening on {where} and the `rerun` executable is not on PATH "
                           f"(pip install rerun-sdk); {HEADLESS_HINT}")
        try:
            rr.spawn(port=VIEWER_PORT, connect=False, executable_path=executable, recording=rec)
        except Exception as exc:  # noqa: BLE001 - whatever the viewer binary does wrong
            raise CliError(f"cannot start the Rerun viewer {executable} ({_first_line(exc)}); {HEADLESS_HINT}") from None
        if not _listening(VIEWER_HOST, VIEWER_PORT):
            raise CliError(f"the Rerun viewer {executable} started but is not listening on {where} "
                           f"(it could not open a window?); {HEADLESS_HINT}")
    rec.connect_grpc(f"rerun+http://{where}/relay")


def _listening(host: str, port: int, timeout_s: float = 0.5) -> bool:
    """Something accepts TCP connections on ``host:port`` (a quick connect, closed at once)."""
    import socket

    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _has_display() -> bool:
    """A window can open: always on macOS and Windows, elsewhere where X11 or Wayland is named in the environment."""
    import os
    import sys

    if sys.platform in ("darwin", "win32"):
        return True
    return any(os.environ.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def _viewer_executable() -> str | None:
    """The ``rerun`` viewer: on PATH, else beside this Python (a virtual environment that is not activated)."""
    import os
    import shutil
    import sys
    from pathlib import Path

    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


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
