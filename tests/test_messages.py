"""The messages of fixed-size fields are packed by one struct: the same bytes as z_serialize writes, the same
verdicts as z_deserialize's path on every payload, valid or not."""

import numpy as np
import pytest

from fasm import messages
from fasm.messages import (
    JointState, JointVelocityCommand, MessageError, ObstacleEstimateMessage, ObstacleMeasurement, ReferencePose,
    _packed,
)

rng = np.random.default_rng(7)


def random_message(cls):
    if cls is JointState:
        return JointState(int(rng.integers(0, 2**63)), float(rng.normal()), rng.normal(size=6), rng.normal(size=6))
    if cls is JointVelocityCommand:
        return JointVelocityCommand(int(rng.integers(0, 2**63)), float(rng.normal()), int(rng.integers(0, 2**40)),
                                    rng.normal(size=6))
    q = rng.normal(size=4)
    return ReferencePose(int(rng.integers(0, 2**63)), float(rng.normal()), rng.normal(size=3), q / np.linalg.norm(q))


def same(a, b) -> bool:
    return type(a) is type(b) and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in a.WIRE)


def verdict(decode, payload):
    try:
        return decode(payload)
    except MessageError:
        return "refused"


def serialized_decode(cls):
    """`cls.decode` as it reads a class without a struct: z_deserialize's path, the header checks included."""
    def decode(payload):
        saved = messages._PACKED[cls]
        messages._PACKED[cls] = None
        try:
            return cls.decode(payload)
        finally:
            messages._PACKED[cls] = saved
    return decode


@pytest.mark.parametrize("cls", [JointState, JointVelocityCommand, ReferencePose])
def test_the_struct_writes_and_reads_what_zenohs_serialisation_does(cls):
    assert _packed(cls) is not None
    for _ in range(200):
        msg = random_message(cls)
        payload = msg.encode()
        assert payload == msg._encode_serialized()
        assert same(cls.decode(payload), msg) and same(serialized_decode(cls)(payload), msg)


@pytest.mark.filterwarnings("ignore:overflow encountered")  # a damaged quaternion's norm, refused by its check
@pytest.mark.parametrize("cls", [JointState, JointVelocityCommand, ReferencePose])
def test_a_damaged_payload_gets_the_same_verdict_on_both_paths(cls):
    refused = 0
    for _ in range(400):
        payload = bytearray(random_message(cls).encode())
        damage = rng.integers(0, 4)
        if damage == 0:  # truncated
            payload = payload[:rng.integers(0, len(payload))]
        elif damage == 1:  # trailing bytes
            payload += bytes(rng.integers(1, 9))
        elif damage == 2:  # one byte anywhere: the header, a number, a length prefix
            payload[rng.integers(0, len(payload))] = int(rng.integers(0, 256))
        else:  # a NaN or an infinity in place of one value
            payload[-8:] = np.array([rng.choice([np.nan, np.inf, -np.inf])]).tobytes()
        fast, reference = verdict(cls.decode, bytes(payload)), verdict(serialized_decode(cls), bytes(payload))
        assert (fast == "refused") == (reference == "refused"), (bytes(payload).hex(), fast, reference)
        if fast != "refused":
            assert same(fast, reference)
        refused += fast == "refused"
    assert refused > 200  # most damage is caught


def test_a_vector_of_the_wrong_size_is_written_as_before_and_refused_when_read():
    msg = JointVelocityCommand(1, 0.0, 1, np.zeros(5))
    assert msg.encode() == msg._encode_serialized()
    with pytest.raises(MessageError, match="67 bytes where the message takes 75"):
        JointVelocityCommand.decode(msg.encode())


def test_a_payload_of_another_length_or_a_padded_length_prefix_is_refused():
    from fasm.messages import ServiceStatus

    payload = ServiceStatus(1, 0.5, "x", "running", "{}", "").encode()
    with pytest.raises(MessageError, match=f"{len(payload) + 1} bytes where the message takes {len(payload)}"):
        ServiceStatus.decode(payload + b"\x00")
    at = payload.index(b"\x01x")  # the service name's length prefix, 1, in one byte
    with pytest.raises(MessageError, match="more bytes than its value needs"):
        ServiceStatus.decode(payload[:at] + b"\x81\x00" + payload[at + 1:])


def test_messages_with_strings_or_unsized_vectors_keep_zenohs_path():
    assert _packed(ObstacleMeasurement) is None and _packed(ObstacleEstimateMessage) is None
