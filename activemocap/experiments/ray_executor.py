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
  needs nothing, a clip file named in ``files`` goes into Ray's object store once, and a worker that lacks that
  file (or holds other bytes under its path) writes the shipped copy under its own temp folder, same file name,
  and runs the job on it.
* **The same results.** Each task sees the BLAS thread variables of the driver (``runtime_env["env_vars"]``), so an
  episode runs as in a local worker process and gives the same numbers bit for bit.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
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


def _localised(job, files: dict):
    """``job`` with each string element that names a shipped file replaced by a copy of the shipped bytes on this
    worker where its own file at that path is missing or differs (a temp folder keyed by the content)."""
    if not files or not isinstance(job, tuple):
        return job
    out = []
    for item in job:
        if isinstance(item, str) and item in files:
            data = files[item]
            path = Path(item)
            if not (path.is_file() and path.read_bytes() == data):
                folder = Path(tempfile.gettempdir()) / "activemocap-clips" / hashlib.sha256(data).hexdigest()[:16]
                folder.mkdir(parents=True, exist_ok=True)
                path = folder / Path(item).name
                if not path.is_file():
                    partial = path.with_suffix(path.suffix + f".{os.getpid()}.part")
                    partial.write_bytes(data)
                    os.replace(partial, path)
                item = str(path)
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
    ``files``: clip files the jobs name, shipped to the workers (module docstring)."""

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
        shipped = {f: Path(f).read_bytes() for f in self.files if Path(f).is_file()}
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
