"""POL slopes, covariance maps and the wind fit, on synthetic frozen flow.

The synthetic data: von Karman phase screens moved by v t with an exact
Fourier shift, W(x, t) = W0(x - v t), and the slopes taken as the
subaperture-averaged OPD gradient (a box filter in the Fourier domain),
sampled on a 9x9 grid with a round, obstructed pupil (68 valid subapertures,
like CIAO's).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft as sfft
from scipy.optimize import curve_fit

from prex_ctrl.estimation.covariance import (
    covariance_maps,
    map_separations,
    separation_offsets,
)
from prex_ctrl.estimation.subapertures import illuminated_centroids
from prex_ctrl.estimation.pol import (
    PolSlopeReconstructor,
    pol_slopes_batch,
    tip_tilt,
)
from prex_ctrl.estimation.wind_fit import (
    QUALITIES,
    QUALITY_AT_EDGE,
    QUALITY_LOW_SIGNAL,
    QUALITY_MULTIPLE_LAYERS,
    QUALITY_NO_PEAK,
    QUALITY_OK,
    QUALITY_TOO_CENTRAL,
    default_lags,
    estimate_wind,
    fit_gaussian_2d,
    fit_wind,
)

N = 9
PITCH = 8.2 / N
RATE = 500.0


# --------------------------------------------------------------------------- synthetic data


def pupil_mask(n: int = N, obstruction: float = 0.14) -> np.ndarray:
    """Round pupil with a central obstruction on an n x n grid."""
    c = (n - 1) / 2
    yy, xx = np.mgrid[:n, :n]
    r = np.hypot(yy - c, xx - c) / (n / 2)
    return (r <= 1.0) & (r >= obstruction)


MASK = pupil_mask()


def frozen_flow(layers, n_frames=1000, seed=0, mask=MASK, oversample=2, screen_subaps=48, l0=25.0):
    """POL slopes (T, 2, N, N) in m/m of frozen-flow layers [(speed, direction_deg, weight), ...]."""
    rng = np.random.default_rng(seed)
    n = mask.shape[0]
    m = screen_subaps * oversample
    k = sfft.fftfreq(m, PITCH / oversample)
    ky, kx = np.meshgrid(k, k, indexing="ij")
    psd = (kx**2 + ky**2 + 1 / l0**2) ** (-11 / 6)
    psd[0, 0] = 0.0
    box = np.sinc(kx * PITCH) * np.sinc(ky * PITCH)  # subaperture average
    transfer = (2j * np.pi * kx * box, 2j * np.pi * ky * box)  # d/dx, d/dy
    rows = (np.arange(n) * oversample)[:, None]
    cols = (np.arange(n) * oversample)[None, :]
    t = np.arange(n_frames) / RATE
    out = np.zeros((n_frames, 2, n, n))
    for speed, direction, weight in layers:
        w_hat = sfft.fft2(rng.standard_normal((m, m))) * np.sqrt(psd)
        vx, vy = speed * math.cos(math.radians(direction)), speed * math.sin(math.radians(direction))
        layer = np.empty_like(out)
        for start in range(0, n_frames, 100):
            tt = t[start : start + 100, None, None]
            shift = np.exp(-2j * np.pi * (kx * vx + ky * vy) * tt)  # W(x - v t)
            for c in range(2):
                layer[start : start + 100, c] = sfft.ifft2(w_hat * transfer[c] * shift).real[:, rows, cols]
        out += layer * math.sqrt(weight) / layer.std()
    out *= 1e-6  # ~1 urad rms, CIAO-like
    out[:, :, ~mask] = np.nan
    return out


def brute_force_maps(pol, mask, lags, binning=1):
    """The estimator written out separation by separation (test reference only)."""
    if binning > 1:  # block means over the valid samples
        blocks = pol[: pol.shape[0] // binning * binning].reshape(-1, binning, *pol.shape[1:])
        good = np.isfinite(blocks)
        with np.errstate(invalid="ignore"):
            pol = np.where(good, blocks, 0).sum(1) / good.sum(1)
        lags = [lag // binning for lag in lags]
    t_count, _, n, _ = pol.shape
    valid = np.isfinite(pol) & mask
    mu = np.where(valid, pol, 0).sum(0) / np.maximum(valid.sum(0), 1)
    g = np.where(valid, pol - mu, 0.0)
    v = valid.astype(float)
    out = np.full((len(lags), 2 * n - 1, 2 * n - 1), np.nan)
    for li, lag in enumerate(lags):
        ts = np.arange(t_count - lag)
        for dy in range(-(n - 1), n):
            for dx in range(-(n - 1), n):
                a = np.s_[:, :, max(0, -dy) : min(n, n - dy), max(0, -dx) : min(n, n - dx)]
                b = np.s_[:, :, max(0, dy) : min(n, n + dy), max(0, dx) : min(n, n + dx)]
                num = (g[ts][a] * g[ts + lag][b]).sum()
                cnt = (v[ts][a] * v[ts + lag][b]).sum()
                if cnt:
                    out[li, dy + n - 1, dx + n - 1] = num / cnt
    return out


def random_slopes(seed, t_count=150, n=7, dropout=0.03, offset=3.0):
    """i.i.d. slopes with large static offsets, random dropouts and one lost frame."""
    rng = np.random.default_rng(seed)
    mask = pupil_mask(n, 0.25)
    pol = rng.standard_normal((t_count, 2, n, n)) + offset * rng.standard_normal((1, 2, n, n))
    pol[:, :, ~mask] = np.nan
    lost = rng.random((t_count, n, n)) < dropout
    pol[:, 0][lost] = np.nan
    pol[:, 1][lost] = np.nan
    pol[t_count // 3] = np.nan
    return pol, mask


@pytest.fixture(scope="module")
def flow_10ms_45():
    return frozen_flow([(10.0, 45.0, 1.0)], seed=11)


# --------------------------------------------------------------------------- covariance maps


@pytest.mark.parametrize("method", ["gemm", "fft"])
@pytest.mark.parametrize("binning, lags", [(1, [0, 1, 4, 9]), (3, [0, 3, 12, 27])])
def test_batch_maps_equal_the_estimator_written_out(method, binning, lags):
    pol, mask = random_slopes(1)
    maps, counts = covariance_maps(pol, mask, lags, binning=binning, method=method, return_counts=True)
    reference = brute_force_maps(pol, mask, lags, binning)
    assert maps.shape == (4, 13, 13) and counts.shape == (4, 13, 13)
    np.testing.assert_array_equal(np.isnan(maps), np.isnan(reference))
    np.testing.assert_allclose(maps, reference, rtol=0, atol=1e-12)
    assert np.all(counts == np.rint(counts)) and np.all(counts >= 0)


def test_pair_counts_of_a_full_square():
    mask = np.ones((3, 3), bool)
    pol = np.random.default_rng(0).standard_normal((20, 2, 3, 3))
    _, counts = covariance_maps(pol, mask, [0, 5], return_counts=True)
    dx, dy = map_separations(3)
    per_frame = (3 - np.abs(dx)) * (3 - np.abs(dy))
    np.testing.assert_array_equal(counts[0], 2 * 20 * per_frame)  # both axes
    np.testing.assert_array_equal(counts[1], 2 * 15 * per_frame)


def test_peak_sign_is_plus_v_dt():
    """frame[t+1] = frame[t] moved one column to +x (v along +x): peak at dx = +1, dy = 0."""
    rng = np.random.default_rng(5)
    base = rng.standard_normal((2, 40, 40))
    mask = np.ones((8, 8), bool)
    # W(x, t) = W0(x - v t): frame t shows columns shifted right by t
    pol = np.stack([base[:, 10:18, 10 - t : 18 - t] for t in range(10)])
    maps = covariance_maps(pol, mask, [1, 2])
    dx, dy = map_separations(8)
    for li, lag in enumerate([1, 2]):
        k = np.nanargmax(maps[li])
        assert (dx.flat[k], dy.flat[k]) == (lag, 0)
    # and along y, with the frozen-flow generator: v at 90 deg peaks at dy > 0
    flow = frozen_flow([(15.0, 90.0, 1.0)], n_frames=300, seed=6)
    m = covariance_maps(flow, MASK, [100])[0]
    dx, dy = map_separations(N)
    k = np.nanargmax(m)
    assert dy.flat[k] == round(15.0 * 100 / RATE / PITCH) and dx.flat[k] == 0


def test_nan_subapertures_are_excluded_without_bias(flow_10ms_45):
    # Static offsets of 20 sigma: a zero-filled dropout would bias the map by ~(20 sigma)^2 * 5%.
    rng = np.random.default_rng(7)
    pol = flow_10ms_45 + 20e-6 * rng.standard_normal((1, 2, N, N))
    lossy = pol.copy()
    lost = rng.random((pol.shape[0], N, N)) < 0.05
    lossy[:, 0][lost] = np.nan
    lossy[:, 1][lost] = np.nan
    lossy[100:103] = np.nan  # lost frames
    lags = [0, 45, 126]
    clean = covariance_maps(pol, MASK, lags)
    maps = covariance_maps(lossy, MASK, lags)
    variance = clean[0, N - 1, N - 1]
    interior = np.isfinite(clean) & (covariance_maps(pol, MASK, lags, return_counts=True)[1] > 4000)
    assert np.max(np.abs(maps - clean)[interior]) < 0.05 * variance
    assert abs(np.mean((maps - clean)[interior])) < 0.005 * variance
    e_clean = estimate_wind(pol, MASK, RATE, PITCH)
    e_lossy = estimate_wind(lossy, MASK, RATE, PITCH)
    assert e_lossy.quality == QUALITY_OK
    assert e_lossy.speed_m_s == pytest.approx(e_clean.speed_m_s, abs=0.1)
    assert e_lossy.direction_deg == pytest.approx(e_clean.direction_deg, abs=0.5)


# --------------------------------------------------------------------------- wind


def test_gaussian_fit_matches_scipy_curve_fit():
    rng = np.random.default_rng(8)
    yy, xx = np.mgrid[-2:3, -2:3].astype(float)

    def model(xy, a, x0, y0, sx, sy, c):
        x, y = xy
        return a * np.exp(-0.5 * ((x - x0) ** 2 / sx**2 + (y - y0) ** 2 / sy**2)) + c

    truth = (3e-12, 0.31, -0.42, 0.9, 1.2, -2e-13)
    z = model((xx.ravel(), yy.ravel()), *truth) + 5e-14 * rng.standard_normal(25)
    p0 = [z.max(), 0, 0, 1, 1, z.min()]
    params, cov, ok = fit_gaussian_2d(xx, yy, z, p0)
    ref, ref_cov = curve_fit(model, (xx.ravel(), yy.ravel()), z, p0=p0)
    assert ok
    np.testing.assert_allclose(params, ref, rtol=1e-5, atol=1e-18)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(ref_cov)), rtol=1e-3)


@pytest.mark.parametrize(
    "speed, direction, seed",
    [(5.0, 30.0, 21), (10.0, 45.0, 22), (15.0, 200.0, 23), (20.0, 120.0, 24), (25.0, 290.0, 25)],
)
def test_wind_recovered_from_two_seconds(speed, direction, seed):
    pol = frozen_flow([(speed, direction, 1.0)], seed=seed)
    result = estimate_wind(pol, MASK, RATE, PITCH)
    assert result.quality == QUALITY_OK, [(l.lag_frames, l.quality) for l in result.lags]
    assert result.speed_m_s == pytest.approx(speed, rel=0.05)
    assert abs((result.direction_deg - direction + 180) % 360 - 180) < (6.0 if speed < 8 else 2.0)
    assert result.vx_m_s == pytest.approx(speed * math.cos(math.radians(direction)), abs=0.05 * speed)
    assert result.vy_m_s == pytest.approx(speed * math.sin(math.radians(direction)), abs=0.05 * speed)
    # errors: finite, positive and not absurdly off the truth
    assert 0 < result.speed_err_m_s < 0.1 * speed and 0 < result.direction_err_deg < 10
    assert abs(result.speed_m_s - speed) < 4 * result.speed_err_m_s + 0.1
    assert 0 <= result.direction_deg < 360
    assert result.layers[0]["speed_m_s"] == result.speed_m_s and 0.5 < result.layers[0]["strength"] <= 1.1
    used = [l for l in result.lags if l.quality == QUALITY_OK]
    for lag in used:  # every offset's own velocity agrees
        assert math.hypot(*lag.velocity_m_s) == pytest.approx(speed, rel=0.1)


def test_float32_products_give_the_float64_wind(flow_10ms_45):
    lags = default_lags(RATE, PITCH, 1000)
    batch = estimate_wind(flow_10ms_45, MASK, RATE, PITCH, lags, binning=1, dtype=np.float64)
    assert batch.quality == QUALITY_OK
    single = estimate_wind(flow_10ms_45, MASK, RATE, PITCH, lags, binning=1)  # float32 products
    assert single.speed_m_s == pytest.approx(batch.speed_m_s, rel=1e-5)
    assert single.direction_deg == pytest.approx(batch.direction_deg, rel=1e-5)


def test_binning_changes_little_even_with_noise(flow_10ms_45):
    """Block averages keep the white noise averaged (keeping every 4th pair would not)."""
    noisy = flow_10ms_45 + 1e-6 * np.random.default_rng(17).standard_normal(flow_10ms_45.shape)
    lags = default_lags(RATE, PITCH, 1000, binning=4)
    full = estimate_wind(noisy, MASK, RATE, PITCH, lags, binning=1)
    binned = estimate_wind(noisy, MASK, RATE, PITCH, lags)  # default binning: 4 for CIAO
    assert full.quality == binned.quality == QUALITY_OK
    assert binned.speed_m_s == pytest.approx(full.speed_m_s, abs=0.5 * full.speed_err_m_s)
    assert binned.direction_deg == pytest.approx(full.direction_deg, abs=0.5 * full.direction_err_deg)
    with pytest.raises(ValueError, match="multiples of binning = 4"):
        estimate_wind(noisy, MASK, RATE, PITCH, [10, 20], binning=4)


@pytest.mark.parametrize("value", [0.0, 3e-7, "per-subaperture"])
def test_constant_slopes_give_no_peak_and_no_velocity(value):
    if value == "per-subaperture":
        frame = np.random.default_rng(9).standard_normal((2, N, N)) * 1e-6
        pol = np.repeat(frame[None], 600, axis=0)
    else:
        pol = np.full((600, 2, N, N), value)
    pol[:, :, ~MASK] = np.nan
    result = estimate_wind(pol, MASK, RATE, PITCH)
    assert result.quality == QUALITY_NO_PEAK
    for v in (result.speed_m_s, result.direction_deg, result.vx_m_s, result.vy_m_s):
        assert math.isnan(v)
    assert result.layers == []


def test_slow_layer_is_too_central():
    pol = frozen_flow([(1.0, 60.0, 1.0)], seed=12)
    result = estimate_wind(pol, MASK, RATE, PITCH)
    assert result.quality == QUALITY_TOO_CENTRAL
    assert math.isnan(result.speed_m_s)


def test_peak_beyond_the_rim_is_at_edge():
    pol = frozen_flow([(25.0, 0.0, 1.0)], seed=13)
    lag = round(7.8 * PITCH / 25.0 * RATE)  # peak at dx = 7.8 of 8
    result = estimate_wind(pol, MASK, RATE, PITCH, [lag])
    assert result.quality == QUALITY_AT_EDGE and math.isnan(result.speed_m_s)


def test_white_noise_is_low_signal():
    pol = 1e-6 * np.random.default_rng(14).standard_normal((1000, 2, N, N))
    pol[:, :, ~MASK] = np.nan
    result = estimate_wind(pol, MASK, RATE, PITCH)
    assert result.quality == QUALITY_LOW_SIGNAL and math.isnan(result.speed_m_s)


def test_two_strong_layers_are_flagged():
    pol = frozen_flow([(10.0, 0.0, 0.5), (15.0, 180.0, 0.5)], seed=15)
    result = estimate_wind(pol, MASK, RATE, PITCH)
    assert result.quality == QUALITY_MULTIPLE_LAYERS
    assert len(result.layers) >= 2
    speeds = sorted(layer["speed_m_s"] for layer in result.layers[:2])
    assert speeds[0] == pytest.approx(10.0, rel=0.2) and speeds[1] == pytest.approx(15.0, rel=0.2)


def test_result_dict_has_the_cli_keys(flow_10ms_45):
    d = estimate_wind(flow_10ms_45, MASK, RATE, PITCH).to_dict()
    for key in ("speed_m_s", "direction_deg", "vx_m_s", "vy_m_s", "speed_err_m_s", "direction_err_deg",
                "quality", "layers"):
        assert key in d
    assert set(d["layers"][0]) == {"speed_m_s", "direction_deg", "strength"}
    assert d["quality"] in QUALITIES


# --------------------------------------------------------------------------- validation


def test_shape_and_dtype_errors_name_the_array():
    pol = np.zeros((10, 2, N, N))
    with pytest.raises(ValueError, match=r"pol_slopes: expected shape \(T, 2, 9, 9\)"):
        covariance_maps(pol[:, :, :8], MASK, [1])
    with pytest.raises(TypeError, match="pol_slopes: expected real"):
        covariance_maps(pol.astype(complex), MASK, [1])
    with pytest.raises(ValueError, match=r"subap_mask: expected shape \(N, N\)"):
        covariance_maps(pol, MASK[:, :8], [1])
    with pytest.raises(TypeError, match="subap_mask: expected a boolean"):
        covariance_maps(pol, MASK * 0.5, [1])
    with pytest.raises(ValueError, match="lags_frames: offsets must be >= 0"):
        covariance_maps(pol, MASK, [-1])
    with pytest.raises(ValueError, match="lags_frames: offset 10 frames >= the number of frames 10"):
        covariance_maps(pol, MASK, [10])
    with pytest.raises(TypeError, match="lags_frames: expected integer"):
        covariance_maps(pol, MASK, [1.5])
    with pytest.raises(ValueError, match=r"maps: expected shape"):
        fit_wind(np.zeros((2, 16, 16)), [1, 2], RATE, PITCH)
    with pytest.raises(ValueError, match="lags_frames: expected 2 offsets"):
        fit_wind(np.zeros((2, 17, 17)), [1], RATE, PITCH)
    with pytest.raises(ValueError, match="pitch_m"):
        estimate_wind(pol, MASK, RATE, -1.0, [1])


# --------------------------------------------------------------------------- POL slopes


def _loop_data(k, seed=10, t_count=40, a=7):
    rng = np.random.default_rng(seed)
    v = int(MASK.sum())
    im = rng.standard_normal((2 * v, a))
    commands = rng.standard_normal((t_count, a))
    open_loop = rng.standard_normal((t_count, 2, N, N))
    open_loop[:, :, ~MASK] = np.nan
    applied = np.vstack([np.zeros((k, a)), commands])[:t_count]  # V[n-k], flat mirror before the start
    dm = applied @ im.T
    residual = open_loop.copy()
    residual[:, 0, MASK] -= dm[:, :v]
    residual[:, 1, MASK] -= dm[:, v:]
    return im, commands, open_loop, residual


@pytest.mark.parametrize("k", [0, 1, 2])
@pytest.mark.parametrize("initial", ["first", "zeros", "nan"])
def test_pol_streaming_equals_batch_and_recovers_open_loop(k, initial):
    im, commands, open_loop, residual = _loop_data(k)
    batch = pol_slopes_batch(residual, commands, im, MASK, k, initial=initial)
    rec = PolSlopeReconstructor(im, MASK, k, initial=initial)
    stream = []
    for n in range(len(commands)):
        stream.append(rec.update(residual[n], commands[n]))
        assert rec.valid == (n >= k)
    stream = np.array(stream)
    np.testing.assert_allclose(stream, batch, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(batch[k:], open_loop[k:], atol=1e-12)  # exact once V[n-k] is known
    assert np.all(np.isnan(batch[:, :, ~MASK]))
    if initial == "zeros":
        np.testing.assert_allclose(batch, open_loop, atol=1e-12)  # the loop started flat
    if initial == "nan":
        assert np.all(np.isnan(batch[:k]))
    if initial == "first" and k:
        v = int(MASK.sum())
        expected = residual[0, 0, MASK] + (im @ commands[0])[:v]
        np.testing.assert_allclose(batch[0, 0, MASK], expected)


def test_pol_accepts_a_sparse_interaction_matrix():
    import scipy.sparse as sp

    im, commands, _, residual = _loop_data(2)
    dense = pol_slopes_batch(residual, commands, im, MASK, 2)
    sparse = pol_slopes_batch(residual, commands, sp.csr_matrix(im), MASK, 2)
    np.testing.assert_allclose(sparse, dense, atol=1e-12)
    rec = PolSlopeReconstructor(sp.csc_matrix(im), MASK, 2)
    np.testing.assert_allclose(rec.update(residual[0], commands[0]), dense[0], atol=1e-12)


def test_pol_errors_name_the_array():
    im, commands, _, residual = _loop_data(1)
    with pytest.raises(ValueError, match=r"interaction_matrix: expected shape \(136, A\)"):
        PolSlopeReconstructor(im[:-1], MASK, 1)
    rec = PolSlopeReconstructor(im, MASK, 1)
    with pytest.raises(ValueError, match=r"residual_slopes: expected shape \(2, 9, 9\)"):
        rec.update(residual[0, :, :8], commands[0])
    with pytest.raises(ValueError, match=r"commands: expected shape \(7,\)"):
        rec.update(residual[0], commands[0, :6])
    with pytest.raises(TypeError, match="commands: expected real"):
        rec.update(residual[0], commands[0].astype(complex))
    with pytest.raises(ValueError, match=r"commands: expected shape \(40, 7\)"):
        pol_slopes_batch(residual, commands[1:], im, MASK, 1)
    with pytest.raises(ValueError, match=r"residual_slopes: expected shape \(T, 2, 9, 9\)"):
        pol_slopes_batch(residual[0], commands, im, MASK, 1)
    with pytest.raises(ValueError, match="loop_delay_frames"):
        PolSlopeReconstructor(im, MASK, -1)
    with pytest.raises(ValueError, match="initial: expected one of"):
        PolSlopeReconstructor(im, MASK, 1, initial="last")


def test_tip_tilt_is_the_nan_aware_pupil_mean():
    rng = np.random.default_rng(16)
    pol = rng.standard_normal((5, 2, N, N))
    pol[:, :, ~MASK] = 99.0  # outside the mask: ignored even when finite
    pol[1, 0, 4, 1] = np.nan  # a lost x-slope in frame 1
    pol[3] = np.nan  # a lost frame
    tt = tip_tilt(pol, MASK)
    assert tt.shape == (5, 2)
    np.testing.assert_allclose(tt[0], pol[0][:, MASK].mean(axis=1))
    keep = MASK.copy()
    keep[4, 1] = False
    assert tt[1, 0] == pytest.approx(pol[1, 0][keep].mean())
    assert tt[1, 1] == pytest.approx(pol[1, 1][MASK].mean())
    assert np.all(np.isnan(tt[3]))
    np.testing.assert_allclose(tip_tilt(pol[0], MASK), tt[0])
    with pytest.raises(ValueError, match=r"pol_slopes: expected shape"):
        tip_tilt(pol[:, :, :8], MASK)


# --------------------------------------------------------------------------- lit centroids


def test_lit_centroids_of_an_annulus():
    diameter, obstruction, n = 8.2, 1.116, 9
    mask = np.ones((n, n), bool)
    offsets, fraction = illuminated_centroids(mask, diameter, obstruction, supersampling=128)
    pitch = diameter / n
    # Lit area = the annulus (to the sampling's resolution).
    assert fraction.sum() * pitch**2 == pytest.approx(math.pi / 4 * (diameter**2 - obstruction**2), rel=2e-4)
    # Fully lit squares keep their centre; partly lit ones shift towards the lit side,
    # mirror-symmetrically.
    full = fraction == 1.0
    assert full.sum() > 30 and np.all(offsets[:, full] == 0)
    assert offsets[1, 0, 2] > 0.1 and offsets[0, 2, 0] > 0.1  # outer rim: inwards
    assert offsets[1, n // 2 - 1, n // 2] < 0  # next to the obstruction: outwards
    np.testing.assert_allclose(offsets[0], -offsets[0][:, ::-1], atol=1e-12)
    np.testing.assert_allclose(offsets[1], -offsets[1][::-1, :], atol=1e-12)
    np.testing.assert_allclose(offsets[0], offsets[1].T, atol=1e-12)
    with pytest.raises(ValueError, match="obstruction"):
        illuminated_centroids(mask, 8.2, 9.0)


def test_separation_offsets_average_the_pairs():
    mask = pupil_mask()
    n = mask.shape[0]
    assert np.all(separation_offsets(mask, np.zeros((2, n, n))) == 0)
    # A common shift of every subaperture cancels in every separation.
    np.testing.assert_allclose(separation_offsets(mask, np.full((2, n, n), 0.3)), 0.0, atol=1e-15)
    # One subaperture moved by +a in x: pairs starting at it see -a, pairs ending at it +a,
    # each bin divided by its pair count.
    offsets = np.zeros((2, n, n))
    i0, j0, a = 4, 1, 0.2
    offsets[0, i0, j0] = a
    expected = np.zeros((2 * n - 1, 2 * n - 1))
    counts = np.zeros_like(expected)
    for (ip, jp) in zip(*np.nonzero(mask)):
        for (iq, jq) in zip(*np.nonzero(mask)):
            b = (iq - ip + n - 1, jq - jp + n - 1)
            counts[b] += 1
            expected[b] += offsets[0, iq, jq] - offsets[0, ip, jp]
    expected = np.where(counts > 0, expected / np.maximum(counts, 1), 0)
    out = separation_offsets(mask, offsets)
    np.testing.assert_allclose(out[0], expected, atol=1e-15)
    assert np.all(out[1] == 0)
    with pytest.raises(ValueError, match="position_offsets"):
        separation_offsets(mask, np.zeros((2, n - 1, n - 1)))


def test_fit_wind_locates_the_peak_in_true_separations(flow_10ms_45):
    lags = default_lags(RATE, PITCH, 1000)
    maps, counts = covariance_maps(flow_10ms_45, pupil_mask(), lags, return_counts=True)
    plain = fit_wind(maps, lags, RATE, PITCH, counts=counts)
    shift = np.zeros((2,) + maps.shape[1:])
    shift[0] += 0.1  # every pixel 0.1 subaperture further along +x
    moved = fit_wind(maps, lags, RATE, PITCH, counts=counts, separation_offsets=shift)
    for a, b in zip(plain.lags, moved.lags):
        if a.quality == QUALITY_OK:
            assert b.displacement_subaps[0] == pytest.approx(a.displacement_subaps[0] + 0.1, abs=1e-6)
            assert b.displacement_subaps[1] == pytest.approx(a.displacement_subaps[1], abs=1e-6)
    with pytest.raises(ValueError, match="separation_offsets"):
        fit_wind(maps, lags, RATE, PITCH, separation_offsets=shift[:, :-1])
