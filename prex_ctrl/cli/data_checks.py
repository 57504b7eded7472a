"""Why telemetry gives no wind: the reasons a verdict like "no peak" or "fit failed" has in the data.

The wind fit (:func:`prex_ctrl.estimation.wind_fit.estimate_wind`) says *what* it found in the
covariance maps; when that is nothing usable, the commands look at the input itself and say
*why*, in the user's terms:

- slopes that are NaN: the residual slopes themselves, or a DM command column, since
  ``S_pol = S_res + IM V[n - k]`` is NaN for every slope a NaN command reaches through the
  interaction matrix;
- too few frames: the longest temporal offset is capped at a quarter of the data (so that
  3/4 of the frames pair), and within it a layer must move at least one subaperture to be
  told from the static peak at the centre (Perera et al. 2021, sec. 4.1).

This is a check of the data, not a second estimator: it reads the arrays the fit read.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["QUALITY_MEANING", "telemetry_problems", "verdict_reason"]

#: The offset a layer needs at least to leave the central peak, subapertures (as the fit's bar).
MIN_MOVE_SUBAPS = 1.0
#: Fastest wind the offsets are designed for, m/s (the commands' default).
MAX_SPEED_M_S = 25.0
#: What each verdict of the fit means, for when the data show nothing wrong.
QUALITY_MEANING = {
    "no peak": "no covariance peak stands above the noise at any offset",
    "peak too central": "the peak stays within 1 subaperture of the centre at every offset: "
                        "a layer too slow to measure in these data, or dome seeing",
    "peak at edge": "the peak reaches the edge of the covariance map: a wind too fast for the offsets",
    "fit failed": "the 2-D Gaussian fit of the peak did not converge",
    "low signal": "the peak is weaker than a tenth of the slope variance",
}


def _columns(indices: np.ndarray, total: int) -> str:
    shown = ", ".join(str(int(i)) for i in indices[:8])
    more = f" and {indices.size - 8} more" if indices.size > 8 else ""
    return f"{shown}{more} (of {total})"


def telemetry_problems(record, window: slice, pol: np.ndarray) -> list[str]:
    """What in the analysed frames keeps the wind fit from working, one sentence each.

    Parameters
    ----------
    record : TelemetryRecord
        The telemetry (residual slopes and DM commands when recorded).
    window : slice
        The analysed frames (``--start-s`` / ``--duration-s``).
    pol : ndarray, shape (T, 2, N, N)
        The POL slopes of the whole record, m/m (NaN outside the subapertures).

    Returns
    -------
    list of str
        Empty when nothing in the data explains a failed fit.
    """
    problems: list[str] = []
    mask = np.asarray(record.subap_mask, dtype=bool)
    block = pol[window][:, :, mask]  # (T, 2, n_valid)
    n = block.shape[0]
    rate = float(record.frame_rate_hz)
    if n == 0:
        return ["no frames in the analysed window"]
    finite = np.isfinite(block)
    if record.residual_slopes is not None and record.pol_slopes is None:
        residual = np.asarray(record.residual_slopes)[window][:, :, mask]
        commands = np.asarray(record.dm_commands)[window]
        if not np.isfinite(residual).any():
            problems.append("every residual slope of the analysed frames is NaN")
        else:
            bad = np.flatnonzero(~np.isfinite(commands).all(axis=0))
            if bad.size:
                frames = int((~np.isfinite(commands[:, bad])).any(axis=1).sum())
                problems.append(
                    f"DM command column {_columns(bad, commands.shape[1])} is NaN in {frames} of {n} frames: "
                    f"S_pol = S_res + IM V is NaN there for every slope the actuator reaches")
    if not finite.any():
        if not problems:
            problems.append("every POL slope of the analysed frames is NaN")
        elif problems[-1].startswith("DM command"):
            problems[-1] += ", here every POL slope of the analysed frames"
    elif not finite.all():
        share = 1.0 - finite.mean()
        if share > 0.5:
            problems.append(f"{share * 100:.0f} % of the POL slopes of the analysed frames are NaN")
    # The longest offset is n / 4 frames: a layer must move one subaperture within it.
    longest_s = (n // 4) / rate
    slowest = math.inf if longest_s == 0 else MIN_MOVE_SUBAPS * record.subap_pitch_m / longest_s
    if slowest > MAX_SPEED_M_S:
        problems.append(
            f"only {n} frames ({n / rate:.3g} s) analysed: the longest offset, a quarter of them, is "
            f"{longest_s:.3g} s, in which even a {MAX_SPEED_M_S:g} m/s wind moves less than one "
            f"{record.subap_pitch_m:.3g} m subaperture (at least "
            f"{4 * MIN_MOVE_SUBAPS * record.subap_pitch_m / MAX_SPEED_M_S:.2g} s needed; the controller fits 2 s)")
    return problems


def verdict_reason(quality: str, problems: list[str]) -> str | None:
    """One sentence for a verdict other than "ok": the data's problems, else what the verdict means."""
    if quality in ("ok", "multiple strong layers"):
        return None
    if problems:
        return "; ".join(problems)
    return QUALITY_MEANING.get(quality)
