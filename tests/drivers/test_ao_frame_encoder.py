"""`drivers.wire.ao.AOFrameEncoder`, the prepared per-telescope encoder of a real-time publisher.

It must send exactly what `encode_ao_frame` sends (every part, byte for byte), fall back to
the checked encoder's conversions for anything but the prepared layout, and refuse in its
constructor what the checked encoder refuses, with the same message.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.wire.ao import AOFrameEncoder, decode_ao_frame, encode_ao_frame


def _bytes(parts):
    return [bytes(p) for p in parts]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n, n_commands", [(1, 1), (9, 97), (40, 1400)])
def test_the_prepared_encoder_sends_the_checked_encoders_bytes(dtype, n, n_commands):
    rng = np.random.default_rng(n)
    encoder = AOFrameEncoder(7, "UT3", (2, n, n), n_commands, dtype)
    for counter, t_ns in [(0, 0), (1, 1_000_000), (2**63 - 1, -(2**63)), (123456789, 2**62)]:
        slopes = rng.standard_normal((2, n, n)).astype(dtype)
        slopes[:, 0, 0] = np.nan  # outside the subaperture mask
        commands = rng.standard_normal(n_commands).astype(dtype)
        fast = _bytes(encoder.encode(counter, t_ns, slopes, commands))
        checked = _bytes(encode_ao_frame(7, counter, t_ns, slopes, commands, telescope="UT3"))
        assert fast == checked
        frame = decode_ao_frame(encoder.encode(counter, t_ns, slopes, commands))
        assert (frame.counter, frame.timestamp_ns, frame.telescope) == (counter, t_ns, "UT3")
        np.testing.assert_array_equal(frame.residual_slopes, slopes)


def test_other_layouts_take_the_checked_encoders_conversions():
    encoder = AOFrameEncoder(1, "UT1", (2, 3, 3), 4, np.float64)
    slopes = np.arange(18.0).reshape(2, 3, 3)
    commands = np.arange(4.0)
    reference = _bytes(encode_ao_frame(1, 5, 6, slopes, commands, telescope="UT1"))
    # Big-endian, non-contiguous, a list, a numpy integer counter: converted as the checked encoder does.
    assert _bytes(encoder.encode(5, 6, slopes.astype(">f8"), commands)) == reference
    fortran = np.asfortranarray(slopes)
    assert _bytes(encoder.encode(np.int64(5), np.int64(6), fortran, commands)) == reference
    assert _bytes(encoder.encode(5, 6, slopes, list(commands))) == reference
    # float32 arrays for a float64 encoder travel as float32, as the checked encoder sends them.
    as32 = _bytes(encoder.encode(5, 6, slopes.astype(np.float32), commands.astype(np.float32)))
    assert as32 == _bytes(encode_ao_frame(1, 5, 6, slopes.astype(np.float32), commands.astype(np.float32),
                                          telescope="UT1"))


@pytest.mark.parametrize("counter, t_ns, message", [
    (-1, 0, "frame counter -1"), (2**63, 0, "non-negative int64"), (0, 2**63, "does not fit an int64"),
])
def test_out_of_range_integers_raise_as_in_the_checked_encoder(counter, t_ns, message):
    encoder = AOFrameEncoder(1, "UT1", (2, 2, 2), 3, np.float64)
    with pytest.raises(ValueError, match=message):
        encoder.encode(counter, t_ns, np.zeros((2, 2, 2)), np.zeros(3))


def test_a_wrong_shape_raises_the_checked_encoders_error():
    encoder = AOFrameEncoder(1, "UT1", (2, 2, 2), 3, np.float64)
    with pytest.raises(ValueError, match=r"residual_slopes must be \(2, N, N\)"):
        encoder.encode(0, 0, np.zeros((2, 2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"commands must be \(A,\)"):
        encoder.encode(0, 0, np.zeros((2, 2, 2)), np.zeros((3, 1)))


@pytest.mark.parametrize("kwargs, message", [
    (dict(telescope_id=70000, telescope="UT1"), "does not fit a uint16"),
    (dict(telescope_id=1, telescope="UT 1"), "printable ASCII"),
    (dict(telescope_id=1, telescope=""), "printable ASCII"),
])
def test_the_constructor_refuses_what_the_checked_encoder_refuses(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AOFrameEncoder(slopes_shape=(2, 2, 2), n_commands=3, dtype=np.float64, **kwargs)


def test_the_constructor_refuses_a_bad_shape_or_dtype():
    with pytest.raises(ValueError, match=r"\(2, N, N\)"):
        AOFrameEncoder(1, "UT1", (3, 2, 2), 3, np.float64)
    with pytest.raises(ValueError, match="not allowed on the wire"):
        AOFrameEncoder(1, "UT1", (2, 2, 2), 3, np.int32)
