"""Codec tests: hand-computed frames, hypothesis round trips, a 100k-frame decoder fuzz."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import damiao
from drivers.damiao import (
    MitCommand,
    MotorError,
    MotorFeedback,
    SpecialCommand,
    decode_feedback,
    decode_mit,
    encode_feedback,
    encode_mit,
    encode_special,
)
from drivers.errors import CodecError
from drivers.motors import DAMIAO_FACTORY_RANGES, VENDOR_SDK_RANGES, MitRanges

R = VENDOR_SDK_RANGES  # P +-12.5, V +-45, KP 0..500, KD 0..5, T +-18


def test_zero_command_matches_hand_computed_frame():
    # p: int(12.5 * 65535 / 25) = 32767 = 0x7FFF; v, t: int(45 * 4095 / 90) = 2047 = 0x7FF; gains 0.
    assert encode_mit(0.0, 0.0, 0.0, 0.0, 0.0, R) == bytes.fromhex("7F FF 7F F0 00 00 07 FF")


def test_mixed_command_matches_hand_computed_frame():
    # p = 1.0: int(13.5 * 65535 / 25) = 35388 = 0x8A3C
    # v = -2.0: int(43 * 4095 / 90) = 1956 = 0x7A4
    # kp = 80: int(80 * 4095 / 500) = 655 = 0x28F ; kd = 2: int(2 * 4095 / 5) = 1638 = 0x666
    # t = 3.0: int(21 * 4095 / 36) = 2388 = 0x954
    assert encode_mit(1.0, -2.0, 80.0, 2.0, 3.0, R) == bytes.fromhex("8A 3C 7A 42 8F 66 69 54")


def test_ranges_change_the_encoding():
    # Same torque, different TMAX: 4340 factory (28 N m) vs 4310 factory (10 N m).
    t4340 = encode_mit(0, 0, 0, 0, 5.0, DAMIAO_FACTORY_RANGES["DM-J4340"])
    t4310 = encode_mit(0, 0, 0, 0, 5.0, DAMIAO_FACTORY_RANGES["DM-J4310"])
    # int(33 * 4095 / 56) = 2413 = 0x96D ; int(15 * 4095 / 20) = 3071 = 0xBFF
    assert ((t4340[6] & 0xF) << 8 | t4340[7]) == 0x96D
    assert ((t4310[6] & 0xF) << 8 | t4310[7]) == 0xBFF


def test_range_ends_encode_to_full_scale():
    frame = encode_mit(-12.5, 45.0, 500.0, 0.0, -18.0, R)
    assert frame == bytes.fromhex("00 00 FF FF FF 00 00 00")


def test_special_frames():
    assert encode_special(SpecialCommand.ENABLE) == bytes.fromhex("FF FF FF FF FF FF FF FC")
    assert encode_special(SpecialCommand.DISABLE) == bytes.fromhex("FF FF FF FF FF FF FF FD")
    assert encode_special(SpecialCommand.SET_ZERO) == bytes.fromhex("FF FF FF FF FF FF FF FE")
    assert encode_special(SpecialCommand.CLEAR_ERROR) == bytes.fromhex("FF FF FF FF FF FF FF FB")
    assert damiao.special_command_of(bytes.fromhex("FF FF FF FF FF FF FF FC")) is SpecialCommand.ENABLE
    assert damiao.special_command_of(bytes.fromhex("FF FF FF FF FF FF FF 00")) is None
    with pytest.raises(CodecError, match="special command"):
        decode_mit(encode_special(SpecialCommand.ENABLE), R)


def test_refresh_frame():
    assert damiao.encode_refresh(8) == bytes.fromhex("08 00 CC 00 00 00 00 00")
    req = damiao.decode_register_request(damiao.encode_refresh(8))
    assert (req.motor_id, req.op) == (8, damiao.RegisterOp.REFRESH)


def test_feedback_matches_hand_computed_frame():
    # motor 2 enabled: B0 = 1 << 4 | 2 = 0x12 ; p 0x8A3C ; v 0x7A4 ; t 0x954 ; 40 C, 35 C
    data = bytes.fromhex("12 8A 3C 7A 49 54 28 23")
    fb = decode_feedback(0x12, data, R)
    assert fb.motor_id == 2
    assert fb.error_code is MotorError.ENABLED
    assert fb.position_rad == pytest.approx(35388 * 25 / 65535 - 12.5, abs=1e-12)
    assert fb.velocity_rad_s == pytest.approx(1956 * 90 / 4095 - 45, abs=1e-12)
    assert fb.torque_nm == pytest.approx(2388 * 36 / 4095 - 18, abs=1e-12)
    assert (fb.temp_mos_c, fb.temp_rotor_c) == (40, 35)
    arb, encoded = encode_feedback(fb, R)
    assert (arb, encoded) == (0x12, data)


def test_error_codes_have_names():
    data = bytes.fromhex("A2 80 00 80 08 00 1E 1E")  # over-current on motor 2
    fb = decode_feedback(0x12, data, R)
    assert fb.error_code is MotorError.OVER_CURRENT and fb.error_code.name == "OVER_CURRENT"
    assert fb.error_code.is_fault and not MotorError.ENABLED.is_fault


@pytest.mark.parametrize(
    ("arb", "data", "match"),
    [
        (0x12, bytes(7), "8 bytes"),
        (0x13, bytes.fromhex("12 80 00 80 08 00 1E 1E"), "names motor 2"),
        (0x12, bytes.fromhex("32 80 00 80 08 00 1E 1E"), "unknown error code 0x3"),
        (0x19, bytes.fromhex("19 80 00 80 08 00 1E 1E"), "no configured ranges"),
    ],
)
def test_malformed_feedback_raises_codec_error(arb, data, match):
    with pytest.raises(CodecError, match=match):
        decode_feedback(arb, data, {2: R})


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 12.6, -12.51])
def test_encode_rejects_non_finite_and_out_of_range(bad):
    with pytest.raises(CodecError):
        encode_mit(bad, 0.0, 0.0, 0.0, 0.0, R)


def _in(lo, hi):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


ranges_strategy = st.builds(
    MitRanges,
    p_max_rad=_in(0.5, 50.0),
    v_max_rad_s=_in(0.5, 100.0),
    t_max_nm=_in(0.5, 100.0),
    kp_max=_in(1.0, 1000.0),
    kd_max=_in(0.1, 10.0),
)


@settings(max_examples=300, deadline=None)
@given(ranges=ranges_strategy, fractions=st.lists(_in(0.0, 0.999), min_size=5, max_size=5))
def test_mit_round_trip_within_one_count(ranges, fractions):
    fp, fv, fkp, fkd, ft = fractions
    cmd = MitCommand(
        position_rad=(2 * fp - 1) * ranges.p_max_rad,
        velocity_rad_s=(2 * fv - 1) * ranges.v_max_rad_s,
        kp=fkp * ranges.kp_max,
        kd=fkd * ranges.kd_max,
        torque_nm=(2 * ft - 1) * ranges.t_max_nm,
    )
    back = decode_mit(encode_mit(*cmd, ranges), ranges)
    spans = (
        (2 * ranges.p_max_rad, 16),
        (2 * ranges.v_max_rad_s, 12),
        (ranges.kp_max, 12),
        (ranges.kd_max, 12),
        (2 * ranges.t_max_nm, 12),
    )
    for original, decoded, (span, bits) in zip(cmd, back, spans):
        q = span / (2**bits - 1)
        # Truncation: the decoded value never exceeds the original and is less than one count below it.
        assert -1e-9 * span <= original - decoded < q * (1 + 1e-9)


@settings(max_examples=300, deadline=None)
@given(
    ranges=ranges_strategy,
    motor_id=st.integers(1, 15),
    code=st.sampled_from(list(MotorError)),
    fractions=st.lists(_in(0.0, 1.0), min_size=3, max_size=3),
    temps=st.tuples(st.integers(0, 255), st.integers(0, 255)),
)
def test_feedback_round_trip_within_one_count(ranges, motor_id, code, fractions, temps):
    fp, fv, ft = fractions
    fb = MotorFeedback(
        motor_id,
        code,
        (2 * fp - 1) * ranges.p_max_rad,
        (2 * fv - 1) * ranges.v_max_rad_s,
        (2 * ft - 1) * ranges.t_max_nm,
        *temps,
    )
    arb, data = encode_feedback(fb, ranges)
    back = decode_feedback(arb, data, {motor_id: ranges})
    assert (back.motor_id, back.error_code, back.temp_mos_c, back.temp_rotor_c) == (motor_id, code, *temps)
    assert abs(back.position_rad - fb.position_rad) <= damiao.quantum(-ranges.p_max_rad, ranges.p_max_rad, 16) * 1.001
    assert abs(back.velocity_rad_s - fb.velocity_rad_s) <= damiao.quantum(-ranges.v_max_rad_s, ranges.v_max_rad_s, 12) * 1.001
    assert abs(back.torque_nm - fb.torque_nm) <= damiao.quantum(-ranges.t_max_nm, ranges.t_max_nm, 12) * 1.001


@settings(max_examples=200, deadline=None)
@given(data=st.binary(min_size=8, max_size=8))
def test_any_command_frame_decodes_inside_its_ranges(data):
    if damiao.special_command_of(data) is not None:
        return
    cmd = decode_mit(data, R)
    assert -R.p_max_rad <= cmd.position_rad <= R.p_max_rad
    assert 0.0 <= cmd.kp <= R.kp_max and 0.0 <= cmd.kd <= R.kd_max


FUZZ_FRAMES = 100_000


def test_fuzz_decoder_100k_random_frames_only_typed_errors():
    rng = np.random.default_rng(1234)
    ranges = {m: R for m in (1, 2, 4, 5, 6, 7, 8)}
    # Mostly 8-byte frames on feedback ids, often with a matching motor nibble, so that many frames
    # get past the framing checks and exercise the field decoding; the rest is fully random.
    lengths = np.where(rng.random(FUZZ_FRAMES) < 0.8, 8, rng.integers(0, 9, size=FUZZ_FRAMES))
    feedback_ids = rng.choice([0x11, 0x12, 0x14, 0x15, 0x16, 0x17, 0x18, 0x13], FUZZ_FRAMES)
    ids = np.where(rng.random(FUZZ_FRAMES) < 0.8, feedback_ids, rng.integers(0, 0x800, FUZZ_FRAMES))
    payload = rng.integers(0, 256, size=(FUZZ_FRAMES, 8), dtype=np.uint8)
    matching = rng.random(FUZZ_FRAMES) < 0.7
    payload[matching, 0] = (payload[matching, 0] & 0xF0) | ((ids[matching] - 0x10) & 0x0F)
    decoded = rejected = 0
    for i in range(FUZZ_FRAMES):
        data = payload[i, : lengths[i]].tobytes()
        try:
            fb = decode_feedback(int(ids[i]), data, ranges)
        except CodecError:
            rejected += 1
            continue
        decoded += 1
        assert fb.motor_id in ranges and isinstance(fb.error_code, MotorError)
        assert -R.p_max_rad <= fb.position_rad <= R.p_max_rad
        assert -R.v_max_rad_s <= fb.velocity_rad_s <= R.v_max_rad_s
        assert -R.t_max_nm <= fb.torque_nm <= R.t_max_nm
    assert decoded + rejected == FUZZ_FRAMES
    # Both branches are exercised: plenty of valid frames and plenty of rejected ones.
    assert decoded > 10_000 and rejected > 10_000
