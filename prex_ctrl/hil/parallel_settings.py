"""Several settings' mode comparisons at once, one worker process per setting.

The settings of ``prex hil`` (bright and faint fringe tracker) share one open-loop stream and
nothing else: each compares its three modes in process (:func:`compare_modes` on the
stream) in a worker of its own (*spawn*, single-threaded BLAS:
:mod:`hil_sim.worker_env`), so two cores run the two settings side by side.
The workers send their progress and results back on a queue; Ctrl-C ends them with the
command (they ignore SIGINT and are terminated).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from hil_sim.config import PlantConfig
from hil_sim.worker_env import single_threaded_blas_workers
from prex_ctrl.child_processes import die_with_parent, sigint_ignored_in_children
from prex_ctrl.hil.in_process import ClosedLoopResult, compare_modes


@dataclass(frozen=True)
class SettingJob:
    """One setting's comparison.

    Attributes
    ----------
    label : str
        The setting's name (e.g. ``"bright"``).
    config : PlantConfig
        Its configuration.
    stream_path : str
        Its open-loop stream (:mod:`hil_sim.stream`).
    record_dir : str or None
        Where the open-loop run records its telemetry (NPZ per telescope), if anywhere.
    """

    label: str
    config: PlantConfig
    stream_path: str
    record_dir: str | None = None


def _worker(out: multiprocessing.Queue, job: SettingJob, seconds: float, seed: int | None, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends the worker
    die_with_parent(parent_pid)
    try:
        from hil_sim.stream.store import StreamStore
        from prex_ctrl.control.modes import MODE_OPEN
        from prex_ctrl.hil.in_process import run_closed_loop

        stream = StreamStore.open(job.stream_path)

        def run(config, mode, *args, step_observer=None, **kwargs):
            record = job.record_dir if mode == MODE_OPEN else None
            return run_closed_loop(config, mode, *args, record_dir=record, stream=stream, **kwargs)

        results = compare_modes(job.config, seconds, seed=seed, runner=run,
                                progress=lambda mode, t: out.put(("progress", job.label, mode, t)))
        out.put(("result", job.label, results))
    except BaseException:  # reported to the parent, which raises it
        out.put(("error", job.label, traceback.format_exc()))


def compare_settings(jobs: list[SettingJob], seconds: float, seed: int | None = None, *,
                     progress: Callable[[str, str, float], None] | None = None,
                     workers: int | None = None) -> dict[str, list[ClosedLoopResult]]:
    """Every job's :func:`compare_modes` on its stream, up to ``workers`` (default all) at once.

    ``progress(label, mode, simulated_s)`` is called in this process as the workers report.
    Returns the results per label. A worker's error is raised here as a RuntimeError
    carrying its traceback.
    """
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    limit = len(jobs) if workers is None else max(1, int(workers))
    waiting = list(jobs)
    running: dict[str, multiprocessing.Process] = {}
    results: dict[str, list[ClosedLoopResult]] = {}
    try:
        while waiting or running:
            while waiting and len(running) < limit:
                job = waiting.pop(0)
                p = ctx.Process(target=_worker, args=(out, job, seconds, seed, os.getpid()),
                                name=f"prex-hil-{job.label}", daemon=True)
                with single_threaded_blas_workers(), sigint_ignored_in_children():
                    p.start()
                running[job.label] = p
            try:
                kind, label, *payload = out.get(timeout=0.5)
            except queue.Empty:
                dead = [lab for lab, p in running.items() if not p.is_alive()]
                if dead:
                    raise RuntimeError(f"the {dead[0]} worker ended without a result "
                                       f"(exit code {running[dead[0]].exitcode})")
                continue
            if kind == "progress" and progress is not None:
                progress(label, *payload)
            elif kind == "result":
                results[label] = payload[0]
                running.pop(label).join(timeout=10.0)
            elif kind == "error":
                raise RuntimeError(f"the {label} setting failed:\n{payload[0]}")
    finally:
        for p in running.values():
            p.terminate()
            p.join(timeout=5.0)
    return {job.label: results[job.label] for job in jobs}
