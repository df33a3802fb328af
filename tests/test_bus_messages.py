"""bus.messages: bit-exact round trips, and every malformed payload rejected."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest

from bus.messages import (
    MAX_TEXT,
    PART_CHARS,
    VERSION,
    Control,
    ControlKind,
    ControlParts,
    MessageError,
    NeighbourShare,
    RunBounds,
    SensorReading,
    WheelCommand,
    control_parts,
    decode,
    encode,
    validate,
)

RNG = np.random.default_rng(1234)
AWKWARD = [0.0, -0.0, 5e-324, -1.7976931348623157e308, 0.1, np.pi, 1e-300]


def finite_floats(n: int) -> np.ndarray:
    """Random float64 bit patterns (finite only) plus awkward values."""
    vals = RNG.integers(0, 2**64, size=4 * n, dtype=np.uint64).view(np.float64)
    vals = np.concatenate([vals[np.isfinite(vals)], AWKWARD])
    return RNG.permutation(vals)[:n].copy()


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return np.asarray(a, "<f8").tobytes() == np.asarray(b, "<f8").tobytes()


def sensor(n_det: int = 3) -> SensorReading:
    return SensorReading(
        tick=2**40 + 3,
        t=float(finite_floats(1)[0]),
        agent_id=5,
        fallen=True,
        state=tuple(finite_floats(8).tolist()),
        detections=tuple(map(tuple, finite_floats(5 * n_det).reshape(n_det, 5).tolist())),
        roster=((0, 0), (5, 2**40)),
        applied=tuple(finite_floats(2).tolist()),
    )


def share() -> NeighbourShare:
    p, v = tuple(finite_floats(2).tolist()), tuple(finite_floats(2).tolist())
    target = tuple(finite_floats(4).tolist())
    known = tuple(map(tuple, finite_floats(14).reshape(2, 7).tolist()))
    return NeighbourShare(-7, -0.0, 2, p, v, True, -3, False, target, False, known, True)


def command() -> WheelCommand:
    return WheelCommand(123456789, 5e-324, 0, tuple(finite_floats(2).tolist()), True)


@pytest.mark.parametrize("n_det", [0, 1, 17])
def test_sensor_round_trip_is_bit_exact(n_det: int) -> None:
    msg = sensor(n_det)
    out = decode(encode(msg))
    assert isinstance(out, SensorReading)
    assert (out.tick, out.agent_id, out.fallen) == (msg.tick, msg.agent_id, msg.fallen)
    assert struct.pack("<d", out.t) == struct.pack("<d", msg.t)
    assert same_bits(out.state, msg.state)
    assert same_bits(out.applied, msg.applied)
    assert len(out.detections) == n_det and all(len(r) == 5 for r in out.detections)
    assert same_bits(
        np.array(out.detections).reshape(-1, 5), np.array(msg.detections).reshape(-1, 5)
    )
    assert out.roster == msg.roster


def test_command_round_trip_is_bit_exact() -> None:
    msg = command()
    out = decode(encode(msg))
    assert isinstance(out, WheelCommand)
    assert (out.tick, out.agent_id) == (msg.tick, msg.agent_id)
    assert struct.pack("<d", out.t) == struct.pack("<d", msg.t)
    assert same_bits(out.torques, msg.torques) and out.hold is True


def test_share_round_trip_is_bit_exact() -> None:
    msg = share()
    out = decode(encode(msg))
    assert isinstance(out, NeighbourShare)
    assert (out.tick, out.agent_id, out.detecting, out.formation, out.fallen) == (
        msg.tick,
        msg.agent_id,
        msg.detecting,
        msg.formation,
        msg.fallen,
    )
    assert struct.pack("<d", out.t) == struct.pack("<d", msg.t)
    assert same_bits(out.position, msg.position) and same_bits(out.velocity, msg.velocity)
    assert same_bits(out.target, msg.target) and (out.informed, out.blind) == (False, True)
    assert same_bits(np.array(out.known), np.array(msg.known))


@pytest.mark.parametrize("kind", list(ControlKind))
def test_control_round_trip(kind: ControlKind) -> None:
    msg = Control(kind, -2, 99, 'json {"é": 1}')
    assert decode(encode(msg)) == msg


ALL = [sensor(2), command(), share(), Control(ControlKind.DONE, 3, 1, "bye")]


@pytest.mark.parametrize("msg", ALL, ids=lambda m: type(m).__name__)
def test_every_truncation_is_rejected(msg) -> None:
    payload = encode(msg)
    for cut in range(len(payload)):
        if isinstance(msg, Control) and cut >= len(payload) - 3:
            continue  # a shorter text is still a valid control message
        with pytest.raises(MessageError):
            decode(payload[:cut])


@pytest.mark.parametrize("msg", ALL[:3], ids=lambda m: type(m).__name__)
def test_trailing_bytes_are_rejected(msg) -> None:
    with pytest.raises(MessageError):
        decode(encode(msg) + b"\0")


@pytest.mark.parametrize("msg", ALL, ids=lambda m: type(m).__name__)
def test_wrong_version_and_magic_and_kind_are_rejected(msg) -> None:
    payload = bytearray(encode(msg))
    for index, value in [(2, VERSION + 1), (2, 0), (0, ord("X")), (3, 0), (3, 200)]:
        bad = bytearray(payload)
        bad[index] = value
        with pytest.raises(MessageError):
            decode(bytes(bad))


def test_garbage_is_rejected_never_crashes() -> None:
    rng = np.random.default_rng(7)
    for n in range(200):
        blob = rng.integers(0, 256, size=int(rng.integers(0, 120)), dtype=np.uint8).tobytes()
        if n % 2:
            blob = b"FM" + bytes([VERSION]) + blob  # past the header checks
        with contextlib.suppress(MessageError):
            decode(blob)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_rejected(bad: float) -> None:
    s = sensor(1)
    rows = np.r_[np.zeros((5, 7)), [[0, 1, 2, 3, 4, 5, bad]]]
    cases = [
        SensorReading(s.tick, bad, 1, False, s.state),
        SensorReading(s.tick, 0.0, 1, False, np.r_[s.state[:7], bad]),
        SensorReading(s.tick, 0.0, 1, False, s.state, applied=(0.0, bad)),
        SensorReading(s.tick, 0.0, 1, False, s.state, np.array([[0, 1, 2, bad, 4.0]])),
        WheelCommand(1, 0.0, 1, np.array([bad, 0.0])),
        NeighbourShare(1, 0.0, 1, np.array([0.0, bad]), np.zeros(2), False, 0, False),
        NeighbourShare(1, 0.0, 1, np.zeros(2), np.array([bad, 0.0]), False, 0, False),
        # a bad value in the last of many relay rows (checked in one pass over them all)
        NeighbourShare(1, 0.0, 1, np.zeros(2), np.zeros(2), False, 0, False, known=rows),
    ]
    for msg in cases:
        with pytest.raises(MessageError):
            decode(encode(msg))


def test_finite_rows_whose_sum_overflows_are_kept() -> None:
    # decode sums the rows to check them at once: an overflow must fall back to each value
    big = np.array([[0.0, 1e308, 1e308, 1e308, -1e308, 0.0, 0.0]])
    msg = NeighbourShare(1, 0.0, 1, np.zeros(2), np.zeros(2), False, 0, False, known=big)
    assert decode(encode(msg)).known == tuple(map(tuple, big))


def test_bad_control_kind_and_text_are_rejected() -> None:
    payload = bytearray(encode(Control(ControlKind.START, -1, 0, "ok")))
    bad_kind = bytearray(payload)
    bad_kind[4] = 99
    with pytest.raises(MessageError):
        decode(bytes(bad_kind))
    with pytest.raises(MessageError):
        decode(bytes(payload[:-2]) + b"\xff\xfe")


def test_message_error_is_a_value_error() -> None:
    assert issubclass(MessageError, ValueError)


def test_wall_parts_and_detours_round_trip_bit_for_bit():
    """Issue 9's additions: SensorReading.walls (rows of 6), NeighbourShare.detour."""
    from bus.messages import NO_DETOUR, RunBounds, validate

    walls = tuple(map(tuple, finite_floats(12).reshape(2, 6).tolist()))
    msg = sensor()._replace(walls=walls)
    back = decode(encode(msg))
    assert back == msg and all(same_bits(a, b) for a, b in zip(back.walls, walls))
    assert decode(encode(sensor())).walls == ()  # none sensed: nothing sent
    s = share()._replace(detour=(0, 17, -1))
    assert decode(encode(s)).detour == (0, 17, -1)
    assert share().detour == NO_DETOUR == decode(encode(share())).detour
    assert decode(encode(share()._replace(boxed=True))).boxed is True
    assert share().boxed is False is decode(encode(share())).boxed
    with pytest.raises(MessageError, match="detour side"):
        validate(
            share()._replace(agent_id=0, tick=0, known=(), formation=0, detour=(0, 1, 2)),
            RunBounds(3, 10),
        )
    cut = encode(msg)[:-8]  # a wall row short
    with pytest.raises(MessageError, match="walls"):
        decode(cut)


def test_a_receiver_gets_the_same_roster_object_tick_after_tick() -> None:
    # The agent loop rebuilds its member set only when the roster object changes.
    a = SensorReading(1, 0.005, 0, False, (0.0,) * 8, (), ((0, 0), (1, 0), (2, 7)))
    b = a._replace(tick=2, t=0.01)
    ra, rb = decode(encode(a)).roster, decode(encode(b)).roster
    assert ra == a.roster and ra is rb
    other = decode(encode(a._replace(roster=((0, 0), (2, 7))))).roster
    assert other == ((0, 0), (2, 7)) and other is not ra


def test_a_roster_given_as_a_list_still_encodes() -> None:
    msg = SensorReading(1, 0.0, 0, False, (0.0,) * 8, (), [(0, 0), (1, 3)])
    assert decode(encode(msg)).roster == ((0, 0), (1, 3))


def test_a_roster_valid_in_one_run_is_checked_again_in_another() -> None:
    msg = decode(encode(SensorReading(1, 0.0, 0, False, (0.0,) * 8, (), ((0, 0), (4, 0)))))
    validate(msg, RunBounds(5, 100))  # cached as valid for a team of 5
    with pytest.raises(MessageError, match="roster row"):
        validate(msg, RunBounds(3, 100))  # not for a team of 3


def test_a_text_longer_than_a_control_message_goes_in_parts_and_is_joined() -> None:
    text = "".join(chr(48 + k % 40) for k in range(int(2.5 * MAX_TEXT)))  # a large run's report
    with pytest.raises(MessageError, match="too long"):
        decode(encode(Control(ControlKind.DONE, 7, 0, text)))  # what used to be sent
    parts = control_parts(ControlKind.DONE, 7, text)
    n = -(-len(text) // PART_CHARS)
    assert n > 1 and [p.tick for p in parts] == list(range(n - 1, -1, -1))
    joiner, other = ControlParts(), control_parts(ControlKind.DONE, 3, "short")
    assert [p.tick for p in other] == [0]
    got = []
    for part in [parts[0], *other, *parts[1:]]:  # another sender's message in between
        whole = joiner.add(decode(encode(part)))  # every part fits one message
        if whole is not None:
            got.append(whole)
    assert [(m.sender, m.text) for m in got] == [(3, "short"), (7, text)]
    assert control_parts(ControlKind.DONE, 1, "") == [Control(ControlKind.DONE, 1, 0, "")]


def test_a_sender_of_endless_parts_is_refused_at_the_bound() -> None:
    joiner = ControlParts(max_parts=3)
    assert joiner.add(Control(ControlKind.DONE, 1, 9, "a")) is None
    assert joiner.add(Control(ControlKind.DONE, 1, 8, "b")) is None
    with pytest.raises(MessageError, match="more than 3 parts"):
        joiner.add(Control(ControlKind.DONE, 1, 7, "c"))
    assert joiner.add(Control(ControlKind.DONE, 1, 0, "z")).text == "z"  # what it held is gone
