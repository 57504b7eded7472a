"""Deblended layer positions: every layer's peak fitted with its neighbours' taken out (detection step 4).

At every offset where a layer is resolved (predicted >= ``resolve_subaps``,
~2 sigma of the ~1-subaperture-wide peaks, from every other layer,
>= ``min_distance_subaps`` from the centre, inside the reliable map), the
heights of all peaks on the map (layers and unexplained strong peaks) are
fitted linearly with shifted copies of the zero-offset map T_0 plus a
constant, the other peaks are subtracted, and the layer's position is fitted
with a single Gaussian, :func:`prex_ctrl.estimation.gaussian_fit.fit_gaussian_2d`
(the paper's sub-subaperture method), three rounds.  Subtracting whole
template peaks matters: the slope covariance falls off over several
subapertures, and the wing of a neighbour 3-4 subapertures away otherwise
pulls a Gaussian fit towards it by 0.1-0.2 subaperture (a 5 % bias of the
5 m/s layer of the paper's figure 3).  Without a zero-offset map the layers
within ``group_radius_subaps`` are fitted jointly as Gaussians on a sloping
plane (:func:`prex_ctrl.estimation.gaussian_fit.fit_gaussians_2d`).

The velocity of each layer is then the weighted fit through the origin of
its fitted positions (:func:`prex_ctrl.estimation.layers.tracks.weighted_velocity`);
the deblended velocities predict the peaks of a second pass
(:func:`deblend_layers`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

from prex_ctrl.estimation.gaussian_fit import DEFAULT_WIDTH_BOUNDS, fit_gaussian_2d, fit_gaussians_2d
from prex_ctrl.estimation.layers.tracks import weighted_velocity

__all__ = ["deblend_layers", "nuisance_peaks", "peak_template"]

# Gaussian widths outside this range (subapertures) are not a layer's peak (~0.9-1.0 on 9x9).
_WIDTH_MIN, _WIDTH_MAX = DEFAULT_WIDTH_BOUNDS
# Floor of a fitted position error, subapertures: the fit's own error ignores that map
# residuals are correlated, and one lucky offset must not carry a whole track.
_POSITION_ERR_FLOOR = 0.03
# Passes of the deblending: the first refines the velocities that place the second's peaks.
_PASSES = 2


def _fit_group(image, centres, half, plane):
    """Joint Gaussian fit of the peaks predicted at ``centres`` [(x, y), ...] (map pixels).

    The window is the union of the (2 half + 1)^2 boxes around the rounded
    centres, finite pixels only; K > 1 peaks sit on a plane (the wings of
    their neighbours), a lone one on a constant.  Returns (positions (K, 2)
    in map pixels, their errors (K, 2), amplitudes (K,), heights (K,):
    amplitude plus the background under the peak), or None when the fit
    fails or the window is too small.
    """
    size = image.shape[0]
    take = np.zeros(image.shape, dtype=bool)
    for cx, cy in centres:
        r, c = round(float(cy)), round(float(cx))
        take[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = True
    take &= np.isfinite(image)
    rows, cols = np.nonzero(take)
    z = image[rows, cols]
    k = len(centres)
    plane = plane and k > 1
    if z.size <= 5 * k + 3 + 2 * plane:
        return None
    # Centred coordinates: the constant and the plane do not trade off.
    xm, ym = float(cols.mean()), float(rows.mean())
    x, y = cols - xm, rows - ym
    low = float(z.min())
    p0 = []
    for cx, cy in centres:
        r = min(max(round(float(cy)), 0), size - 1)
        c = min(max(round(float(cx)), 0), size - 1)
        peak = image[r, c] if np.isfinite(image[r, c]) else float(z.max())
        p0 += [max(peak - low, 1e-3 * abs(peak) + 1e-30), cx - xm, cy - ym, 1.0, 1.0]
    p0.append(low)
    if k == 1:  # a lone peak: the project's single-Gaussian fit
        params, cov, ok = fit_gaussian_2d(x, y, z, p0)
    else:
        params, cov, ok = fit_gaussians_2d(x, y, z, p0 + [0.0, 0.0] if plane else p0, plane=plane)
    if not (ok and np.all(np.isfinite(params))):
        return None
    p = params[: 5 * k].reshape(k, 5)
    if np.any(p[:, 3:5] < _WIDTH_MIN) or np.any(p[:, 3:5] > _WIDTH_MAX):
        return None
    background = params[5 * k] + (params[5 * k + 1] * p[:, 1] + params[5 * k + 2] * p[:, 2] if plane else 0.0)
    errors = np.sqrt(np.maximum(np.stack([np.diag(cov)[1 : 5 * k : 5], np.diag(cov)[2 : 5 * k : 5]], 1), 0.0))
    positions = p[:, 1:3] + (xm, ym)
    return positions, errors, p[:, 0], p[:, 0] + background


def _deblend(images, interiors, lag_dt, velocities, extra, tol, min_distance, resolve, group_radius, half,
             plane=True):
    """Fitted positions of every layer at every offset where it is resolved (step 4).

    Parameters are per-offset images (NaN outside the reliable map), their
    interior masks, dt, the layers' velocities (subapertures / s), and per
    offset the unexplained strong peaks [(x, y), ...] to fit as nuisances.

    Returns a list per layer of (lag index, x, y, sigma_x, sigma_y, height)
    tuples, positions relative to the centre, subapertures.
    """
    n_layers = len(velocities)
    out: list[list[tuple]] = [[] for _ in range(n_layers)]
    if n_layers == 0:
        return out
    u = np.array(velocities, dtype=float).reshape(n_layers, 2)
    for li, (image, interior, dt) in enumerate(zip(images, interiors, lag_dt)):
        size = image.shape[0]
        centre = (size - 1) // 2
        pred = u * dt
        gap = np.hypot(pred[:, None, 0] - pred[None, :, 0], pred[:, None, 1] - pred[None, :, 1])
        np.fill_diagonal(gap, np.inf)
        usable = np.hypot(pred[:, 0], pred[:, 1]) >= min_distance
        for k in range(n_layers):
            r, c = round(float(pred[k, 1])) + centre, round(float(pred[k, 0])) + centre
            usable[k] &= 0 <= r < size and 0 <= c < size and bool(interior[r, c]) and gap[k].min() >= resolve
        # Groups: layers (usable or not: an unusable neighbour still blends) within group_radius.
        near = gap <= group_radius
        done = np.zeros(n_layers, dtype=bool)
        for k in np.flatnonzero(usable):
            if done[k]:
                continue
            group, frontier = {int(k)}, [int(k)]
            while frontier:
                j = frontier.pop()
                for m in np.flatnonzero(near[j]):
                    if int(m) not in group:
                        group.add(int(m))
                        frontier.append(int(m))
            members = sorted(group)
            done[members] = True
            if any(not usable[m] for m in members):
                # A blend with a layer that cannot be fitted (too close to another or the
                # centre, or off the map) biases every position in the group: drop them.
                continue
            centres = [(pred[m, 0] + centre, pred[m, 1] + centre) for m in members]
            for ex, ey in extra[li]:
                near_group = min(math.hypot(ex - pred[m, 0], ey - pred[m, 1]) for m in members) <= group_radius
                if near_group and np.hypot(pred[:, 0] - ex, pred[:, 1] - ey).min() >= resolve:
                    centres.append((ex + centre, ey + centre))
            fit = _fit_group(image, centres, half, plane)
            if fit is None:
                continue
            positions, errors, amplitudes, heights = fit
            for j, m in enumerate(members):
                fx, fy = positions[j, 0] - centre, positions[j, 1] - centre
                if amplitudes[j] <= 0 or math.hypot(fx - pred[m, 0], fy - pred[m, 1]) > tol:
                    continue
                sx = max(float(errors[j, 0]), _POSITION_ERR_FLOOR)
                sy = max(float(errors[j, 1]), _POSITION_ERR_FLOOR)
                out[m].append((li, fx, fy, sx, sy, float(heights[j])))
    return out


def _shifted(template, x, y, rows, cols):
    """template(d - r) at the map pixels (rows, cols) for a peak at r = (x, y) (map pixels).

    Cubic-spline interpolation (the template is prefiltered once, outside);
    zero beyond the template's reliable part.
    """
    centre = (template.shape[0] - 1) // 2
    coords = np.vstack([rows - (y - centre), cols - (x - centre)])
    return map_coordinates(template, coords, order=3, mode="constant", cval=0.0, prefilter=False)


def _deblend_template(images, interiors, lag_dt, velocities, extra, template, tol, min_distance, resolve,
                      half, n_iter=3):
    """Fitted positions with the neighbours' peaks subtracted (step 4, template form).

    For frozen flow the map at offset dt is, in expectation,
    T_dt(d) = sum_k a_k T_0(d - r_k) / T_0(0): every layer's peak has the
    shape of the zero-offset map, wings included.  At each offset, from the
    current positions r_k: the heights a_k and a constant by linear least
    squares on the union of the peaks' windows, then each layer's position
    by a single Gaussian fit (:func:`prex_ctrl.estimation.wind_fit.fit_gaussian_2d`)
    on the map minus the other peaks; ``n_iter`` times.  The slowly falling
    wing of a neighbour 3-4 subapertures away otherwise pulls a Gaussian fit
    towards it by ~0.1-0.2 subaperture.

    ``template`` is the spline-prefiltered zero-offset map normalised to 1 at
    its centre (0 outside its reliable part).  Returns what :func:`_deblend` returns.
    """
    n_layers = len(velocities)
    out: list[list[tuple]] = [[] for _ in range(n_layers)]
    if n_layers == 0:
        return out
    u = np.array(velocities, dtype=float).reshape(n_layers, 2)
    for li, (image, interior, dt) in enumerate(zip(images, interiors, lag_dt)):
        size = image.shape[0]
        centre = (size - 1) // 2
        finite = np.isfinite(image)
        pred = u * dt
        gap = np.hypot(pred[:, None, 0] - pred[None, :, 0], pred[:, None, 1] - pred[None, :, 1])
        np.fill_diagonal(gap, np.inf)
        pixel = np.rint(pred[:, ::-1]).astype(int) + centre  # (row, col)
        inside = np.all((pixel >= 0) & (pixel < size), axis=1)
        on_map = inside.copy()
        on_map[inside] = finite[pixel[inside, 0], pixel[inside, 1]]
        usable = inside & (np.hypot(pred[:, 0], pred[:, 1]) >= min_distance) & (gap.min(axis=1) >= resolve)
        usable[inside] &= interior[pixel[inside, 0], pixel[inside, 1]]
        if not usable.any():
            continue
        # Components: every layer on the map (fitted or not: its peak is there) and the
        # unexplained strong peaks; positions in map pixels.
        comp = [(pred[k, 0] + centre, pred[k, 1] + centre) for k in range(n_layers) if on_map[k]]
        layer_of = [k for k in range(n_layers) if on_map[k]]
        # A stray peak near a layer's prediction is that layer's, not another component.
        comp += [(ex + centre, ey + centre) for ex, ey in extra[li]
                 if np.hypot(pred[:, 0] - ex, pred[:, 1] - ey).min() >= resolve]
        comp = np.array(comp, dtype=float)
        take = np.zeros(image.shape, dtype=bool)
        for cx, cy in comp:
            r, c = round(float(cy)), round(float(cx))
            take[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = True
        take &= finite
        rows, cols = np.nonzero(take)
        z = image[rows, cols]
        grid_r, grid_c = np.nonzero(finite)
        result = {}
        for _ in range(n_iter):
            basis = np.column_stack([_shifted(template, cx, cy, rows, cols) for cx, cy in comp] + [np.ones(z.size)])
            amps = np.linalg.lstsq(basis, z, rcond=None)[0]
            full = [_shifted(template, cx, cy, grid_r, grid_c) * a for (cx, cy), a in zip(comp, amps[:-1])]
            moved = False
            for j, k in enumerate(layer_of):
                if not usable[k]:
                    continue
                cleaned = image.copy()
                cleaned[grid_r, grid_c] -= sum(f for m, f in enumerate(full) if m != j)
                r0, c0 = round(float(comp[j, 1])), round(float(comp[j, 0]))
                wr, wc = np.mgrid[max(0, r0 - half) : r0 + half + 1, max(0, c0 - half) : c0 + half + 1]
                ok_px = finite[wr, wc]
                if np.count_nonzero(ok_px) <= 8:
                    continue
                wz = cleaned[wr, wc][ok_px]
                params, cov, ok = fit_gaussian_2d((wc[ok_px] - c0).astype(float), (wr[ok_px] - r0).astype(float), wz)
                if not (ok and np.all(np.isfinite(params)) and params[0] > 0
                        and _WIDTH_MIN <= params[3] <= _WIDTH_MAX and _WIDTH_MIN <= params[4] <= _WIDTH_MAX):
                    result.pop(k, None)
                    continue
                fx, fy = c0 + params[1], r0 + params[2]
                if math.hypot(fx - centre - pred[k, 0], fy - centre - pred[k, 1]) > tol:
                    result.pop(k, None)
                    continue
                moved |= math.hypot(fx - comp[j, 0], fy - comp[j, 1]) > 1e-3
                comp[j] = fx, fy
                sx = max(math.sqrt(max(cov[1, 1], 0.0)), _POSITION_ERR_FLOOR)
                sy = max(math.sqrt(max(cov[2, 2], 0.0)), _POSITION_ERR_FLOOR)
                result[k] = (li, fx - centre, fy - centre, sx, sy, float(amps[j]))
            if not moved:
                break
        for k, row in result.items():
            out[k].append(row)
    return out



def peak_template(images, lags, reference):
    """The zero-offset map as the peak template of the deblending, or None without a positive one.

    Spline-prefiltered (:func:`_shifted` interpolates it) and normalised to 1
    at its centre; WFS noise sits on the centre pixel only, so the noise-free
    ``reference`` variance, (m/m)^2, replaces it when smaller.
    """
    centre = (images.shape[1] - 1) // 2
    zero = np.flatnonzero(lags == 0)
    if not (zero.size and images[zero[0], centre, centre] > 0):
        return None
    shape = np.nan_to_num(images[zero[0]], nan=0.0)
    shape[centre, centre] = min(shape[centre, centre], reference)
    return spline_filter(shape / shape[centre, centre], order=3)


def nuisance_peaks(pool, assigned, n_maps, min_distance, static, moving_lags, dts):
    """Per map index, the strong peaks no track took, [(x, y), ...] subapertures, fitted as nuisances.

    A static or slow layer's peak (step 6) is on every map, near r_s dt / dt_s:
    it is added to every moving offset too.
    """
    strong = (assigned < 0) & (pool.radius >= min_distance)
    extra = {li: [] for li in range(n_maps)}
    for i in np.flatnonzero(strong):
        extra[int(pool.lag[i])].append((float(pool.x[i]), float(pool.y[i])))
    if static is not None:
        for li in moving_lags:
            scale = dts[li] / dts[static["_lag"]]
            extra[int(li)].append((static["x_subaps"] * scale, static["y_subaps"] * scale))
    return extra


def deblend_layers(images, interiors, dts, velocities, extra, template, tol, min_distance, resolve,
                   group_radius, half):
    """Step 4: deblended positions of every layer, two passes (module docstring).

    ``velocities`` are the tracks' (ux, uy), subapertures / s; with a
    ``template`` (:func:`peak_template`) the neighbours' template peaks are
    subtracted, without one the layers are fitted as Gaussians on a plane.

    Returns
    -------
    list of list of tuple
        Per layer, (map index, x, y, sigma_x, sigma_y, height) of every
        offset it was fitted at, subapertures and (m/m)^2.
    """
    fits: list[list[tuple]] = [[] for _ in velocities]
    for _ in range(_PASSES):
        if template is not None:
            fits = _deblend_template(images, interiors, dts, velocities, extra, template, tol,
                                     min_distance, resolve, half)
        else:
            fits = _deblend(images, interiors, dts, velocities, extra, tol, min_distance, resolve,
                            group_radius, half)
        new = []
        for k, rows in enumerate(fits):
            if len(rows) >= 2:
                arr = np.array(rows)
                t = dts[arr[:, 0].astype(int)]
                new.append((weighted_velocity(t, arr[:, 1], arr[:, 3])[0],
                            weighted_velocity(t, arr[:, 2], arr[:, 4])[0]))
            else:
                new.append(velocities[k])
        velocities = new
    return fits
