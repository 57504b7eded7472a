"""Raw ESO loop-data folders (CIAO, GPAO, NAOMI): written from the plant, translated by
aotpy's real translators, read into records, and written back as AOT with P-REx's estimates.

Gradients, commands and matrices go through ESO's float32 columns, so they are compared
to float32 precision; frame counters and rates are exact.
"""

from __future__ import annotations

import os
import shutil
import warnings

import numpy as np
import pytest
from astropy.io import fits

aotpy = pytest.importorskip("aotpy")

from aotpy.translators import CIAOTranslator, GPAOTranslator, NAOMITranslator

from drivers.files.eso import (
    SITE_MONITOR_UID,
    detect_eso_recording,
    read_eso_recording,
    site_wind_of,
)
from drivers.files.aot_read import read_atmospheric_estimate
from drivers.files.aot_write import add_atmospheric_estimate, atmospheric_estimate, write_aosystem
from drivers.files.npz import write_npz
from drivers.files.reader import (
    find_telemetry_sources,
    read_telemetry,
    read_telemetry_source,
)
from hil_sim.recording.eso_writer import (
    alpao241_positions,
    naomi_modes_to_actuators,
    write_ciao_recording,
    write_gpao_recording,
    write_naomi_recording,
)
from hil_sim.plant import HILPlant
from hil_sim.recording.recorder import record_run
from prex_ctrl.cli.wind_command import pol_slopes_of
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.subapertures import fully_illuminated_mask
from prex_ctrl.estimation.wind_fit import estimate_wind

SITE_SPEED, SITE_FROM = 9.0, 230.0
ARCSEC = np.pi / 648000.0


@pytest.fixture(scope="module")
def plant_record():
    """2.5 s of one UT under the paper's figure-1 layer (10 m/s towards 45 deg)."""
    cfg = load_plant_config("vlti_gravity", overrides={
        "simulation.duration_s": 2.5, "simulation.seed": 11,
        "array.telescopes": [{"name": "U3", "x_m": 0.0, "y_m": 0.0}]})
    plant = HILPlant(cfg)
    return record_run(plant).records()[0], plant


@pytest.fixture(scope="module")
def ciao_folder(plant_record, tmp_path_factory):
    record, plant = plant_record
    folder = tmp_path_factory.mktemp("eso") / "CIAO_LOOP_2018-06-27"
    cm = plant.telescopes[0].reconstructor(np.eye(2 * record.n_valid))  # the loop's own R
    write_ciao_recording(record, folder, control_matrix=cm, site_wind_speed_m_s=SITE_SPEED,
                         site_wind_direction_deg=SITE_FROM)
    return folder


def wind_of(record):
    mask = fully_illuminated_mask(record.subap_mask, record.telescope_diameter_m,
                                  record.central_obstruction_m)
    return estimate_wind(pol_slopes_of(record), record.subap_mask, record.frame_rate_hz,
                         record.subap_pitch_m, analysis_mask=mask)


def test_the_folder_has_what_aotpy_s_ciao_translator_reads(ciao_folder, plant_record):
    record, _ = plant_record
    header = fits.getheader(ciao_folder / "CIAO_LOOP_0001.fits")
    assert header["ESO TEL AMBI WINDSP"] == SITE_SPEED
    assert header["ESO TEL AMBI WINDDIR"] == SITE_FROM
    assert header["ESO AOS LOOP RATE"] == 500.0 and header["TELESCOP"] == "ESO-VLT-U3"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. a modes count that does not match S2M
        system = CIAOTranslator.translate(str(ciao_folder), 3)
    wfs = system.wavefront_sensors[0]
    assert wfs.measurements.data.shape == (record.n_frames, 2, 68)
    assert [lp.uid for lp in system.loops] == ["HO Loop", "TT Loop"]
    ho = system.loops[0]
    assert ho.commands.data.shape == (record.n_frames, 60) and ho.closed
    # The control matrix splits into S2M and M2V that multiply back to it.
    cm = fits.getdata(ciao_folder / "Recn.REC1.CM_0001.fits").astype(np.float64)
    s2m = fits.getdata(ciao_folder / "RecnOptimiser.S2M_0001.fits").astype(np.float64)
    m2v = fits.getdata(ciao_folder / "RecnOptimiser.M2V_0001.fits").astype(np.float64)
    assert np.allclose(m2v @ s2m, cm, rtol=0, atol=1e-5 * np.abs(cm).max())
    assert site_wind_of(system) == (SITE_SPEED, SITE_FROM)


def test_record_from_the_translation_is_the_plant_s_run(ciao_folder, plant_record):
    record, _ = plant_record
    eso = read_eso_recording(ciao_folder)
    got = eso.record
    assert eso.instrument == "CIAO" and got.telescope == "U3"
    assert (eso.site_wind_speed_m_s, eso.site_wind_from_deg) == (SITE_SPEED, SITE_FROM)
    assert np.array_equal(got.subap_mask, record.subap_mask)
    assert got.frame_rate_hz == 500.0 and got.loop_delay_frames == 2
    assert got.subap_pitch_m == pytest.approx(8.2 / 9, rel=1e-12)
    assert np.array_equal(got.frame_counter, record.frame_counter)
    f32 = np.finfo(np.float32).eps * 4
    assert np.allclose(got.residual_slopes, record.residual_slopes, rtol=f32, atol=0, equal_nan=True)
    assert np.allclose(got.dm_commands, record.dm_commands, rtol=f32, atol=0)
    # The HODM columns of the IM come back exactly; the tip-tilt ones as HO_IM @ TT2HO.
    ho = record.interaction_matrix[:, :60]
    assert np.allclose(got.interaction_matrix[:, :60], ho, rtol=f32, atol=f32 * np.abs(ho).max())
    dt = np.diff(got.timestamp_s)
    assert np.allclose(dt, 1 / 500.0, atol=2e-6)  # microsecond clock
    assert got.r0_m == pytest.approx(record.r0_m, rel=1e-6)  # from the header's seeing


def test_wind_from_the_eso_folder_matches_the_plant_record(ciao_folder, plant_record):
    record, _ = plant_record
    direct, via_eso = wind_of(record), wind_of(read_eso_recording(ciao_folder).record)
    assert direct.quality == via_eso.quality == "ok"
    assert abs(via_eso.speed_m_s - 10.0) < 3 * via_eso.speed_err_m_s + 0.2
    # POL through TT2HO is not exact (the DM cannot make pure tip-tilt): within the errors.
    assert abs(via_eso.speed_m_s - direct.speed_m_s) < 2 * direct.speed_err_m_s
    assert abs(via_eso.direction_deg - direct.direction_deg) < 2 * direct.direction_err_deg + 0.5


def test_without_tt2ho_the_tip_tilt_loop_is_left_out_with_a_warning(ciao_folder, tmp_path):
    folder = tmp_path / "no_tt2ho"
    shutil.copytree(ciao_folder, folder)
    (folder / "RecnOptimiser.TT2HO.fits").unlink()
    with pytest.warns(UserWarning, match="TT2HO"):
        record = read_eso_recording(folder).record
    assert record.n_actuators == 60


def test_estimates_written_back_as_aot_read_back_alone(ciao_folder, tmp_path):
    source = read_telemetry_source(ciao_folder)
    system = source.aosystem()
    add_atmospheric_estimate(system, atmospheric_estimate([9.9, 4.0], [45.0, 150.0], [0.7, 0.3]))
    out = tmp_path / "ciao_prex.fits"
    write_aosystem(system, out)
    back = read_atmospheric_estimate(out)
    assert np.allclose(back["speed_m_s"], [[9.9, 4.0]])
    assert np.allclose(back["direction_deg"], [[45.0, 150.0]])
    assert np.allclose(back["weights"], [[0.7, 0.3]])
    # The completed translation is a self-contained AOT file: no overrides needed.
    again = read_telemetry_source(out)
    assert again.kind == "aot" and again.site_wind_speed_m_s == SITE_SPEED
    assert np.array_equal(again.record.residual_slopes, source.record.residual_slopes,
                          equal_nan=True)
    assert again.record.loop_delay_frames == 2


def test_read_telemetry_takes_a_folder_and_files_as_before(ciao_folder, plant_record, tmp_path):
    record, _ = plant_record
    assert read_telemetry(ciao_folder).n_frames == record.n_frames
    write_npz(record, tmp_path / "run.npz")
    assert np.array_equal(read_telemetry(tmp_path / "run.npz").residual_slopes,
                          record.residual_slopes, equal_nan=True)
    with pytest.raises(ValueError, match="no such file"):
        read_telemetry(tmp_path / "missing.npz")


def test_broken_folders_name_what_is_wrong(ciao_folder, tmp_path):
    missing = tmp_path / "missing_cm"
    shutil.copytree(ciao_folder, missing)
    (missing / "Recn.REC1.CM_0001.fits").unlink()
    with pytest.raises(ValueError, match=r"missing_cm.*Recn\.REC1\.CM_0001\.fits"):
        read_eso_recording(missing)

    keyword = tmp_path / "no_rate"
    shutil.copytree(ciao_folder, keyword)
    with fits.open(keyword / "CIAO_LOOP_0001.fits", mode="update") as hdus:
        del hdus[0].header["ESO AOS LOOP RATE"]
    with pytest.raises(ValueError, match="no_rate.*LOOP RATE"):
        read_eso_recording(keyword)

    naomi = tmp_path / "naomi"
    naomi.mkdir()
    (naomi / "NAOMI_LOOP_0001.fits").write_bytes(b"")
    assert detect_eso_recording(naomi) == "NAOMI"
    with pytest.raises(ValueError, match=r"naomi: incomplete ESO recording: NAOMI_PIXELS_0001"):
        read_eso_recording(naomi)
    with pytest.raises(ValueError, match="not an ESO loop-data folder"):
        read_eso_recording(tmp_path)


def test_sources_under_a_folder_count_an_eso_folder_once(ciao_folder, tmp_path):
    shutil.copytree(ciao_folder, tmp_path / "night" / "CIAO1")
    (tmp_path / "night" / "broken.npz").write_bytes(b"not telemetry")
    (tmp_path / "night" / "notes.txt").write_text("seeing 0.8")
    found = find_telemetry_sources(tmp_path)
    assert [p.name for p in found] == ["CIAO1", "broken.npz"]
    assert find_telemetry_sources(tmp_path / "night" / "CIAO1") == [tmp_path / "night" / "CIAO1"]
    assert SITE_MONITOR_UID.startswith("ESO ASM")


def test_writer_refuses_what_is_not_ciao(plant_record, tmp_path):
    record, _ = plant_record
    from dataclasses import replace
    with pytest.raises(ValueError, match="pixel_scale_arcsec"):
        write_ciao_recording(replace(record, pixel_scale_arcsec=None), tmp_path / "x")
    with pytest.raises(ValueError, match="62 commands"):
        write_ciao_recording(replace(record, dm_commands=record.dm_commands[:, :60],
                                     interaction_matrix=record.interaction_matrix[:, :60]),
                             tmp_path / "y")


# -- NAOMI (the ATs: 4 x 4 SH, modal control) ------------------------------------------

F32 = np.finfo(np.float32).eps * 4

#: NAOMI's geometry as far as the plant goes: 1.82 m AT, 4 x 4 SH (12 valid), and a
#: 14-command corrector (12 ring actuators + tip-tilt) standing for NAOMI's 14 modes.
NAOMI_PLANT = {
    "array.telescopes": [{"name": "AT1", "x_m": 0.0, "y_m": 0.0}],
    "telescope.diameter_m": 1.82, "telescope.central_obstruction_m": 0.138,
    "telescope.pupil_pixels_per_subaperture": 8,
    "wfs.subapertures": 4, "wfs.pixel_scale_arcsec": 0.5, "wfs.wavelength_m": 0.7e-6,
    "dm.layout": "rings", "dm.ring_actuators": [4, 8], "dm.actuators": 12,
    "dm.actuator_radius_frac": 0.9, "dm.coupling": 0.3,
}


def assert_same_record(got, record):
    """Counters, mask and rate exact; slopes, commands and IM to float32 precision."""
    assert np.array_equal(got.subap_mask, record.subap_mask)
    assert np.array_equal(got.frame_counter, record.frame_counter)
    assert got.frame_rate_hz == record.frame_rate_hz
    assert got.loop_delay_frames == record.loop_delay_frames
    assert np.allclose(got.residual_slopes, record.residual_slopes, rtol=F32, atol=0, equal_nan=True)
    assert np.allclose(got.dm_commands, record.dm_commands, rtol=F32, atol=0)
    im = record.interaction_matrix
    assert np.allclose(got.interaction_matrix, im, rtol=F32, atol=F32 * np.abs(im).max())
    assert np.allclose(np.diff(got.timestamp_s), 1 / record.frame_rate_hz, atol=2e-6)
    assert got.r0_m == pytest.approx(record.r0_m, rel=1e-6)  # from the site monitor's seeing


def wind_any_mask(record):
    mask = fully_illuminated_mask(record.subap_mask, record.telescope_diameter_m,
                                  record.central_obstruction_m)
    # On 4 x 4 no subaperture is fully lit: use them all.
    return estimate_wind(pol_slopes_of(record), record.subap_mask, record.frame_rate_hz,
                         record.subap_pitch_m, analysis_mask=mask if mask.any() else None)


def symlinked_copy(folder, target):
    shutil.copytree(folder, target, copy_function=os.symlink)
    return target


def replace_file(path, hdus):
    path.unlink()  # a symlink into the fixture: never write through it
    hdus.writeto(path)


@pytest.fixture(scope="module")
def naomi_plant():
    """2 s of one AT under the figure-1 layer (10 m/s towards 45 deg)."""
    cfg = load_plant_config("vlti_gravity", overrides={
        "simulation.duration_s": 2.0, "simulation.seed": 5, **NAOMI_PLANT})
    plant = HILPlant(cfg)
    return record_run(plant).records()[0], plant


@pytest.fixture(scope="module")
def naomi_folder(naomi_plant, tmp_path_factory):
    record, plant = naomi_plant
    folder = tmp_path_factory.mktemp("eso") / "NAOMI_2019-05-01"
    cm = plant.telescopes[0].reconstructor(np.eye(2 * record.n_valid))
    write_naomi_recording(record, folder, corrector=plant.telescopes[0].corrector,
                          control_matrix=cm, loop_gain=plant.config.ao.loop_gain,
                          site_wind_speed_m_s=SITE_SPEED, site_wind_direction_deg=SITE_FROM)
    return folder


def test_the_naomi_folder_has_what_aotpy_s_naomi_translator_reads(naomi_folder, naomi_plant):
    record, _ = naomi_plant
    header = fits.getheader(naomi_folder / "NAOMI_LOOP_0001.fits")
    assert header["TELESCOP"] == "ESO-VLTI-A1" and header["ESO AOS CM MODES CONTROLLED"] == 14
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. a modes count that is not NAOMI's 14
        system = NAOMITranslator.translate(str(naomi_folder), 1)
    assert detect_eso_recording(naomi_folder) == "NAOMI"
    wfs, loop = system.wavefront_sensors[0], system.loops[0]
    assert wfs.measurements.data.shape == (record.n_frames, 2, 12)
    assert loop.modal_coefficients.data.shape == (record.n_frames, 14)
    assert loop.commands.data.shape == (record.n_frames, 241) and loop.closed
    assert loop.modes_to_measurements.data.shape == (12, 2, 14)
    assert loop.modes.data.shape[0] == 14  # aotpy's Zernike 2..15 images
    # The 241 positions are M2DM c, and DM2M takes them back to the coefficients.
    m2dm = np.asarray(loop.modes_to_commands.data, dtype=np.float64)
    dm2m = np.asarray(loop.commands_to_modes.data, dtype=np.float64)
    assert np.allclose(dm2m @ m2dm, np.eye(14), atol=1e-4)
    c = np.asarray(loop.modal_coefficients.data, dtype=np.float64)
    positions = np.asarray(loop.commands.data, dtype=np.float64)
    assert np.allclose(positions, c @ m2dm.T, rtol=0, atol=F32 * np.abs(positions).max())
    assert site_wind_of(system) == (SITE_SPEED, SITE_FROM)


def test_the_241_actuators_reproduce_the_plant_s_mirror_shapes(naomi_plant):
    _, plant = naomi_plant
    corrector = plant.telescopes[0].corrector
    m2dm = naomi_modes_to_actuators(corrector)
    ax, ay, pitch = alpao241_positions(1.82)
    assert ax.size == 241 and pitch == pytest.approx(1.82 / 15)
    x, y = (c.ravel() for c in corrector.pupil.corner_coordinates())
    lit = corrector.pupil.corner_area_weights() > 0
    alpao = np.exp(np.log(0.3) / pitch**2 * ((x[lit, None] - ax) ** 2 + (y[lit, None] - ay) ** 2))
    shapes = corrector.influence[lit].toarray()
    misfit = np.linalg.norm(alpao @ m2dm - shapes, axis=0) / np.linalg.norm(shapes, axis=0)
    assert misfit.max() < 0.01  # measured 0.4 %: the 241-actuator DM is far finer


def test_naomi_record_is_the_plant_s_modal_run(naomi_folder, naomi_plant):
    record, _ = naomi_plant
    eso = read_eso_recording(naomi_folder)
    got = eso.record
    assert eso.instrument == "NAOMI" and got.telescope == "AT1"
    assert (eso.site_wind_speed_m_s, eso.site_wind_from_deg) == (SITE_SPEED, SITE_FROM)
    assert got.n_actuators == 14  # the modal coefficients, with the modal IM
    assert got.subap_pitch_m == pytest.approx(1.82 / 4, rel=1e-12)
    assert got.layer_wind_speeds_m_s is None  # the site wind is not a layer of the record
    assert_same_record(got, record)


def test_wind_from_the_naomi_folder_matches_the_plant_record(naomi_folder, naomi_plant):
    record, _ = naomi_plant
    direct, via_eso = wind_any_mask(record), wind_any_mask(read_eso_recording(naomi_folder).record)
    assert direct.quality == via_eso.quality == "ok"
    assert abs(direct.speed_m_s - 10.0) < 3 * direct.speed_err_m_s
    assert abs(via_eso.speed_m_s - direct.speed_m_s) < 0.1 * direct.speed_err_m_s
    assert abs(via_eso.direction_deg - direct.direction_deg) < 0.1 * direct.direction_err_deg


def test_naomi_written_back_as_aot_reads_back_alone_zonally(naomi_folder, tmp_path):
    source = read_telemetry_source(naomi_folder)
    assert source.kind == "NAOMI"
    out = tmp_path / "naomi_prex.fits"
    write_aosystem(source.aosystem(), out)
    again = read_telemetry_source(out)
    assert again.kind == "aot" and again.site_wind_speed_m_s == SITE_SPEED
    # The AOT file holds the 241 positions and REF_IM @ DM2M: the same POL slopes.
    assert again.record.n_actuators == 241
    modal, zonal = pol_slopes_of(source.record), pol_slopes_of(again.record)
    assert np.allclose(zonal, modal, rtol=0, atol=1e-5 * np.nanmax(np.abs(modal)), equal_nan=True)


def test_broken_naomi_folders_name_what_is_wrong(naomi_folder, tmp_path):
    missing = symlinked_copy(naomi_folder, tmp_path / "no_ref_im")
    (missing / "ModalRecnCalibrat.REF_IM_0001.fits").unlink()
    with pytest.raises(ValueError, match=r"no_ref_im.*ModalRecnCalibrat\.REF_IM_0001\.fits"):
        read_eso_recording(missing)

    for keyword in ("ESO AOS LOOP RATE", "ESO TEL AMBI WINDSP"):
        broken = symlinked_copy(naomi_folder, tmp_path / keyword.replace(" ", "_"))
        hdus = fits.open(naomi_folder / "NAOMI_LOOP_0001.fits")
        del hdus[0].header[keyword]
        replace_file(broken / "NAOMI_LOOP_0001.fits", hdus)
        with pytest.raises(ValueError, match=f"{keyword.replace(' ', '_')}.*{keyword}"):
            read_eso_recording(broken)

    anonymous = symlinked_copy(naomi_folder, tmp_path / "anonymous")
    hdus = fits.open(naomi_folder / "NAOMI_LOOP_0001.fits")
    hdus[0].header["TELESCOP"] = "ESO-VLTI-A1234"
    replace_file(anonymous / "NAOMI_LOOP_0001.fits", hdus)
    with pytest.raises(ValueError, match=r"ESO-VLTI-A1234.*telescope_number="):
        read_eso_recording(anonymous)
    assert read_eso_recording(anonymous, telescope_number=3).record.telescope == "AT3"


def test_naomi_writer_refuses_what_is_not_naomi(naomi_plant, plant_record, tmp_path):
    record, plant = naomi_plant
    from dataclasses import replace
    corrector = plant.telescopes[0].corrector
    with pytest.raises(ValueError, match="12 valid subapertures on 4 x 4"):
        write_naomi_recording(plant_record[0], tmp_path / "x", corrector=corrector)
    with pytest.raises(ValueError, match="14 modes, got 12 commands"):
        write_naomi_recording(replace(record, dm_commands=record.dm_commands[:, :12],
                                      interaction_matrix=record.interaction_matrix[:, :12]),
                              tmp_path / "y", corrector=corrector)


# -- GPAO (GRAVITY+: the 40 x 40 HO pipeline at 1 kHz) --------------------------------

#: gravity_plus as GPAO's HO pipeline: its DM corrects tip-tilt itself (offloaded to M2,
#: which the plant does not model), and the sensor has the pipeline's 0.42"/pix at 850 nm.
GPAO_PLANT = {
    "array.telescopes": [{"name": "U2", "x_m": 0.0, "y_m": 0.0}],
    "dm.tip_tilt_mirror": False, "wfs.pixel_scale_arcsec": 0.42,
    "wfs.field_of_view_arcsec": 2.52, "wfs.wavelength_m": 0.85e-6,
}


@pytest.fixture(scope="module")
def gpao_plant():
    """0.4 s of one UT with the 40 x 40 sensor under the figure-1 layer."""
    cfg = load_plant_config("gravity_plus", overrides={
        "simulation.duration_s": 0.4, "simulation.seed": 3, **GPAO_PLANT})
    plant = HILPlant(cfg)
    return record_run(plant).records()[0], plant


@pytest.fixture(scope="module")
def gpao_folder(gpao_plant, tmp_path_factory):
    record, plant = gpao_plant
    return write_gpao_recording(record, tmp_path_factory.mktemp("gpao") / "night",
                                regularisation=plant.config.ao.regularisation,
                                loop_gain=plant.config.ao.loop_gain,
                                site_wind_speed_m_s=SITE_SPEED, site_wind_direction_deg=SITE_FROM)


def test_the_gpao_folder_has_what_aotpy_s_gpao_translator_reads(gpao_folder, gpao_plant):
    record, _ = gpao_plant
    assert gpao_folder.name == "GPAO_UT2_20180627T030000-HOLoopRecorder"
    assert detect_eso_recording(gpao_folder) == "GPAO"
    pixels = gpao_folder / "GPAO_UT2_20180627T030000-HOPixelRecorder"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        system = GPAOTranslator.translate(str(gpao_folder), str(pixels), 2)
    wfs = system.wavefront_sensors[0]
    assert wfs.measurements.data.shape == (record.n_frames, 2, 1248)
    assert [lp.uid for lp in system.loops] == ["HO loop", "TTOL (M2 tip-tilt offload)"]  # no AVC
    loop = system.loops[0]
    assert loop.framerate == 1000.0 and loop.commands.data.shape == (record.n_frames, 1340)
    assert loop.interaction_matrix.data.shape == (1248, 2, 1340)
    # The modal matrices factor the control and interaction matrices.
    cm = loop.control_matrix.data.reshape(1340, -1).astype(np.float64)
    s2m = loop.measurements_to_modes.data.reshape(1340, -1).astype(np.float64)
    m2v = loop.modes_to_commands.data.astype(np.float64)
    assert np.allclose(m2v @ s2m, cm, rtol=0, atol=1e-4 * np.abs(cm).max())
    im = loop.interaction_matrix.data.reshape(-1, 1340).astype(np.float64)
    m2s = loop.modes_to_measurements.data.reshape(-1, 1340).astype(np.float64)
    v2m = loop.commands_to_modes.data.astype(np.float64)
    assert np.allclose(m2s @ v2m, im, rtol=0, atol=1e-4 * np.abs(im).max())
    assert not system.atmosphere_params  # aotpy's GPAO translation reads no header


def test_gpao_record_is_the_plant_s_run(gpao_folder, gpao_plant):
    record, _ = gpao_plant
    eso = read_eso_recording(gpao_folder)
    got = eso.record
    assert eso.instrument == "GPAO" and got.telescope == "U2"
    assert got.subap_pitch_m == pytest.approx(8.2 / 40, rel=1e-12)
    assert got.pixel_scale_arcsec == pytest.approx(0.42) and got.wfs_wavelength_m == pytest.approx(850e-9)
    assert (eso.site_wind_speed_m_s, eso.site_wind_from_deg) == (SITE_SPEED, SITE_FROM)
    assert_same_record(got, record)


def test_wind_from_the_gpao_folder_matches_the_plant_record(gpao_folder, gpao_plant):
    record, _ = gpao_plant
    direct, via_eso = wind_of(record), wind_of(read_eso_recording(gpao_folder).record)
    assert direct.quality == via_eso.quality == "ok"
    assert abs(direct.speed_m_s - 10.0) < 3 * direct.speed_err_m_s + 0.2
    assert abs(via_eso.speed_m_s - direct.speed_m_s) < 0.1 * direct.speed_err_m_s
    assert abs(via_eso.direction_deg - direct.direction_deg) < 0.1 * direct.direction_err_deg


def test_gpao_gradients_are_placed_by_the_valid_map(gpao_folder, gpao_plant, tmp_path):
    record, _ = gpao_plant
    shuffled = symlinked_copy(gpao_folder.parent, tmp_path / "night")
    folder = shuffled / gpao_folder.name
    name = "HORecnOptimiser.SUBAP_VALID_MAP.fits"
    cells = fits.getdata(gpao_folder / name)[0]
    order = np.random.default_rng(1).permutation(cells.size)
    replace_file(folder / name, fits.HDUList([fits.PrimaryHDU(cells[order][None])]))
    # Every vector is indexed by grid cell, so the map's order changes nothing on the grid.
    got = read_eso_recording(folder).record
    assert np.allclose(got.residual_slopes, record.residual_slopes, rtol=F32, atol=0,
                       equal_nan=True)
    im = record.interaction_matrix
    assert np.allclose(got.interaction_matrix, im, rtol=F32, atol=F32 * np.abs(im).max())
    # A map that leaves the grid is refused.
    replace_file(folder / name, fits.HDUList([fits.PrimaryHDU((cells + 1600)[None])]))
    with pytest.raises(ValueError, match="SUBAP_VALID_MAP"):
        read_eso_recording(folder)


def test_broken_gpao_folders_name_what_is_wrong(gpao_folder, tmp_path):
    def copy(label):
        return symlinked_copy(gpao_folder.parent, tmp_path / label / "night") / gpao_folder.name

    missing = copy("no_im")
    (missing / "HOSynthIMComp.IM.fits").unlink()
    with pytest.raises(ValueError, match=r"incomplete ESO recording: HOSynthIMComp\.IM\.fits"):
        read_eso_recording(missing)

    no_pixels = copy("no_pixels")
    shutil.rmtree(no_pixels / "GPAO_UT2_20180627T030000-HOPixelRecorder")
    with pytest.raises(ValueError, match=r"HOPixelRecorder is missing.*pixel_folder="):
        read_eso_recording(no_pixels)

    no_freq = copy("no_freq")
    replace_file(no_freq / "HOCtr.CFG.DYNAMIC.fits", fits.HDUList([fits.PrimaryHDU()]))
    with pytest.raises(ValueError, match="no_freq.*LOOP_FREQ"):
        read_eso_recording(no_freq)

    no_site = copy("no_site")
    hdus = fits.open(gpao_folder / f"{gpao_folder.name}.fits")
    for key in ("ESO TEL AMBI WINDSP", "ESO TEL AMBI WINDDIR", "ESO TEL AMBI FWHM"):
        del hdus[0].header[key]
    replace_file(no_site / f"{gpao_folder.name}.fits", hdus)
    eso = read_eso_recording(no_site)  # the site monitor is optional for GPAO
    assert eso.site_wind_speed_m_s is None and eso.record.r0_m is None


def test_gpao_writer_refuses_what_the_pipeline_is_not(gpao_plant, plant_record, tmp_path):
    record, _ = gpao_plant
    from dataclasses import replace
    with pytest.raises(ValueError, match="differs from GPAO HO's 0.42 arcsec/pix"):
        write_gpao_recording(replace(record, pixel_scale_arcsec=0.25), tmp_path)
    with pytest.raises(ValueError, match=r"HO pipeline has a 40 x 40 Shack-Hartmann"):
        write_gpao_recording(plant_record[0], tmp_path)
    with pytest.raises(ValueError, match="pipeline: expected one of"):
        write_gpao_recording(record, tmp_path, pipeline="LGS")


def test_a_night_with_all_three_counts_each_folder_once(ciao_folder, naomi_folder, gpao_folder,
                                                        tmp_path):
    night = tmp_path / "night"
    for folder in (ciao_folder, naomi_folder, gpao_folder):
        symlinked_copy(folder, night / folder.name)
    found = find_telemetry_sources(night)
    assert [p.name for p in found] == sorted(f.name for f in (ciao_folder, naomi_folder,
                                                               gpao_folder))
    assert [read_telemetry_source(p).kind for p in found] == ["CIAO", "GPAO", "NAOMI"]
