"""What the live display costs the controller: the status's display fields, per AO frame.

Run::

    python benchmarks/bench_monitor_status.py [--statuses 400]

For 4 telescopes (6 baselines), AO 500 Hz, FT 1 kHz, status 10 Hz (the vlti_gravity preset),
it times, with perf_counter_ns, medians and 99th percentiles:

- ``ResidualOpdSeries.add``: once per FT measurement;
- the display fields of one status without the PSD (``display_fields``: decimated series,
  statistics, Kalman state, delay lines), and their JSON encoding (``json_safe`` + ``json.dumps``,
  as the publisher does);
- the PSD: one Hann periodogram per 0.5 s segment (scipy.signal.periodogram, at the first status
  after the segment completes), and every ``psd_every`` samples (4 s) their mean over 4 s, binned;
- for scale, in the same run: the base status the node published before (``status_message`` with
  the same counters, and its encoding).

The budget is the amortised cost per AO frame, under 1 % of the frame's 2 ms (20 us):
``add * FT/AO + (fields + encoding) * status/AO + (segment / 0.5 s + psd / 4 s) / AO``. The worst
single status (fields, a segment, the PSD and the encoding at once) is printed too.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from itertools import combinations

import numpy as np
from timing import per_call

from drivers.actuators.base import ActuatorStatus
from drivers.wire.actuator_states import DelayLineFault
from prex_ctrl.estimation.wind_kalman import WindKalman
from prex_ctrl.runtime.status import json_safe, status_message
from prex_ctrl.runtime.status_series import ResidualOpdSeries, display_fields

NAMES = ["U1", "U2", "U3", "U4"]
AO_HZ, FT_HZ, STATUS_HZ = 500.0, 1000.0, 10.0
BUDGET = 0.01  # of a frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--statuses", type=int, default=400)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    baselines = [f"{a}-{b}" for a, b in combinations(NAMES, 2)]
    series = ResidualOpdSeries(baselines, FT_HZ, STATUS_HZ, 2.2e-6)
    ft = rng.normal(0, 1e-7, (20000, len(baselines)))
    for row in ft[:8000]:
        series.add(row)
    kalman = [WindKalman() for _ in NAMES]
    for kf in kalman:
        kf.update(7.07, 7.07, np.eye(2) * 0.04, 0.0)
        kf.update(7.1, 7.0, np.eye(2) * 0.04, 1.0)
    lines = [0, 1, 2, 3]
    positions = {line: ActuatorStatus(line, 1, 1e-6 * line, DelayLineFault(0), 0) for line in lines}
    centre, stroke = np.zeros(4), np.full(4, 60.00003)

    def fields():
        return display_fields(mode="prex+woofer", time_s=1.0, names=NAMES, kalman=kalman, lines=lines,
                              positions=positions, centre_m=centre, stroke_m=stroke, residual=series)

    # The PSD only when due: keep the series from recomputing it in the per-status timing.
    series._psd_at = series.count
    add_med, add_p99 = per_call(lambda i: series.add(ft[8000 + i % 10000]), 20000)
    # Neither due nor carried while the status fields are timed (no sample is added meanwhile).
    series._take_segments()
    series._psd_at, repeat, series.psd_repeat = series.count, series.psd_repeat, 0
    fields_med, fields_p99 = per_call(lambda i: fields(), args.statuses, warm=20)
    sample = fields()
    series.psd_repeat = repeat
    encode_med, encode_p99 = per_call(lambda i: json.dumps(json_safe(sample)), args.statuses, warm=20)
    seg_times, psd_times = [], []
    for k in range(max(40, args.statuses // 5)):
        series._segments_done -= 1  # the last segment again: one periodogram
        t0 = time.perf_counter_ns()
        series._take_segments()
        seg_times.append(time.perf_counter_ns() - t0)
        t0 = time.perf_counter_ns()
        series._spectrum()
        psd_times.append(time.perf_counter_ns() - t0)
    seg_med, seg_p99 = float(np.median(seg_times)) / 1e3, float(np.percentile(seg_times, 99)) / 1e3
    psd_med, psd_p99 = float(np.median(psd_times)) / 1e3, float(np.percentile(psd_times, 99)) / 1e3

    # The base status, for scale (what the node published without the display fields).
    class Est:  # a wind estimate's fields, as status_message reads them
        speed_m_s, direction_deg, vx_m_s, vy_m_s, speed_err_m_s, direction_err_deg, quality = (
            10.0, 45.0, 7.07, 7.07, 0.2, 1.0, "ok")

    counters = {"rtc": {n: {"received": 10**6, "used": 10**6, "dropped": {"bad magic": 2}, "gaps": 0,
                            "restarts": 0} for n in NAMES}, "alarms": [], "controller": {"gate_weight": 1.0}}
    base = lambda i: status_message(names=NAMES, estimates=[Est()] * 4, pistons_m=np.zeros(4),  # noqa: E731
                                    lines=lines, setpoints_m=np.zeros(4), frame_counter=i, verdict="ok",
                                    counters=counters)
    base_med, _ = per_call(base, args.statuses, warm=20)
    base_msg = base(0)
    base_enc_med, _ = per_call(lambda i: json.dumps(json_safe(base_msg)), args.statuses, warm=20)

    frame_us = 1e6 / AO_HZ
    per_frame = (add_med * FT_HZ / AO_HZ + (fields_med + encode_med) * STATUS_HZ / AO_HZ
                 + seg_med * (FT_HZ / series._segment) / AO_HZ + psd_med * (FT_HZ / series.psd_every) / AO_HZ)
    size = len(json.dumps(json_safe(sample)))
    series._psd_at = series.count - series.psd_every  # due: the next fields() computes and carries it
    with_psd = fields()
    size_psd = len(json.dumps(json_safe(with_psd)))
    print(f"4 telescopes (6 baselines), AO {AO_HZ:g} Hz, FT {FT_HZ:g} Hz, status {STATUS_HZ:g} Hz; "
          f"frame {frame_us:.0f} us, budget {BUDGET:.0%} = {BUDGET * frame_us:.1f} us")
    print(f"{'step':<44}{'median us':>11}{'p99 us':>10}{'per s':>8}")
    rows = [("series.add (per FT measurement)", add_med, add_p99, FT_HZ),
            ("display fields, no PSD (per status)", fields_med, fields_p99, STATUS_HZ),
            ("their JSON encoding (per status)", encode_med, encode_p99, STATUS_HZ),
            (f"PSD segment periodogram (every {series._segment / FT_HZ:g} s)", seg_med, seg_p99,
             FT_HZ / series._segment),
            (f"PSD mean and bins (every {series.psd_every / FT_HZ:g} s)", psd_med, psd_p99, FT_HZ / series.psd_every),
            ("for scale: base status_message", base_med, float("nan"), STATUS_HZ),
            ("for scale: its JSON encoding", base_enc_med, float("nan"), STATUS_HZ)]
    for name, med, p99, rate in rows:
        print(f"{name:<44}{med:>11.1f}{p99:>10.1f}{rate:>8g}")
    print(f"display fields' JSON: {size} bytes ({size_psd} with the PSD); base status {len(json.dumps(json_safe(base_msg)))}"
          " bytes")
    print(f"amortised per AO frame: {per_frame:.2f} us = {per_frame / frame_us:.3%} of a frame "
          f"(budget {BUDGET:.0%}: {'met' if per_frame < BUDGET * frame_us else 'NOT met'})")
    worst = fields_p99 + seg_p99 + psd_p99 + encode_p99
    print(f"worst single status (p99s of fields + segment + PSD + encoding): {worst:.0f} us = {worst / frame_us:.2f} frames")
    print(f"median single status with a segment and the PSD: {fields_med + seg_med + psd_med + encode_med:.0f} us")


if __name__ == "__main__":
    main()
