"""Writing result files atomically, so that a reader never sees half a file, and reading JSON ones back.

In the core so that every layer's command (``sim`` in the stand-ins as much as ``flightmodel fit`` in
the product) writes its ``--json``/``--out`` files the same way; ``flightmodel.params`` re-exports it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file in the same folder and an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results and parameters are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_json_file(path: Path, error: type[Exception], missing: str, unreadable: str):
    """The JSON document in ``path``; ``error(f"{path}: {missing}")`` when there is no such file and
    ``error(f"{path}: {unreadable}: <why>")`` when it cannot be read or parsed (the callers' files validate the rest)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: {unreadable}: {exc}") from None


__all__ = ["atomic_write_text", "read_json_file"]
