"""core/progress.py: a long command's progress, a bar on a terminal, log lines elsewhere; the daemon's, the team's from
its messages and the sim's."""

from __future__ import annotations

import asyncio
import io
import logging
import time
from types import SimpleNamespace

import pytest

from core.progress import Progress
from service.daemon.progress import watch


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_without_a_terminal_a_line_every_10_s_while_it_changes_and_every_60_s_while_it_does_not(caplog):
    clock = _Clock()
    progress = Progress(120, file=io.StringIO(), now=clock)
    assert not progress.bar
    caplog.set_level(logging.INFO, logger="activemocap.progress")
    for t, frames, state in [(1, 0, "taking_off"), (9.9, 0, "to_start"), (10.0, 0, "calibrating"), (15, 3, "capturing"),
                             (20, 30, "capturing"), (31, 30, "capturing"), (79.9, 30, "capturing"), (80, 30, "capturing")]:
        clock.t = t
        progress.update(frames, state)
    lines = [r.getMessage() for r in caplog.records if r.name == "activemocap.progress"]
    assert lines == ["progress: calibrating, 0 of 120 frames captured, 10 s in",
                     "progress: capturing, 30 of 120 frames captured, 20 s in",
                     "progress: capturing, 30 of 120 frames captured, 80 s in"]


def test_on_a_terminal_a_bar_with_the_state_and_the_frames_and_whole_log_lines_above_it():
    term = _Terminal()
    handler = logging.StreamHandler(term)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with Progress(120, file=term) as progress:
            assert progress.bar
            progress.update(45, "capturing")
            logging.getLogger("activemocap.daemon").warning("a log line")
            progress.update(46, "capturing")
        assert "emit" not in vars(handler)  # the handler is itself again
    finally:
        root.removeHandler(handler)
    text = term.getvalue()
    assert "capturing: 45/120 frames" in text and "capturing: 46/120 frames" in text
    assert "\na log line\n" in text.replace("\r", "\n")


def test_watch_reports_the_daemons_state_and_frames():
    seen = []
    progress = SimpleNamespace(update=lambda done, status: seen.append((done, status)))
    daemon = SimpleNamespace(frames_captured=0, mission=SimpleNamespace(state=SimpleNamespace(value="capturing")))

    async def main():
        task = asyncio.create_task(watch(daemon, progress, poll_s=0.01))
        await asyncio.sleep(0.05)
        daemon.frames_captured = 7
        await asyncio.sleep(0.05)
        task.cancel()

    asyncio.run(main())
    assert seen[0] == (0, "capturing") and seen[-1] == (7, "capturing")


@pytest.mark.network
def test_the_team_demo_reads_each_members_state_and_frames_from_its_messages(tcp_port):
    """demo --drones N: the daemons fly in other processes; the parent reads their mission and health messages."""
    from activemocap.team_demo import TeamWatch
    from core.messages import HealthMsg, Keys, MissionMsg
    from core.zenoh_io import Publisher, close_quietly, open_session

    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    router = open_session(listen=[endpoint], mode="router")
    seen = []
    members = [SimpleNamespace(id="drone1", prefix="activemocap/drone1"), SimpleNamespace(id="drone2", prefix="activemocap/drone2")]
    progress = SimpleNamespace(update=lambda done, status: seen.append((done, status)), close=lambda: None)
    team = TeamWatch(endpoint, members, progress, frames_each=120)
    pubs = []
    try:
        pubs = [Publisher(router, Keys(m.prefix).mission) for m in members] + [Publisher(router, Keys("activemocap/drone1").health)]
        want = (12, "drone1 capturing 12/120, drone2 calibrating 0/120")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and (not seen or seen[-1] != want):
            pubs[0].publish(MissionMsg(timestamp_s=1.0, state="capturing"))
            pubs[1].publish(MissionMsg(timestamp_s=1.0, state="calibrating"))
            pubs[2].publish(HealthMsg(timestamp_s=1.0, source="daemon", counters={"frames.captured": 12}))
            time.sleep(0.1)
            team.report()
        assert seen[-1] == want, seen[-3:]
    finally:
        team.close()
        close_quietly(*pubs, router)


def test_a_progress_line_says_what_it_counts(caplog):
    clock = _Clock()
    progress = Progress(0, counted="frames published", file=io.StringIO(), now=clock)
    caplog.set_level(logging.INFO, logger="activemocap.progress")
    clock.t = 10.0
    progress.update(50, "subject moving, daemon capturing")
    assert [r.getMessage() for r in caplog.records if r.name == "activemocap.progress"] == [
        "progress: subject moving, daemon capturing, 50 frames published, 10 s in"]


def _bridge(frames: int, moving: bool, state: str | None, follows: bool = True):
    return SimpleNamespace(counters=SimpleNamespace(frames=frames), motion_started_s=3.0 if moving else None,
                           mission=SimpleNamespace(state=state) if follows else None)


def test_the_sim_says_whether_the_subject_moves_and_what_each_daemon_said():
    from sim_bridge.cli import progress_status

    assert progress_status([_bridge(0, False, None)], ["drone1"]) == "subject still, daemon not heard yet"
    assert progress_status([_bridge(9, True, "capturing")], ["drone1"]) == "subject moving, daemon capturing"
    assert progress_status([_bridge(9, True, None, follows=False)], ["drone1"]) == "subject moving"
    two = [_bridge(4, False, "capturing"), _bridge(4, False, "calibrating")]
    assert progress_status(two, ["drone1", "drone2"]) == "subject still; drone1 capturing, drone2 calibrating"


def test_the_sim_reports_the_frames_all_its_bridges_published():
    from sim_bridge.cli import _watch

    seen = []
    progress = SimpleNamespace(update=lambda done, status: seen.append((done, status)))
    bridges = [_bridge(3, True, "capturing"), _bridge(4, True, "capturing")]

    async def main():
        task = asyncio.create_task(_watch(bridges, ["drone1", "drone2"], progress, poll_s=0.01))
        await asyncio.sleep(0.05)
        bridges[1].counters.frames = 5
        await asyncio.sleep(0.05)
        task.cancel()

    asyncio.run(main())
    assert seen[0] == (7, "subject moving; drone1 capturing, drone2 capturing") and seen[-1][0] == 8


def test_the_detector_reports_frames_received_people_found_and_observations_published():
    from perception.cli import _watch, describe_counts

    counters = {"frame.received": 12, "frame.processed": 10, "frame.no_person": 3, "observation.published": 10}
    assert describe_counts(counters) == ("12 frames received, 10 processed, a person found in 7, "
                                         "10 observations published")
    seen = []
    progress = SimpleNamespace(update=lambda done, status: seen.append((done, status)))
    node = SimpleNamespace(counters=lambda: dict(counters))

    async def main():
        task = asyncio.create_task(_watch(node, progress, poll_s=0.01))
        await asyncio.sleep(0.03)
        counters.update({"frame.received": 13, "frame.processed": 11, "observation.published": 11})
        await asyncio.sleep(0.03)
        task.cancel()

    asyncio.run(main())
    assert seen[0] == (10, "12 frames received, a person in 7 of 10")
    assert seen[-1] == (11, "13 frames received, a person in 8 of 11")


def test_record_reports_the_samples_and_keys_until_its_duration_or_a_stop():
    import threading

    from activemocap.record_cli import record_until

    seen, counts = [], iter([(0, 0), (5, 1), (9, 3)] + [(9, 3)] * 100)
    progress = SimpleNamespace(update=lambda done, status: seen.append((done, status)))
    started = time.monotonic()
    record_until(threading.Event(), 0.1, lambda: next(counts), progress, poll_s=0.02)
    assert 0.1 <= time.monotonic() - started < 1.0
    assert seen[:3] == [(0, "0 keys heard"), (5, "1 key heard"), (9, "3 keys heard")]
    stop = threading.Event()
    stop.set()
    seen.clear()
    record_until(stop, float("inf"), lambda: (1, 1), progress, poll_s=0.02)  # a stop ends it at once
    assert seen == []
