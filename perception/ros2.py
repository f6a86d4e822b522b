"""ROS 2 cameras as a frame source: sensor_msgs/msg/CompressedImage, CDR-encoded, over Zenoh.

A drone that already runs ROS 2 publishes its camera as ``sensor_msgs/msg/CompressedImage``.
Two ways put that on Zenoh, both carrying the message as CDR with its 4-byte encapsulation header:

* rmw_zenoh (ROS 2's Zenoh middleware): key ``<domain_id>/<topic without leading '/'>/<type>/<type hash>``,
  e.g. ``0/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_...``;
  subscribe with a wildcard for the hash: ``0/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/*``.
* zenoh-bridge-ros2dds (bridging a DDS middleware): key = the topic name without its leading
  '/' (plus the bridge's namespace, if it was given one), e.g. ``camera/image_raw/compressed``.

The CDR is decoded by ``rosbags`` (its ROS 2 Humble type store), not by hand. A CompressedImage
carries no intrinsics and no size, so frames get the configured camera intrinsics, and an image
of another size is counted as bad by the detector. ROS 2 headers have no sequence number: the
frame id counts the messages this source received, from 0; the timestamp is the header stamp.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from core.camera import Intrinsics
from core.messages import FrameMsg, MessageError

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"


class RosMessageError(ValueError):
    """A sample is not a CDR CompressedImage this source can use; the message says which part."""


@dataclass(frozen=True)
class CompressedImage:
    """The fields of a decoded sensor_msgs/msg/CompressedImage: stamp (s), frame_id (the TF frame), format, data."""

    stamp_s: float
    frame_id: str
    format: str
    data: bytes


@lru_cache(maxsize=1)
def _typestore():
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise RosMessageError("the ROS 2 frame source needs rosbags: pip install 'activemocap[ros2]'") from exc
    return get_typestore(Stores.ROS2_HUMBLE)


def require_rosbags() -> None:
    """Raise RosMessageError (with the install hint) now, rather than on the first sample, if rosbags is missing."""
    _typestore()


def decode_compressed_image(cdr: bytes) -> CompressedImage:
    """Decode CDR bytes (with the encapsulation header) of a sensor_msgs/msg/CompressedImage."""
    store = _typestore()
    try:
        msg = store.deserialize_cdr(bytes(cdr), COMPRESSED_IMAGE_TYPE)
    except Exception as exc:  # rosbags raises assorted errors (struct, index, value) on truncated or foreign data
        raise RosMessageError(f"{COMPRESSED_IMAGE_TYPE}: cannot decode {len(cdr)} CDR bytes ({type(exc).__name__}: {exc})") from None
    stamp = msg.header.stamp
    return CompressedImage(
        stamp_s=float(stamp.sec) + 1e-9 * float(stamp.nanosec),
        frame_id=str(msg.header.frame_id),
        format=str(msg.format),
        data=bytes(msg.data.tobytes()),
    )


def encode_compressed_image(image: CompressedImage) -> bytes:
    """CDR bytes (little-endian, with the encapsulation header) of a CompressedImage: for tests and tools."""
    import numpy as np

    store = _typestore()
    types = store.types
    sec = int(image.stamp_s // 1)
    nanosec = int(round((image.stamp_s - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    msg = types[COMPRESSED_IMAGE_TYPE](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=image.frame_id
        ),
        format=image.format,
        data=np.frombuffer(image.data, dtype=np.uint8),
    )
    return bytes(store.serialize_cdr(msg, COMPRESSED_IMAGE_TYPE))


def image_encoding(format_field: str, data: bytes) -> str:
    """The FrameMsg encoding ("jpeg" or "png") of a CompressedImage, from its format field or its magic bytes.

    ROS 2's ``format`` is "jpeg", "png", or image_transport's "<raw encoding>; jpeg compressed <encoding>".
    """
    text = format_field.lower()
    if "png" in text or data.startswith(b"\x89PNG"):
        return "png"
    if "jpeg" in text or "jpg" in text or data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    raise RosMessageError(f"{COMPRESSED_IMAGE_TYPE}.format: {format_field[:64]!r} is neither jpeg nor png")


def frame_from_cdr(cdr: bytes, frame_id: int, intrinsics: Intrinsics) -> FrameMsg:
    """A FrameMsg from one CDR CompressedImage sample, with ``intrinsics`` (the configured camera)."""
    image = decode_compressed_image(cdr)
    if not image.data:
        raise RosMessageError(f"{COMPRESSED_IMAGE_TYPE}.data: empty image")
    try:
        return FrameMsg(
            frame_id=frame_id,
            timestamp_s=image.stamp_s,
            encoding=image_encoding(image.format, image.data),
            width_px=intrinsics.width_px,
            height_px=intrinsics.height_px,
            image=image.data,
            intrinsics=intrinsics,
            source=f"ros2:{image.frame_id}"[:64],
        )
    except MessageError as exc:
        raise RosMessageError(f"{COMPRESSED_IMAGE_TYPE}: {exc}") from None
