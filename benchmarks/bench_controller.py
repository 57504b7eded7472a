"""Per-frame cost of the two-stage controller (tweeter + gate + limits + anti-windup), one core.

Run::

    python benchmarks/bench_controller.py [--frames 20000]

Times single calls with perf_counter_ns and prints the median and the 99th percentile, for
4 telescopes (6 baselines), AO 500 Hz, FT 100 Hz. The budget for the whole per-frame
step (estimator update + tweeter + limits) is 50 us median and 200 us p99; this script
covers the controller and the piston prediction that feeds it (the slope/covariance part of
the estimator is timed by ``bench_estimator.py``). Timings on a shared machine vary.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse

import numpy as np
from timing import per_call

from prex_ctrl.control.limits import CommandLimiter
from prex_ctrl.estimation.piston import PistonPredictor
from prex_ctrl.control.tweeter import Tweeter
from prex_ctrl.control.gate import TweeterGate
from prex_ctrl.control.two_stage import TwoStageController
from prex_ctrl.estimation.wind_fit import QUALITY_OK
from prex_ctrl.estimation.wind_kalman import WindKalman

N_TEL, AO_HZ, FT_HZ = 4, 500.0, 100.0




def controller(stroke_m: float = 1e-4) -> TwoStageController:
    return TwoStageController(n_telescopes=N_TEL, ao_rate_hz=AO_HZ, ft_rate_hz=FT_HZ, woofer_gain=0.4,
                              crossover_hz=0.3, stroke_m=stroke_m, slew_m_s=0.5, fade_time_s=0.2,
                              stale_after_s=3.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    args = parser.parse_args()
    n = args.frames
    rng = np.random.default_rng(0)
    pistons = np.cumsum(rng.normal(0, 5e-9, (n + 1000, N_TEL)), axis=0)
    tt = rng.normal(0, 3e-7, (n + 1000, N_TEL, 2))
    wind = np.tile([7.07, 7.07], (N_TEL, 1))
    ft = rng.normal(0, 1e-7, (n + 1000, 6))
    kalman = WindKalman()
    state = kalman.update(7.07, 7.07, 0.2, 0.0)

    rows = []

    def bench(name, fn):
        rows.append((name, *per_call(fn, n)))

    lim = CommandLimiter(N_TEL, 1e-4, 0.5, 1 / AO_HZ)
    bench("CommandLimiter.apply", lambda i: lim.apply(pistons[i]))
    tw = Tweeter(N_TEL, AO_HZ, 0.3)
    bench("Tweeter.step", lambda i: tw.step(pistons[i], 1.0))
    gate = TweeterGate(0.2, 1 / AO_HZ, 3.0)
    bench("TweeterGate.update(trusted)", lambda i: gate.update(bool(i & 256)))
    gate2 = TweeterGate(0.2, 1 / AO_HZ, 3.0)
    bench("TweeterGate.update_from_wind", lambda i: gate2.update_from_wind(QUALITY_OK, state, 0.001 * (i % 1000)))

    c = controller()
    bench("TwoStageController.on_ao_frame(trusted)", lambda i: c.on_ao_frame(pistons[i], True))
    c = controller()
    bench("TwoStageController.on_ao_frame(quality, state)",
          lambda i: c.on_ao_frame(pistons[i], quality=QUALITY_OK, wind_state=state, now_s=0.001 * (i % 1000)))
    c = controller()
    bench("TwoStageController.on_fringe_measurement", lambda i: c.on_fringe_measurement(ft[i]))
    c = controller()
    pred = PistonPredictor(N_TEL, 1 / AO_HZ)

    def chain(i):
        p = pred.update(tt[i], wind)
        c.on_ao_frame(p, quality=QUALITY_OK, wind_state=state, now_s=0.001 * (i % 1000))
        if i % 5 == 0:
            c.on_fringe_measurement(ft[i])

    bench("PistonPredictor.update + on_ao_frame (+ FT every 5th)", chain)
    # saturated: the limiter cuts every frame and the anti-windup clamp runs
    c = controller(stroke_m=1e-9)
    bench("on_ao_frame, limiter cutting every frame", lambda i: c.on_ao_frame(pistons[i] + 1e-6, True))

    print(f"{N_TEL} telescopes, AO {AO_HZ:g} Hz, FT {FT_HZ:g} Hz, {n} calls each")
    print(f"  {'':58s} {'median':>9s} {'p99':>9s}")
    for name, p50, p99 in rows:
        print(f"  {name:58s} {p50:6.2f} us {p99:6.2f} us")


if __name__ == "__main__":
    main()
