"""Running a sweep's episodes as Ray tasks (``eval ... --executor ray``), on a local Ray or a cluster's.

:class:`RayExecutor` is an :class:`~activemocap.experiments.sweep.Executor`: each job is one remote task
(one CPU), the outcomes come back as they finish, and :meth:`RayExecutor.close` cancels what still runs and shuts
down the Ray this process started. Ray is the optional extra ``[cluster]``; nothing imports it unless chosen.

* **The project on the workers.** A Ray that this process starts (no ``--ray-address``) runs its workers with this
  interpreter and its installed package, so nothing is shipped. On a cluster (``--ray-address``) the project's
  packages go with the job as ``runtime_env["py_modules"]`` (zipped from this checkout), so the workers run the
  driver's code, not whichever version a node has installed; its dependencies (numpy, torch, casadi, ...) must be
  installed on the nodes (``pip install 'activemocap[cluster]'`` there).
* **The clips.** Teleport jobs carry their loaded clip's arrays. Flight jobs name their motion: a procedural name
  needs nothing; a clip's files (the ``.bvh``, or the ``.amc`` with its ``.asf``) go into Ray's object store once,
  and a worker that lacks them (or holds other bytes under their paths) writes the shipped copies into one temp
  folder, same file names, and runs the job on them (:func:`_localised`).
* **The same results.** Each task sees the BLAS thread variables of the driver (``runtime_env["env_vars"]``), so an
  episode runs as in a local worker process and gives the same numbers bit for bit.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import signal
import tempfile
from collections.abc import Sequence
from pathlib import Path

from activemocap.experiments.sweep import _HARD_STOPS, Outcome, _one_line

PROJECT_PACKAGES = ("activemocap", "core", "service", "flightmodel", "sim_bridge", "perception", "config")
"""The top-level packages a worker imports (pyproject's ``packages.find``)."""

SHIPPED_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached (one line naming what to do)."""


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--executor ray: Ray is not installed; pip install -e '.[cluster]'") from None
    return ray


def clip_files(spec: str) -> list[Path]:
    """The files a motion spec reads (none for a procedural name): ``x.bvh``; ``x.amc`` and the ``.asf`` beside it
    named by subject; ``x.amc:y.asf`` both (:func:`sim_bridge.motion.load_motion`)."""
    from sim_bridge.motion.asf_amc import default_asf_path

    paired = re.match(r"^(?P<amc>.+\.amc):(?P<asf>.+\.asf)$", str(spec), re.IGNORECASE)
    if paired:
        return [Path(paired["amc"]), Path(paired["asf"])]
    path = Path(str(spec))
    if not path.is_file():
        return []
    return [path, default_asf_path(path)] if path.suffix.lower() == ".amc" else [path]


def clip_bundle(spec: str) -> dict[str, bytes]:
    """{path as the spec names it: bytes} of the files of ``spec`` that exist here."""
    return {str(f): f.read_bytes() for f in clip_files(spec) if f.is_file()}


def _localised(job, bundles: dict):
    """``job`` with each string element that is a shipped motion spec rewritten to a copy of its files on this
    worker, where its own files at those paths are missing or differ: all of one spec's files in one temp folder
    keyed by their content, under their own names (so a ``.asf`` stays beside its ``.amc``, the stem, and with it
    the episode's motion label, stays the same)."""
    if not bundles or not isinstance(job, tuple):
        return job
    out = []
    for item in job:
        bundle = bundles.get(item) if isinstance(item, str) else None
        if bundle and not all(Path(f).is_file() and Path(f).read_bytes() == data for f, data in bundle.items()):
            digest = hashlib.sha256(b"".join(Path(f).name.encode() + b"\0" + data for f, data in sorted(bundle.items())))
            folder = Path(tempfile.gettempdir()) / "activemocap-clips" / digest.hexdigest()[:16]
            folder.mkdir(parents=True, exist_ok=True)
            for f, data in bundle.items():
                path = folder / Path(f).name
                if not path.is_file():
                    partial = path.with_name(path.name + f".{os.getpid()}.part")
                    partial.write_bytes(data)
                    os.replace(partial, path)
            item = ":".join(str(folder / Path(part).name) for part in
                            ([p for p in re.split(r"(?<=\.amc):", item, maxsplit=1, flags=re.IGNORECASE)]))
        out.append(item)
    return tuple(out)


@contextlib.contextmanager
def _signals_through():
    """Ray's waits run the signal handlers and wrap what they raise in a SystemError unless it is a
    KeyboardInterrupt: the sweep's stop (a BaseException, :class:`~activemocap.experiments.sweep.SweepStopped`)
    goes up as itself."""
    try:
        yield
    except SystemError as exc:
        cause = exc.__cause__ or exc.__context__
        if isinstance(cause, BaseException) and not isinstance(cause, Exception):
            raise cause from None
        raise


def _task(fn, job, files):
    """What a Ray worker runs: the job (its shipped files localised); an exception is the outcome's one line."""
    try:
        return fn(_localised(job, files)), None
    except Exception as exc:  # noqa: BLE001 - an episode's failure is counted, the sweep goes on
        return None, _one_line(exc)


class RayExecutor:
    """Each job a Ray task of one CPU. ``address``: a running cluster ("auto", "ray://host:10001", "host:6379"),
    or None to start a local Ray of ``num_cpus`` CPUs on loopback that :meth:`close` shuts down again.
    ``files``: motion specs the jobs name (``x.bvh``, ``x.amc``, ``x.amc:y.asf``; procedural names ship nothing),
    their files shipped to the workers (module docstring)."""

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, files: Sequence[str] = (),
                 poll_s: float = 0.5) -> None:
        if num_cpus is not None and int(num_cpus) < 1:
            raise ValueError(f"--jobs: must be >= 1, got {num_cpus}")
        self.address = address
        self.num_cpus = None if num_cpus is None else int(num_cpus)
        self.files = [str(f) for f in files]
        self.poll_s = float(poll_s)
        self._ray = None
        self._started = False
        self._pending: list = []
        self._environ: dict | None = None

    def _runtime_env(self) -> dict:
        env = {"env_vars": {k: os.environ[k] for k in SHIPPED_VARIABLES if k in os.environ}}
        if self.address is not None:
            import importlib

            env["py_modules"] = [str(Path(importlib.import_module(name).__file__).parent) for name in PROJECT_PACKAGES]
        return env

    def _connect(self):
        ray = _import_ray()
        if ray.is_initialized():
            self._ray = ray
            return ray
        # Ray's init installs its own SIGINT/SIGTERM handlers in the driver: keep the sweep's (sweep.stop_on_signals).
        saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        self._environ = dict(os.environ)  # Ray sets a few of its own in the driver; close() takes them back
        try:
            if self.address is None:
                ray.init(address="local", num_cpus=self.num_cpus or os.cpu_count() or 1, include_dashboard=False,
                         runtime_env=self._runtime_env(), log_to_driver=False, configure_logging=False,
                         _node_ip_address="127.0.0.1")
            else:
                ray.init(address=self.address, runtime_env=self._runtime_env(), log_to_driver=False,
                         configure_logging=False)
        except Exception as exc:  # noqa: BLE001 - Ray raises many kinds (ConnectionError, RuntimeError, ...)
            raise RayUnavailable(f"--ray-address {self.address}: cannot connect to Ray: {_one_line(exc)}"
                                 if self.address else f"--executor ray: cannot start a local Ray: {_one_line(exc)}") from None
        finally:
            for sig, handler in saved.items():
                if handler is not None:
                    signal.signal(sig, handler)
        self._ray, self._started = ray, True
        return ray

    def map(self, fn, jobs):
        jobs = list(jobs)
        if not jobs:
            return
        ray = self._connect()
        if self.close not in _HARD_STOPS:
            _HARD_STOPS.append(self.close)
        shipped = {spec: bundle for spec in self.files if (bundle := clip_bundle(spec))}
        files_ref = ray.put(shipped)
        fn_ref = ray.put(fn)
        remote = ray.remote(num_cpus=1, max_retries=0)(_task)
        index = {}
        for i, job in enumerate(jobs):
            ref = remote.remote(fn_ref, job, files_ref)
            index[ref] = i
        self._pending = list(index)
        while self._pending:
            with _signals_through():
                ready, self._pending = ray.wait(self._pending, num_returns=1, timeout=self.poll_s)
            if not ready:
                yield None  # a tick: the caller's progress may say the time
                continue
            for ref in ready:
                try:
                    with _signals_through():
                        result, error = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - the worker died, or the task could not run
                    result, error = None, f"its Ray task failed: {_one_line(exc)}"
                yield Outcome(index[ref], result, error)

    def close(self) -> None:
        """Stop the tasks still running: on a cluster cancel them (force: their workers are killed); a local Ray this
        started is shut down, its workers with it. Ray's variables in this process's environment are taken back."""
        if self.close in _HARD_STOPS:
            _HARD_STOPS.remove(self.close)
        ray, pending, self._pending = self._ray, self._pending, []
        if ray is None:
            return
        if not self._started:  # a cluster's: its workers go on with other work once these tasks are cancelled
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
        else:  # ours: the shutdown ends the workers with the rest of the local Ray
            with contextlib.suppress(Exception):
                ray.shutdown()
            self._started = False
            if self._environ is not None:
                for key in set(os.environ) - set(self._environ):
                    del os.environ[key]
                os.environ.update(self._environ)
                self._environ = None
        self._ray = None
