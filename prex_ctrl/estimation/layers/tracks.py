"""Layer tracks: peaks associated across offsets by a velocity through the origin (detection steps 3 and 6).

Under frozen flow a layer of velocity u (subapertures / s) sits at r = u dt
on the map of offset dt.  Each peak at any offset is a velocity hypothesis
u = r / dt that predicts where the layer must be at every other offset.  The
peaks within ``match_radius_subaps`` of the predictions are associated, u
refitted through the origin,

    u = sum dt r / sum dt^2        (per axis),

and the association repeated until stable.  The best-supported track (most
offsets, then the largest summed height) is a layer if seen at
>= ``min_lags`` offsets *and* travelling >= ``min_travel_subaps`` between
them: a bump of the map's statistical structure that stays put is matched at
neighbouring offsets too, but it does not travel.  Its peaks leave the pool;
repeat.  Peaks within ``min_distance_subaps`` of the centre never join a
track (paper sec. 4: dome seeing stays there).

A static or slow layer (step 6) is a significant maximum near the centre at
the longest offsets that no moving layer explains (:func:`static_layer`).
The positions fitted after deblending give the velocity by weighted least
squares through the origin (:func:`weighted_velocity`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["find_tracks", "static_layer", "weighted_velocity"]

# Refits of a track's velocity before its membership is taken as stable.
_MAX_REFITS = 5


def _through_origin(dt: NDArray, x: NDArray, y: NDArray) -> tuple[float, float]:
    """Unweighted least squares r = u dt per axis: u = sum dt r / sum dt^2."""
    s = float(np.dot(dt, dt))
    return float(np.dot(dt, x)) / s, float(np.dot(dt, y)) / s


def _associate(ux, uy, px, py, pdt, plag, pool, tol):
    """Per offset, the pooled peak nearest to the prediction u dt within ``tol`` (an array per peak)."""
    dist = np.hypot(px - ux * pdt, py - uy * pdt)
    ok = pool & (dist <= tol)
    members = []
    for lag in np.unique(plag[ok]):
        idx = np.flatnonzero(ok & (plag == lag))
        members.append(int(idx[np.argmin(dist[idx])]))
    return np.array(sorted(members), dtype=np.int64)


def find_tracks(px, py, pdt, plag, ph, movable, tol, min_lags, min_travel, min_seed):
    """Greedy search for tracks r = u dt through the origin (module docstring).

    ``px``, ``py`` are the peak positions (subapertures), ``pdt`` their
    offsets (s), ``plag`` their map indices, ``ph`` their heights,
    ``movable`` the peaks allowed to join; ``tol`` the match radius,
    ``min_lags``, ``min_travel`` (subapertures) the acceptance of a track and
    ``min_seed`` (subapertures) how far from the centre a seed must be.

    Returns a list of (ux, uy, member indices), subapertures per second, best first.
    """
    pool = movable.copy()
    tracks = []
    while np.count_nonzero(pool) >= min_lags:
        best, best_score = None, None
        seeds = np.flatnonzero(pool & (np.hypot(px, py) >= min_seed))
        for s in seeds:
            ux, uy = px[s] / pdt[s], py[s] / pdt[s]
            # The seed's own position error grows with dt' / dt at the other offsets.
            members = _associate(ux, uy, px, py, pdt, plag, pool, tol * np.maximum(1.0, pdt / pdt[s]))
            for _ in range(_MAX_REFITS):
                if members.size == 0:
                    break
                ux, uy = _through_origin(pdt[members], px[members], py[members])
                again = _associate(ux, uy, px, py, pdt, plag, pool, tol)
                if np.array_equal(again, members):
                    break
                members = again
            if members.size < min_lags:
                continue
            travel = math.hypot(ux, uy) * float(pdt[members].max() - pdt[members].min())
            if travel < min_travel:
                continue
            score = (members.size, float(ph[members].sum()))
            if best_score is None or score > best_score:
                best, best_score = (ux, uy, members), score
        if best is None:
            break
        tracks.append(best)
        pool[best[2]] = False
    return tracks



def weighted_velocity(dt, pos, err) -> tuple[float, float]:
    """Weighted least squares through the origin for one axis, chi2-inflated.

    With w_l = 1 / err_l^2 for positions ``pos`` (subapertures) at offsets ``dt`` (s):

        u = sum_l w_l dt_l r_l / sum_l w_l dt_l^2,
        sigma_u = (sum_l w_l dt_l^2)^(-1/2) max(1, chi2 / (n - 1))^1/2.

    Returns (u, sigma_u), subapertures / s.
    """
    w = 1.0 / err**2
    sw = float(np.sum(w * dt * dt))
    u = float(np.sum(w * dt * pos)) / sw
    sigma = 1.0 / math.sqrt(sw)
    if dt.size > 1:
        chi2 = float(np.sum(w * (pos - u * dt) ** 2)) / (dt.size - 1)
        sigma *= math.sqrt(max(chi2, 1.0))
    return u, sigma



def static_layer(per_lag, moving_lags, dts, velocities, reference, min_distance, slow_radius, tol, pitch_m):
    """A peak near the centre at the longest offsets that no moving layer explains (step 6), or None.

    ``per_lag`` are the per-map peaks (:attr:`~prex_ctrl.estimation.layers.peaks.PeakPool.per_lag`),
    ``velocities`` the moving layers' (ux, uy), subapertures / s; the result's
    ``_lag`` is the map index it was found at, for the caller.

    Seen within ``slow_radius`` of the centre at the longest offset and at
    >= 2 of the 3 longest (when there are that many); a moving layer
    predicted within ``tol`` of it explains it.  Within ``min_distance`` it
    is dome seeing (or a layer too slow to move a subaperture); out to
    ``slow_radius`` a layer too slow to be tracked (step 3 needs it to
    reach ``min_distance`` and then travel ``min_travel_subaps``).
    """
    longest = sorted(moving_lags.tolist(), key=lambda li: dts[li])[-3:]
    found = []
    for li in longest:
        xs, ys, hs = per_lag[li][:3]
        hits = [
            i for i in np.flatnonzero(np.hypot(xs, ys) < slow_radius)
            if not any(math.hypot(xs[i] - ux * dts[li], ys[i] - uy * dts[li]) <= tol for ux, uy in velocities)
        ]
        if hits:
            i = max(hits, key=lambda i: hs[i])
            found.append((li, float(xs[i]), float(ys[i]), float(hs[i] / reference)))
    if not found or found[-1][0] != longest[-1] or len(found) < min(2, len(longest)):
        return None
    li, x, y, _ = found[-1]
    radius = math.hypot(x, y)
    return {
        "strength": float(np.mean([f[3] for f in found])),
        "x_subaps": x,
        "y_subaps": y,
        "dome_seeing": radius < min_distance,
        # The fastest wind that stays this close at the longest offset.
        "max_speed_m_s": (min_distance if radius < min_distance else slow_radius) * pitch_m / float(dts[li]),
        "_lag": li,
    }

