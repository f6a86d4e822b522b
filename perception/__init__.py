"""The detector node: camera frames in, 15-joint observations out (docs/perception.md).

* ``backend``: the backend interface (:class:`~perception.backend.PoseEstimate`, ``create_backend``).
* ``joint_maps``: one table per backend from its joints to the project's 15.
* ``mediapipe_backend``, ``onnx_backend`` (with ``decoding`` and ``crop``): the backends.
* ``lift``: the 3D lift sent with each observation.
* ``detector``: FrameMsg -> ObservationMsg, no I/O; ``node``: the Zenoh loop; ``ros2``: ROS 2 frames.
* ``cli``: ``activemocap detect`` (also ``python -m perception detect``).
"""
