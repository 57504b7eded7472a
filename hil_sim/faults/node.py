"""Fault injection on the emulated delay-line node, on the plant's clock.

:class:`hil_sim.nodes.plant_node.PlantNode` calls its ``node_faults`` with ``(node, time_s)`` before
every tick; the classes here are such callables, picklable so that a plant in a spawned
process can take them.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil_sim.nodes.delay_line_node import DelayLineNodeGroup


@dataclass(frozen=True)
class SilentBetween:
    """The actuator stops answering between two times: no status frames (commands still apply).

    Attributes
    ----------
    start_s, end_s : float
        Plant time window, s; ``end_s = inf`` for a node that never comes back.
    """

    start_s: float
    end_s: float = float("inf")

    def __post_init__(self) -> None:
        if not self.start_s <= self.end_s:
            raise ValueError(f"SilentBetween: start_s ({self.start_s}) must not be after end_s ({self.end_s})")

    def __call__(self, node: DelayLineNodeGroup, time_s: float) -> None:
        node.silent = self.start_s <= time_s < self.end_s
