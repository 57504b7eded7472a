"""Raw ESO CIAO loop-data folders: written from the plant, translated by aotpy's real
CIAOTranslator, read into records, and written back as AOT with P-REx's estimates.

Gradients, commands and matrices go through ESO's float32 columns, so they are compared
to float32 precision; frame counters and rates are exact.
"""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest
from astropy.io import fits

aotpy = pytest.importorskip("aotpy")

from aotpy.translators import CIAOTranslator  # noqa: E402

from drivers.eso_recording import (SITE_MONITOR_UID, detect_eso_recording,  # noqa: E402
                                   read_eso_recording, site_wind_of)
from drivers.telemetry_aot import (add_atmospheric_estimate, atmospheric_estimate,  # noqa: E402
                                   read_atmospheric_estimate, write_aosystem)
from drivers.telemetry_npz import write_npz  # noqa: E402
from drivers.telemetry_reader import (find_telemetry_sources, read_telemetry,  # noqa: E402
                                      read_telemetry_source)
from hil_sim.eso_recording_writer import write_ciao_recording  # noqa: E402
from hil_sim.plant import HILPlant  # noqa: E402
from hil_sim.recorder import record_run  # noqa: E402
from prex_ctrl.cli.wind_command import pol_slopes_of  # noqa: E402
from prex_ctrl.config import load_config  # noqa: E402
from prex_ctrl.subaperture_geometry import fully_illuminated_mask  # noqa: E402
from prex_ctrl.wind_fit import estimate_wind  # noqa: E402

SITE_SPEED, SITE_FROM = 9.0, 230.0
ARCSEC = np.pi / 648000.0


@pytest.fixture(scope="module")
def plant_record():
    """2.5 s of one UT under the paper's figure-1 layer (10 m/s towards 45 deg)."""
    cfg = load_config("vlti_gravity", overrides={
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
    with pytest.raises(ValueError, match="NAOMI recordings are recognised but not read yet"):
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
