"""The per-frame POL and tip/tilt step of PrexPipeline against its definition (numpy)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from prex_ctrl.estimation.pipeline import PrexPipeline

N, A, DELAY = 5, 7, 2


def reference(res, applied, im, mask):
    """POL = residual + IM @ applied (Perera et al. 2021, eq. 1); tip/tilt = nanmean, 0 if not finite."""
    v = int(mask.sum())
    pol = np.stack([np.concatenate([r[0][mask], r[1][mask]]) for r in res]) + applied @ im.T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "mean of empty slice": NaN, then 0
        tt = np.stack([np.nanmean(pol[:, :v], axis=1), np.nanmean(pol[:, v:], axis=1)], axis=1)
    tt[~np.isfinite(tt)] = 0.0
    return tt


@pytest.mark.parametrize("damage", ["none", "nan", "all_nan", "inf"])
def test_tip_tilt_of_each_frame_follows_the_definition_with_the_delayed_commands(damage):
    rng = np.random.default_rng(11)
    mask = np.ones((N, N), bool)
    mask[0, 0] = mask[-1, -1] = False
    v = int(mask.sum())
    im = rng.normal(size=(2 * v, A))
    pipe = PrexPipeline(3, im, mask, DELAY, 500.0, 0.5, wind_window_s=0.5, wind_every_s=0.25)
    commands = rng.normal(size=(40, 3, A))
    for k in range(40):
        res = rng.normal(size=(3, 2, N, N))
        if damage == "nan":
            res[1, 0, 2, 3] = np.nan  # one x-slope of telescope 1
        elif damage == "all_nan":
            res[2, 1] = np.nan  # every y-slope of telescope 2
        elif damage == "inf":
            res[0, 0, 1, 1] = np.inf
        out = pipe.on_frames(res, commands[k], k / 500.0)
        applied = commands[max(k - DELAY, 0)]  # V[n - k]; the first command stands in before it
        np.testing.assert_allclose(out.tip_tilt, reference(res, applied, im, mask), rtol=1e-12, atol=1e-15)
        assert np.isfinite(out.pistons).all()
