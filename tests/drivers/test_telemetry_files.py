"""Telemetry files: the record's checks, NPZ (version 1) and AOT FITS round trips.

Arrays are compared for exact equality: both formats store float64 as float64 (AOT
images keep the array's dtype; only AOT's time lists are float64, exact for frame counters
below 2**53). The pitch comes back from AOT as enclosing_diameter / N, equal to rounding.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

aotpy = pytest.importorskip("aotpy")

from drivers.files.aot_mapping import ESTIMATE_UID  # noqa: E402
from drivers.files.aot_read import read_aot, read_atmospheric_estimate  # noqa: E402
from drivers.files.aot_write import verify_aot, write_aot, write_atmospheric_estimate  # noqa: E402
from drivers.files.npz import read_npz, write_npz  # noqa: E402
from drivers.files.record import TelemetryRecord, grid_from_vector, valid_vector  # noqa: E402

ARCSEC = np.pi / 648000.0
N_FRAMES, N_ACT = 40, 62  # 60-actuator HODM + tip-tilt, like CIAO


def ciao_mask() -> np.ndarray:
    """9 x 9 annulus: subapertures whose centres lie 0.5 to 4.5 pitches from the centre."""
    i, j = np.mgrid[:9, :9] - 4
    r = np.hypot(i, j)
    return (r >= 0.5) & (r <= 4.5)


def make_record(rng: np.random.Generator, **overrides) -> TelemetryRecord:
    mask = ciao_mask()
    v = int(mask.sum())
    fields = dict(
        frame_rate_hz=500.0, subap_pitch_m=8.2 / 9, subap_mask=mask,
        residual_slopes=grid_from_vector(rng.normal(0, 1e-6, (N_FRAMES, 2 * v)), mask),
        dm_commands=rng.normal(0, 1e-7, (N_FRAMES, N_ACT)),
        interaction_matrix=rng.normal(0, 1.0, (2 * v, N_ACT)), loop_delay_frames=2,
        frame_counter=np.arange(N_FRAMES, dtype=np.int64) + 123_456_789_012,
        timestamp_s=1.7e9 + np.arange(N_FRAMES) / 500.0,
        telescope="UT1", telescope_diameter_m=8.2, central_obstruction_m=1.116,
        wfs_wavelength_m=1.95e-6, pixel_scale_arcsec=0.5, r0_m=0.1, L0_m=25.0,
        layer_altitudes_m=np.array([0.0, 5e3, 10e3]), layer_weights=np.array([0.4, 0.3, 0.3]),
        layer_wind_speeds_m_s=np.array([5.0, 10.0, 15.0]),
        layer_wind_directions_deg=np.array([0.0, 45.0, 180.0]))
    fields.update(overrides)
    return TelemetryRecord(**fields)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20210521)


ARRAY_FIELDS = ("subap_mask", "residual_slopes", "dm_commands", "interaction_matrix",
                "pol_slopes", "frame_counter", "timestamp_s", "layer_altitudes_m",
                "layer_weights", "layer_wind_speeds_m_s", "layer_wind_directions_deg")
SCALAR_FIELDS = ("frame_rate_hz", "loop_delay_frames", "telescope", "telescope_diameter_m",
                 "central_obstruction_m", "wfs_wavelength_m", "r0_m", "L0_m")


def assert_same(a: TelemetryRecord, b: TelemetryRecord, fields=ARRAY_FIELDS + SCALAR_FIELDS):
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, name
            assert x.dtype == y.dtype, name
            assert np.array_equal(x, y, equal_nan=True), name
        else:
            assert x == y, name


# -- the record -------------------------------------------------------------------------


def test_ciao_mask_has_68_valid_subapertures():
    assert ciao_mask().sum() == 68


def test_valid_vector_row_order(rng):
    rec = make_record(rng)
    vec = rec.valid_vector(rec.residual_slopes)
    assert vec.shape == (N_FRAMES, 136)
    rows, cols = np.nonzero(rec.subap_mask)  # row-major
    assert np.array_equal(vec[:, :68], rec.residual_slopes[:, 0, rows, cols])
    assert np.array_equal(vec[:, 68:], rec.residual_slopes[:, 1, rows, cols])
    assert np.array_equal(grid_from_vector(vec, rec.subap_mask), rec.residual_slopes,
                          equal_nan=True)
    assert valid_vector(rec.residual_slopes[0], rec.subap_mask).shape == (136,)


def test_record_sizes(rng):
    rec = make_record(rng)
    assert (rec.n_frames, rec.n_valid, rec.n_actuators) == (N_FRAMES, 68, N_ACT)


@pytest.mark.parametrize("change, message", [
    (lambda r: {"residual_slopes": r.residual_slopes[:, :, :8, :8]},
     r"residual_slopes: expected shape \(T, 2, 9, 9\) matching subap_mask, got \(40, 2, 8, 8\)"),
    (lambda r: {"dm_commands": r.dm_commands[:-1]}, r"dm_commands: expected shape \(40, A\)"),
    (lambda r: {"interaction_matrix": r.interaction_matrix[:-1]},
     r"interaction_matrix: expected shape \(2V, A\) = \(136, 62\)"),
    (lambda r: {"subap_mask": r.subap_mask.astype(int)}, "subap_mask: expected dtype bool"),
    (lambda r: {"dm_commands": None}, "dm_commands: required together with"),
    (lambda r: {"loop_delay_frames": None}, "loop_delay_frames: required"),
    (lambda r: {"loop_delay_frames": 1.5}, "loop_delay_frames: expected a non-negative integer"),
    (lambda r: {"residual_slopes": None, "dm_commands": None, "interaction_matrix": None},
     "pol_slopes: required"),
    (lambda r: {"residual_slopes": np.nan_to_num(r.residual_slopes)},
     "residual_slopes: expected NaN outside subap_mask"),
    (lambda r: {"frame_counter": r.frame_counter.astype(float)},
     "frame_counter: expected an integer array"),
    (lambda r: {"timestamp_s": r.timestamp_s[:-1]}, r"timestamp_s: expected shape \(40,\)"),
    (lambda r: {"layer_weights": np.array([0.5, 0.5])}, "layer_weights: expected 3 layers"),
    (lambda r: {"ft_opd_m": np.zeros(3)}, "ft_opd_m, ft_time_s: expected both or neither"),
    (lambda r: {"frame_rate_hz": 0.0}, "frame_rate_hz: expected a positive"),
    (lambda r: {"central_obstruction_m": 9.0}, "central_obstruction_m: expected <"),
])
def test_record_rejects_bad_inputs(rng, change, message):
    rec = make_record(rng)
    fields = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
    fields.update(change(rec))
    with pytest.raises(ValueError, match=message):
        TelemetryRecord(**fields)


# -- NPZ --------------------------------------------------------------------------------


def test_npz_round_trip_loop_data(rng, tmp_path):
    rec = make_record(rng, true_piston_m=rng.normal(size=N_FRAMES),
                      ft_opd_m=rng.normal(size=7), ft_time_s=np.arange(7) * 0.01)
    path = tmp_path / "ut1.telemetry"  # no .npz suffix is added
    write_npz(rec, path)
    assert path.exists()
    back = read_npz(path)
    assert_same(rec, back, ARRAY_FIELDS + ("true_piston_m", "ft_opd_m", "ft_time_s"))
    assert_same(rec, back, SCALAR_FIELDS + ("subap_pitch_m", "pixel_scale_arcsec"))
    assert back.pol_slopes is None
    with np.load(path, allow_pickle=False) as raw:  # the keys of docs/conventions.md's table
        assert {"format_version", "frame_rate", "subap_pitch", "subap_mask", "residual_slopes",
                "dm_commands", "interaction_matrix", "loop_delay_frames", "frame_counter",
                "timestamp", "true_piston", "telescope", "ft_opd", "ft_time"} <= set(raw.files)
        assert int(raw["format_version"]) == 1


def test_npz_round_trip_pol_only(rng, tmp_path):
    rec = make_record(rng)
    pol = TelemetryRecord(frame_rate_hz=1000.0, subap_pitch_m=0.2, subap_mask=rec.subap_mask,
                          pol_slopes=rec.residual_slopes)
    write_npz(pol, tmp_path / "pol.npz")
    back = read_npz(tmp_path / "pol.npz")
    assert_same(pol, back, ("pol_slopes", "subap_mask", "frame_rate_hz", "subap_pitch_m",
                            "telescope", "r0_m"))
    assert back.residual_slopes is None and back.telescope == ""


def test_npz_refuses_to_overwrite(rng, tmp_path):
    rec = make_record(rng)
    write_npz(rec, tmp_path / "a.npz")
    with pytest.raises(FileExistsError):
        write_npz(rec, tmp_path / "a.npz")
    write_npz(rec, tmp_path / "a.npz", overwrite=True)


def _rewrite(path, tmp_path, drop=(), **extra):
    with np.load(path, allow_pickle=False) as raw:
        data = {k: raw[k] for k in raw.files if k not in drop}
    data.update(extra)
    out = tmp_path / "edited.npz"
    np.savez(out, **data)
    return out


@pytest.mark.parametrize("drop, extra, message", [
    (("subap_pitch",), {}, "missing required key 'subap_pitch'"),
    (("dm_commands",), {}, r"missing required key\(s\) \['dm_commands'\]"),
    (("format_version",), {}, "missing required key 'format_version'"),
    ((), {"format_version": np.array(2)}, "'format_version' is .*supports 1"),
    ((), {"pol_slope": np.zeros(3)}, r"unknown key\(s\) \['pol_slope'\]"),
    ((), {"frame_rate": np.array([500.0, 500.0])}, "'frame_rate' expected a scalar"),
    ((), {"loop_delay_frames": np.array(2.5)}, "'loop_delay_frames' expected an integer"),
    ((), {"dm_commands": np.zeros((3, 62))}, r"dm_commands: expected shape \(40, A\)"),
])
def test_npz_bad_files(rng, tmp_path, drop, extra, message):
    path = tmp_path / "good.npz"
    write_npz(make_record(rng), path)
    bad = _rewrite(path, tmp_path, drop, **extra)
    with pytest.raises(ValueError, match=message) as info:
        read_npz(bad)
    assert "edited.npz" in str(info.value)


def test_npz_not_a_telemetry_file(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("not a zip archive")
    with pytest.raises(ValueError, match="notes.npz: not an npz telemetry file"):
        read_npz(text)
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ValueError, match="single.npy: not an npz telemetry file"):
        read_npz(tmp_path / "single.npy")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="missing required key 'format_version'"):
        read_npz(tmp_path / "other.npz")


# -- AOT FITS ---------------------------------------------------------------------------


@pytest.mark.filterwarnings("error")  # aotpy's reader warns about dubious files
@pytest.mark.parametrize("tip_tilt_columns", [0, 2])
def test_aot_round_trip(rng, tmp_path, tip_tilt_columns, capsys):
    rec = make_record(rng)
    path = tmp_path / "ut1.fits"
    write_aot(rec, path, tip_tilt_columns=tip_tilt_columns)
    aotpy.verify_file(path, log_level=aotpy.io.fits.AOTFITSErrorLevel.CRITICAL)
    assert capsys.readouterr().out.strip() == "No errors found."
    assert verify_aot(path) == []

    back = read_aot(path)
    assert_same(rec, back)
    assert back.subap_pitch_m == pytest.approx(rec.subap_pitch_m, rel=1e-15)
    assert back.pixel_scale_arcsec == pytest.approx(0.5, rel=1e-15)
    assert back.residual_slopes.dtype.isnative

    system = aotpy.AOSystem.read_from_file(path)
    assert len(system.loops) == 1 + (tip_tilt_columns > 0)
    if tip_tilt_columns:
        assert isinstance(system.wavefront_correctors[1], aotpy.TipTiltMirror)
    wfs = system.wavefront_sensors[0]
    assert wfs.measurements.data.shape == (N_FRAMES, 2, 68)
    assert wfs.measurements.unit == "rad"
    assert system.main_telescope.enclosing_diameter == 8.2


def test_aot_float32_is_kept(rng, tmp_path):
    rec = make_record(rng)
    rec32 = dataclasses.replace(rec, residual_slopes=rec.residual_slopes.astype(np.float32))
    write_aot(rec32, tmp_path / "f32.fits")
    back = read_aot(tmp_path / "f32.fits")
    assert back.residual_slopes.dtype == np.float32
    assert np.array_equal(back.residual_slopes, rec32.residual_slopes, equal_nan=True)


def test_aot_pol_only_is_an_open_loop(rng, tmp_path):
    rec = make_record(rng)
    pol = dataclasses.replace(rec, pol_slopes=rec.residual_slopes, residual_slopes=None,
                              dm_commands=None, interaction_matrix=None, loop_delay_frames=None)
    write_aot(pol, tmp_path / "pol.fits", verify=True)
    back = read_aot(tmp_path / "pol.fits")
    assert back.residual_slopes is None
    assert np.array_equal(back.pol_slopes, pol.pol_slopes, equal_nan=True)
    assert aotpy.AOSystem.read_from_file(tmp_path / "pol.fits").loops[0].closed is False


@pytest.mark.parametrize("order", ["random", "column-major"])
def test_aot_permuted_subaperture_order(rng, tmp_path, order):
    """A file whose valid-subaperture index is not row-major reads onto the same grid."""
    rec = make_record(rng)
    write_aot(rec, tmp_path / "rowmajor.fits", tip_tilt_columns=2)
    system = aotpy.AOSystem.read_from_file(tmp_path / "rowmajor.fits")
    v = rec.n_valid
    if order == "random":
        new_index = rng.permutation(v)  # new AOT index of each row-major valid cell
    else:
        cm = np.full(rec.subap_mask.shape, -1)
        cm.T[rec.subap_mask.T] = np.arange(v)  # numbered down the columns
        new_index = cm[rec.subap_mask]
    assert not np.array_equal(new_index, np.arange(v))
    wfs = system.wavefront_sensors[0]
    mask = np.full(rec.subap_mask.shape, -1, dtype=np.int32)
    mask[rec.subap_mask] = new_index
    meas = np.empty_like(wfs.measurements.data)
    meas[:, :, new_index] = wfs.measurements.data
    wfs.subaperture_mask.data, wfs.measurements.data = mask, meas
    for loop in system.loops:
        im = np.empty_like(loop.interaction_matrix.data)
        im[new_index] = loop.interaction_matrix.data
        loop.interaction_matrix.data = im
    system.write_to_file(tmp_path / "permuted.fits")
    assert verify_aot(tmp_path / "permuted.fits") == []
    assert_same(rec, read_aot(tmp_path / "permuted.fits"))


def _unit_variant(rec, tmp_path, unit, factor):
    """Write rec with slopes (and IM) divided by factor and labelled unit."""
    write_aot(rec, tmp_path / "si.fits")
    system = aotpy.AOSystem.read_from_file(tmp_path / "si.fits")
    wfs = system.wavefront_sensors[0]
    wfs.measurements.data = wfs.measurements.data / factor
    wfs.measurements.unit = unit
    loop = system.loops[0]
    loop.interaction_matrix.data = loop.interaction_matrix.data / factor
    loop.interaction_matrix.unit = f"{unit}/m"
    system.write_to_file(tmp_path / "units.fits", overwrite=True)
    return tmp_path / "units.fits"


@pytest.mark.parametrize("unit, factor", [("arcsec", ARCSEC), ("pix", 0.5 * ARCSEC),
                                          ("m/m", 1.0), ("mas", 1e-3 * ARCSEC)])
def test_aot_slope_units_are_converted(rng, tmp_path, unit, factor):
    rec = make_record(rng)
    back = read_aot(_unit_variant(rec, tmp_path, unit, factor))
    np.testing.assert_allclose(back.residual_slopes, rec.residual_slopes, rtol=1e-14)
    np.testing.assert_allclose(back.interaction_matrix, rec.interaction_matrix, rtol=1e-14)


def test_aot_pixels_like_aotpy_ciao(rng, tmp_path):
    """aotpy's CIAO translation sets no slope unit, pixel scale, subaperture mask, loop
    delay nor telescope diameter: they come from arguments."""
    rec = make_record(rng)
    write_aot(rec, tmp_path / "si.fits")
    system = aotpy.AOSystem.read_from_file(tmp_path / "si.fits")
    wfs, loop = system.wavefront_sensors[0], system.loops[0]
    wfs.measurements.data = wfs.measurements.data / (0.5 * ARCSEC)
    loop.interaction_matrix.data = loop.interaction_matrix.data / (0.5 * ARCSEC)
    wfs.measurements.unit = loop.interaction_matrix.unit = None
    wfs.detector = wfs.subaperture_mask = loop.delay = None
    system.main_telescope.enclosing_diameter = None
    path = tmp_path / "ciao_like.fits"
    system.write_to_file(path)
    args = dict(subap_mask=rec.subap_mask, loop_delay_frames=2, subap_pitch_m=8.2 / 9)
    for missing, message in [("subap_mask", "no subaperture_mask: pass subap_mask="),
                             ("loop_delay_frames", "pass loop_delay_frames="),
                             ("subap_pitch_m", "no enclosing_diameter: pass subap_pitch_m=")]:
        with pytest.raises(ValueError, match=message):
            read_aot(path, slope_unit="pix", pixel_scale_arcsec=0.5,
                     **{k: v for k, v in args.items() if k != missing})
    with pytest.raises(ValueError, match="slope unit missing: pass slope_unit="):
        read_aot(path, **args)
    with pytest.raises(ValueError, match="no WFS pixel scale is known"):
        read_aot(path, slope_unit="pix", **args)
    back = read_aot(path, slope_unit="pix", pixel_scale_arcsec=0.5, **args)
    np.testing.assert_allclose(back.residual_slopes, rec.residual_slopes, rtol=1e-14)
    np.testing.assert_allclose(back.interaction_matrix, rec.interaction_matrix, rtol=1e-14)


def test_aot_metadata_and_sky_rotation(rng, tmp_path):
    rec = make_record(rng, layer_wind_directions_deg=np.array([350.0, 45.0, 180.0]),
                      L0_m=np.inf)
    write_aot(rec, tmp_path / "rot.fits", sky_rotation_deg=30.0)
    atm = aotpy.AOSystem.read_from_file(tmp_path / "rot.fits").atmosphere_params[0]
    np.testing.assert_allclose(atm.layers_wind_direction.data, [[20.0, 75.0, 210.0]])
    assert atm.wavelength == 500e-9 and atm.r0 == [0.1]
    back = read_aot(tmp_path / "rot.fits", sky_rotation_deg=30.0)
    np.testing.assert_allclose(back.layer_wind_directions_deg, [350.0, 45.0, 180.0])
    assert back.L0_m == np.inf
    assert (back.telescope_diameter_m, back.central_obstruction_m) == (8.2, 1.116)


def test_aot_r0_from_other_wavelength_and_seeing(rng, tmp_path):
    write_aot(make_record(rng), tmp_path / "a.fits")
    system = aotpy.AOSystem.read_from_file(tmp_path / "a.fits")
    system.atmosphere_params[0].wavelength = 2.2e-6
    system.atmosphere_params[0].r0 = [0.1 * (2.2e-6 / 500e-9) ** 1.2]
    system.write_to_file(tmp_path / "k.fits")
    assert read_aot(tmp_path / "k.fits").r0_m == pytest.approx(0.1, rel=1e-12)
    system.atmosphere_params[0] = aotpy.AtmosphericParameters(
        "ESO ASM", wavelength=500e-9, seeing=[0.98 * 500e-9 / 0.1 / ARCSEC])
    system.write_to_file(tmp_path / "seeing.fits")
    assert read_aot(tmp_path / "seeing.fits").r0_m == pytest.approx(0.1, rel=1e-12)


def test_aot_write_checks_pitch_against_diameter(rng, tmp_path):
    rec = make_record(rng, telescope_diameter_m=8.0)
    with pytest.raises(ValueError, match="AOT gives the pitch as enclosing_diameter/N"):
        write_aot(rec, tmp_path / "x.fits")


@pytest.mark.filterwarnings("ignore:.*Primary HDU should not contain data")
def test_aot_bad_files(rng, tmp_path):
    text = tmp_path / "text.fits"
    text.write_text("SIMPLE = nonsense")
    with pytest.raises(ValueError, match="text.fits: not a readable AOT FITS file"):
        read_aot(text)
    from astropy.io import fits
    fits.PrimaryHDU(np.zeros((4, 4))).writeto(tmp_path / "image.fits")
    with pytest.raises(ValueError, match="image.fits: not a readable AOT FITS file"):
        read_aot(tmp_path / "image.fits")
    with pytest.raises(FileNotFoundError):
        read_aot(tmp_path / "missing.fits")

    write_aot(make_record(rng), tmp_path / "ok.fits")
    system = aotpy.AOSystem.read_from_file(tmp_path / "ok.fits")
    system.wavefront_sensors[0].measurements.data = \
        system.wavefront_sensors[0].measurements.data[:, :, :60]
    system.write_to_file(tmp_path / "bad.fits")
    with pytest.raises(ValueError, match=r"measurements: expected shape \(T, 2, 68\)"):
        read_aot(tmp_path / "bad.fits")


def test_aot_missing_delay_needs_argument(rng, tmp_path):
    write_aot(make_record(rng), tmp_path / "ok.fits")
    system = aotpy.AOSystem.read_from_file(tmp_path / "ok.fits")
    system.loops[0].delay = None
    system.write_to_file(tmp_path / "nodelay.fits")
    with pytest.raises(ValueError, match="pass loop_delay_frames="):
        read_aot(tmp_path / "nodelay.fits")
    assert read_aot(tmp_path / "nodelay.fits", loop_delay_frames=3).loop_delay_frames == 3


def test_atmospheric_estimate_round_trip(rng, tmp_path):
    path = tmp_path / "ut1.fits"
    rec = make_record(rng)
    write_aot(rec, path)
    write_atmospheric_estimate(path, path, [10.2, 4.0], [45.3, 300.0], [0.7, 0.3],
                               heights_m=[0.0, 8e3], sky_rotation_deg=10.0)
    # Re-running replaces the entry instead of adding another.
    write_atmospheric_estimate(path, path, [[10.1, 4.1]], [[45.0, 300.0]], [[0.6, 0.4]],
                               timestamps_s=[1.7e9], sky_rotation_deg=10.0)
    assert verify_aot(path) == []
    system = aotpy.AOSystem.read_from_file(path)
    assert [a.uid for a in system.atmosphere_params] == ["Atmosphere", ESTIMATE_UID]
    est = system.atmosphere_params[1]
    np.testing.assert_allclose(est.layers_wind_speed.data, [[10.1, 4.1]])
    np.testing.assert_allclose(est.layers_wind_direction.data, [[55.0, 310.0]])
    np.testing.assert_allclose(est.layers_relative_weight.data, [[0.6, 0.4]])
    got = read_atmospheric_estimate(path, sky_rotation_deg=10.0)
    np.testing.assert_allclose(got["direction_deg"], [[45.0, 300.0]])
    assert got["heights_m"] is None and got["timestamps_s"].tolist() == [1.7e9]
    # The recording's own atmosphere, not the estimate, fills the record.
    assert_same(rec, read_aot(path))
    with pytest.raises(ValueError, match="direction_deg: expected shape"):
        write_atmospheric_estimate(path, tmp_path / "x.fits", [10.0], [45.0, 50.0])


def test_aot_minimal_record(rng, tmp_path):
    """No times, no detector, no atmosphere, no names: still a clean AOT file."""
    full = make_record(rng)
    rec = TelemetryRecord(frame_rate_hz=1000.0, subap_pitch_m=0.5, subap_mask=full.subap_mask,
                          residual_slopes=full.residual_slopes, dm_commands=full.dm_commands,
                          interaction_matrix=full.interaction_matrix, loop_delay_frames=1)
    write_aot(rec, tmp_path / "min.fits", verify=True)
    back = read_aot(tmp_path / "min.fits")
    assert_same(rec, back, ("residual_slopes", "dm_commands", "interaction_matrix",
                            "frame_counter", "timestamp_s", "telescope", "r0_m", "L0_m",
                            "layer_weights", "pixel_scale_arcsec", "loop_delay_frames"))
    assert back.telescope_diameter_m == 4.5 and back.subap_pitch_m == 0.5


def test_aot_from_an_eso_recording_keeps_the_site_wind_out_of_the_layers(rng, tmp_path):
    """The site monitor's wind (from, North through East) is never the record's layer wind."""
    from drivers.files.eso import SITE_MONITOR_UID
    from drivers.files.aot_mapping import SITE_MONITOR_UID as _SITE_MONITOR_UID
    from drivers.files.aot_write import write_aosystem
    from drivers.files.reader import read_telemetry_source
    from hil_sim.recording.eso_writer import write_ciao_recording

    assert _SITE_MONITOR_UID == SITE_MONITOR_UID  # one name for the one entry
    speed, origin = 9.0, 230.0  # unlike any of make_record's layers
    folder = write_ciao_recording(make_record(rng), tmp_path / "CIAO_LOOP_2018-06-27",
                                  site_wind_speed_m_s=speed, site_wind_direction_deg=origin)
    source = read_telemetry_source(folder)
    out = tmp_path / "ciao.fits"
    write_aosystem(source.aosystem(), out)
    uids = [a.uid for a in aotpy.AOSystem.read_from_file(out).atmosphere_params]
    assert uids[0] == SITE_MONITOR_UID and "AO System" in uids  # the case that went wrong

    again = read_telemetry_source(out)
    assert (again.site_wind_speed_m_s, again.site_wind_from_deg) == (speed, origin)
    # The AO system's entry is chosen: its seeing gives r0, and it has no layers.
    assert again.record.layer_wind_speeds_m_s is None
    assert again.record.layer_wind_directions_deg is None
    assert again.record.r0_m == pytest.approx(source.record.r0_m, rel=1e-12)
    # Asked for by name, the site monitor's entry is still read as it stands.
    named = read_aot(out, atmosphere_uid=SITE_MONITOR_UID)
    np.testing.assert_array_equal(named.layer_wind_speeds_m_s, [speed])
    np.testing.assert_array_equal(named.layer_wind_directions_deg, [origin])

    # With the site monitor as the only entry, its seeing alone gives r0, still no layers.
    system = aotpy.AOSystem.read_from_file(out)
    site = [a for a in system.atmosphere_params if a.uid == SITE_MONITOR_UID]
    system.atmosphere_params = site
    system.write_to_file(tmp_path / "site_only.fits")
    alone = read_aot(tmp_path / "site_only.fits")
    seeing_rad = float(np.mean(site[0].seeing)) * ARCSEC
    assert alone.r0_m == pytest.approx(0.98 * 500e-9 / seeing_rad, rel=1e-12)
    assert alone.layer_wind_speeds_m_s is None and alone.layer_wind_directions_deg is None
