"""The plant in two parts: the open-loop stream computed ahead, the closed part at the clock.

- :mod:`hil_sim.stream.store`: the versioned, memory-mapped store of a stream (docs/stream_format.md).
- :mod:`hil_sim.stream.compute`: computes a stream in parallel worker processes or on a Dask cluster.
- :mod:`hil_sim.stream.closed_plant`: :class:`StreamPlant`, the delay lines and fringe tracker
  stepped on a stream, a drop-in for :class:`hil_sim.plant.HILPlant`.
"""
