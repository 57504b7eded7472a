"""The residual-OPD fields of the status, against signals of known content (sines, constants, steps).

The generator here is the test's own: tones of chosen frequency and amplitude, whose mean,
rms, within-lambda/4 fraction and spectral peak are known in closed form.
"""

import json
import math

import numpy as np
import pytest

from prex_ctrl.runtime.status import json_safe
from prex_ctrl.runtime.status_series import (MAX_SERIES_POINTS, PSD_BINS, SERIES_RATE_HZ, ResidualOpdSeries,
                                             round_sig)

BASELINES = ["U1-U2", "U1-U3", "U2-U3"]
WAVELENGTH = 2.2e-6


def fed(rate_hz, status_hz, seconds, signal):
    s = ResidualOpdSeries(BASELINES, rate_hz, status_hz, WAVELENGTH)
    for k in range(int(round(seconds * rate_hz))):
        s.add(signal(k / rate_hz))
    return s


def tones(t):
    return [80e-9 * math.sin(2 * math.pi * 37.0 * t), 30e-9 + 0.0 * t, 40e-9 * math.sin(2 * math.pi * 5.0 * t)]


def test_statistics_of_the_last_second_are_those_of_the_signal():
    f = fed(1000.0, 10.0, 3.0, tones).fields()
    stats = f["stats"]
    assert stats["window_s"] == 1.0
    assert stats["rms_m"] == pytest.approx([80e-9 / math.sqrt(2), 30e-9, 40e-9 / math.sqrt(2)], rel=2e-3)
    assert stats["mean_m"][1] == pytest.approx(30e-9, rel=1e-3) and abs(stats["mean_m"][0]) < 1e-10
    assert stats["within_quarter_wave"] == [1.0, 1.0, 1.0]


def test_within_quarter_wave_counts_the_samples_below_lambda_over_4():
    # A triangle wave of amplitude lambda/2: |x| < lambda/4 half of the time.
    def triangle(t):
        phase = (t * 10.0) % 1.0
        x = (4 * phase - 1 if phase < 0.5 else 3 - 4 * phase) * WAVELENGTH / 2
        return [x, x, 0.0]

    stats = fed(1000.0, 10.0, 2.0, triangle).fields()["stats"]
    assert stats["within_quarter_wave"][0] == pytest.approx(0.5, abs=0.01)
    assert stats["within_quarter_wave"][2] == 1.0


def test_psd_peaks_at_the_tone_and_integrates_to_its_variance():
    f = fed(1000.0, 10.0, 4.0, tones).fields()
    psd = f["psd"]
    freq = np.array(psd["freq_hz"])
    p = np.array(psd["psd_m2_hz"], dtype=float)
    assert p.shape == (3, len(freq)) and len(freq) <= PSD_BINS
    assert freq[np.argmax(p[0])] == pytest.approx(37.0, rel=0.12)
    assert freq[np.argmax(p[2])] == pytest.approx(5.0, rel=0.25)
    # Parseval: the variance of a sine of amplitude A is A^2 / 2; the constant's is 0.
    assert psd["variance_m2"][0] == pytest.approx(80e-9 ** 2 / 2, rel=0.03)
    assert psd["variance_m2"][2] == pytest.approx(40e-9 ** 2 / 2, rel=0.03)
    assert psd["variance_m2"][1] < 1e-30
    assert psd["window_s"] == 4.0 and psd["resolution_hz"] == 2.0


def test_series_are_block_means_indexed_by_sample_and_bounded():
    ramp = lambda t: [t * 1e-6, -t * 1e-6, 0.0]  # noqa: E731 - the sample index in micrometres
    s = fed(1000.0, 10.0, 2.0, ramp)
    f = s.fields()
    d = f["decimation"]
    assert d == math.ceil(1000.0 / SERIES_RATE_HZ)
    series = f["series"]
    n = len(series["opd_m"][0])
    assert 2 <= n <= MAX_SERIES_POINTS
    first = series["first_index"]
    assert first + n * d == 2000  # the last complete block ends at the last sample
    # Block k spans samples first + k d ... first + (k+1) d - 1: its mean is at the block's middle.
    expect = [(first + k * d + (d - 1) / 2) / 1000.0 * 1e-6 for k in range(n)]
    assert series["opd_m"][0] == pytest.approx(expect, rel=1e-3)
    # The points of 1.5 status periods (0.15 s) or more: a display misses none at the status rate.
    assert n * d >= 150


@pytest.mark.parametrize("ft_hz, status_hz", [(1000.0, 10.0), (100.0, 10.0), (4000.0, 1.0), (1000.0, 100.0)])
def test_the_fields_stay_small_at_any_rate(ft_hz, status_hz):
    s = fed(ft_hz, status_hz, 5.0, tones)
    size = len(json.dumps(json_safe(s.fields())))
    assert size < 6000, size
    assert len(s.fields()["series"]["opd_m"][0]) <= MAX_SERIES_POINTS


def test_the_psd_is_carried_for_a_short_while_after_each_computation():
    s = ResidualOpdSeries(BASELINES, 1000.0, 10.0, WAVELENGTH)
    carried = []
    for k in range(8000):
        s.add(tones(k / 1000.0))
        if k % 100 == 99:  # a status every 0.1 s of samples
            carried.append("psd" in s.fields())
    # One every psd_every (4 s = 40 statuses), carried by the message that computed it and the next.
    assert sum(carried) == 2 * (8000 // s.psd_every) - 1 or sum(carried) == 2 * (8000 // s.psd_every)
    assert not any(carried[:19])


def test_missing_measurements_and_a_new_run():
    s = ResidualOpdSeries(BASELINES, 100.0, 10.0, WAVELENGTH)
    assert s.fields()["series"]["opd_m"] == [[], [], []] and "stats" not in s.fields()
    for k in range(400):
        s.add([np.nan, 1e-8, 1e-8 if k % 2 else np.nan])
    f = s.fields()
    assert f["stats"]["rms_m"][0] is None and f["stats"]["rms_m"][2] == pytest.approx(1e-8)
    assert all(v is None for v in f["series"]["opd_m"][0])
    # Constants have no variance; the NaNs (baseline 0 all, baseline 2 every other) do no harm.
    assert f["psd"]["variance_m2"][1] < 1e-30 and f["psd"]["variance_m2"][2] < 1e-30
    s.reset()
    assert s.count == 0 and s.fields()["count"] == 0


def test_round_sig_keeps_four_digits_and_gives_null_for_nan():
    assert round_sig([1.23456789e-7, -9.87654e3, 0.0, np.nan]) == [1.235e-7, -9877.0, 0.0, None]


def test_bad_rates_are_refused():
    with pytest.raises(ValueError, match="rate_hz"):
        ResidualOpdSeries(BASELINES, 0.0, 10.0, WAVELENGTH)
