"""Frame-to-setpoint latency of a flight, from what the daemon's units recorded.

Pure functions of the streamer's sent setpoints and the hand-off's and intake's time stamps, so the
daemon, the benchmarks and the tests read the same figures.
"""

from __future__ import annotations

import numpy as np

STAGES = ("wait", "handover", "compute", "send", "total")


def _first_sent_s(sent) -> dict[int, float]:
    first: dict[int, float] = {}
    for s in sent:
        first.setdefault(s.command_id, s.time_s)
    return first


def frame_to_setpoint_s(sent, command_frames: dict[int, int], frame_received_s: dict[int, float]) -> np.ndarray:
    """Per commanded frame: seconds from the observation's arrival to the first setpoint sent for its command."""
    first = _first_sent_s(sent)
    out = [first[cid] - frame_received_s[fid] for cid, fid in command_frames.items() if cid in first and fid in frame_received_s]
    return np.asarray(out, dtype=float)


def breakdown_s(sent, command_frames: dict[int, int], frame_received_s: dict[int, float],
                frame_planner_s: dict[int, tuple[float, float, float]]) -> dict[str, np.ndarray]:
    """Per commanded frame, seconds: ``wait`` (arrival -> handed to the planner: the newest-frame
    mailbox, a busy worker), ``handover`` (the worker round trip minus its compute: pickling, IPC,
    scheduling), ``compute`` (the pipeline in the worker), ``send`` (decision back -> first setpoint
    sent) and ``total`` (= :func:`frame_to_setpoint_s`). ``frame_planner_s[frame]``: (handed, back, compute)."""
    first = _first_sent_s(sent)
    rows = []
    for cid, fid in command_frames.items():
        if cid in first and fid in frame_received_s and fid in frame_planner_s:
            received, (handed, back, compute) = frame_received_s[fid], frame_planner_s[fid]
            rows.append((handed - received, back - handed - compute, compute, first[cid] - back, first[cid] - received))
    arr = np.asarray(rows, dtype=float).reshape(-1, len(STAGES))
    return dict(zip(STAGES, arr.T))
