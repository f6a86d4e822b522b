"""sensor_msgs/msg/CompressedImage (CDR, via rosbags) -> frames."""

from __future__ import annotations

import pytest

pytest.importorskip("rosbags", reason="the ros2 extra (rosbags) is not installed")

from tests.support.perception import encode, marker_image  # noqa: E402
from perception.ros2 import (  # noqa: E402
    CompressedImage,
    RosMessageError,
    decode_compressed_image,
    encode_compressed_image,
    frame_from_cdr,
    image_encoding,
)
from core.camera import Intrinsics  # noqa: E402

JPEG = encode(marker_image(64, 48, {"red": (20.0, 20.0)}), "jpeg")


def test_cdr_round_trip_keeps_stamp_frame_and_bytes():
    msg = CompressedImage(stamp_s=1700000000.123456789, frame_id="camera_optical", format="jpeg", data=JPEG)
    cdr = encode_compressed_image(msg)
    assert cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header, as rmw_zenoh and DDS send it
    back = decode_compressed_image(cdr)
    assert back.frame_id == "camera_optical" and back.format == "jpeg" and back.data == JPEG
    assert back.stamp_s == pytest.approx(msg.stamp_s, abs=1e-6)


def test_frame_from_cdr_uses_the_configured_camera():
    intr = Intrinsics(64, 48, 40.0)
    cdr = encode_compressed_image(CompressedImage(12.5, "cam", "bgr8; jpeg compressed bgr8", JPEG))
    frame = frame_from_cdr(cdr, 4, intr)
    assert (frame.frame_id, frame.timestamp_s, frame.encoding, frame.width_px, frame.height_px) == (4, 12.5, "jpeg", 64, 48)
    assert frame.intrinsics == intr and frame.image == JPEG and frame.source == "ros2:cam"


def test_formats_by_name_or_magic_bytes():
    png = encode(marker_image(8, 8, {}), "png")
    assert image_encoding("png", png) == "png"
    assert image_encoding("rgb8; png compressed bgr8", png) == "png"
    assert image_encoding("", JPEG) == "jpeg"
    with pytest.raises(RosMessageError, match="format"):
        image_encoding("tiff", b"II*\x00")


def test_bad_samples_raise_ros_message_error():
    cdr = encode_compressed_image(CompressedImage(1.0, "cam", "jpeg", JPEG))
    intr = Intrinsics(64, 48, 40.0)
    with pytest.raises(RosMessageError, match="CompressedImage"):
        frame_from_cdr(cdr[:30], 0, intr)            # truncated CDR
    with pytest.raises(RosMessageError, match="CompressedImage"):
        frame_from_cdr(b"", 0, intr)                  # empty payload
    with pytest.raises(RosMessageError, match="data"):
        frame_from_cdr(encode_compressed_image(CompressedImage(1.0, "cam", "jpeg", b"")), 0, intr)
    with pytest.raises(RosMessageError, match="jpeg"):  # says jpeg, is not: the frame layer refuses it
        frame_from_cdr(encode_compressed_image(CompressedImage(1.0, "cam", "jpeg", b"GIF89a....")), 0, intr)
