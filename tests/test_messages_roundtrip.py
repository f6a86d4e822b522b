"""Every message survives encode -> decode exactly, and every malformed field is named in a MessageError."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.camera import Intrinsics, camera_looking_at
from core.messages import (
    MAX_IMAGE_BYTES,
    MAX_JSON_BYTES,
    MESSAGE_TYPES,
    FrameMsg,
    FusedPoseMsg,
    GroundTruthMsg,
    HealthMsg,
    Keys,
    MessageError,
    MissionMsg,
    ObservationMsg,
    PlanMsg,
    SceneMsg,
    TeamPlanMsg,
    VehicleMsg,
    WindowMsg,
    decode_any,
)
from core.observation import Observation

JPEG = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4
PNG = b"\x89PNG\r\n\x1a\n" + b"\x00" * 100


def _camera():
    return camera_looking_at([1.0, -7.0, -2.5], [0.0, 0.0, -1.0])


def _observation(rng) -> ObservationMsg:
    return ObservationMsg(
        frame_id=42,
        timestamp_s=1234.56789,
        keypoints_px=rng.uniform(0, 1000, (15, 2)),
        confidence=rng.uniform(0, 1, 15),
        lift_m=rng.normal(0, 0.5, (15, 3)),
        lift_confidence=np.ones(15),
        intrinsics=Intrinsics(640, 480, 400.0, 321.5, 239.25),
        camera=_camera(),
        source="test",
    )


def _all_messages(rng):
    cam = _camera()
    return [
        _observation(rng),
        ObservationMsg(0, 0.0, np.zeros((15, 2)), np.zeros(15), np.zeros((15, 3)), np.zeros(15)),
        GroundTruthMsg(7, 3.2, rng.normal(size=(15, 3)), cam, np.array([1.0, 2.0, -3.0]), 0.5, -0.2, -4.0, "sim"),
        FrameMsg(3, 1.0, "jpeg", 640, 480, JPEG, Intrinsics(640, 480, 500.0), cam, "render"),
        FrameMsg(4, 1.2, "png", 32, 16, PNG),
        FusedPoseMsg(9, 5.0, rng.normal(size=(15, 3))),
        PlanMsg(9, 5.0, ["a", "b", "c"], rng.normal(size=(3, 4, 3)), np.array([0.3, 1e6, 0.0]),
                np.array([True, True, False]), 1, "active"),
        PlanMsg(9, 5.0, [], np.zeros((0, 3, 3)), [], [], -1, "active"),
        WindowMsg(9, 5.0, np.array([4.6, 4.8, 5.0, 5.2]), rng.normal(size=(4, 15, 3)), 2, [1.0, -0.5, 0.0], 0.3),
        VehicleMsg(2.0, [1.0, 2.0, -5.0], [0.1, -0.2, 0.0], -1.0, "OFFBOARD", True),
        MissionMsg(2.0, "capture", "calibrate", "bone lengths estimated"),
        HealthMsg(2.0, "daemon", {"observation.dropped": 3, "observation.malformed": 0}),
        TeamPlanMsg("drone2", 5.0, [1.0, 2.0, -3.0], [0.5, 0.0, -0.1], [5.2, 5.4, 5.6], rng.normal(size=(3, 3))),
        TeamPlanMsg("drone_3-b", 5.0, [1.0, 2.0, -3.0], [0.0, 0.0, 0.0], [], np.zeros((0, 3))),
        SceneMsg(1.0, [[9.0, 3.0, 0.3, 8.0]], [[0.0, 20.0, 10.0, 4.0, 0.3, 6.0]],
                 [[-10.0, -10.0], [-6.0, -10.0], [-8.0, -6.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], (3, 4),
                 -0.5, "daemon"),
        SceneMsg(0.0, np.zeros((0, 4)), np.zeros((0, 6)), np.zeros((0, 2)), ()),
    ]


def _fields_equal(a, b) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.size == 0:  # an empty (0, N, 3) list cannot carry N: it decodes as (0, 0, 3)
                assert y.size == 0 and x.dtype == y.dtype, name
            else:
                assert x.dtype == y.dtype and np.array_equal(x, y), name
        elif hasattr(x, "position_m"):
            assert np.array_equal(x.position_m, y.position_m) and np.array_equal(x.rotation, y.rotation), name
        else:
            assert x == y, name


def test_every_message_round_trips_exactly():
    rng = np.random.default_rng(0)
    seen = set()
    for msg in _all_messages(rng):
        payload, attachment = msg.to_sample()
        back = type(msg).from_sample(payload, attachment)
        _fields_equal(msg, back)
        _fields_equal(msg, decode_any(payload, attachment))
        seen.add(msg.SCHEMA)
    assert seen == set(MESSAGE_TYPES)


def test_json_envelope_and_readonly_arrays():
    msg = _observation(np.random.default_rng(1))
    obj = json.loads(msg.encode())
    assert list(obj)[:2] == ["schema", "version"]
    assert obj["schema"] == "activemocap.observation" and obj["version"] == ObservationMsg.VERSION
    assert np.array(obj["keypoints_px"]).shape == (15, 2)
    with pytest.raises(ValueError):
        msg.keypoints_px[0, 0] = 1.0
    frame = FrameMsg(3, 1.0, "jpeg", 640, 480, JPEG)
    payload, attachment = frame.to_sample()
    assert payload == JPEG
    assert json.loads(attachment)["schema"] == "activemocap.frame"


def test_observation_conversion_round_trip():
    msg = _observation(np.random.default_rng(2))
    obs = msg.to_observation()
    assert isinstance(obs, Observation) and obs.frame_id == 42 and obs.timestamp_s == msg.timestamp_s
    back = ObservationMsg.from_observation(obs, source="test")
    _fields_equal(msg, back)
    other = camera_looking_at([5.0, 5.0, -3.0], [0.0, 0.0, 0.0])
    assert np.array_equal(msg.to_observation(camera=other).camera.position_m, other.position_m)
    no_camera = ObservationMsg.from_observation(obs, include_camera=False)
    assert ObservationMsg.decode(no_camera.encode()).camera is None
    with pytest.raises(MessageError, match="camera"):
        no_camera.to_observation()


def _mutate(msg, path, value) -> bytes:
    obj = json.loads(msg.encode())
    node = obj
    for part in path[:-1]:
        node = node[part]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return json.dumps(obj).encode()


_DELETE = object()


@pytest.mark.parametrize(
    "path, value, named",
    [
        (("schema",), "activemocap.plan", "schema"),
        (("version",), 2, "version"),
        (("version",), True, "version"),
        (("frame_id",), -1, "frame_id"),
        (("frame_id",), 1.5, "frame_id"),
        (("frame_id",), True, "frame_id"),
        (("timestamp_s",), "now", "timestamp_s"),
        (("keypoints_px",), [[0.0, 0.0]] * 14, "keypoints_px"),
        (("keypoints_px",), [[0.0, 0.0, 0.0]] * 15, "keypoints_px"),
        (("keypoints_px", 3), [0.0, "1"], "keypoints_px"),
        (("keypoints_px", 3), [0.0, None], "keypoints_px"),
        (("keypoints_px", 3), [0.0, [1.0]], "keypoints_px"),
        (("keypoints_px", 3), [0.0, True], "keypoints_px"),
        (("keypoints_px",), "abc", "keypoints_px"),
        (("confidence", 0), 1.5, "confidence"),
        (("confidence", 0), -0.1, "confidence"),
        (("lift_m",), [[0.0, 0.0, 0.0]] * 15 + [[1.0, 1.0, 1.0]], "lift_m"),
        (("lift_confidence",), [1.0] * 16, "lift_confidence"),
        (("intrinsics", "focal_px"), -5.0, "intrinsics.focal_px"),
        (("intrinsics", "width_px"), 0, "intrinsics.width_px"),
        (("intrinsics", "cx_px"), _DELETE, "intrinsics"),
        (("intrinsics",), None, "intrinsics"),
        (("camera", "R_world_from_camera"), [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "camera.R_world_from_camera"),
        (("camera", "R_world_from_camera"), [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "camera.R_world_from_camera"),
        (("camera", "position_m"), [0, 0], "camera.position_m"),
        (("camera", "extra"), 1, "camera"),
        (("camera",), [1, 2, 3], "camera"),
        (("source",), 5, "source"),
        (("source",), "x" * 300, "source"),
        (("keypoints_px",), _DELETE, "keypoints_px"),
        (("unexpected",), 1, "unexpected"),
    ],
)
def test_malformed_observation_fields_are_named(path, value, named):
    msg = _observation(np.random.default_rng(3))
    with pytest.raises(MessageError) as info:
        ObservationMsg.decode(_mutate(msg, path, value))
    assert named in str(info.value)
    assert str(info.value).startswith("activemocap.observation")


@pytest.mark.parametrize(
    "data, named",
    [
        (b"", "not valid JSON"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
        (b'{"schema": "activemocap.observation", "version": 1, "frame_id": NaN}', "not valid JSON"),
        (b'{"schema": "activemocap.observation", "version": 1, "frame_id": Infinity}', "not valid JSON"),
        (b"[" * 100000 + b"]" * 100000, "not valid JSON"),
        (b'{"a": ' + b"9" * 5000 + b"}", "not valid JSON"),
        (b" " * (MAX_JSON_BYTES + 1), "limit"),
        (b"{}", "schema"),
    ],
)
def test_malformed_envelopes(data, named):
    with pytest.raises(MessageError, match=named):
        ObservationMsg.decode(data)


def test_constructor_rejects_what_decode_would():
    with pytest.raises(MessageError, match="keypoints_px: contains NaN"):
        ObservationMsg(0, 0.0, np.full((15, 2), np.nan), np.ones(15), np.zeros((15, 3)), np.ones(15))
    with pytest.raises(MessageError, match="chosen_index"):
        PlanMsg(0, 0.0, ["a"], np.zeros((1, 2, 3)), [0.0], [False], 0, "active")
    with pytest.raises(MessageError, match="chosen_index"):
        PlanMsg(0, 0.0, ["a"], np.zeros((1, 2, 3)), [0.0], [True], 1, "active")
    with pytest.raises(MessageError, match="positions_m"):
        PlanMsg(0, 0.0, ["a", "b"], np.zeros((1, 2, 3)), [0.0, 0.0], [True, True], 0, "active")
    with pytest.raises(MessageError, match="uncertainty"):
        PlanMsg(0, 0.0, ["a"], np.zeros((1, 2, 3)), [np.inf], [True], 0, "active")
    with pytest.raises(MessageError, match="valid"):
        PlanMsg.decode(_mutate(PlanMsg(0, 0.0, ["a"], np.zeros((1, 2, 3)), [0.0], [True], 0, "p"), ("valid",), [1]))
    with pytest.raises(MessageError, match="armed"):
        VehicleMsg(0.0, [0, 0, 0], [0, 0, 0], 0.0, "HOLD", 1)
    with pytest.raises(MessageError, match="state"):
        MissionMsg(0.0, "")
    with pytest.raises(MessageError, match="counters"):
        HealthMsg(0.0, "daemon", {"x": -1})
    with pytest.raises(MessageError, match="counters"):
        HealthMsg.decode(_mutate(HealthMsg(0.0, "d", {"x": 1}), ("counters", "x"), 1.0))


def test_frame_errors():
    good = FrameMsg(3, 1.0, "jpeg", 640, 480, JPEG, Intrinsics(640, 480, 500.0))
    payload, attachment = good.to_sample()
    with pytest.raises(MessageError, match="attachment: missing"):
        FrameMsg.from_sample(payload, None)
    with pytest.raises(MessageError, match="image: empty"):
        FrameMsg.from_sample(b"", attachment)
    with pytest.raises(MessageError, match="jpeg signature"):
        FrameMsg.from_sample(PNG, attachment)
    with pytest.raises(MessageError, match="image: .* exceeds"):
        FrameMsg.from_sample(b"\xff\xd8\xff" + b"\x00" * MAX_IMAGE_BYTES, attachment)
    meta = json.loads(attachment)
    for field, value, named in [
        ("encoding", "gif", "encoding"),
        ("width_px", 641, "intrinsics: size"),
        ("intrinsics", None, "intrinsics"),
        ("schema", "activemocap.observation", "schema"),
        ("timestamp_s", None, "timestamp_s"),
    ]:
        bad = dict(meta, **{field: value})
        with pytest.raises(MessageError, match=named):
            FrameMsg.from_sample(payload, json.dumps(bad).encode())
    with pytest.raises(MessageError, match="attachment: not valid JSON"):
        FrameMsg.from_sample(payload, b"{")


def test_decode_any_rejects_unknown_schema():
    with pytest.raises(MessageError, match="unknown schema"):
        decode_any(b'{"schema": "nope", "version": 1}')
    with pytest.raises(MessageError, match="unknown schema"):
        decode_any(b'{"schema": "activemocap.frame", "version": 1}')


def test_keys():
    keys = Keys("lab/drone7")
    assert keys.observation == "lab/drone7/observation"
    assert keys.ground_truth == "lab/drone7/ground_truth"
    assert keys.frame == "lab/drone7/frame"
    assert keys.health == "lab/drone7/health"
    assert keys.all == "lab/drone7/**"
    assert Keys().plan == "activemocap/drone1/plan"
    for bad in ("", "/x", "x/", "a/*/b", "a/**"):
        with pytest.raises(ValueError, match="key_prefix"):
            Keys(bad)


def test_window_message_checks_its_frames():
    joints = np.zeros((3, 15, 3))
    with pytest.raises(MessageError, match="activemocap.window.joints_m"):
        WindowMsg(1, 1.0, [0.0, 0.2], joints, 1, [0.0, 0.0, 0.0], 0.0)
    with pytest.raises(MessageError, match="activemocap.window.current_index"):
        WindowMsg(1, 1.0, [0.0, 0.2, 0.4], joints, 3, [0.0, 0.0, 0.0], 0.0)
    with pytest.raises(MessageError, match="activemocap.window.times_s"):
        WindowMsg(1, 1.0, [], np.zeros((0, 15, 3)), 0, [0.0, 0.0, 0.0], 0.0)


def _team_plan(**changes) -> TeamPlanMsg:
    fields = dict(member_id="drone2", timestamp_s=10.0, position_m=[1.0, 2.0, -3.0], velocity_m_s=[0.5, 0.0, 0.0],
                  times_s=[10.2, 10.4], positions_m=[[1.1, 2.0, -3.0], [1.2, 2.0, -3.0]])
    fields.update(changes)
    return TeamPlanMsg(**fields)


@pytest.mark.parametrize(
    "changes, named",
    [
        ({"member_id": ""}, "member_id"),
        ({"member_id": "drone/2"}, "member_id"),
        ({"member_id": "a*"}, "member_id"),
        ({"member_id": 2}, "member_id"),
        ({"position_m": [1.0, 2.0]}, "position_m"),
        ({"velocity_m_s": [0.0, np.nan, 0.0]}, "velocity_m_s"),
        ({"times_s": [10.2, 10.4, 10.6]}, "positions_m"),
        ({"positions_m": [[1.0, 2.0], [1.0, 2.0]]}, "positions_m"),
        ({"positions_m": np.zeros((2, 3, 1))}, "positions_m"),
        ({"times_s": [10.4, 10.2]}, "times_s: must be strictly increasing"),
        ({"times_s": [10.2, 10.2]}, "times_s: must be strictly increasing"),
        ({"times_s": [9.9, 10.4]}, "times_s: must lie"),
        ({"times_s": [10.0, 10.4]}, "times_s: must lie"),
        ({"times_s": [10.2, 100.0]}, "times_s: must lie"),
        ({"times_s": [[10.2], [10.4]]}, "times_s"),
        ({"timestamp_s": np.inf}, "timestamp_s"),
    ],
)
def test_team_plan_rejects_bad_fields(changes, named):
    with pytest.raises(MessageError, match=named) as info:
        _team_plan(**changes)
    assert str(info.value).startswith("activemocap.team_plan")


@pytest.mark.parametrize(
    "path, value, named",
    [
        (("positions_m",), [[1.0, 2.0, -3.0]], "positions_m"),
        (("positions_m", 0), [1.0, "x", -3.0], "positions_m"),
        (("times_s",), [10.2, None], "times_s"),
        (("times_s",), [10.2] * 2000, "times_s: more than"),
        (("member_id",), None, "member_id"),
        (("velocity_m_s",), _DELETE, "velocity_m_s"),
        (("extra",), 1, "extra"),
    ],
)
def test_team_plan_decoder_names_the_field(path, value, named):
    with pytest.raises(MessageError, match=named):
        TeamPlanMsg.decode(_mutate(_team_plan(), path, value))


def test_team_plan_hold_and_keys():
    hold = TeamPlanMsg.decode(_team_plan(times_s=[], positions_m=[]).encode())
    assert hold.times_s.shape == (0,) and hold.positions_m.shape == (0, 3)
    keys = Keys("activemocap/drone1")
    assert keys.team_plan == "activemocap/drone1/team_plan"
    assert keys.member("drone2").team_plan == "activemocap/drone2/team_plan"
    assert Keys("drone1").member("drone3").prefix == "drone3"
    for bad in ("", "a/b", "*"):
        with pytest.raises(ValueError, match="team member id"):
            keys.member(bad)


def test_a_scene_message_carries_the_scene_and_names_what_is_wrong():
    from core.scene import Scene, procedural_scene

    street = procedural_scene("street", seed=1)
    scene = Scene(street.cylinders, street.boxes, ([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]],), ground_d_m=0.5)
    back = SceneMsg.decode(SceneMsg.from_scene(scene, 2.0, "daemon").encode()).to_scene()
    assert np.array_equal(back.cylinders, scene.cylinders) and np.array_equal(back.boxes, scene.boxes)
    assert len(back.no_fly) == 1 and np.array_equal(back.no_fly[0], scene.no_fly[0]) and back.ground_d_m == 0.5
    with pytest.raises(MessageError, match="activemocap.scene.no_fly_sizes: sum to 3, but there are 4 vertices"):
        SceneMsg(0.0, np.zeros((0, 4)), np.zeros((0, 6)), np.zeros((4, 2)), (3,))
    with pytest.raises(MessageError, match="no_fly_sizes\\[0\\]"):
        SceneMsg(0.0, np.zeros((0, 4)), np.zeros((0, 6)), np.zeros((2, 2)), (2,))
    with pytest.raises(MessageError, match="activemocap.scene.cylinders: sizes and heights must be > 0"):
        SceneMsg(0.0, [[1.0, 1.0, 0.0, 5.0]], np.zeros((0, 6)), np.zeros((0, 2)), ())
