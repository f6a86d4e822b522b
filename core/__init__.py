"""The core every layer may import: the skeleton, the camera model, the observation type, the message
schemas and their Zenoh transport, and the user-facing argument errors (docs/architecture.md).

* ``skeleton``: the 15 joints, their bones and names.
* ``camera``: intrinsics, camera poses, projection, look-at.
* ``observation``: one camera's 2D/3D detection of the subject (:class:`~core.observation.Observation`).
* ``messages``: the Zenoh message schemas and key names (docs/messages.md).
* ``zenoh_io``: sessions, publishers and mailboxes over Zenoh.
* ``arguments``: :class:`~core.arguments.CliError` and the checks of a command's arguments.

The core imports nothing of the project but :mod:`config`.
"""
