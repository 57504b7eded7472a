"""Pupil, Shack-Hartmann, mirrors and interaction matrix: exact geometric checks."""

import numpy as np
import pytest

from hil_sim.ao.ao_loop import Reconstructor, interaction_matrix_by_poking
from hil_sim.ao.deformable_mirror import Corrector
from hil_sim.ao.pupil import Pupil
from hil_sim.ao.shack_hartmann import ShackHartmann, centroid_noise_rms_rad


@pytest.fixture(scope="module")
def ciao():
    pupil = Pupil(8.2, 1.116, 9, 6)
    return pupil, ShackHartmann(pupil)


def test_ciao_pupil_has_68_valid_subapertures(ciao):
    pupil, _ = ciao
    assert pupil.n_valid == 68  # VLT CIAO: the subapertures of its 9 x 9 lenslet array that see light
    assert pupil.pitch_m == pytest.approx(8.2 / 9)
    assert not pupil.subap_mask[4, 4]  # the centre one is under the obstruction


def test_slopes_of_a_plane_wave_are_its_gradient_in_design_order(ciao):
    pupil, wfs = ciao
    x, y = pupil.corner_coordinates()
    opd = (2e-7 * x - 5e-7 * y + 1e-6).ravel()  # tilt in m/m plus a piston
    slopes = wfs.measure(opd)
    np.testing.assert_allclose(slopes[: pupil.n_valid], 2e-7, rtol=1e-12)
    np.testing.assert_allclose(slopes[pupil.n_valid :], -5e-7, rtol=1e-12)
    grid = wfs.to_grid(slopes)
    assert grid.shape == (2, 9, 9)
    assert np.isnan(grid[:, ~pupil.subap_mask]).all()
    assert np.isfinite(grid[:, pupil.subap_mask]).all()
    assert wfs.piston_weights @ opd == pytest.approx(1e-6, rel=1e-9)


def test_slopes_follow_a_local_gradient_row_major():
    pupil = Pupil(8.0, 0.0, 4, 4, min_illumination=0.0)
    wfs = ShackHartmann(pupil)
    x, y = pupil.corner_coordinates()
    opd = (x**2).ravel()  # over a pixel, the mean of dW/dx = 2x is 2 x_pixel_centre
    grid = wfs.to_grid(wfs.measure(opd))
    centres = (np.arange(16) + 0.5) * 0.5 - 4.0
    lit = pupil.pixel_mask.reshape(4, 4, 4, 4)
    gradient = np.broadcast_to(2 * centres, (16, 16)).reshape(4, 4, 4, 4)
    expected = (gradient * lit).sum(axis=(1, 3)) / lit.sum(axis=(1, 3))
    assert expected[0, 0] != expected[1, 0]  # partly lit subapertures differ
    np.testing.assert_allclose(grid[0], expected, atol=1e-12)
    np.testing.assert_allclose(grid[1], 0.0, atol=1e-12)


def test_interaction_matrix_by_poking_and_reconstruction(ciao):
    pupil, wfs = ciao
    corrector = Corrector(pupil, "rings", 0.5, True, (3, 9, 15, 21, 12), 0.65, expected_actuators=60)
    assert corrector.n_commands == 62
    im = interaction_matrix_by_poking(wfs, corrector)
    assert im.shape == (2 * 68, 62)
    # The tip-tilt mirror (last two commands) gives uniform slopes of one m/m.
    dense = im.toarray()
    np.testing.assert_allclose(dense[:68, -2], 1.0, rtol=1e-9)
    np.testing.assert_allclose(dense[68:, -1], 1.0, rtol=1e-9)
    np.testing.assert_allclose(dense[68:, -2], 0.0, atol=1e-9)
    commands = np.random.default_rng(0).normal(0, 1e-7, 62)
    np.testing.assert_allclose(im @ commands, wfs.measure(corrector.opd_m(commands)), rtol=1e-9, atol=1e-15)
    reconstructor = Reconstructor(im, 1e-6)
    slopes = im @ commands
    np.testing.assert_allclose(im @ reconstructor(slopes), slopes, rtol=0, atol=1e-3 * np.abs(slopes).max())


def test_fried_geometry_counts_and_bad_geometry(ciao):
    pupil, _ = ciao
    assert Corrector(pupil, "fried", 0.15).n_dm == 88
    with pytest.raises(ValueError, match="gives 88 actuators, configured 60"):
        Corrector(pupil, "fried", 0.15, expected_actuators=60)
    with pytest.raises(ValueError, match="layout must be"):
        Corrector(pupil, "hexagonal", 0.15)


def test_measured_slope_noise_matches_the_configured_level(ciao):
    pupil, _ = ciao
    # The paper's faint case: 8 photons per subaperture per 2 ms frame.
    sigma = centroid_noise_rms_rad(8, 1.95e-6, pupil.pitch_m, 0.79, 0.5, 4)
    assert 1e-7 < sigma < 1e-6
    wfs = ShackHartmann(pupil, sigma)
    rng = np.random.default_rng(1)
    noise = np.array([wfs.measure(np.zeros((pupil.n_pixels + 1) ** 2), rng) for _ in range(500)])
    assert noise.std() == pytest.approx(sigma, rel=0.02)
    assert centroid_noise_rms_rad(0, 1.95e-6, 0.9, 0.8, 0.5, 4) == 0.0
    with pytest.raises(ValueError, match="rng is required"):
        wfs.measure(np.zeros((pupil.n_pixels + 1) ** 2))
