"""Recording a flight to MCAP (Foxglove, ``mcap`` readers): a pure core under a thin Zenoh layer.

* :mod:`service.recording.schema`: the JSON schema of every message, generated from the classes in
  :mod:`core.messages` (their dataclass fields, types and array shapes), in one place.
* :mod:`service.recording.wellknown`: the Foxglove well-known messages derived from ours (transforms,
  poses, scene updates, image annotations, camera calibration), for Foxglove's panels.
* :mod:`service.recording.mcap_file`: :class:`McapRecorder`, messages -> MCAP records on a file;
  :class:`BackgroundRecorder`, the same in a writer thread (the daemon's loop only enqueues).
* :mod:`service.recording.zenoh_recorder`: subscribe to ``{prefix}/**`` and feed a recorder.

docs/viewer.md describes the channels.
"""
