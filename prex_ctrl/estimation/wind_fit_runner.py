"""Where P-REx's periodic wind fit runs: in the frame path, or in a worker process beside it.

The wind fit (covariance maps of the last ``wind_window_s`` of POL slopes + the Gaussian fit,
:func:`prex_ctrl.estimation.wind_fit.estimate_wind`, every telescope) runs once a second and
costs far more than the rest of a frame: run inside the frame path, it sets the controller's
worst-case latency (measurements: ``benchmarks/``).
A runner separates *when a fit is computed* from *when its result takes effect*:

    frame n      the window of frames n-W+1 .. n is complete: ``submit(n)``
    frame n + D  ``collect`` -> the estimates, applied to the wind (Kalman) at this frame

with ``D`` = ``fit_delay_frames`` fixed by the configuration. The result is a pure function of
the window, and the frame it takes effect at is fixed, so an ``inline`` run and a ``process``
run of the same telemetry give the same pistons (the lock-stepped HIL run stays the in-process
run of the same seed).

Runners
-------
``InlineFitRunner``
    Computes at ``submit``, in the caller's thread. Offline tools, the in-process HIL loop.
``ProcessFitRunner``
    The POL ring lives in POSIX shared memory (:class:`multiprocessing.shared_memory.SharedMemory`);
    a spawned worker process (``os.nice`` +``nice``, so on a loaded machine the frame path wins
    the CPU) fits the window in place and sends back the estimates over a pipe. Nothing but
    the frame index crosses to the worker, so ``submit`` is cheap. A process rather than a
    thread because the fit's Python and numpy code holds the GIL for long stretches, which
    would delay the frame path beside it even with the numba kernels ``nogil``.

The pipeline writes frame ``n`` into ring slot ``n mod C`` with ``C = W + D + 1`` slots: the
window being fitted is not overwritten before it is collected, so the worker needs no lock.
``collect`` waits for the worker when the result is late (the deterministic frame matters more
than one late frame, and the wait is counted); if the worker died or does not answer within
``timeout_s`` the fit is computed inline from the same ring and counted as a fallback: the
loop never stops for want of a worker.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter

from prex_ctrl.child_processes import sigint_ignored_in_children
from prex_ctrl.estimation.wind_fit import WindEstimate, estimate_wind
from prex_ctrl.validation import positive_finite

__all__ = ["FIT_RUNNERS", "FitResult", "InlineFitRunner", "ProcessFitRunner", "WindFitTask", "fit_ring_window",
           "make_fit_runner", "warm_up_slopes"]

@dataclass(frozen=True)
class WindFitTask:
    """What a fit needs besides the data: the geometry and options, fixed for a run.

    Attributes
    ----------
    n_telescopes : int
        Telescopes in the ring.
    window_frames : int
        Frames per fit, ``W``.
    ring_frames : int
        Slots of the ring, ``C >= W``.
    subap_mask, analysis_mask : ndarray of bool, shape (N, N)
        Valid subapertures, and those the fit uses.
    frame_rate_hz : float
        AO frame rate, Hz.
    pitch_m : float
        Subaperture pitch, m.
    wind_options : dict
        Further keyword arguments of :func:`~prex_ctrl.estimation.wind_fit.estimate_wind`.
    """

    n_telescopes: int
    window_frames: int
    ring_frames: int
    subap_mask: NDArray[np.bool_]
    analysis_mask: NDArray[np.bool_]
    frame_rate_hz: float
    pitch_m: float
    wind_options: dict = field(default_factory=dict)

    @property
    def n_slopes(self) -> int:
        """Slopes per telescope and frame, ``2 V`` (x then y of the valid subapertures)."""
        return 2 * int(np.count_nonzero(self.subap_mask))

    @property
    def ring_shape(self) -> tuple[int, int, int]:
        """``(n_telescopes, ring_frames, 2 V)``."""
        return (self.n_telescopes, self.ring_frames, self.n_slopes)


@dataclass(frozen=True)
class FitResult:
    """The estimates of one fit, per telescope, and how it went.

    Attributes
    ----------
    estimates : list of WindEstimate
        One per telescope.
    compute_s : float
        Wall time of the fit where it ran, s.
    wait_s : float
        Time ``collect`` blocked the caller, s (0 when the result was ready).
    fallback : str or None
        Why the fit was computed inline instead of by the worker, or None.
    """

    estimates: list[WindEstimate]
    compute_s: float
    wait_s: float = 0.0
    fallback: str | None = None


def fit_ring_window(task: WindFitTask, ring: NDArray[np.float64], end_frame: int) -> list[WindEstimate]:
    """Fit the wind of every telescope on the window of ``W`` frames ending at ``end_frame``.

    Parameters
    ----------
    task : WindFitTask
        Geometry and options.
    ring : ndarray, shape (n_telescopes, C, 2 V)
        POL slopes, m/m, frame ``m`` in slot ``m mod C``.
    end_frame : int
        Index of the window's last frame (0-based count of frames since reset).

    Returns
    -------
    list of WindEstimate
    """
    w, c = task.window_frames, task.ring_frames
    slots = np.arange(end_frame - w + 1, end_frame + 1) % c
    iy, ix = np.nonzero(task.subap_mask)
    v = iy.size
    n = task.subap_mask.shape[0]
    out = []
    for i in range(task.n_telescopes):
        window = ring[i, slots]  # fancy indexing: a copy, oldest first
        frames = np.full((w, 2, n, n), np.nan)
        frames[:, 0, iy, ix] = window[:, :v]
        frames[:, 1, iy, ix] = window[:, v:]
        out.append(estimate_wind(frames, task.subap_mask, task.frame_rate_hz, task.pitch_m,
                                 analysis_mask=task.analysis_mask, **task.wind_options))
    return out


def warm_up_slopes(subap_mask: NDArray[np.bool_], n_frames: int, seed: int = 0) -> NDArray[np.float64]:
    """A synthetic frozen-flow slope field, shape (n_frames, 2, N, N), NaN outside the mask.

    A smooth random field (a few subapertures across) moving one subaperture per 25 frames:
    enough for the fit to find a Gaussian-like peak, so that running it compiles every numba
    kernel of a real fit (seconds on a cold cache, which must not happen mid-loop).
    """
    mask = np.asarray(subap_mask, dtype=bool)
    n = mask.shape[0]
    rng = np.random.default_rng(seed)
    field_ = gaussian_filter(rng.standard_normal((2, 3 * n, 4 * n)), sigma=(0, 1.5, 1.5))[:, n:2 * n, :]
    out = np.empty((n_frames, 2, n, n))
    for k in range(n_frames):
        shift = min(k // 25, 3 * n)
        out[k] = np.where(mask, field_[:, :, shift:shift + n], np.nan)
    return out


class InlineFitRunner:
    """Fits in the caller's thread, at ``submit``; the ring is a plain array."""

    kind = "inline"

    def __init__(self, task: WindFitTask) -> None:
        self.task = task
        self.ring = np.full(task.ring_shape, np.nan)
        self._results: dict[int, FitResult] = {}
        self._tickets = 0
        self.fallbacks = 0

    def submit(self, end_frame: int) -> int:
        """Start the fit of the window ending at frame ``end_frame``; returns its ticket."""
        t0 = time.perf_counter()
        estimates = fit_ring_window(self.task, self.ring, end_frame)
        self._tickets += 1
        self._results[self._tickets] = FitResult(estimates, time.perf_counter() - t0)
        return self._tickets

    def collect(self, ticket: int) -> FitResult:
        """The result of ``ticket`` (computed already)."""
        return self._results.pop(ticket)

    def discard_pending(self) -> None:
        """Forget fits not collected yet (a reset)."""
        self._results.clear()

    def check_worker(self) -> bool:
        """Always True: the fits run in the caller's thread."""
        return True

    def close(self) -> None:
        """Nothing to release."""
        self._results.clear()

    def __enter__(self) -> InlineFitRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _worker_main(task: WindFitTask, shm_name: str, conn: Any, nice: int) -> None:
    """The worker process: warm up, then fit the windows it is told of until told to stop."""
    # Ctrl-C at a terminal reaches the whole process group: the parent decides when to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if nice:
        try:
            os.nice(nice)
        except OSError:  # not permitted: run at the same priority
            pass
    shm = SharedMemory(name=shm_name)
    try:
        ring = np.ndarray(task.ring_shape, dtype=np.float64, buffer=shm.buf)
        warm = warm_up_slopes(task.subap_mask, task.window_frames)
        estimate_wind(warm, task.subap_mask, task.frame_rate_hz, task.pitch_m,
                      analysis_mask=task.analysis_mask, **task.wind_options)
        conn.send(("ready", os.getpid()))
        while True:
            message = conn.recv()
            if message is None:
                break
            ticket, end_frame = message
            t0 = time.perf_counter()
            try:
                estimates = fit_ring_window(task, ring, end_frame)
            except Exception as exc:  # noqa: BLE001 - reported to the parent, which falls back
                conn.send((ticket, None, f"{type(exc).__name__}: {exc}"))
                continue
            conn.send((ticket, estimates, time.perf_counter() - t0))
        del ring
    except (EOFError, KeyboardInterrupt, BrokenPipeError):  # parent gone or interrupted: just stop
        pass
    finally:
        shm.close()


#: Thread-count variables of the BLAS and OpenMP libraries numpy may load.
_BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def _single_threaded_blas():
    """Let a process spawned inside start its BLAS with one thread (unless the caller chose).

    The fit's matrix products are small (a 40 x 1000 panel): a threaded BLAS spends more on
    waking its threads than it saves, and the worker must not take the frame path's core.
    The variables are read when the child loads numpy, so they are set for the spawn only.
    """
    added = [name for name in _BLAS_THREAD_VARIABLES if name not in os.environ]
    for name in added:
        os.environ[name] = "1"
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


class ProcessFitRunner:
    """Fits in a spawned worker process on a shared-memory ring (module docstring).

    Parameters
    ----------
    task : WindFitTask
        Geometry and options (sent to the worker once).
    start_timeout_s : float, default 120
        Time the worker may take to start and compile its kernels, s.
    timeout_s : float, default 5
        Longest ``collect`` waits for a result before computing it inline, s (while it
        waits, `idle` is called, if set).
    nice : int, default 5
        Niceness added to the worker (lower priority than the frame path).

    Raises
    ------
    RuntimeError
        When the worker does not come up within ``start_timeout_s``.
    """

    kind = "process"

    def __init__(self, task: WindFitTask, *, start_timeout_s: float = 120.0, timeout_s: float = 5.0,
                 nice: int = 5) -> None:
        self.task = task
        self.timeout_s = positive_finite(timeout_s, "timeout_s", "s")
        nbytes = int(np.prod(task.ring_shape)) * 8
        self._shm = SharedMemory(create=True, size=max(nbytes, 8))
        self.ring = np.ndarray(task.ring_shape, dtype=np.float64, buffer=self._shm.buf)
        self.ring[:] = np.nan
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with ZeroMQ threads
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_worker_main, args=(task, self._shm.name, child, nice),
                                     name="prex-wind-fit", daemon=True)
        self.fallbacks = 0
        self.fallback_reasons: list[str] = []
        #: Called as ``idle(waited_s)`` every `idle_slice_s` while `collect` waits for the
        #: worker (None: wait without returning to the caller).
        self.idle: Callable[[float], None] | None = None
        self.idle_slice_s = 0.01
        self._alive = False
        self._pending: dict[int, int] = {}  # ticket -> end frame
        self._results: dict[int, FitResult] = {}
        self._tickets = 0
        try:
            with _single_threaded_blas(), sigint_ignored_in_children():
                self._process.start()
            child.close()
            if not self._conn.poll(start_timeout_s):
                raise RuntimeError(f"the wind-fit worker did not start within {start_timeout_s} s")
            try:
                ready, self.worker_pid = self._conn.recv()
            except EOFError:
                self._process.join(timeout=5.0)
                raise RuntimeError(
                    f"the wind-fit worker exited during start-up (exit code {self._process.exitcode}); a "
                    "script that starts a controller needs an `if __name__ == '__main__':` guard "
                    "(multiprocessing spawn re-imports it)") from None
            if ready != "ready":
                raise RuntimeError(f"the wind-fit worker sent {ready!r} instead of 'ready'")
        except BaseException:
            self.close()
            raise
        self._alive = True

    @property
    def alive(self) -> bool:
        """Whether the worker takes fits (False after it died or timed out)."""
        return self._alive and self._process.is_alive()

    def submit(self, end_frame: int) -> int:
        """Tell the worker to fit the window ending at frame ``end_frame``; returns its ticket."""
        self._tickets += 1
        ticket = self._tickets
        if self.alive:
            try:
                self._conn.send((ticket, end_frame))
                self._pending[ticket] = end_frame
                return ticket
            except (BrokenPipeError, OSError) as exc:
                self._lose_worker(f"send failed: {exc}")
        self._results[ticket] = self._inline(end_frame, 0.0, "no worker")
        return ticket

    def collect(self, ticket: int) -> FitResult:
        """The result of ``ticket``: waits for the worker, or computes inline (counted)."""
        if ticket in self._results:
            return self._results.pop(ticket)
        if ticket not in self._pending:
            raise KeyError(f"no fit was submitted with ticket {ticket}")
        end_frame = self._pending[ticket]
        t0 = time.perf_counter()
        deadline = t0 + self.timeout_s
        while True:
            remaining = deadline - time.perf_counter()
            if self.idle is not None and remaining > 0:
                # In slices, so that the caller stays alive (its status, its holds) while it waits.
                if not multiprocessing.connection.wait([self._conn, self._process.sentinel],
                                                       min(remaining, self.idle_slice_s)):
                    self.idle(time.perf_counter() - t0)
                    continue
                remaining = deadline - time.perf_counter()
            try:
                # The sentinel too: a worker that dies mid-fit is noticed at once, not at the timeout.
                ready = remaining > 0 and self._conn in multiprocessing.connection.wait(
                    [self._conn, self._process.sentinel], remaining)
                if not ready and remaining > 0 and not self._process.is_alive():
                    raise EOFError(f"worker exited (exit code {self._process.exitcode})")
                message = self._conn.recv() if ready else None
            except (EOFError, OSError) as exc:
                self._lose_worker(f"pipe closed: {exc}")
                message = None
            if message is None:
                if self.alive:
                    self._lose_worker(f"no answer within {self.timeout_s} s")
                del self._pending[ticket]
                return self._inline(end_frame, time.perf_counter() - t0, "worker lost")
            got, estimates, info = message
            self._pending.pop(got, None)
            if got != ticket:  # an older fit answered after it was given up on: discard it
                continue
            wait = time.perf_counter() - t0
            if estimates is None:
                return self._inline(end_frame, wait, f"worker error: {info}")
            return FitResult(estimates, float(info), wait)

    def discard_pending(self) -> None:
        """Forget fits not collected yet (a reset); their late answers are discarded."""
        self._results.clear()
        self._pending.clear()

    def check_worker(self) -> bool:
        """Whether the worker is still taking fits; notices its death at once (its process sentinel).

        Cheap (one non-blocking ``wait`` on the sentinel): the controller calls it at its
        status rate, so a killed worker is reported before the next fit is due.
        """
        if self._alive and multiprocessing.connection.wait([self._process.sentinel], timeout=0):
            self._process.join(timeout=0.1)
            self._lose_worker(f"worker exited (exit code {self._process.exitcode})")
        return self._alive

    def _inline(self, end_frame: int, wait_s: float, reason: str) -> FitResult:
        self.fallbacks += 1
        self.fallback_reasons.append(reason)
        t0 = time.perf_counter()
        estimates = fit_ring_window(self.task, self.ring, end_frame)
        return FitResult(estimates, time.perf_counter() - t0, wait_s, reason)

    def _lose_worker(self, reason: str) -> None:
        """Stop using the worker (it stays stopped: the rest of the run fits inline)."""
        self._alive = False
        self.fallback_reasons.append(reason)
        if self._process.is_alive():
            self._process.kill()  # SIGKILL: also ends a stopped (SIGSTOP) worker
        self._process.join(timeout=1.0)  # reap it: no zombie for the rest of the run

    def close(self) -> None:
        """Stop the worker and release the shared memory."""
        if self._process.is_alive():
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(timeout=2.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=2.0)
        self._alive = False
        self._conn.close()
        if hasattr(self, "ring"):
            del self.ring  # the buffer must have no exports before the segment closes
        self._shm.close()
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> ProcessFitRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: Runner name (its class's ``kind``) -> factory ``(task, **options)``; the inline runner
#: takes no options (it has no worker to configure).
_RUNNERS: dict[str, Callable[..., InlineFitRunner | ProcessFitRunner]] = {
    ProcessFitRunner.kind: ProcessFitRunner,
    InlineFitRunner.kind: lambda task, **_options: InlineFitRunner(task),
}
#: Runner names (``controller.wind_fit_runner``), the default first.
FIT_RUNNERS: tuple[str, ...] = tuple(_RUNNERS)


def make_fit_runner(kind: str, task: WindFitTask, **options) -> InlineFitRunner | ProcessFitRunner:
    """The runner called ``kind`` (:data:`FIT_RUNNERS`)."""
    try:
        factory = _RUNNERS[kind]
    except (KeyError, TypeError):
        raise ValueError(f"wind fit runner: expected one of {', '.join(FIT_RUNNERS)}, got {kind!r}") from None
    return factory(task, **options)
