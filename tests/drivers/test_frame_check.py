"""An AO frame against its telescope's static data: each mismatch its own reason, NaN inside the mask used."""

import numpy as np
import pytest

from drivers.wire.frame_check import DEFAULT_MAX_SLOPE_RAD, StaticFrameCheck

MASK = np.array([[0, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1], [0, 1, 1, 0]], dtype=bool)
A = 7


def frame(value=1e-7):
    slopes = np.where(MASK, value, np.nan) * np.ones((2, 1, 1))
    return slopes, np.zeros(A)


@pytest.fixture
def check():
    return StaticFrameCheck(MASK, A)


def test_a_frame_of_the_static_data_passes_nan_inside_the_mask_too(check):
    slopes, commands = frame()
    assert check.reason(slopes, commands) is None
    slopes[0, 1, 1] = np.nan  # no measurement in one subaperture
    assert check.reason(slopes, commands) is None
    assert check.reason(np.float32(slopes), np.float32(commands)) is None
    assert check.reason(*frame(np.nan)) is None  # a frame without any measurement


@pytest.mark.parametrize("edit, reason", [
    (lambda s, c: (s[:, :3, :3], c), "grid mismatch"),
    (lambda s, c: (np.zeros((2, 5, 5)), c), "grid mismatch"),
    (lambda s, c: (s[:1], c), "grid mismatch"),
    (lambda s, c: (s, c[:-1]), "command count mismatch"),
    (lambda s, c: (s, np.zeros((A, 1))), "command count mismatch"),
    (lambda s, c: (np.where(np.isnan(s), 0.0, s), c), "mask mismatch"),
    (lambda s, c: (np.where(MASK, np.inf, np.nan) * np.ones((2, 1, 1)), c), "bad value"),
    (lambda s, c: (np.where(MASK, -np.inf, np.nan) * np.ones((2, 1, 1)), c), "bad value"),
    (lambda s, c: (s, np.full(A, np.nan)), "bad value"),
    (lambda s, c: (s, np.full(A, -np.inf)), "bad value"),
    (lambda s, c: (s * 1e4, c), "out of range"),
    (lambda s, c: (np.where(MASK, -2 * DEFAULT_MAX_SLOPE_RAD, np.nan) * np.ones((2, 1, 1)), c), "out of range"),
])
def test_each_mismatch_has_its_reason(check, edit, reason):
    assert check.reason(*edit(*frame())) == reason


def test_the_bounds_are_inclusive_and_the_command_bound_optional():
    slopes, commands = frame(DEFAULT_MAX_SLOPE_RAD)
    assert StaticFrameCheck(MASK, A).reason(slopes, commands + 1e300) is None  # no command bound
    bounded = StaticFrameCheck(MASK, A, max_command=10.0)
    assert bounded.reason(slopes, commands + 10.0) is None
    assert bounded.reason(slopes, commands - 10.5) == "out of range"
    with pytest.raises(ValueError, match="max_slope_rad"):
        StaticFrameCheck(MASK, A, max_slope_rad=0.0)
    with pytest.raises(ValueError, match="max_command"):
        StaticFrameCheck(MASK, A, max_command=-1.0)
