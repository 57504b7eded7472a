r"""The sender's timestamps on the controller's frame clock.

Inside the controller, time is ``frame_index / frame_rate`` (docs/conventions.md: the AO
frame counter is authoritative). The fringe tracker's exposures and the accelerometers'
samples carry only the sender's ``timestamp_ns`` (docs/protocol.md, General rules). The
state-space woofer needs both on its own clock: it lines each FT exposure up with the
accelerometer samples inside it and propagates its state from the exposure's centroid to
the command's time. The last AO frame set gives the link between the two clocks:

.. math:: t = \frac{i_{\rm set}}{f_{\rm AO}} + 10^{-9}\,(\mathrm{ts} - \mathrm{ts}_{\rm set})

with the difference of timestamps taken in integer ns (a Unix-epoch ns count has no ns
resolution left as a float64).

Assumption: the AO RTC, the fringe tracker and the accelerometers stamp on one time base
(the observatory's; the HIL plant's simulated clock). Sender clocks that drift against each
other would show here as a drift of the FT's and the accelerometers' times; this module
does not estimate one.
"""
from __future__ import annotations

__all__ = ["SenderClock"]


class SenderClock:
    """Maps a sender's ``timestamp_ns`` onto the controller's frame clock (s).

    Unset until the first frame set (:meth:`set_reference`): :meth:`time_s` is then None.
    """

    def __init__(self) -> None:
        self._t_ref_s: float | None = None
        self._ts_ref_ns = 0

    @property
    def ready(self) -> bool:
        """Whether a frame set has given the reference."""
        return self._t_ref_s is not None

    def set_reference(self, time_s: float, timestamp_ns: int) -> None:
        """The frame set of controller time ``time_s`` (s) was stamped ``timestamp_ns`` (ns)."""
        self._t_ref_s = float(time_s)
        self._ts_ref_ns = int(timestamp_ns)

    def time_s(self, timestamp_ns: int) -> float | None:
        """``timestamp_ns`` (ns, the senders' time base) on the controller's clock, s; None before a reference."""
        if self._t_ref_s is None:
            return None
        return self._t_ref_s + (int(timestamp_ns) - self._ts_ref_ns) * 1e-9
