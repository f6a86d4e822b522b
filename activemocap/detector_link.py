"""The detector node in its own process, driven frame by frame: a rendered frame out, its observation back.

The lockstep harness and the flight experiment cannot import the detector (mediapipe lives in its
own environment, ``venv-detect``, made by ``scripts/setup-detect-env.sh``), so
:class:`DetectorLink` starts ``venv-detect/bin/python -m perception detect`` as a child process,
joined to this process by one Zenoh session on loopback (this side listens on a free port, the
node dials it; multicast scouting off). :meth:`DetectorLink.observe` publishes one
:class:`~core.messages.FrameMsg` on ``{prefix}/frame`` and blocks until the node's
:class:`~core.messages.ObservationMsg` for that ``frame_id`` arrives on ``{prefix}/observation``.
A frame is sent once and never again: the node's tracker sees every frame once, in order, so a
run with the same frames gives the same observations (MediaPipe's video mode is deterministic
given its input sequence; tests/test_detector_lockstep.py checks it). Simulated time stands still
while it waits, so the wall time the detector takes changes nothing in the episode.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PYTHON = "venv-detect/bin/python"
"""The detector environment's interpreter, relative to the repository root (``make setup-detect``)."""
PYTHON_VARIABLE = "ACTIVEMOCAP_DETECT_PYTHON"
"""Environment variable naming another interpreter of a detector environment (over the default)."""
START_TIMEOUT_S = 60.0
FRAME_TIMEOUT_S = 30.0
KEY_PREFIX = "activemocap/detector-link"


class DetectorLinkError(RuntimeError):
    """The detector node could not start, died, or gave no observation for a frame; the message says which."""


def detector_python(path: str | os.PathLike | None = None) -> Path:
    """The interpreter of the detector's environment: ``path``, else ``$ACTIVEMOCAP_DETECT_PYTHON``, else
    ``venv-detect/bin/python`` under the repository (a relative path counts from the repository root)."""
    chosen = Path(path or os.environ.get(PYTHON_VARIABLE) or DEFAULT_PYTHON)
    return chosen if chosen.is_absolute() else REPO_ROOT / chosen


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def detector_toml(detector_table: dict) -> str:
    """TOML text of a config holding ``detector_table`` as its ``[detector]`` table (sub-tables as ``[detector.x]``)."""
    from sim_bridge.daemon_configs import to_toml

    tables = {"detector": {k: v for k, v in detector_table.items() if not isinstance(v, dict)}}
    tables.update({f"detector.{k}": v for k, v in detector_table.items() if isinstance(v, dict)})
    return to_toml(tables)


class DetectorProcess:
    """A detector node (``python -m perception detect --source frame``) in a child process, joined over Zenoh.

    ``endpoint``: the Zenoh endpoint the node dials; ``mode``: its session mode ("peer" to a session
    that listens there, "client" to a router such as the loopback's); ``key_prefix``: the drone's keys
    (frames in, observations out); ``config_file``: the node's TOML config (None: the defaults).
    ``ready()`` is true once the node has printed its start line (it subscribes to the frames then).
    :meth:`stop` ends it (SIGTERM, then SIGKILL) and returns its exit line (``detector: stopped: ...``).
    """

    def __init__(self, python: str | os.PathLike | None, *, endpoint: str, mode: str, key_prefix: str,
                 config_file: str | os.PathLike | None = None) -> None:
        self.python = detector_python(python)
        if not self.python.is_file():
            raise DetectorLinkError(f"detector environment: no interpreter at {self.python} "
                                    f"(run `make setup-detect`, or set {PYTHON_VARIABLE})")
        command = [str(self.python), "-m", "perception", "detect", "--zenoh", endpoint, "--mode", mode,
                   "--source", "frame", "--key-prefix", key_prefix]
        if config_file:
            command += ["--config", str(config_file)]
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), PYTHONUNBUFFERED="1")
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env.setdefault(name, "1")
        self._stderr: deque[str] = deque(maxlen=40)
        self._ready = threading.Event()
        self.exit_line = ""
        """The node's last stdout line that starts with ``detector: stopped:`` (its counts), once it has said it."""
        self._process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._readers = [threading.Thread(target=self._read_stdout, args=(self._process.stdout,), daemon=True,
                                          name="detector-stdout"),
                         threading.Thread(target=self._read_stderr, args=(self._process.stderr,), daemon=True,
                                          name="detector-stderr")]
        for reader in self._readers:
            reader.start()

    def ready(self) -> bool:
        """Whether the node has started (printed its start line); DetectorLinkError if it exited instead."""
        self.check_alive("at start")
        return self._ready.is_set()

    def wait_ready(self, timeout_s: float, also=lambda: True) -> None:
        """Block until :meth:`ready` and ``also()``; DetectorLinkError when the node exits or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while not (self.ready() and also()):
            if time.monotonic() > deadline:
                raise DetectorLinkError(f"detector node not ready within {timeout_s:g} s: {self.tail()}")
            time.sleep(0.05)

    def check_alive(self, where: str) -> None:
        """DetectorLinkError naming ``where`` if the node has exited (or was stopped)."""
        if self._process is None:
            raise DetectorLinkError("detector node: already stopped")
        if self._process.poll() is not None:
            raise DetectorLinkError(f"detector node exited with code {self._process.returncode} {where}: {self.tail()}")

    def _read_stdout(self, stream) -> None:
        for line in stream:
            if line.startswith("detector:"):
                self._ready.set()
            if line.startswith("detector: stopped:"):
                self.exit_line = line.strip()

    def _read_stderr(self, stream) -> None:
        for line in stream:
            self._stderr.append(line.rstrip())

    def tail(self) -> str:
        """The node's last lines of stderr, joined (for an error message)."""
        return " | ".join(list(self._stderr)[-6:]) or "(no output)"

    def stop(self) -> str:
        """Stop the node (SIGTERM, then SIGKILL after 10 s) and return its exit line ("" if it gave none)."""
        process, self._process = self._process, None
        if process is None:
            return self.exit_line
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10.0)
        for reader in self._readers:
            reader.join(timeout=2.0)
        for stream in (process.stdout, process.stderr):
            if stream is not None:
                stream.close()
        return self.exit_line


class DetectorLink:
    """A detector node (:class:`DetectorProcess`) driven frame by frame; :meth:`observe` one frame at a time.

    ``python``: the detector environment's interpreter (:func:`detector_python`); ``detector_table``: the
    node's ``[detector]`` config table (nested dict, e.g. ``cfg.section("detector")``), None for the
    built-in defaults; ``key_prefix``: the
    keys of this link (its own, so no daemon or bridge on the same network hears it). Use as a context
    manager, or call :meth:`close`: the node is stopped (SIGTERM, then SIGKILL) and the session closed.
    """

    def __init__(self, python: str | os.PathLike | None = None, *, detector_table: dict | None = None,
                 key_prefix: str = KEY_PREFIX, start_timeout_s: float = START_TIMEOUT_S,
                 frame_timeout_s: float = FRAME_TIMEOUT_S) -> None:
        from core.messages import Keys, ObservationMsg
        from core.zenoh_io import BlockingSubscription, Publisher, close_quietly, open_session

        self.python = detector_python(python)
        if not self.python.is_file():
            raise DetectorLinkError(f"detector environment: no interpreter at {self.python} "
                                    f"(run `make setup-detect`, or set {PYTHON_VARIABLE})")
        self.frame_timeout_s = float(frame_timeout_s)
        self.keys = Keys(key_prefix)
        self.sent = 0
        self.stale = 0
        """Observations of an earlier frame than the one waited for (none in a healthy run)."""
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self._session = open_session(listen=[self.endpoint], gossip=False)
        self._node: DetectorProcess | None = None
        self._tmp = tempfile.TemporaryDirectory(prefix="activemocap-detector-")
        try:
            config_file = None
            if detector_table is not None:
                config_file = Path(self._tmp.name) / "detector.toml"
                config_file.write_text(detector_toml(detector_table))
            self._observations = BlockingSubscription(self._session, self.keys.observation, ObservationMsg)
            self._frames = Publisher(self._session, self.keys.frame)
            self._subject = Publisher(self._session, self.keys.fused_pose)
            self._node = DetectorProcess(self.python, endpoint=self.endpoint, mode="peer", key_prefix=self.keys.prefix,
                                         config_file=config_file)
            # Ready: the node said it subscribes (its start line), and its subscription has reached this session.
            self._node.wait_ready(float(start_timeout_s), also=lambda: self._frames.has_subscribers)
        except BaseException:
            self._stop_process()
            close_quietly(getattr(self, "_frames", None), getattr(self, "_subject", None),
                          getattr(self, "_observations", None), self._session)
            self._tmp.cleanup()
            raise

    def observe(self, frame, subject=None):
        """The node's :class:`~core.messages.ObservationMsg` for ``frame`` (a FrameMsg); DetectorLinkError when
        the node dies or stays silent for ``frame_timeout_s``. ``subject``: the daemon's latest
        :class:`~core.messages.FusedPoseMsg`, sent just before the frame (on the same session, so it reaches
        the node first) for the node's subject hint; None sends none."""
        if self._node is None:
            raise DetectorLinkError("detector link: already closed")
        if subject is not None:
            self._subject.publish(subject)
        self._frames.publish(frame)
        self.sent += 1
        deadline = time.monotonic() + self.frame_timeout_s
        while True:
            left = deadline - time.monotonic()
            self._node.check_alive(f"at frame {frame.frame_id}")
            if left <= 0:
                raise DetectorLinkError(f"detector node: no observation of frame {frame.frame_id} within "
                                        f"{self.frame_timeout_s:g} s: {self._node.tail()}")
            try:
                msg = self._observations.get(min(left, 0.5))
            except TimeoutError:
                continue
            if msg.frame_id == frame.frame_id:
                return msg
            self.stale += 1

    def _stop_process(self) -> None:
        node, self._node = self._node, None
        if node is not None:
            node.stop()

    def close(self) -> None:
        from core.zenoh_io import close_quietly

        self._stop_process()
        close_quietly(self._frames, self._subject, self._observations, self._session)
        self._tmp.cleanup()

    def __enter__(self) -> "DetectorLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

