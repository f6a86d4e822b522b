"""Size of a flight recording per minute, and the hour-long extrapolation; prints JSON.

    python benchmarks/recording_size.py FLIGHT.mcap

The MCAP's chunk index gives each chunk's compressed size and time span; the rate is taken over
the chunks of the capture (from the first to the last fused pose, when there are any), where every
stream runs at its steady rate, and an hour is that rate times 60 (the streams are constant-rate
and each chunk is compressed alone, so the size grows linearly; the summary and index at the end
add a few kB). Uncompressed bytes per topic show where the size goes.
"""

from __future__ import annotations

import argparse
import json
import os
from collections import Counter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording")
    args = parser.parse_args()
    from mcap.reader import make_reader

    raw: Counter[str] = Counter()
    fused_times = []
    with open(args.recording, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for _, channel, message in reader.iter_messages():
            raw[channel.topic] += len(message.data)
            if channel.topic.endswith("/fused_pose"):
                fused_times.append(message.log_time)
    stats = summary.statistics
    start, end = (min(fused_times), max(fused_times)) if len(fused_times) > 1 else (stats.message_start_time, stats.message_end_time)
    chunks = [c for c in summary.chunk_indexes if c.message_start_time >= start and c.message_end_time <= end]
    if len(chunks) >= 2:
        span_ns = max(c.message_end_time for c in chunks) - min(c.message_start_time for c in chunks)
        steady = sum(c.compressed_size for c in chunks) / (span_ns / 60e9)
    else:  # too short for whole chunks inside the capture: the whole file's rate
        span_ns = stats.message_end_time - stats.message_start_time
        steady = os.path.getsize(args.recording) / (span_ns / 60e9)
    total_minutes = (stats.message_end_time - stats.message_start_time) / 60e9
    print(json.dumps({
        "file": args.recording,
        "file_mb": os.path.getsize(args.recording) / 2**20,
        "minutes_recorded": total_minutes,
        "messages": stats.message_count,
        "chunks": len(summary.chunk_indexes),
        "chunks_in_capture": len(chunks),
        "capture_mb_per_minute": steady / 2**20,
        "hour_mb_extrapolated": 60 * steady / 2**20,
        "whole_file_mb_per_minute": os.path.getsize(args.recording) / 2**20 / total_minutes if total_minutes > 0 else None,
        "uncompressed_mb_by_topic": {k: v / 2**20 for k, v in raw.most_common()},
    }, indent=2))


if __name__ == "__main__":
    main()
