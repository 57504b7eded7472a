"""Pseudo-open-loop slopes and the global tip/tilt (slopes arrive in m/m: the drivers convert them).

Perera et al. (2021), sec. 2, eq. 1: closed-loop residual slopes plus the
slopes the mirror commands in use during the exposure produce,

    S_pol[n] = S_res[n] + IM @ V[n - k],

with IM the interaction matrix (slopes per unit command), V[n] the commands
emitted with frame n and k the loop delay in frames (the commands of frame n
act from the measurement of frame n + k on).  Sec. 3: the global tip/tilt of
a frame is the mean POL slope over the pupil.

Conventions (``docs/conventions.md``): slopes (2, N, N) per frame, [0] = x (along columns),
[1] = y (along rows), NaN outside ``subap_mask``; IM rows are the x-slopes of
the valid subapertures in row-major order, then the y-slopes.

The first k frames have no recorded V[n - k].  ``initial`` chooses:
``"first"`` (default) uses the first commands received, V[0] - right for a
recording that starts inside a running loop, where the integrator's commands
change little over k frames; ``"zeros"`` uses flat mirrors - right when the
loop itself starts with the recording; ``"nan"`` returns NaN slopes for those
frames, which the covariance maps then skip like any missing frame.

Two forms of the same equation live here: :func:`pol_slopes_batch` for a
recording (one matrix product over all frames, sparse IMs kept sparse) and
:class:`PolSlopeReconstructor` for the controller, one frame at a time: its
:meth:`~PolSlopeReconstructor.step` is one compiled, allocation-free call
that also forms the tip/tilt, and
:class:`~prex_ctrl.estimation.pipeline.PrexPipeline` runs it every AO frame.
The two agree to round-off (the tests check it).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import integer_at_least

__all__ = [
    "record_pol_slopes",
    "INITIAL_POLICIES",
    "PolSlopeReconstructor",
    "pol_slopes_batch",
    "tip_tilt",
]

#: What stands in for V[n - k] while n < k.
INITIAL_POLICIES = ("first", "zeros", "nan")


# --------------------------------------------------------------------------- validation


def _real_array(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected real floating-point values, got dtype {arr.dtype}")
    return np.asarray(arr, dtype=np.float64)


def _check_mask(subap_mask: ArrayLike) -> NDArray[np.bool_]:
    mask = np.asarray(subap_mask)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
        raise ValueError(f"subap_mask: expected shape (N, N), got {mask.shape}")
    if mask.dtype != np.bool_:
        if mask.dtype.kind in "iu" and np.all((mask == 0) | (mask == 1)):
            return mask.astype(bool)
        raise TypeError(f"subap_mask: expected a boolean array, got dtype {mask.dtype}")
    return mask


def _check_im(interaction_matrix, n_valid: int):
    """Dense (2V, A) float array, or a scipy sparse matrix kept sparse."""
    if hasattr(interaction_matrix, "tocsr") and not isinstance(interaction_matrix, np.ndarray):
        im = interaction_matrix.tocsr().astype(np.float64)
    else:
        im = _real_array("interaction_matrix", interaction_matrix)
    if im.ndim != 2 or im.shape[0] != 2 * n_valid:
        raise ValueError(
            f"interaction_matrix: expected shape ({2 * n_valid}, A) for {n_valid} valid subapertures, "
            f"got {im.shape}"
        )
    return im


def _check_delay(loop_delay_frames: int) -> int:
    if isinstance(loop_delay_frames, bool) or not isinstance(loop_delay_frames, (int, np.integer)):
        raise TypeError(f"loop_delay_frames: expected an integer >= 0, got {loop_delay_frames!r}")
    if loop_delay_frames < 0:
        raise ValueError(f"loop_delay_frames: expected an integer >= 0, got {loop_delay_frames}")
    return int(loop_delay_frames)


def _check_initial(initial: str) -> str:
    if initial not in INITIAL_POLICIES:
        raise ValueError(f"initial: expected one of {INITIAL_POLICIES}, got {initial!r}")
    return initial


# --------------------------------------------------------------------------- POL


@njit(cache=True, nogil=True)
def _pol_and_tip_tilt(res_flat, applied, im_t, take, pol, tt):  # pragma: no cover - numba
    """POL slopes and global tip/tilt of one frame of every telescope, written in place.

    ``pol[t, j] = res_flat[t, take[j]] + sum_a applied[t, a] im_t[a, j]`` (Perera et al. 2021,
    eq. 1: residual plus the interaction matrix times the commands applied); ``tt[t] = (mean x,
    mean y)`` of ``pol[t]`` over its V x- and V y-slopes, NaN slopes left out (``nanmean``);
    0 where the mean is not finite (no slope left, or an inf).  Nothing is allocated: the
    caller owns ``pol`` (n_tel, 2V) and ``tt`` (n_tel, 2), e.g. a slot of its POL ring.
    """
    nt, two_v = pol.shape
    v = two_v // 2
    na = applied.shape[1]
    for t in range(nt):
        for axis in range(2):
            total = 0.0
            used = 0
            for j in range(axis * v, (axis + 1) * v):
                value = res_flat[t, take[j]]
                for a in range(na):
                    value += applied[t, a] * im_t[a, j]
                pol[t, j] = value
                if not np.isnan(value):
                    total += value
                    used += 1
            mean = total / used if used else np.nan
            tt[t, axis] = mean if np.isfinite(mean) else 0.0


class PolSlopeReconstructor:
    """Streaming POL slopes, S_pol[n] = S_res[n] + IM @ V[n - k] (Perera et al. 2021, eq. 1).

    The per-frame POL of the controller: :class:`~prex_ctrl.estimation.pipeline.PrexPipeline`
    owns one for all its telescopes and calls :meth:`step` every AO frame.

    Parameters
    ----------
    interaction_matrix : array_like or scipy.sparse matrix, shape (2 V, A)
        Slopes (m/m) per unit command, rows in the order of ``docs/conventions.md``
        (kept dense: the per-frame kernel runs over all its entries).
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures (V of them).
    loop_delay_frames : int
        k >= 0: commands emitted with frame n act on frame n + k.
    initial : {"first", "zeros", "nan"}
        Stand-in for V[n - k] during the first k frames (module docstring).
    n_telescopes : int, default 1
        Telescopes sharing the WFS, IM and delay, processed together.

    Notes
    -----
    Keeps a ring of the last k command vectors of every telescope; per frame
    one compiled call (:meth:`step`) forms the POL slopes and the tip/tilt
    without allocating.  :attr:`valid` tells whether the last frame had its
    true V[n - k].
    """

    def __init__(
        self,
        interaction_matrix: ArrayLike,
        subap_mask: ArrayLike,
        loop_delay_frames: int,
        initial: Literal["first", "zeros", "nan"] = "first",
        *,
        n_telescopes: int = 1,
    ) -> None:
        self._mask = _check_mask(subap_mask)
        self._n = self._mask.shape[0]
        self._n_valid = int(self._mask.sum())
        im = _check_im(interaction_matrix, self._n_valid)
        dense = im.toarray() if hasattr(im, "toarray") else im
        self._im_t = np.ascontiguousarray(dense.T)  # (A, 2V): the kernel's inner loop runs along rows
        self._k = _check_delay(loop_delay_frames)
        self._initial = _check_initial(initial)
        self._n_tel = integer_at_least(n_telescopes, "n_telescopes", 1)
        iy, ix = np.nonzero(self._mask)
        # Flat index of the valid x- then y-slopes inside one telescope's (2, N, N) frame.
        flat = iy * self._n + ix
        self._take = np.concatenate([flat, flat + self._n * self._n]).astype(np.int64)
        # Shapes of one call of update(): a single telescope drops its leading axis.
        single = self._n_tel == 1
        self._frame_shape = (2, self._n, self._n) if single else (self._n_tel, 2, self._n, self._n)
        self._command_shape = (self.n_commands,) if single else (self._n_tel, self.n_commands)
        self._pol = np.empty((self._n_tel, 2 * self._n_valid))
        self._tt = np.empty((self._n_tel, 2))
        self.reset()

    @property
    def n_commands(self) -> int:
        """A, the command vector length."""
        return int(self._im_t.shape[0])

    @property
    def n_telescopes(self) -> int:
        """Telescopes processed per frame."""
        return self._n_tel

    @property
    def loop_delay_frames(self) -> int:
        """k, frames."""
        return self._k

    @property
    def n_frames(self) -> int:
        """Frames processed since construction or :meth:`reset`."""
        return self._count

    @property
    def valid(self) -> bool:
        """True when the last frame used the recorded V[n - k] (n >= k)."""
        return self._count > self._k

    def reset(self) -> None:
        """Forget the command history."""
        # Zeros stand in for V[n - k], n < k, unless "first" fills the ring with V[0].
        self._history = np.zeros((max(self._k, 1), self._n_tel, self.n_commands))
        self._count = 0

    def step(self, residual_flat: NDArray[np.float64], commands: NDArray[np.float64],
             pol_out: NDArray[np.float64], tt_out: NDArray[np.float64]) -> None:
        """One frame of every telescope, written into ``pol_out`` and ``tt_out`` (the per-frame path).

        Parameters
        ----------
        residual_flat : ndarray of float64, shape (n_telescopes, 2 N N)
            S_res[n] of each telescope, its (2, N, N) frame flattened, m/m.
        commands : ndarray of float64, shape (n_telescopes, A)
            V[n], the commands emitted with this frame.
        pol_out : ndarray of float64, shape (n_telescopes, 2 V)
            Receives S_pol[n] of the valid subapertures, x-slopes then y-slopes, m/m.
        tt_out : ndarray of float64, shape (n_telescopes, 2)
            Receives the global tip/tilt, the mean POL x- and y-slope, m/m (0 where not
            finite, see :func:`_pol_and_tip_tilt`).

        Notes
        -----
        No checks and no allocation: the caller validates its inputs once.  With
        ``initial="nan"`` the first k frames are formed with flat mirrors; :attr:`valid`
        (or :meth:`update`) tells they are not to be used.
        """
        k, count = self._k, self._count
        if k == 0:
            applied = commands
        else:
            if count == 0 and self._initial == "first":
                self._history[:] = commands  # V[0] stands in for V[-k .. -1]
            applied = self._history[count % k]  # V[n - k]: read by the kernel before V[n] replaces it
        _pol_and_tip_tilt(residual_flat, applied, self._im_t, self._take, pol_out, tt_out)
        if k:
            self._history[count % k] = commands
        self._count = count + 1

    def update(self, residual_slopes: ArrayLike, commands: ArrayLike) -> NDArray[np.float64]:
        """POL slopes of the next frame, checked and on the full grid.

        Parameters
        ----------
        residual_slopes : array_like, shape (2, N, N), or (n_telescopes, 2, N, N)
            S_res[n], m/m; values outside the mask are ignored.
        commands : array_like, shape (A,), or (n_telescopes, A)
            V[n], the commands emitted with this frame.

        Returns
        -------
        ndarray, shape like ``residual_slopes``
            S_pol[n], m/m; NaN outside the mask (and where S_res is NaN), and
            everywhere during the first k frames with ``initial="nan"``.
        """
        res = _real_array("residual_slopes", residual_slopes)
        if res.shape != self._frame_shape:
            raise ValueError(f"residual_slopes: expected shape {self._frame_shape}, got {res.shape}")
        cmd = _real_array("commands", commands)
        if cmd.shape != self._command_shape:
            raise ValueError(f"commands: expected shape {self._command_shape}, got {cmd.shape}")
        nt, cells = self._n_tel, 2 * self._n * self._n
        self.step(np.ascontiguousarray(res).reshape(nt, cells), np.ascontiguousarray(cmd).reshape(nt, -1),
                  self._pol, self._tt)
        out = np.full((nt, cells), np.nan)
        if self._initial != "nan" or self.valid:
            out[:, self._take] = self._pol
        return out.reshape(self._frame_shape)


def pol_slopes_batch(
    residual_slopes: ArrayLike,
    commands: ArrayLike,
    interaction_matrix: ArrayLike,
    subap_mask: ArrayLike,
    loop_delay_frames: int,
    initial: Literal["first", "zeros", "nan"] = "first",
) -> NDArray[np.float64]:
    """POL slopes of a recording, S_pol[n] = S_res[n] + IM @ V[n - k] (Perera et al. 2021, eq. 1).

    Parameters
    ----------
    residual_slopes : array_like, shape (T, 2, N, N)
        S_res, m/m.
    commands : array_like, shape (T, A)
        V[n] emitted with each frame.
    interaction_matrix : array_like or scipy.sparse matrix, shape (2 V, A)
        Slopes (m/m) per unit command.
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.
    loop_delay_frames : int
        k >= 0.
    initial : {"first", "zeros", "nan"}
        Stand-in for V[n - k] when n < k (module docstring).

    Returns
    -------
    ndarray, shape (T, 2, N, N)
        S_pol, m/m; NaN outside the mask; the same as
        :class:`PolSlopeReconstructor` frame by frame, to round-off.
    """
    mask = _check_mask(subap_mask)
    n = mask.shape[0]
    n_valid = int(mask.sum())
    res = _real_array("residual_slopes", residual_slopes)
    if res.ndim != 4 or res.shape[1:] != (2, n, n):
        raise ValueError(f"residual_slopes: expected shape (T, 2, {n}, {n}), got {res.shape}")
    t_count = res.shape[0]
    im = _check_im(interaction_matrix, n_valid)
    cmd = _real_array("commands", commands)
    if cmd.shape != (t_count, im.shape[1]):
        raise ValueError(f"commands: expected shape ({t_count}, {im.shape[1]}), got {cmd.shape}")
    k = _check_delay(loop_delay_frames)
    _check_initial(initial)
    applied = np.empty_like(cmd)
    head = min(k, t_count)
    applied[head:] = cmd[: t_count - head]
    if head:
        applied[:head] = cmd[0] if initial == "first" else 0.0
    dm = np.asarray((im @ applied.T).T)  # (T, 2V)
    iy, ix = np.nonzero(mask)
    out = np.full((t_count, 2, n, n), np.nan)
    out[:, 0, iy, ix] = res[:, 0, iy, ix] + dm[:, :n_valid]
    out[:, 1, iy, ix] = res[:, 1, iy, ix] + dm[:, n_valid:]
    if initial == "nan" and head:
        out[:head] = np.nan
    return out


# --------------------------------------------------------------------------- tip/tilt


def tip_tilt(pol_slopes: ArrayLike, subap_mask: ArrayLike) -> NDArray[np.float64]:
    """Global tip/tilt per frame: the mean POL slope over the valid subapertures.

    Perera et al. (2021), sec. 3.  A subaperture that is NaN in a frame is
    left out of that frame's mean only; a frame with none left gives NaN.

    Parameters
    ----------
    pol_slopes : array_like, shape (T, 2, N, N) or (2, N, N)
        POL slopes, m/m.
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.

    Returns
    -------
    ndarray, shape (T, 2) or (2,)
        (tip, tilt) = mean x-slope, mean y-slope, m/m (rad): the gradient of
        the pupil-averaged OPD, so dP = -(tip vx + tilt vy) dt under frozen flow.
    """
    mask = _check_mask(subap_mask)
    n = mask.shape[0]
    pol = _real_array("pol_slopes", pol_slopes)
    single = pol.ndim == 3
    if single:
        pol = pol[None]
    if pol.ndim != 4 or pol.shape[1:] != (2, n, n):
        raise ValueError(f"pol_slopes: expected shape (T, 2, {n}, {n}) or (2, {n}, {n}), got {pol.shape}")
    values = pol[:, :, mask]  # (T, 2, V)
    good = np.isfinite(values)
    count = good.sum(axis=2)
    total = np.where(good, values, 0.0).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return out[0] if single else out


def record_pol_slopes(record) -> NDArray[np.floating]:
    """POL slopes of a telemetry record (:mod:`drivers.files`): the recorded ones, or rebuilt
    from its residual slopes, DM commands and interaction matrix (:func:`pol_slopes_batch`)."""
    if record.pol_slopes is not None:
        return record.pol_slopes
    return pol_slopes_batch(record.residual_slopes, record.dm_commands, record.interaction_matrix,
                            record.subap_mask, record.loop_delay_frames)
