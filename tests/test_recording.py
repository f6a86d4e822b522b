"""Recording a flight to MCAP and viewing it: a lockstep capture with the daemon's recorder on, the bridge over
real Zenoh into ``activemocap record``'s recorder, each read back with the ``mcap`` reader."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

import config
from activemocap.lockstep import make_episode, run_episode
from service.daemon.settings import DaemonSettings
from core.messages import MESSAGE_TYPES, Keys
from service.recording.schema import message_schema

jsonschema = pytest.importorskip("jsonschema")
mcap_reader = pytest.importorskip("mcap.reader")
cv2 = pytest.importorskip("cv2")

FRAMES = 10
PREFIX = "test/rec"


def _protobuf_decoder(schema):
    """A decoder of the protobuf channel's messages built from the MCAP schema's FileDescriptorSet alone."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cls.FromString


def read_back(path):
    """{topic: (schema, channel, [(log_time_ns, data)])} in file order."""
    out = {}
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, (schema, channel, []))[2].append((message.log_time, message.data))
    return out


def check_every_record(topics) -> dict:
    """Each JSON record validates against its channel's schema (which equals the message class's), each
    protobuf one decodes with its schema; per channel the log times never decrease. Returns decoded JSON."""
    decoded = {}
    for topic, (schema, channel, records) in topics.items():
        times = [t for t, _ in records]
        assert times == sorted(times), f"{topic}: log times go back"
        if channel.message_encoding == "json":
            assert schema.encoding == "jsonschema"
            js = json.loads(schema.data)
            assert js == message_schema(MESSAGE_TYPES[schema.name])
            validator = jsonschema.Draft202012Validator(js)
            objs = [json.loads(d) for _, d in records]
            for obj in objs:
                validator.validate(obj)
            assert [round(o["timestamp_s"] * 1e9) for o in objs] == times, f"{topic}: log time is the message's time"
            decoded[topic] = objs
        else:
            assert channel.message_encoding == "protobuf" and schema.name.startswith("foxglove.")
            decode = _protobuf_decoder(schema)
            decoded[topic] = [decode(d) for _, d in records]
    return decoded


@pytest.fixture(scope="module")
def lockstep_flight(tmp_path_factory):
    """A short lockstep capture with ``daemon.record_mcap`` on, ground truth and rendered frames recorded too."""
    tmp = tmp_path_factory.mktemp("flight")
    cfg = config.load(overrides={"mission.capture_frames": FRAMES, "mission.calibration": "skip",
                                 "daemon.online_refit": False, "daemon.flight_log_dir": str(tmp),
                                 "daemon.record_mcap": True, "zenoh.key_prefix": PREFIX})
    settings = DaemonSettings.from_config(cfg)
    ep = make_episode(cfg, settings, still_s=20.0, flight_log_path=tmp / "flight.csv", record_frames=True)
    result = asyncio.run(run_episode(ep, max_time_s=200.0))
    assert result.outcome == "completed", result.transitions
    return ep, tmp / "flight.mcap"


@pytest.mark.slow
def test_daemon_records_its_flight_next_to_the_flight_log(lockstep_flight):
    ep, path = lockstep_flight
    assert path.is_file() and (path.stat().st_mode & 0o777) == 0o644
    keys = Keys(PREFIX)
    topics = read_back(path)
    decoded = check_every_record(topics)
    published = ep.daemon.outputs.counters()
    # One channel per key, as many records as the daemon published (its output port counts them).
    for kind in ("fused_pose", "plan", "window", "vehicle", "mission", "health"):
        key = f"{PREFIX}/{kind}"
        assert key in topics, sorted(topics)
        assert len(topics[key][2]) == published[f"published.{kind}"] > 0, kind
    assert len(topics[keys.fused_pose][2]) == FRAMES
    # Every observation the daemon took in, and the simulation's truth and frames, one per captured frame.
    received = ep.daemon.inputs.counters()["observation.received"] - ep.daemon.inputs.counters()["observation.dropped"]
    assert len(topics[keys.observation][2]) == received
    n_frames = len(ep.truth)
    assert len(topics[keys.ground_truth][2]) == n_frames
    assert len(topics[keys.frame][2]) == n_frames == len(topics[keys.frame + "/metadata"][2])
    # The frame channel is foxglove.CompressedImage; its bytes decode to the camera's image.
    schema = topics[keys.frame][0]
    assert schema.name == "foxglove.CompressedImage"
    image = decoded[keys.frame][-1]
    assert image.format == "jpeg" and image.frame_id == "camera"
    pixels = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    assert pixels.shape == (settings_height(), settings_width(), 3)
    # Foxglove well-known channels: transforms, poses, scenes.
    assert topics[keys.vehicle + "/tf"][0].name == "foxglove.FrameTransform"
    assert topics[keys.vehicle + "/pose"][0].name == "foxglove.PoseInFrame"
    for key in (keys.fused_pose, keys.ground_truth, keys.plan, keys.window):
        assert topics[key + "/scene"][0].name == "foxglove.SceneUpdate"
    scene = decoded[keys.plan + "/scene"][-1]
    assert len(scene.entities[0].lines) == len(decoded[keys.plan][-1]["candidate_names"])
    fused = decoded[keys.fused_pose][-1]
    sphere = decoded[keys.fused_pose + "/scene"][-1].entities[0].spheres[0].pose.position
    assert np.allclose([sphere.x, sphere.y, sphere.z], fused["joints_m"][0])


def settings_width() -> int:
    return int(config.load().get_key("camera.width_px"))


def settings_height() -> int:
    return int(config.load().get_key("camera.height_px"))


def bridge_to_command(tcp_port: int, keys: Keys, frames: int, argv: list[str]):
    """The simulation bridge (rendering, 10 Hz) on a loopback Zenoh router, ``activemocap ARGV --zenoh ... --key-prefix ...``
    in a subprocess; once it is subscribed, ``frames`` frames and a health message, then SIGINT.
    Returns (the bridge's counters, the command's exit status, its output)."""
    import signal
    import subprocess
    import sys
    import time

    from tests.support.bridge import small_world
    from core.zenoh_io import close_quietly, open_session
    from sim_bridge.bridge import Bridge
    from sim_bridge.lockstep import HoverVehicle

    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    session = open_session(listen=[endpoint], mode="router")
    bridge = Bridge(session, keys, small_world(still_s=0.5, rate_hz=10.0), render=True, jpeg_quality=70)
    proc = subprocess.Popen([sys.executable, "-m", "activemocap", *argv, "--zenoh", endpoint, "--key-prefix", keys.prefix],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        async def main():
            for _ in range(3000):
                if bridge.has_subscribers() or proc.poll() is not None:
                    break
                await asyncio.sleep(0.01)
            assert proc.poll() is None, proc.stdout.read()
            counters = await bridge.run(HoverVehicle((0.0, 0.0, -3.0), yaw_rad=0.0), rate_hz=10.0, max_frames=frames)
            bridge.publish_health(time.time(), force=True)
            return counters

        counters = asyncio.run(main())
        time.sleep(1.0)  # the last samples cross the loopback
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        bridge.close()
        close_quietly(session)
    return counters, proc.returncode, text


@pytest.mark.network
@pytest.mark.slow
def test_record_command_keeps_every_sample_of_the_bridge_over_zenoh(tmp_path, tcp_port):
    """``activemocap record`` against the simulation bridge on real Zenoh: every published sample recorded."""
    keys = Keys("test/zrec")
    out = tmp_path / "zenoh.mcap"
    counters, returncode, text = bridge_to_command(tcp_port, keys, 12, ["record", "--out", str(out), "--duration", "60"])
    assert returncode == 0, text
    assert f"wrote {out}" in text
    topics = read_back(out)
    check_every_record(topics)
    assert len(topics[keys.observation][2]) == counters.observations == 12
    assert len(topics[keys.ground_truth][2]) == counters.ground_truths == 12
    assert len(topics[keys.frame][2]) == counters.rendered == 12
    assert len(topics[keys.health][2]) >= 1
    schema, _, records = topics[keys.frame]
    image = _protobuf_decoder(schema)(records[0][1])
    assert cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR).shape[2] == 3


def read_rrd(path):
    """{entity path: temporal rows} and the set of values on the ``frame`` timeline, with rerun's own RRD reader."""
    from rerun.chunk import RrdReader

    rows, frames = {}, set()
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        if "frame" in chunk.timeline_names:
            frames.update(v for v in chunk.to_record_batch().column("frame").to_pylist() if v is not None)
    return rows, frames


@pytest.mark.slow
@pytest.mark.optional
def test_view_save_writes_an_rrd_that_rerun_reads_back(lockstep_flight, tmp_path, capsys):
    pytest.importorskip("rerun")
    from activemocap.cli import main

    _, mcap_path = lockstep_flight
    out = tmp_path / "flight.rrd"
    assert main(["view", str(mcap_path), "--save", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert (out.stat().st_mode & 0o777) == 0o644
    rows, frames = read_rrd(out)
    expected = {"/world/fused/joints", "/world/fused/bones", "/world/truth/joints", "/world/truth/bones",
                "/world/forecast/joints", "/world/forecast/bones", "/world/drone", "/world/drone/trail",
                "/world/candidates", "/world/candidates/chosen", "/world/camera", "/world/camera/image",
                "/world/camera/image/observed", "/world/camera/image/reprojected", "/plots/error_m",
                "/plots/uncertainty", "/plots/setpoint_speed_m_s", "/plots/mission_state", "/mission"}
    assert expected <= set(rows), sorted(expected - set(rows))
    # Every recorded frame is on the frame timeline; one fused skeleton per captured frame.
    recorded = {m.frame_id for _, m in _messages(mcap_path) if hasattr(m, "frame_id")}
    assert frames == recorded and len(frames) >= FRAMES
    assert rows["/world/fused/joints"] == FRAMES == rows["/world/camera/image/reprojected"]
    assert rows["/plots/error_m"] == FRAMES


def _messages(path):
    from service.recording.reader import read_messages

    return list(read_messages(path))


def test_view_says_in_one_line_when_rerun_is_missing(monkeypatch, capsys, tmp_path):
    import importlib.util

    from activemocap import view_cli
    from activemocap.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    assert main(["view", str(tmp_path / "x.mcap"), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"activemocap view: error: {view_cli.MISSING_RERUN}"


@pytest.mark.optional
def test_view_of_a_file_that_is_not_a_recording_is_one_line_and_leaves_no_rrd(tmp_path, capsys):
    pytest.importorskip("rerun")
    from activemocap.cli import main

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    out = tmp_path / "bad.rrd"
    assert main(["view", str(bad), "--save", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "not a readable MCAP file" in err[0]
    assert not list(tmp_path.glob("bad.rrd*"))


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.optional
def test_view_watches_a_live_drone_over_zenoh(tmp_path, tcp_port):
    """``activemocap view --zenoh`` against the bridge on real Zenoh: every frame on the timeline, saved as .rrd."""
    pytest.importorskip("rerun")
    keys = Keys("test/live")
    out = tmp_path / "live.rrd"
    counters, returncode, text = bridge_to_command(tcp_port, keys, 8, ["view", "--save", str(out)])
    assert returncode == 0 and f"wrote {out}" in text, text
    rows, frames = read_rrd(out)
    assert counters.frames == 8 and len(frames) == 8
    for entity in ("/world/truth/joints", "/world/camera/image/observed", "/world/camera"):
        assert rows[entity] == 8, (entity, rows)
    assert rows["/world/camera/image"] >= 8  # the image and the pinhole


def test_generated_schemas_accept_every_message_and_reject_what_the_decoder_rejects():
    """The JSON schema of each message class, generated from its fields, agrees with its decoder on samples."""
    from tests.test_messages_roundtrip import _all_messages

    from core.messages import FrameMsg

    seen = set()
    for msg in _all_messages(np.random.default_rng(3)):
        validator = jsonschema.Draft202012Validator(message_schema(type(msg)))
        obj = json.loads(msg.to_sample()[1] if isinstance(msg, FrameMsg) else msg.encode())
        validator.validate(obj)
        seen.add(msg.SCHEMA)
        for bad in ({**obj, "extra": 1}, {k: v for k, v in obj.items() if k != "timestamp_s"},
                    {**obj, "timestamp_s": "now"}, {**obj, "version": obj["version"] + 1}):
            assert not validator.is_valid(bad)
    assert seen == set(MESSAGE_TYPES)
    shape = message_schema(MESSAGE_TYPES["activemocap.fused_pose"])["properties"]["joints_m"]
    assert shape["minItems"] == shape["maxItems"] == 15 and shape["items"]["minItems"] == 3


def test_process_recorder_counts_what_it_cannot_record_and_never_raises(tmp_path):
    """Malformed samples are counted by the recording process; a dead one is counted by the sender, not raised."""
    import time

    from core.messages import MissionMsg
    from service.recording.process import ProcessRecorder

    keys = Keys("test/proc")
    rec = ProcessRecorder(tmp_path / "ok.mcap", keys.prefix)
    rec.write(keys.mission, MissionMsg(1.0, "capturing", "calibrating", "test"))
    rec.write_sample(keys.health, b"{not json")
    assert rec.close() == tmp_path / "ok.mcap"
    assert (rec.written, rec.malformed, rec.failed) == (2, 1, 0)  # the mission message and its tf_static
    topics = read_back(tmp_path / "ok.mcap")
    assert len(topics[keys.mission][2]) == 1 and keys.health not in topics

    dead = ProcessRecorder(tmp_path / "dead.mcap", keys.prefix)
    dead._proc.kill()
    dead._proc.join()
    for i in range(3):
        dead.write(keys.mission, MissionMsg(float(i), "capturing"))
    for _ in range(200):
        if dead.failed:
            break
        time.sleep(0.01)
    assert dead.close(timeout_s=1.0) is None
    assert dead.failed >= 1
