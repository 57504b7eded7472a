"""The two-stage fringe controller: P-REx tweeter, its gate and high-pass, the fringe-tracker woofer, the modes.

Pure array code stepped by its caller (no I/O, no threads); the actuator limiter is
:mod:`prex_ctrl.control.limits`.
"""
