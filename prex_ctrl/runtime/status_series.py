"""What the status carries for a live display: the residual OPD's short series, statistics and PSD.

The controller sees the fringe tracker's measured residual OPD per baseline (docs/protocol.md
section 7) at the FT's rate, far faster than the status goes out. :class:`ResidualOpdSeries`
keeps the last few seconds of it in a ring and gives the status, at a bounded size
(docs/protocol.md section 6, "Display fields"):

- ``series``: block means of ``decimation`` samples (at most :data:`SERIES_RATE_HZ` points
  a second), the last ones covering 1.5 status periods (at most :data:`MAX_SERIES_POINTS` per
  baseline), each with its sample index, so a display appends the points it has not seen and a
  lost or extra message loses nothing;
- ``stats``: mean, rms and the fraction within lambda/4 of the last second at full rate;
- ``psd``: the one-sided Welch PSD of the last :data:`PSD_WINDOW_S` s, recomputed every
  ``psd_every_s`` of FT samples from one Hann periodogram per :data:`PSD_SEGMENT_S` segment (each
  taken at the first status after its segment completes: the cost is spread), averaged into
  :data:`PSD_BINS` logarithmic bins, carried by the
  messages of the ``psd_repeat`` samples that follow each computation.

Everything is a function of the stream of measurements (indices, not wall time), so the fields
do not depend on who else calls the node's ``status()``.

:func:`display_fields` adds the rest a display needs that the base status lacks: the mode, the
controller's time, the Kalman state per telescope, the delay lines' positions against stroke.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import periodogram

__all__ = ["MAX_SERIES_POINTS", "PSD_BINS", "PSD_WINDOW_S", "SERIES_RATE_HZ", "ResidualOpdSeries",
           "display_fields", "round_sig"]

#: Highest rate of the decimated series, points per second per baseline.
SERIES_RATE_HZ = 50.0
#: Most decimated points per baseline in one status message.
MAX_SERIES_POINTS = 64
#: Window of the residual statistics, s.
STATS_WINDOW_S = 1.0
#: Window of the PSD, s.
PSD_WINDOW_S = 4.0
#: Periodogram segment length, s (frequency resolution 1 / segment).
PSD_SEGMENT_S = 0.5
#: Logarithmic frequency bins of the PSD sent.
PSD_BINS = 40
#: Significant digits of the display fields' floats (a display, not a record).
DIGITS = 4


def round_sig(values: ArrayLike, digits: int = DIGITS) -> list:
    """``values`` as nested lists of floats rounded to ``digits`` significant digits; NaN -> None.

    Shortens the JSON of the display fields about threefold (``1.235e-07`` for
    ``1.2345678901234567e-07``).
    """
    a = np.asarray(values, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(np.isfinite(a) & (a != 0), 10.0 ** (digits - 1 - np.floor(np.log10(np.abs(a)))), 1.0)
    r = np.round(a * scale) / scale
    return _none_for_nan(r.tolist())


def _none_for_nan(value: Any) -> Any:
    if isinstance(value, list):
        return [_none_for_nan(v) for v in value]
    return None if not math.isfinite(value) else value


class ResidualOpdSeries:
    """The measured residual OPD per baseline, kept for the status (see the module docstring).

    Parameters
    ----------
    baselines : sequence of str
        Baseline names in the FT's order (``"UT1-UT2"``, ...).
    rate_hz : float
        FT measurement rate, Hz (``fringe_tracker.rate_hz``).
    status_rate_hz : float
        Status rate, Hz (``links.status_rate_hz``): the series of one message covers 1.5 periods.
    wavelength_m : float
        FT wavelength, m: the statistics count the samples with ``|OPD| < wavelength / 4``.
    psd_every_s : float, optional
        PSD period, s of FT samples (default ``max(PSD_WINDOW_S, 3 / status_rate_hz)``: each sample
        enters one PSD).

    Notes
    -----
    Cost per measurement: one row written into a ring of ``PSD_WINDOW_S * rate_hz`` rows.
    Cost per status: block means over at most ``MAX_SERIES_POINTS * decimation`` rows, the
    statistics over one second; per completed 0.5 s segment one periodogram (scipy.signal.periodogram,
    Hann), every ``psd_every_s`` their mean (Welch without overlap) over the
    window. ``benchmarks/bench_monitor_status.py`` measures them.
    """

    def __init__(self, baselines: Sequence[str], rate_hz: float, status_rate_hz: float, wavelength_m: float,
                 *, psd_every_s: float | None = None) -> None:
        if not (rate_hz > 0 and status_rate_hz > 0 and wavelength_m > 0):
            raise ValueError(f"rate_hz, status_rate_hz and wavelength_m must be positive, got "
                             f"{rate_hz}, {status_rate_hz}, {wavelength_m}")
        self.baselines = list(baselines)
        self.rate_hz = float(rate_hz)
        self.wavelength_m = float(wavelength_m)
        period_s = 1.0 / float(status_rate_hz)
        # Points per second: at most SERIES_RATE_HZ, and few enough that 1.5 periods fit in a message.
        points_rate = min(SERIES_RATE_HZ, MAX_SERIES_POINTS / (1.5 * period_s), self.rate_hz)
        self.decimation = max(1, math.ceil(self.rate_hz / points_rate))
        self.series_points = min(MAX_SERIES_POINTS, max(2, math.ceil(1.5 * period_s * self.rate_hz / self.decimation)))
        self.capacity = max(int(round(PSD_WINDOW_S * self.rate_hz)), self.series_points * self.decimation,
                            int(round(STATS_WINDOW_S * self.rate_hz)), 8)
        self.psd_every = max(1, int(round((max(PSD_WINDOW_S, 3.0 * period_s) if psd_every_s is None else psd_every_s)
                                          * self.rate_hz)))
        self.psd_repeat = max(1, int(round(1.5 * period_s * self.rate_hz)))  # carried by >= 1 message
        self._ring = np.full((self.capacity, len(self.baselines)), np.nan)
        self._count = 0
        self._segment = min(self.capacity, max(8, int(round(PSD_SEGMENT_S * self.rate_hz))))
        self._segments = max(1, int(round(PSD_WINDOW_S * self.rate_hz)) // self._segment)
        self._periodograms: deque[np.ndarray] = deque(maxlen=self._segments)
        self._segments_done = 0
        self._psd: dict | None = None
        self._psd_at = 0

    @property
    def count(self) -> int:
        """Measurements received."""
        return self._count

    def reset(self) -> None:
        """Forget every sample (a new run: the indices begin again)."""
        self._ring.fill(np.nan)
        self._count = 0
        self._periodograms.clear()
        self._segments_done = 0
        self._psd = None
        self._psd_at = 0

    def add(self, opd_m: ArrayLike) -> None:
        """One FT measurement, shape (n_baselines,), m (NaN: no measurement on that baseline)."""
        self._ring[self._count % self.capacity] = opd_m
        self._count += 1

    def _last(self, n: int) -> np.ndarray:
        """The last ``n`` samples, oldest first, shape (n, n_baselines) (n <= count, capacity)."""
        end = self._count % self.capacity
        if n <= end:
            return self._ring[end - n:end]
        return np.concatenate([self._ring[self.capacity - (n - end):], self._ring[:end]])

    def fields(self) -> dict:
        """The status's ``residual_opd`` object (docs/protocol.md section 6); empty series before data."""
        n = self._count
        out: dict[str, Any] = {"baselines": self.baselines, "rate_hz": self.rate_hz, "count": n,
                               "decimation": self.decimation, "wavelength_m": self.wavelength_m}
        blocks = min(n // self.decimation, self.series_points)
        if blocks:
            first = (n // self.decimation - blocks) * self.decimation  # index of the first block's first sample
            x = self._last(n - first)[: blocks * self.decimation].reshape(blocks, self.decimation, -1)
            means, _, _, _ = _moments(x, axis=1, quarter_m=0.0)
            out["series"] = {"first_index": int(first), "opd_m": round_sig(means.T)}
        else:
            out["series"] = {"first_index": int(n), "opd_m": [[] for _ in self.baselines]}
        k = min(n, int(round(STATS_WINDOW_S * self.rate_hz)))
        if k:
            mean, rms, within, _ = _moments(self._last(k), axis=0, quarter_m=0.25 * self.wavelength_m)
            out["stats"] = {"window_s": k / self.rate_hz, "mean_m": round_sig(mean), "rms_m": round_sig(rms),
                            "within_quarter_wave": round_sig(within)}
        self._take_segments()
        if self._periodograms and (n - self._psd_at >= self.psd_every
                                   or (self._psd is None and n >= self.psd_every)):
            self._psd = self._spectrum()
            self._psd_at = n
        if self._psd is not None and n - self._psd_at < self.psd_repeat:
            out["psd"] = self._psd
        return out

    def _take_segments(self) -> None:
        """The periodogram of each segment completed since the last call (one per 0.5 s of samples).

        Spread over the statuses, the PSD's cost is one short periodogram at a time, never the
        whole window in one status (which would delay that frame by milliseconds).
        """
        completed = self._count // self._segment
        first = max(self._segments_done, completed - self._segments,
                    -((self.capacity - self._count) // self._segment))  # still in the ring
        for j in range(first, completed):
            x = self._last(self._count - j * self._segment)[: self._segment].copy()
            bad = ~np.isfinite(x)
            if bad.any():  # a missing measurement: the segment's mean (removed by the detrend)
                mean, _, _, _ = _moments(x, axis=0, quarter_m=0.0)
                x[bad] = np.broadcast_to(np.nan_to_num(mean), x.shape)[bad]
            f, p = periodogram(x, fs=self.rate_hz, window="hann", detrend="constant", axis=0)
            self._freq = f
            self._periodograms.append(p)
        self._segments_done = max(self._segments_done, completed)

    def _spectrum(self) -> dict:
        """Welch PSD (Hann segments, not overlapping) of the last segments, one-sided, m^2/Hz,
        averaged into logarithmic bins."""
        p = np.mean(self._periodograms, axis=0)
        f = self._freq
        df = float(f[1] - f[0])
        f, p = f[1:], p[1:]  # the detrended mean's bin carries nothing
        edges = np.geomspace(f[0] * 0.999, f[-1] * 1.001, PSD_BINS + 1)
        which = np.digitize(f, edges) - 1
        used, inverse, counts = np.unique(which, return_inverse=True, return_counts=True)
        centre = np.exp(np.bincount(inverse, weights=np.log(f)) / counts)  # geometric mean of each bin
        binned = np.zeros((len(used), p.shape[1]))
        np.add.at(binned, inverse, p)
        binned /= counts[:, None]  # (bins, baselines)
        return {"index": int(self._count), "window_s": len(self._periodograms) * self._segment / self.rate_hz,
                "resolution_hz": df, "freq_hz": round_sig(centre), "psd_m2_hz": round_sig(binned.T),
                "variance_m2": round_sig(p.sum(axis=0) * df)}


def _moments(x: np.ndarray, axis: int, quarter_m: float) -> tuple[np.ndarray, ...]:
    """Mean, rms and fraction within ``quarter_m`` of the finite values along ``axis``, and their count.

    One pass of plain reductions (no NaN-aware functions, no warnings to silence): a slice with
    no finite value gives NaN.
    """
    finite = np.isfinite(x)
    count = finite.sum(axis=axis)
    z = np.where(finite, x, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = z.sum(axis=axis) / count
        rms = np.sqrt((z * z).sum(axis=axis) / count)
        within = (finite & (np.abs(z) < quarter_m)).sum(axis=axis) / count if quarter_m else None
    return mean, rms, within, count


def display_fields(*, mode: str, time_s: float | None, names: Sequence[str], kalman: Sequence[Any],
                   lines: Sequence[int], positions: Mapping[int, Any], centre_m: ArrayLike, stroke_m: ArrayLike,
                   residual: ResidualOpdSeries) -> dict:
    """The display fields of the status (docs/protocol.md section 6), beside the base keys.

    Parameters
    ----------
    mode : str
        Controller mode.
    time_s : float or None
        Controller time of the last frame set acted on, s (frame index / frame rate).
    names : sequence of str
        Telescope names.
    kalman : sequence of WindKalman
        The pipeline's filters, one per telescope (their ``state``: None before the first).
    lines : sequence of int
        Delay-line index per telescope.
    positions : mapping of int to ActuatorStatus
        The latest status of each line that reported (``position_m``, ``faults``).
    centre_m, stroke_m : array_like, shape (n_lines,)
        The limiter's envelope: a line may move within ``centre +- stroke``, m.
    residual : ResidualOpdSeries

    Returns
    -------
    dict
        ``mode``, ``time_s``, ``kalman``, ``delay_lines``, ``residual_opd``.
    """
    filters = {}
    for name, kf in zip(names, kalman):
        st = kf.state
        if st is None:
            continue
        cov = np.asarray(st.covariance, dtype=float)
        filters[name] = {"vx_m_s": float(st.vx), "vy_m_s": float(st.vy), "speed_m_s": float(st.speed),
                         "direction_deg": float(st.direction_deg),
                         "sigma_vx_m_s": float(np.sqrt(max(cov[0, 0], 0.0))),
                         "sigma_vy_m_s": float(np.sqrt(max(cov[1, 1], 0.0))),
                         "accepted": bool(st.accepted), "rejected": int(st.rejected_count),
                         "consecutive_rejected": int(st.consecutive_rejected),
                         "layer_change": bool(st.layer_change), "mahalanobis": float(st.mahalanobis),
                         "time_s": float(st.time_s)}
    centre = np.broadcast_to(np.asarray(centre_m, dtype=float), (len(lines),))
    stroke = np.broadcast_to(np.asarray(stroke_m, dtype=float), (len(lines),))
    delay_lines = {}
    for i, line in enumerate(lines):
        status = positions.get(line)
        delay_lines[str(line)] = {
            "position_m": None if status is None else float(status.position_m),
            "faults": None if status is None else int(status.faults),
            "low_m": float(centre[i] - stroke[i]), "high_m": float(centre[i] + stroke[i])}
    return {"mode": mode, "time_s": time_s, "kalman": filters, "delay_lines": delay_lines,
            "residual_opd": residual.fields()}
