"""Running an experiment's episodes: in worker processes, stopped by a signal, resumed, with its progress.

Both evals (``eval teleport``, ``eval flight`` with its teams) plan a list of episodes and hand them to
:func:`run_sweep`, which runs the missing ones on an :class:`Executor` and reports each as it
finishes, so that the caller writes its results after every episode.

* **Executors.** :class:`Executor` is the one interface: ``map(fn, jobs)`` yields an
  :class:`Outcome` per job as each finishes, ``close()`` stops whatever still runs. :class:`LocalExecutor`
  runs them in this process (``processes=False``) or in spawned worker processes of its own
  (not a ``ProcessPoolExecutor``, whose running workers cannot be stopped; not daemonic, so that an
  episode's recorder may start its own process): each worker ignores
  SIGINT (a Ctrl-C goes to the whole terminal's group; the parent stops its workers itself) and
  dies with its parent (``PR_SET_PDEATHSIG``). Another executor (a cluster's) only has to offer the
  same two methods.
* **Stopping.** :func:`stop_on_signals` turns the first SIGINT or SIGTERM into :class:`SweepStopped`
  in the main thread; :func:`run_sweep` then kills the workers and re-raises, with every finished
  episode already written. A second signal while it stops kills the workers and exits at once.
* **Resuming.** Each episode has a key (:func:`episode_key`: the clip's content, the policy, the
  seed and the effective config); :func:`finished_episodes` reads the keys a results.json holds,
  and :func:`run_sweep` runs only the planned episodes whose key is not among them.
* **Progress.** :class:`SweepProgress`: episodes done of the total, failures, elapsed and the time
  left, on a bar where stderr is a terminal, else a log line every 10 s (:class:`core.progress.Progress`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol


class SweepStopped(BaseException):
    """A signal stopped the sweep (a BaseException, as KeyboardInterrupt: no ``except Exception`` swallows it).
    ``signal_name``: "SIGINT" or "SIGTERM"; ``exit_status``: 128 + the signal, as the shell reports it."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name
        self.exit_status = 128 + int(getattr(signal, signal_name))

    @property
    def by(self) -> str:
        """Who stopped it, for the one line a command prints: "the user" (Ctrl-C) or the signal."""
        return "the user" if self.signal_name == "SIGINT" else self.signal_name


_HARD_STOPS: list[Callable[[], None]] = []
"""What a second signal does before the process exits at once: each executor's kill of its workers."""


@contextlib.contextmanager
def stop_on_signals():
    """While inside: the first SIGINT or SIGTERM raises :class:`SweepStopped` in the main thread; a second one, while
    that is being handled, kills the workers (:data:`_HARD_STOPS`) at once and lets the stop finish writing; a third
    exits there and then with 128 + the signal. After a stop both stay ignored: the process is returning its
    status, and a signal then (the rest of a double Ctrl-C) would kill it while Python shuts down, its status lost."""
    stopping = {"by": None, "count": 0}

    def handler(signum, frame):  # noqa: ARG001 - the signal module's signature
        if _CRITICAL["depth"] and stopping["count"] == 0:
            _CRITICAL["pending"] = signum  # raised where the section ends (:func:`_critical`)
            return
        stopping["count"] += 1
        if stopping["count"] == 2:
            for stop in list(_HARD_STOPS):
                with contextlib.suppress(Exception):
                    stop()
            return
        if stopping["count"] > 2:
            with contextlib.suppress(OSError):  # os.write: print() is not safe inside a handler
                os.write(1, f"stopped by {SweepStopped(stopping['by']).by} again: exited at once; results.json "
                            f"holds the episodes finished before\n".encode())
            os._exit(128 + signum)
        stopping["by"] = signal.Signals(signum).name
        raise SweepStopped(stopping["by"])

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    _CRITICAL["handler"] = handler
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old if stopping["by"] is None else signal.SIG_IGN)
        _CRITICAL["handler"] = None


_CRITICAL: dict = {"depth": 0, "pending": None, "handler": None}


@contextlib.contextmanager
def _critical():
    """A stop that comes in here is raised where it ends: a worker half started is not left outside the list of
    those :meth:`LocalExecutor.close` kills (Python runs a handler in the main thread, whichever thread the
    kernel gave the signal to, so blocking it in this thread alone is not enough)."""
    _CRITICAL["depth"] += 1
    try:
        yield
    finally:
        _CRITICAL["depth"] -= 1
        pending, handler = _CRITICAL["pending"], _CRITICAL["handler"]
        if not _CRITICAL["depth"] and pending is not None:
            _CRITICAL["pending"] = None
            if handler is not None:
                handler(pending, None)


@dataclass(frozen=True)
class Outcome:
    """One job's end: ``index`` into the jobs given to ``map``; ``result`` (None on failure) or ``error`` (one line)."""

    index: int
    result: Any = None
    error: str | None = None


class Executor(Protocol):
    """Runs jobs: :meth:`map` yields an :class:`Outcome` per job, in the order they finish (and may yield None
    while it waits, so that the progress can say the time); :meth:`close` stops every job still running, at once
    (the sweep calls it on a stop and at the end). ``fn`` and the jobs pickle; equal jobs give equal results
    wherever they run."""

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any]) -> Iterator[Outcome | None]: ...

    def close(self) -> None: ...


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _die_with_parent() -> None:
    """Linux: this process gets SIGKILL when its parent dies (a parent killed with SIGKILL cannot stop it)."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _worker(conn, scratch: str) -> None:
    """A worker process: run ``(index, fn, job)`` requests until the pipe closes; reply ``(index, result, error)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a pending one is dropped with it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})  # blocked by the parent for the start
    _die_with_parent()
    tempfile.tempdir = scratch  # what a killed episode leaves, its parent removes
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        index, fn, job = request
        try:
            reply = (index, fn(job), None)
        except Exception as exc:  # noqa: BLE001 - an episode's failure is counted, the sweep goes on
            reply = (index, None, _one_line(exc))
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - a result that does not pickle
            conn.send((index, None, f"its result could not be sent back: {_one_line(exc)}"))


class LocalExecutor:
    """``jobs`` at once on this machine: in this process (``processes=False``, one at a time) or in ``jobs``
    spawned worker processes (fresh interpreters; the environment is this process's at :meth:`map`)."""

    def __init__(self, jobs: int = 1, *, processes: bool = True) -> None:
        if int(jobs) < 1:
            raise ValueError(f"--jobs: must be >= 1, got {jobs}")
        self.jobs = int(jobs)
        self.processes = bool(processes)
        self._workers: list = []
        self._scratch: str | None = None

    def map(self, fn, jobs):
        if not self.processes:
            for i, job in enumerate(jobs):
                try:
                    yield Outcome(i, fn(job))
                except Exception as exc:  # noqa: BLE001 - counted, the sweep goes on
                    yield Outcome(i, None, _one_line(exc))
            return
        yield from self._map_in_workers(fn, list(jobs))

    def _start_worker(self):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        ours, theirs = ctx.Pipe()
        process = ctx.Process(target=_worker, args=(theirs, self._scratch), name="activemocap-episode")
        worker = {"process": process, "conn": ours, "job": None}
        # Blocked while it starts: here a stop waits until the worker is on the list it kills; there (the mask is
        # inherited) a Ctrl-C stays pending until the worker ignores it, instead of a traceback from its start-up.
        with _critical():
            blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                process.start()
                self._workers.append(worker)
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
                theirs.close()
        return worker

    def _map_in_workers(self, fn, jobs):
        from multiprocessing.connection import wait

        if not jobs:
            return
        self._scratch = self._scratch or tempfile.mkdtemp(prefix="activemocap-sweep-")
        if self.close not in _HARD_STOPS:
            _HARD_STOPS.append(self.close)
        pending = list(range(len(jobs)))[::-1]
        left = len(jobs)

        def give(worker) -> None:
            if pending:
                worker["job"] = pending.pop()
                worker["conn"].send((worker["job"], fn, jobs[worker["job"]]))

        for _ in range(min(self.jobs, len(jobs))):
            give(self._start_worker())
        while left:
            busy = [w for w in self._workers if w["job"] is not None]
            ready = wait([w["conn"] for w in busy] + [w["process"].sentinel for w in busy], timeout=0.5)
            if not ready:
                yield None  # a tick: the caller's progress may say the time
                continue
            for w in busy:
                died = w["process"].sentinel in ready
                if w["conn"] in ready:
                    try:
                        index, result, error = w["conn"].recv()
                    except (EOFError, OSError):
                        died = True  # its pipe closed with it: the same as its sentinel (which may come later)
                    else:
                        w["job"] = None
                        left -= 1
                        if not died:
                            give(w)
                        yield Outcome(index, result, error)
                        if not died:
                            continue
                if died:
                    w["process"].join(1.0)  # its sentinel fired: it has ended, its status is about to be known
                    index, code = w["job"], w["process"].exitcode
                    self._workers.remove(w)
                    w["conn"].close()
                    if pending:
                        give(self._start_worker())
                    if index is None:
                        continue  # it had answered its job before it ended
                    if code in (-signal.SIGINT, -signal.SIGTERM):
                        time.sleep(0.2)  # the group's signal reaches this process's handler too: a stop, not a failure
                    w["job"] = None
                    left -= 1
                    yield Outcome(index, None, f"its worker process died (exit status {code})")
        self._stop_workers()

    def _stop_workers(self) -> None:
        for w in self._workers:
            with contextlib.suppress(OSError, ValueError):
                w["conn"].send(None)
        for w in self._workers:
            w["process"].join(2.0)
        self._kill_workers()

    def _kill_workers(self) -> None:
        for w in self._workers:
            if w["process"].is_alive():
                with contextlib.suppress(OSError):
                    w["process"].kill()
        for w in self._workers:
            w["process"].join(2.0)
            with contextlib.suppress(OSError):
                w["conn"].close()
        self._workers = []

    def close(self) -> None:
        """Kill the workers (an episode still running is lost), stop the resource tracker, remove their scratch."""
        self._kill_workers()
        if self.close in _HARD_STOPS:
            _HARD_STOPS.remove(self.close)
        if self.processes:
            _stop_resource_tracker()
        if self._scratch is not None:
            import shutil

            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None


def _stop_resource_tracker(wait_s: float = 1.0) -> None:
    """End multiprocessing's resource tracker (else it outlives a killed parent while a child holds its pipe): close
    its pipe, wait ``wait_s`` for it to exit, then kill it (its own ``_stop`` waits for ever)."""
    from multiprocessing import resource_tracker

    tracker = getattr(resource_tracker, "_resource_tracker", None)
    fd, pid = getattr(tracker, "_fd", None), getattr(tracker, "_pid", None)
    if fd is None or pid is None:
        return
    tracker._fd = tracker._pid = None  # the next spawn starts a new one
    with contextlib.suppress(OSError):
        os.close(fd)
    deadline = time.monotonic() + wait_s
    try:
        while os.waitpid(pid, os.WNOHANG) == (0, 0):
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                return
            time.sleep(0.02)
    except (ChildProcessError, ProcessLookupError):
        pass


# --- resuming -------------------------------------------------------------------------------------

def content_hash(*parts) -> str:
    """A short sha256 over ``parts`` (bytes, or anything JSON writes with sorted keys)."""
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, (bytes, bytearray, memoryview)):
            digest.update(bytes(part))
        else:
            digest.update(json.dumps(part, sort_keys=True, default=repr).encode())
        digest.update(b"\0")
    return digest.hexdigest()[:16]


def clip_hash(joints_m, times_s) -> str:
    """The content of a loaded clip: its joints (T, 15, 3) and times (T,), as float64 bytes."""
    import numpy as np

    return content_hash(np.ascontiguousarray(joints_m, dtype=float).tobytes(), np.ascontiguousarray(times_s, dtype=float).tobytes())


def episode_key(clip: str, policy: str, seed: int, config: str, drones: int = 1) -> str:
    """An episode's identity for ``--resume``: the clip's content hash, the policy, the seed, the team size and the
    hash of the effective config (every setting the episode reads); equal keys give equal results."""
    return content_hash({"clip": clip, "policy": policy, "seed": int(seed), "drones": int(drones), "config": config})


def finished_episodes(out_dir) -> dict[str, dict]:
    """{key: episode document} of the episodes a results.json in ``out_dir`` holds (none without one).
    A results.json that does not parse, or one of another experiment, is an error naming it."""
    path = Path(out_dir) / "results.json"
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
        return {e["key"]: e for e in doc.get("episodes", []) if isinstance(e, dict) and "key" in e}
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise ValueError(f"--resume: {path} cannot be read: {exc}") from None


# --- the sweep ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Planned:
    """One planned episode: its ``key`` (:func:`episode_key`), a ``label`` for messages and the executor's ``job``."""

    key: str
    label: str
    job: Any


@dataclass
class SweepState:
    """What a sweep has: ``results[i]`` the record of planned episode i (None while missing), ``docs[i]`` its
    results.json document, ``failures`` {i: error}, ``resumed`` the indices taken from an earlier run."""

    planned: list[Planned]
    results: list = field(default_factory=list)
    docs: list = field(default_factory=list)
    failures: dict[int, str] = field(default_factory=dict)
    resumed: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.results = self.results or [None] * len(self.planned)
        self.docs = self.docs or [None] * len(self.planned)

    @property
    def done(self) -> int:
        return sum(r is not None for r in self.results)

    @property
    def complete(self) -> bool:
        return self.done == len(self.planned)

    def finished(self) -> list:
        """The finished records, in the planned order."""
        return [r for r in self.results if r is not None]

    def finished_docs(self) -> list[dict]:
        return [d for d in self.docs if d is not None]

    def failure_docs(self) -> list[dict]:
        return [{"episode": self.planned[i].label, "key": self.planned[i].key, "error": e} for i, e in sorted(self.failures.items())]

    def completeness(self) -> dict:
        """What results.json says about it: ``complete``, episodes finished of planned, failed."""
        return {"complete": self.complete, "episodes_finished": self.done, "episodes_planned": len(self.planned),
                "episodes_failed": len(self.failures), "episodes_resumed": len(self.resumed)}


def run_sweep(planned: Sequence[Planned], fn, executor: Executor, *, to_doc, from_doc, on_change=None,
              resume: dict[str, dict] | None = None, progress: "SweepProgress | None" = None) -> SweepState:
    """Run the planned episodes that ``resume`` (``{key: document}``) does not hold on ``executor``.

    ``to_doc(record, key)``: an episode's results.json document; ``from_doc(doc)``: its record again;
    ``on_change(state)``: before the first episode and after every finished or failed one (write the outputs there). A
    :class:`SweepStopped` closes the executor and goes up, the state so far in its ``state``.
    """
    state = SweepState(list(planned))
    for i, p in enumerate(state.planned):
        doc = (resume or {}).get(p.key)
        if doc is not None:
            state.results[i], state.docs[i] = from_doc(doc), doc
            state.resumed.append(i)
    todo = [i for i, r in enumerate(state.results) if r is None]
    if progress is not None:
        progress.start(len(state.planned), state.done)
    try:
        if on_change is not None:
            on_change(state)  # the plan on disk from the start: a run killed before its first episode says so
        for outcome in executor.map(fn, [state.planned[i].job for i in todo]):
            if outcome is None:
                if progress is not None:
                    progress.tick()
                continue
            i = todo[outcome.index]
            if outcome.error is None:
                state.results[i] = outcome.result
                state.docs[i] = to_doc(outcome.result, state.planned[i].key)
            else:
                state.failures[i] = outcome.error
            if on_change is not None:
                on_change(state)
            if progress is not None:
                progress.finished(state.planned[i].label, failed=outcome.error is not None)
    except SweepStopped as stop:
        stop.state = state
        raise
    finally:
        executor.close()
        if progress is not None:
            progress.close()
    return state


class SweepProgress:
    """Episodes done of the total, failures, elapsed and the estimated time left (from this run's episodes),
    over :class:`core.progress.Progress` (a bar on a terminal, else a log line every 10 s). ``enabled=False``: silent."""

    def __init__(self, what: str, *, enabled: bool = True, bar: bool | None = None, file=None, now=time.monotonic):
        self.what = what
        self.enabled = enabled
        self._bar, self._file, self.now = bar, file, now
        self._progress = None
        self.failed = 0
        self.last = ""

    def start(self, total: int, already: int = 0) -> None:
        self.total, self.already, self.done = int(total), int(already), int(already)
        self.start_s = self.now()
        if self.enabled:
            from core.progress import Progress

            self._progress = Progress(self.total, counted=f"{self.what} episodes", unit="episode", bar=self._bar,
                                      file=self._file, now=self.now)
            self._update()

    def status(self) -> str:
        """"2 failed, about 3 min left" (what the count and the elapsed time do not say)."""
        parts = [f"{self.failed} failed"] if self.failed else []
        ran = self.done - self.already + self.failed
        left = self.total - self.done - self.failed
        if ran and left > 0:
            parts.append(f"about {_duration((self.now() - self.start_s) / ran * left)} left")
        if self.last:
            parts.append(f"last {self.last}")
        return ", ".join(parts) or "running"

    def finished(self, label: str, failed: bool = False) -> None:
        self.failed += int(failed)
        self.done += int(not failed)
        self.last = label + (" failed" if failed else "")
        self._update()

    def tick(self) -> None:
        self._update()

    def _update(self) -> None:
        if self._progress is not None:
            self._progress.update(self.done, self.status())

    def close(self) -> None:
        if self._progress is not None:
            self._progress.close()
            self._progress = None


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def stopped_line(stop: SweepStopped, state: SweepState | None, written: Sequence = ()) -> str:
    """The one line a stopped eval prints: who stopped it, the episodes kept of those planned, what it wrote."""
    line = f"stopped by {stop.by}"
    if state is not None:
        line += f" after {state.done} of {len(state.planned)} episodes"
    if written:
        line += "; wrote " + ", ".join(str(p) for p in written)
    return line
