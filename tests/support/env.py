"""The repository's paths, the shared data beside it, and free loopback ports."""

from __future__ import annotations

import socket
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_DIR = (REPO_ROOT / ".." / "shared").resolve()
SHARED_DATA = SHARED_DIR / "data"
CMU_DIR = SHARED_DATA / "cmu"
PX4_SIH_DIR = SHARED_DATA / "px4_sih"


def free_udp_port() -> int:
    """A currently free UDP port on 127.0.0.1 (never PX4's default offboard port)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in (14540, 14550):
            return port


def free_tcp_port() -> int:
    """A currently free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
