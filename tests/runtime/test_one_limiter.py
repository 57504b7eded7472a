"""The delay-line limits are applied and counted once: by the controller's limiter.

What the production node does per frame, on the limits it builds for both
(:func:`prex_ctrl.runtime.assembly.make_controller` and :func:`actuator_options`): the
controller's :class:`CommandLimiter` limits, the actuator backend only checks and transmits.
Whatever is requested, nothing the limiter let through is refused, the transmitted integers
stay inside stroke and slew exactly, and the clips are counted by the limiter alone.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.actuators.virtual import VirtualActuator
from prex_ctrl.config import load_config
from prex_ctrl.control.limits import CommandLimiter
from prex_ctrl.runtime.assembly import actuator_options, make_controller

DT = 0.002


@settings(max_examples=100, deadline=None)
@given(stroke_nm=st.integers(1, 2_000_000), step_nm=st.floats(1.0, 5e4), centre_nm=st.floats(-5e5, 5e5),
       requests=st.lists(st.lists(st.floats(-5e-3, 5e-3), min_size=2, max_size=2), min_size=1, max_size=30))
def test_limited_setpoints_pass_the_backend_unrefused_and_inside_the_limits(stroke_nm, step_nm, centre_nm,
                                                                            requests):
    stroke, step, centre = stroke_nm * 1e-9 + 0.3e-9, step_nm * 1e-9, centre_nm * 1e-9
    limiter = CommandLimiter(2, stroke, step / DT, DT, centre_m=centre)
    sent: list[tuple[int, int]] = []
    act = VirtualActuator([0, 1], stroke_m=stroke, max_step_m=limiter.max_step_m, centre_m=centre,
                          target=lambda line, x: sent.append((line, round(x * 1e9))))
    lo_nm, hi_nm = (centre - stroke) * 1e9, (centre + stroke) * 1e9
    previous = {0: round(centre * 1e9), 1: round(centre * 1e9)}
    # The wire's rounding, plus what a ramp at full slew loses of a step that is not a whole nm.
    lag_per_command = step - np.floor(step * 1e9) * 1e-9
    for k, q in enumerate(requests):
        applied = limiter.apply(q)
        out = act.send(applied, now_s=(k + 1) * DT)
        assert np.all(np.abs(out - applied) <= 1e-9 + (k + 1) * lag_per_command + 1e-15)
    assert act.state == "tracking" and not act.alarms
    counters = act.counters()
    assert sum(counters["refused: out of envelope"].values()) == 0
    assert not any(key.startswith("clipped") for key in counters)  # the clips are the limiter's
    for line, nm in sent:
        assert lo_nm <= nm <= hi_nm, (line, nm)
        assert abs(nm - previous[line]) <= step * 1e9, (line, nm, previous[line])
        previous[line] = nm


def test_the_node_builds_the_backend_envelope_from_the_controllers_limits():
    config = load_config("vlti_gravity")
    ctrl = make_controller(config, "prex+woofer", 0.1, 0.0)
    options = actuator_options(config, config.ao.frame_rate_hz)
    np.testing.assert_array_equal(ctrl.limiter.stroke_m, options["stroke_m"])
    np.testing.assert_allclose(ctrl.limiter.max_step_m, options["max_step_m"], rtol=1e-15)
    assert set(ctrl.counters) >= {"stroke_hits", "slew_hits"}  # where the status reports the clips
