"""Property tests: no input, however broken, makes a decoder raise anything but MessageError or return NaN."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.messages import JSON_MESSAGES, FrameMsg, MessageError, ObservationMsg, decode_any

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=8), children, max_size=6),
    max_leaves=40,
)


def _finite_everywhere(msg) -> bool:
    for name in msg.__dataclass_fields__:
        value = getattr(msg, name)
        if isinstance(value, float) and not np.isfinite(value):
            return False
        if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            return False
    return True


def _decode_all(payload: bytes, attachment: bytes | None = None) -> None:
    for cls in JSON_MESSAGES:
        try:
            assert _finite_everywhere(cls.decode(payload))
        except MessageError:
            pass
    for args in ((payload, attachment), (attachment or b"", payload)):
        try:
            FrameMsg.from_sample(*args)
        except MessageError:
            pass
    try:
        decode_any(payload, attachment)
    except MessageError:
        pass


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=512), st.none() | st.binary(max_size=128))
def test_random_bytes_raise_only_message_error(payload, attachment):
    _decode_all(payload, attachment)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(json_values, st.sampled_from([cls.SCHEMA for cls in JSON_MESSAGES] + ["activemocap.frame", "x"]))
def test_random_json_raise_only_message_error(value, schema):
    obj = value if not isinstance(value, dict) else {"schema": schema, "version": 1, **value}
    data = json.dumps(obj).encode()
    _decode_all(data, data)


_good = json.loads(
    ObservationMsg(1, 2.0, np.zeros((15, 2)), np.ones(15), np.zeros((15, 3)), np.ones(15)).encode()
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.sampled_from(sorted(k for k in _good if k not in ("schema", "version"))), json_values)
def test_one_field_replaced_raises_only_message_error(field, value):
    data = json.dumps(dict(_good, **{field: value})).encode()
    try:
        msg = ObservationMsg.decode(data)
    except MessageError as exc:
        assert field in str(exc) or "intrinsics" in str(exc)
    else:
        assert _finite_everywhere(msg)
