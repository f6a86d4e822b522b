"""The one error type of the motion sources."""

from __future__ import annotations


class MotionError(ValueError):
    """A motion spec, file or parameter that cannot be turned into a clip; the message names the file/line or field."""
