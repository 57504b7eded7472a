"""The production runtime: the controller node on the real-time links, its assembly and its status.

- :mod:`prex_ctrl.runtime.node`: :class:`~prex_ctrl.runtime.node.ControllerNode`, what ``prex run``
  runs at the telescope and ``prex hil`` over the links;
- :mod:`prex_ctrl.runtime.assembly`: config + AO geometry -> pipeline, controller, backend options
  (shared with the in-process harness);
- :mod:`prex_ctrl.runtime.status`: the status message, its publisher, the per-frame log.
- :mod:`prex_ctrl.runtime.accelerometer_feed`: the accelerometer samples to the state-space
  woofer, and their stall;
- :mod:`prex_ctrl.runtime.sender_clock`: the senders' timestamps on the controller's frame clock.

It may use ``drivers`` (the links), never ``hil_sim``, plotting or the CLI
(docs/conventions.md).
"""
