"""Turbulence theory, von Karman phase screens and the frozen-flow atmosphere, checked against theory.

Reference numbers are copied from the project's turbulence reference sheet
(``reference/theory.md``, "Turbulence theory for checking the plant"), for
r0 = 0.1 m at 500 nm, L0 = 25 m, D = 8.2 m, d = 1.1 m (VLTI UT pupil):

- von Karman D(r) at r = 0.1, 1, 8, 57 m: 5.26, 158.9, 1318, 1713 rad^2
- G-tilt rms, one axis: 3.20e-7 m/m (FFT+subharmonic screens: 3.26e-7)
- differential piston rms at B = 57 m: 2.52 um (FFT+subharmonic screens: 2.54 um)
- single-aperture piston PSD log-log slope over 1-20 Hz at 10 m/s for the annulus: -5.1 .. -5.6;
  asymptote f^(-17/3) (Conan, Rousset & Madec 1995)

Every statistical test uses a fixed seed; the sample sizes give a standard error
several times below the tolerance (measured scatter quoted at each test).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import welch

from hil_sim.atmosphere.frozen_flow import Atmosphere, FrozenFlowLayer, TurbulentLayer
from hil_sim.atmosphere.phase_screen import von_karman_screen, von_karman_screen_pair
from hil_sim import theory as tt

R0 = 0.1  # m at 500 nm
L0 = 25.0  # m
D_TEL = 8.2  # m, UT primary
D_OBS = 1.1  # m, UT central obstruction
PHASE_PER_OPD = 2 * np.pi / 500e-9  # rad per metre of OPD at 500 nm

# theory.md, von Karman structure function table (rad^2).
SF_REFERENCE = {0.1: 5.26, 1.0: 158.9, 8.0: 1318.0, 57.0: 1713.0}
GTILT_RMS_REF = 3.20e-7  # m/m, theory.md "Aperture averages"
DIFF_PISTON_RMS_REF = 2.52e-6  # m at B = 57 m, theory.md "Aperture averages"

# UT station coordinates in the VLTI frame (m), those of the vlti_gravity preset.
UT_STATIONS = np.array([(-9.925, -20.335), (14.887, 30.502), (44.915, 66.183), (103.306, 43.999)])


def annulus_grid(spacing_m: float, half_size_m: float = D_TEL / 2):
    """Square sample grid (cell centres) with the 8.2 m / 1.1 m annulus mask."""
    n = int(round(2 * half_size_m / spacing_m))
    g = (np.arange(n) - (n - 1) / 2) * spacing_m
    x, y = np.meshgrid(g, g)
    r = np.hypot(x, y)
    return x, y, (r <= D_TEL / 2) & (r >= D_OBS / 2)


# --------------------------------------------------------------------------- theory


class TestTheory:
    @pytest.mark.parametrize("r_m, expected", sorted(SF_REFERENCE.items()))
    def test_von_karman_structure_function_reference(self, r_m, expected):
        assert tt.structure_function_von_karman(r_m, R0, L0) == pytest.approx(expected, rel=0.01)

    def test_structure_function_at_zero_and_kolmogorov_limit(self):
        assert tt.structure_function_von_karman(0.0, R0, L0) == 0.0
        # theory.md: Kolmogorov gives 6.88 at r = r0.
        assert tt.structure_function_kolmogorov(0.1, R0) == pytest.approx(6.88)
        small = np.array([1e-6, 1e-4])
        np.testing.assert_allclose(
            tt.structure_function_von_karman(small, R0, 1e6), tt.structure_function_kolmogorov(small, R0), rtol=1e-3
        )

    def test_numerical_integral_equals_closed_form(self):
        r = np.array([0.05, 0.1, 1.0, 8.0, 57.0, 300.0])
        numeric = tt.structure_function_from_psd(r, R0, L0)
        closed = tt.structure_function_von_karman(r, R0, L0)
        # The PSD uses the customary 0.023 for 0.022896 (+0.46 %); the closed form is exact.
        np.testing.assert_allclose(numeric, closed * 0.023 / 0.0228956, rtol=1e-3)
        np.testing.assert_allclose(numeric, closed, rtol=0.01)

    def test_aperture_averages_reference(self):
        gtilt = np.sqrt(tt.gtilt_variance_one_axis(R0, L0, D_TEL, D_OBS))
        assert gtilt == pytest.approx(GTILT_RMS_REF, rel=0.01)
        dp = np.sqrt(tt.differential_piston_opd_variance_m2(57.0, R0, L0, D_TEL, D_OBS))
        assert dp == pytest.approx(DIFF_PISTON_RMS_REF, rel=0.01)
        # Phase flavour at 500 nm is the same number in rad^2.
        assert tt.differential_piston_variance(57.0, R0, L0, D_TEL, D_OBS) == pytest.approx(
            dp**2 * PHASE_PER_OPD**2, rel=1e-12
        )
        # Saturation (theory.md): beyond L0, differential piston -> 2 x single-aperture piston.
        single = tt.piston_opd_variance_m2(R0, L0, D_TEL, D_OBS)
        assert tt.differential_piston_opd_variance_m2(1000.0, R0, L0, D_TEL, D_OBS) == pytest.approx(2 * single, rel=0.01)

    def test_aperture_filter_limits(self):
        assert tt.aperture_filter(0.0, D_TEL, D_OBS) == 1.0
        assert tt.aperture_filter(0.0, D_TEL) == 1.0
        # Airy first zero at pi D k = 3.8317.
        assert abs(tt.aperture_filter(3.8317 / (np.pi * D_TEL), D_TEL)) < 1e-4
        with pytest.raises(ValueError, match="obstruction_m"):
            tt.aperture_filter(1.0, 1.0, 2.0)

    def test_phase_opd_conversion(self):
        assert tt.phase_to_opd_m(2 * np.pi) == pytest.approx(500e-9)
        assert tt.opd_to_phase_rad(1e-6, 2e-6) == pytest.approx(np.pi)

    def test_piston_psd_slope_1_to_20_hz(self):
        f = np.logspace(0, np.log10(20), 25)
        psd = tt.single_aperture_piston_psd_opd(f, 10.0, R0, L0, D_TEL, D_OBS)
        slope = np.polyfit(np.log(f), np.log(psd), 1)[0]
        assert -5.6 <= slope <= -5.1  # theory.md; measured -5.48

    def test_piston_psd_one_sided_integrates_to_variance(self):
        f = np.logspace(-4, 3, 180)
        psd = tt.single_aperture_piston_psd_opd(f, 10.0, R0, L0, D_TEL, D_OBS)
        variance = np.trapezoid(psd * f, np.log(f))
        assert variance == pytest.approx(tt.piston_opd_variance_m2(R0, L0, D_TEL, D_OBS), rel=0.02)

    def test_high_frequency_trend(self):
        assert tt.piston_psd_high_frequency_trend(2.0, 3.0, 1.0) == pytest.approx(3.0 * 2.0 ** (-17 / 3))
        # Far above 0.3 v/D the exact PSD follows the f^(-17/3) trend: a fit over a decade
        # (the Airy rings make the local slope ripple with period v/D in f). Measured -5.663.
        f = np.logspace(np.log10(30), np.log10(300), 60)
        p = tt.single_aperture_piston_psd_opd(f, 10.0, R0, L0, D_TEL, D_OBS)
        assert np.polyfit(np.log(f), np.log(p), 1)[0] == pytest.approx(-17 / 3, abs=0.05)


# --------------------------------------------------------------------------- screens


def _structure_function(screen: np.ndarray, lag_px: int, axis: int) -> float:
    """Mean squared difference at a lag of ``lag_px`` pixels along ``axis`` (0: y, 1: x)."""
    if axis == 1:
        return float(np.mean((screen[:, lag_px:] - screen[:, :-lag_px]) ** 2))
    return float(np.mean((screen[lag_px:, :] - screen[:-lag_px, :]) ** 2))


class TestPhaseScreen:
    PIXEL = 0.125  # m
    LAGS = np.array([2, 4, 8, 16, 32, 64])  # pixels: 0.25 .. 8 m

    @pytest.mark.parametrize("generator", ["single", "pair"])
    def test_structure_function_matches_von_karman(self, generator):
        """Rectangular 64 m x 256 m screens; both axes separately, 2 pixels to 8 m, within 10 %.

        Measured (this seed): ratios 0.97-0.98 at 2 px (power beyond Nyquist is missing),
        0.99-1.05 from 0.5 to 8 m; standard error of the mean <= 2 % at 8 m.
        """
        rng = np.random.default_rng(20240601)
        theory = tt.structure_function_von_karman(self.LAGS * self.PIXEL, R0, L0)
        sums = np.zeros((2, self.LAGS.size))
        n = 0
        for _ in range(4):
            if generator == "pair":
                screens = von_karman_screen_pair((512, 2048), self.PIXEL, R0, L0, rng)
            else:
                screens = (von_karman_screen((512, 2048), self.PIXEL, R0, L0, rng),
                           von_karman_screen((512, 2048), self.PIXEL, R0, L0, rng))
            for s in screens:
                assert s.shape == (512, 2048) and s.dtype == np.float64
                for axis in (0, 1):
                    sums[axis] += [_structure_function(s, int(lag), axis) for lag in self.LAGS]
                n += 1
        ratio = sums / n / theory
        np.testing.assert_array_less(np.abs(ratio - 1), 0.10, err_msg=f"D(r)/D_vK(r), rows = y, x: {ratio}")

    def test_subharmonics_restore_large_scales(self):
        """32 m screens with L0 = 100 m: without subharmonics D(8 m) is ~20 % low, with 3 levels right.

        Measured (this seed, 200 pairs): 0.81 without, within 4 % with (standard error ~1.5 %).
        """
        lag = 64
        theory = tt.structure_function_von_karman(lag * self.PIXEL, R0, 100.0)
        ratios = {}
        for levels in (0, 3):
            rng = np.random.default_rng(7)
            acc = [
                0.5 * (_structure_function(s, lag, 0) + _structure_function(s, lag, 1))
                for _ in range(200)
                for s in von_karman_screen_pair((256, 256), self.PIXEL, R0, 100.0, rng, levels)
            ]
            ratios[levels] = np.mean(acc) / theory
        assert ratios[0] < 0.9
        assert abs(ratios[3] - 1) < 0.10, ratios

    def test_pair_members_independent(self):
        a, b = von_karman_screen_pair((512, 1024), self.PIXEL, R0, L0, np.random.default_rng(3))
        ga, gb = np.diff(a, axis=1).ravel(), np.diff(b, axis=1).ravel()
        assert abs(np.corrcoef(ga, gb)[0, 1]) < 0.02
        assert np.var(ga) == pytest.approx(np.var(gb), rel=0.05)

    def test_reproducible_and_float32(self):
        s1 = von_karman_screen((64, 200), 0.1, R0, L0, np.random.default_rng(1))
        s2 = von_karman_screen((64, 200), 0.1, R0, L0, np.random.default_rng(1))
        s3 = von_karman_screen((64, 200), 0.1, R0, L0, np.random.default_rng(2))
        np.testing.assert_array_equal(s1, s2)
        assert not np.allclose(s1, s3)
        s32 = von_karman_screen((64, 201), 0.1, R0, L0, np.random.default_rng(1), dtype=np.float32)
        assert s32.dtype == np.float32 and s32.shape == (64, 201)

    @pytest.mark.parametrize(
        "kwargs, exc, match",
        [
            (dict(shape=(0, 10)), ValueError, "shape"),
            (dict(shape=(10,)), ValueError, "shape"),
            (dict(shape=(10, 10, 10)), ValueError, "shape"),
            (dict(shape=(10.5, 10)), ValueError, "shape"),
            (dict(shape=5), ValueError, "shape"),
            (dict(pixel_scale_m=0.0), ValueError, "pixel_scale_m"),
            (dict(pixel_scale_m=np.nan), ValueError, "pixel_scale_m"),
            (dict(r0_m=-0.1), ValueError, "r0_m"),
            (dict(L0_m=0.0), ValueError, "L0_m"),
            (dict(rng=42), TypeError, "rng"),
            (dict(subharmonic_levels=-1), ValueError, "subharmonic_levels"),
            (dict(dtype=np.int32), ValueError, "dtype"),
        ],
    )
    def test_bad_arguments(self, kwargs, exc, match):
        args = dict(shape=(16, 32), pixel_scale_m=0.1, r0_m=R0, L0_m=L0, rng=np.random.default_rng(0))
        args.update(kwargs)
        for func in (von_karman_screen, von_karman_screen_pair):
            with pytest.raises(exc, match=match):
                func(**args)


# --------------------------------------------------------------------------- atmosphere


@pytest.fixture(scope="module")
def pupil_statistics():
    """Pupil piston and G-tilt of 8.2 m / 1.1 m apertures on 1.6 km frozen-flow strips.

    Wind at 30 deg, 25 m/s for 64 s; four rows across the wind 30 m apart, each holding
    two apertures 57 m apart along the wind; sampled every 0.5 m of travel, 3 seeds.
    Measured scatter of the per-seed rms: ~3 % (diff. piston), ~2.5 % (G-tilt).
    """
    spacing = 0.15
    x, y, mask = annulus_grid(spacing)
    pair_x = mask[:, 1:] & mask[:, :-1]
    pair_y = mask[1:, :] & mask[:-1, :]
    direction = 30.0
    u = np.array([np.cos(np.radians(direction)), np.sin(np.radians(direction))])
    w = np.array([-u[1], u[0]])
    centres = np.array([row * 30.0 * w + along * u for row in range(4) for along in (0.0, 57.0)])
    px = x[None] + centres[:, 0, None, None]
    py = y[None] + centres[:, 1, None, None]
    footprint = (px.min(), px.max(), py.min(), py.max())
    speed, duration = 25.0, 64.0
    times = np.arange(0.0, duration, 0.5 / speed)
    piston, gx, gy = [], [], []
    for seed in range(3):
        atm = Atmosphere(R0, L0, [TurbulentLayer(0.0, 1.0, speed, direction)], 0.15, footprint, duration, seed=seed)
        sampler = atm.make_sampler(px, py)
        opd = np.empty(px.shape)
        for t in times:
            sampler.opd_m(t, out=opd)
            piston.append(opd[:, mask].mean(axis=1))
            gx.append((opd[:, :, 1:] - opd[:, :, :-1])[:, pair_x].mean(axis=1) / spacing)
            gy.append((opd[:, 1:, :] - opd[:, :-1, :])[:, pair_y].mean(axis=1) / spacing)
    piston = np.array(piston)
    return {"diff_piston": piston[:, 1::2] - piston[:, 0::2], "gx": np.array(gx), "gy": np.array(gy)}


class TestAtmospherePhysics:
    def test_differential_piston_57m(self, pupil_statistics):
        """theory.md: 2.52 um at B = 57 m. Measured 2.54 um (3 seeds)."""
        rms = np.sqrt(np.mean(pupil_statistics["diff_piston"] ** 2))
        assert rms == pytest.approx(DIFF_PISTON_RMS_REF, rel=0.15)

    def test_gtilt_one_axis(self, pupil_statistics):
        """theory.md: 3.20e-7 m/m (FFT+SH screens 3.26e-7). Measured 3.21e-7 (x), 3.29e-7 (y)."""
        for key in ("gx", "gy"):
            rms = np.sqrt(np.mean(pupil_statistics[key] ** 2))
            assert rms == pytest.approx(GTILT_RMS_REF, rel=0.15), key

    def test_single_aperture_piston_psd(self):
        """Piston of one 8.2 m annulus at 10 m/s: Welch PSD slope 1-20 Hz within -17/3 +- 0.5.

        Also the level: with cubic interpolation along the wind the sampled screen keeps
        the theoretical PSD; measured / theory stays within 15 % per band (measured 1.06,
        1.03, 1.00, 1.00 over 1-2, 2-5, 5-10, 10-20 Hz; slope -5.57, theory -5.48).
        """
        pixel, speed, fs, duration = 0.1, 10.0, 200.0, 100.0
        x, y, mask = annulus_grid(0.1)
        x, y = x[mask], y[mask]
        offsets = np.array([-40.0, 0.0, 40.0])  # three apertures across the wind (direction 200 deg)
        theta = np.radians(200.0)
        px = x[None] - np.sin(theta) * offsets[:, None]
        py = y[None] + np.cos(theta) * offsets[:, None]
        footprint = (px.min(), px.max(), py.min(), py.max())
        spectra = []
        for seed in range(2):
            atm = Atmosphere(R0, L0, [TurbulentLayer(0.0, 1.0, speed, 200.0)], pixel, footprint, duration, seed=seed)
            sampler = atm.make_sampler(px, py)
            times = np.arange(0.0, duration, 1 / fs)
            opd = np.empty(px.shape)
            piston = np.array([sampler.opd_m(t, out=opd).mean(axis=1) for t in times])
            f, p = welch(piston, fs=fs, nperseg=int(10 * fs), axis=0)
            spectra.append(p.mean(axis=1))
        psd = np.mean(spectra, axis=0)
        band = (f >= 1.0) & (f <= 20.0)
        slope = np.polyfit(np.log(f[band]), np.log(psd[band]), 1)[0]
        assert abs(slope - (-17 / 3)) < 0.5, slope
        theory = tt.single_aperture_piston_psd_opd(f[band], speed, R0, L0, D_TEL, D_OBS)
        ratio = psd[band] / theory
        for lo, hi in [(1, 2), (2, 5), (5, 10), (10, 20)]:
            sel = (f[band] >= lo) & (f[band] < hi)
            assert ratio[sel].mean() == pytest.approx(1.0, rel=0.15), (lo, hi, ratio[sel].mean())

    @pytest.mark.parametrize("direction", [45.0, 200.0])
    def test_frozen_flow_shift(self, direction):
        """Pattern over a pupil at t + dt = pattern at t shifted by v dt.

        Normalised cross-correlation over integer lags of a 0.1 m grid, parabolic sub-pixel
        peak; must agree within 0.05 of a 0.91 m subaperture. Measured error ~1 mm.
        """
        spacing, speed, dt = 0.1, 12.3, 0.0737
        g = np.arange(-70, 71) * spacing
        x, y = np.meshgrid(g, g)
        r = np.hypot(x, y)
        ii, jj = np.nonzero((r <= D_TEL / 2) & (r >= D_OBS / 2))
        atm = Atmosphere(R0, L0, [TurbulentLayer(0.0, 1.0, speed, direction)], 0.13, (-7.1, 7.1, -7.1, 7.1), 1.0, seed=11)
        sampler = atm.make_sampler(x, y)
        before, after = sampler.opd_m(0.31), sampler.opd_m(0.31 + dt)
        expected = speed * dt * np.array([np.cos(np.radians(direction)), np.sin(np.radians(direction))]) / spacing
        b = after[ii, jj] - after[ii, jj].mean()
        lag = 12
        corr = np.empty((2 * lag + 1, 2 * lag + 1))
        for ly in range(-lag, lag + 1):
            for lx in range(-lag, lag + 1):
                a = before[ii - ly, jj - lx]
                a = a - a.mean()
                corr[ly + lag, lx + lag] = a @ b / np.sqrt((a @ a) * (b @ b))
        ky, kx = np.unravel_index(np.argmax(corr), corr.shape)

        def vertex(cm: float, c0: float, cp: float) -> float:
            return 0.5 * (cm - cp) / (cm - 2 * c0 + cp)

        est = np.array([
            kx - lag + vertex(corr[ky, kx - 1], corr[ky, kx], corr[ky, kx + 1]),
            ky - lag + vertex(corr[ky - 1, kx], corr[ky, kx], corr[ky + 1, kx]),
        ])
        assert corr.max() > 0.99
        assert np.hypot(*(est - expected)) * spacing < 0.05 * 0.91, (est, expected)

    def test_multilayer_structure_function(self):
        """Paper's three layers (0/5/10 km, 5/10/15 m/s, 0/45/180 deg, 0.4/0.3/0.3): the summed OPD
        has the von Karman D(r) of the total r0 (within 10 %); layer r0 = r0 f^(-3/5).
        """
        layers = [
            TurbulentLayer(0.0, 0.4, 5.0, 0.0),
            TurbulentLayer(5000.0, 0.3, 10.0, 45.0),
            TurbulentLayer(10000.0, 0.3, 15.0, 180.0),
        ]
        atm = Atmosphere(R0, L0, layers, 0.1, (-50.0, 50.0, -50.0, 50.0), 20.0, seed=5)
        for lay, frozen in zip(atm.layers, atm.frozen_flow_layers):
            assert frozen.r0_m == pytest.approx(R0 * lay.cn2_fraction ** (-0.6))
        rng = np.random.default_rng(99)
        n = 4000
        for sep in (1.0, 4.0):
            acc = []
            for t in (0.0, 6.0, 12.0, 18.0):
                x0 = rng.uniform(-45, 45, n)
                y0 = rng.uniform(-45, 45, n)
                ang = rng.uniform(0, 2 * np.pi, n)
                w0 = atm.opd_m(x0, y0, t)
                w1 = atm.opd_m(x0 + sep * np.cos(ang), y0 + sep * np.sin(ang), t)
                acc.append(np.mean((w1 - w0) ** 2) * PHASE_PER_OPD**2)
            ratio = np.mean(acc) / tt.structure_function_von_karman(sep, R0, L0)
            assert ratio == pytest.approx(1.0, rel=0.10), (sep, ratio)

    def test_not_periodic_over_long_run(self):
        """60 s at 25 m/s over the four UT stations (130 m array): no pupil pattern ever repeats.

        A periodic screen of period P would give pattern(t + P/v) == pattern(t). We compare each
        UT's pupil pattern at t = 0 with every later frame (one frame per screen pixel of travel)
        and require the smallest relative rms difference after 1 s to stay large.
        """
        spacing, speed, duration = 0.3, 25.0, 60.0
        x, y, mask = annulus_grid(spacing)
        x, y = x[mask], y[mask]
        px = x[None] + UT_STATIONS[:, 0, None]
        py = y[None] + UT_STATIONS[:, 1, None]
        footprint = (-15.0, 108.0, -25.0, 71.0)
        atm = Atmosphere(R0, L0, [TurbulentLayer(0.0, 1.0, speed, 45.0)], 0.15, footprint, duration, seed=3)
        layer = atm.frozen_flow_layers[0]
        assert layer.screen_size_m[1] >= speed * duration + 130.0
        sampler = atm.make_sampler(px, py)

        def pattern(t: float) -> np.ndarray:
            w = sampler.opd_m(t)
            return w - w.mean(axis=1, keepdims=True)

        ref = pattern(0.0)
        scale = np.sqrt(np.mean(ref**2, axis=1))
        worst = np.inf
        for t in np.arange(1.0, duration + 1e-9, 0.15 / speed):
            diff = np.sqrt(np.mean((pattern(min(t, duration)) - ref) ** 2, axis=1)) / scale
            worst = min(worst, diff.min())
        assert worst > 0.3, worst
        # The end of the run is reachable; one step beyond is not.
        atm.opd_m(UT_STATIONS[:, 0], UT_STATIONS[:, 1], duration)
        with pytest.raises(ValueError, match="t_s"):
            atm.opd_m(UT_STATIONS[:, 0], UT_STATIONS[:, 1], duration + 0.01)


class TestAtmosphereInterface:
    FP = (-5.0, 5.0, -5.0, 5.0)

    def _atm(self, **kw):
        args = dict(r0_m=R0, L0_m=L0, layers=[TurbulentLayer(0.0, 1.0, 10.0, 45.0)], pixel_scale_m=0.2,
                    footprint=self.FP, duration_s=2.0, seed=1)
        args.update(kw)
        return Atmosphere(**args)

    def test_reproducible_from_seed(self):
        x = np.linspace(-4, 4, 50)
        a = self._atm(seed=1).opd_m(x, x, 1.3)
        b = self._atm(seed=1).opd_m(x, x, 1.3)
        c = self._atm(seed=2).opd_m(x, x, 1.3)
        d = self._atm(seed=None, rng=np.random.default_rng(1)).opd_m(x, x, 1.3)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, d)
        assert not np.allclose(a, c)
        # Layers get distinct streams.
        two = self._atm(layers=[TurbulentLayer(0, 0.5, 10.0, 45.0), TurbulentLayer(0, 0.5, 10.0, 45.0)])
        s0, s1 = (lay.screen_opd_m for lay in two.frozen_flow_layers)
        assert not np.allclose(s0, s1)

    def test_sampler_matches_generic_and_broadcasts(self):
        atm = self._atm(layers=[TurbulentLayer(0, 0.7, 10.0, 45.0), TurbulentLayer(1e4, 0.3, 7.0, 300.0)])
        x, y = np.meshgrid(np.linspace(-5, 5, 11), np.linspace(-5, 5, 7))
        sampler = atm.make_sampler(x, y)
        out = np.empty(x.shape)
        for t in (0.0, 0.123, 2.0):
            np.testing.assert_allclose(sampler.opd_m(t, out=out), atm.opd_m(x, y, t), rtol=0, atol=1e-15)
        ts = np.array([0.0, 0.5, 1.0])
        series = atm.opd_m(1.0, 2.0, ts)
        assert series.shape == (3,)
        np.testing.assert_allclose(series[1], atm.opd_m(1.0, 2.0, 0.5))

    def test_frozen_flow_sign(self):
        """W(x, t) = W0(x - v t): a point downwind later sees what was upwind earlier."""
        atm = self._atm(duration_s=0.5)
        v = np.array(atm.layers[0].velocity_m_s)
        p0 = np.array([-2.0, -1.0])
        np.testing.assert_allclose(atm.opd_m(*(p0 + v * 0.3), 0.3), atm.opd_m(*p0, 0.0), rtol=1e-6)

    def test_r0_at_wavelength(self):
        assert self._atm().r0_at(2.2e-6) == pytest.approx(R0 * (2.2e-6 / 500e-9) ** 1.2)

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="cn2_fraction"):
            self._atm(layers=[TurbulentLayer(0, 0.5, 10, 0), TurbulentLayer(0, 0.4, 10, 0)])
        with pytest.raises(ValueError, match="wind_direction_deg"):
            TurbulentLayer(0.0, 1.0, 10.0, 360.0)
        with pytest.raises(ValueError, match="wind_direction_deg"):
            TurbulentLayer(0.0, 1.0, 10.0, -1.0)
        with pytest.raises(ValueError, match="wind_speed_m_s"):
            TurbulentLayer(0.0, 1.0, -1.0, 0.0)
        with pytest.raises(ValueError, match="cn2_fraction"):
            TurbulentLayer(0.0, 0.0, 1.0, 0.0)
        with pytest.raises(ValueError, match="altitude_m"):
            TurbulentLayer(-5.0, 1.0, 1.0, 0.0)
        with pytest.raises(ValueError, match="seed"):
            self._atm(seed=None)
        with pytest.raises(ValueError, match="seed"):
            self._atm(rng=np.random.default_rng(0))
        with pytest.raises(ValueError, match="layers"):
            self._atm(layers=[])
        with pytest.raises(ValueError, match="footprint"):
            self._atm(footprint=(1.0, 0.0, 0.0, 1.0))
        with pytest.raises(ValueError, match="pixel_scale_m"):
            self._atm(pixel_scale_m=0.0)
        with pytest.raises(ValueError, match="duration_s"):
            self._atm(duration_s=-1.0)
        with pytest.raises(ValueError, match="max_pixels"):
            FrozenFlowLayer(TurbulentLayer(0, 1, 25.0, 0), R0, L0, 0.01, self.FP, 3600.0, np.random.default_rng(0))
        atm = self._atm()
        with pytest.raises(ValueError, match="footprint"):
            atm.opd_m(5.5, 0.0, 0.0)
        with pytest.raises(ValueError, match="footprint"):
            atm.make_sampler(np.array([0.0, 6.0]), np.array([0.0, 0.0]))
        with pytest.raises(ValueError, match="t_s"):
            atm.opd_m(0.0, 0.0, 2.5)
        with pytest.raises(ValueError, match="t_s"):
            atm.opd_m(0.0, 0.0, -0.1)
        with pytest.raises(ValueError, match="t_s"):
            atm.make_sampler(0.0, 0.0).opd_m(3.0)
