"""Print the plant's validation figures against theory (what the tests assert, with the numbers).

Run::

    python benchmarks/plant_validation.py

Figures: AO slope-rms reduction (60-electrode CIAO DM and a Fried DM) against its fitting limit,
WFS tip/tilt rms against the G-tilt theory, single-aperture piston PSD slope over 1-20 Hz.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import welch

from hil_sim.plant import HILPlant
from hil_sim.config import load_plant_config
from hil_sim.theory import gtilt_variance_one_axis


def ao_reduction(overrides: dict) -> tuple[float, float]:
    """(closed-loop open/residual slope rms ratio, least-squares fitting limit) over 2 s."""
    plant = HILPlant(load_plant_config(overrides={"simulation.duration_s": 2.0, **overrides}))
    wfs = plant.telescopes[0].wfs
    residual, open_loop = [], []
    for _ in range(plant.n_ticks):
        t = plant.time_s
        step = plant.step()
        if step.ao_frames and t >= 0.2:
            residual.append(step.ao_frames[0].residual_slopes[:, plant.subap_mask].ravel())
            open_loop.append(wfs.slope_operator @ plant._samplers[0].opd_m(t))
    open_loop, residual = np.array(open_loop), np.array(residual)
    im = plant.interaction_matrix
    fit = open_loop - open_loop @ np.linalg.pinv(im).T @ im.T
    return open_loop.std() / residual.std(), open_loop.std() / fit.std()


def tip_tilt_and_piston_slope() -> tuple[float, float, float]:
    cfg = load_plant_config(overrides={"simulation.duration_s": 60.0})
    plant = HILPlant(cfg)
    wfs, n_valid = plant.telescopes[0].wfs, plant.pupil.n_valid
    tilts = [
        (wfs.slope_operator @ s.opd_m(t))[:n_valid].mean()
        for s in plant._samplers
        for t in np.arange(0.0, 60.0, 1.0)
    ]
    times = np.arange(0.0, 60.0, 1e-3)
    piston = np.array([plant.telescopes[0].piston_m(plant._samplers[0].opd_m(t)) for t in times])
    f, p = welch(piston, fs=1e3, nperseg=8192)
    band = (f >= 1) & (f <= 20)
    slope = np.polyfit(np.log(f[band]), np.log(p[band]), 1)[0]
    return float(np.std(tilts)), float(np.sqrt(gtilt_variance_one_axis(0.1, 25.0, 8.2, 1.116))), float(slope)


def main() -> None:
    ratio, limit = ao_reduction({})
    print(f"AO, 60-electrode DM: slope rms reduced {ratio:.2f}x (fitting limit {limit:.2f}x)")
    ratio, limit = ao_reduction({"dm.layout": "fried", "dm.actuators": 88, "dm.coupling": 0.15})
    print(f"AO, Fried DM (88):   slope rms reduced {ratio:.2f}x (fitting limit {limit:.2f}x)")
    measured, theory, slope = tip_tilt_and_piston_slope()
    print(f"WFS tip rms {measured:.3e} m/m vs G-tilt theory {theory:.3e} (10 m/s, 4 UTs x 60 s)")
    print(f"piston PSD log-log slope over 1-20 Hz at 10 m/s: {slope:.2f} (-17/3 = -5.67)")


if __name__ == "__main__":
    main()
