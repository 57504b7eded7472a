"""The one slope-unit table of the drivers (`drivers.slope_units`): factors to m/m."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.slope_units import ARCSEC_RAD, slope_unit_factor


def slopes_to_m_per_m(values, unit, pixel_scale_arcsec=None):
    """Slopes in ``unit`` converted to m/m, as a receiving driver does."""
    return np.asarray(values, dtype=np.float64) * slope_unit_factor(unit, pixel_scale_arcsec)


def test_slope_unit_factor():
    assert slope_unit_factor("rad") == 1.0
    assert slope_unit_factor("arcsec") == pytest.approx(4.84813681109536e-06)
    assert slope_unit_factor("pix", 0.5) == pytest.approx(0.5 * 4.84813681109536e-06)
    with pytest.raises(ValueError, match="unknown slope unit 'furlong'"):
        slope_unit_factor("furlong")


def test_unit_conversion_at_the_edge():
    x = np.array([1.0, -2.0, np.nan])
    np.testing.assert_array_equal(slopes_to_m_per_m(x, "m/m"), x)
    np.testing.assert_array_equal(slopes_to_m_per_m(x, "rad"), x)
    np.testing.assert_allclose(slopes_to_m_per_m(x, "arcsec"), x * math.pi / 648000)
    np.testing.assert_allclose(slopes_to_m_per_m(x, "pixel", pixel_scale_arcsec=0.5), x * 0.5 * ARCSEC_RAD)
    assert slopes_to_m_per_m(np.array([2]), "pixel", 0.5)[0] == pytest.approx(4.8481368e-6, rel=1e-7)
    with pytest.raises(ValueError, match="pixel_scale_arcsec"):
        slopes_to_m_per_m(x, "pixel")
    # "mas" is one of the table's angle units (the AOT reader has always read it); an
    # unknown name is refused with the list of the known ones.
    with pytest.raises(ValueError, match="expected one of"):
        slopes_to_m_per_m(x, "furlong")
