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


class DetectorLink:
    """A detector node (``python -m perception detect``) in a child process; :meth:`observe` one frame at a time.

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
        self._stderr: deque[str] = deque(maxlen=40)
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self._session = open_session(listen=[self.endpoint], gossip=False)
        self._process = None
        self._tmp = tempfile.TemporaryDirectory(prefix="activemocap-detector-")
        try:
            config_file = None
            if detector_table is not None:
                config_file = Path(self._tmp.name) / "detector.toml"
                config_file.write_text(detector_toml(detector_table))
            self._observations = BlockingSubscription(self._session, self.keys.observation, ObservationMsg)
            self._frames = Publisher(self._session, self.keys.frame)
            self._start(config_file, float(start_timeout_s))
        except BaseException:
            self._stop_process()
            close_quietly(getattr(self, "_frames", None), getattr(self, "_observations", None), self._session)
            self._tmp.cleanup()
            raise

    def _start(self, config_file: str | None, timeout_s: float) -> None:
        command = [str(self.python), "-m", "perception", "detect", "--zenoh", self.endpoint, "--mode", "peer",
                   "--source", "frame", "--key-prefix", self.keys.prefix]
        if config_file:
            command += ["--config", str(config_file)]
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), PYTHONUNBUFFERED="1")
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env.setdefault(name, "1")
        self._process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready = threading.Event()
        threading.Thread(target=self._read_stdout, args=(ready,), daemon=True, name="detector-stdout").start()
        threading.Thread(target=self._read_stderr, daemon=True, name="detector-stderr").start()
        deadline = time.monotonic() + timeout_s
        # Ready: the node said it subscribes (its start line), and its subscription has reached this session.
        while not (ready.is_set() and self._frames.has_subscribers):
            if self._process.poll() is not None:
                raise DetectorLinkError(f"detector node exited with code {self._process.returncode} at start: {self._tail()}")
            if time.monotonic() > deadline:
                raise DetectorLinkError(f"detector node not ready within {timeout_s:g} s: {self._tail()}")
            time.sleep(0.05)

    def _read_stdout(self, ready: threading.Event) -> None:
        for line in self._process.stdout:
            if line.startswith("detector:"):
                ready.set()

    def _read_stderr(self) -> None:
        for line in self._process.stderr:
            self._stderr.append(line.rstrip())

    def _tail(self) -> str:
        return " | ".join(list(self._stderr)[-6:]) or "(no output)"

    def observe(self, frame):
        """The node's :class:`~core.messages.ObservationMsg` for ``frame`` (a FrameMsg); DetectorLinkError when
        the node dies or stays silent for ``frame_timeout_s``."""
        if self._process is None:
            raise DetectorLinkError("detector link: already closed")
        self._frames.publish(frame)
        self.sent += 1
        deadline = time.monotonic() + self.frame_timeout_s
        while True:
            left = deadline - time.monotonic()
            if self._process.poll() is not None:
                raise DetectorLinkError(f"detector node exited with code {self._process.returncode} "
                                        f"at frame {frame.frame_id}: {self._tail()}")
            if left <= 0:
                raise DetectorLinkError(f"detector node: no observation of frame {frame.frame_id} within "
                                        f"{self.frame_timeout_s:g} s: {self._tail()}")
            try:
                msg = self._observations.get(min(left, 0.5))
            except TimeoutError:
                continue
            if msg.frame_id == frame.frame_id:
                return msg
            self.stale += 1

    def _stop_process(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10.0)
        for stream in (process.stdout, process.stderr):
            if stream is not None:
                stream.close()

    def close(self) -> None:
        from core.zenoh_io import close_quietly

        self._stop_process()
        close_quietly(self._frames, self._observations, self._session)
        self._tmp.cleanup()

    def __enter__(self) -> "DetectorLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

