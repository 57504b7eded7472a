"""``prex monitor``: a live web page of a running controller, fed by its status stream.

- :mod:`~prex_ctrl.monitor.subscriber`: the status SUB socket (CURVE as the config says) on a
  thread, with its ledger;
- :mod:`~prex_ctrl.monitor.view_state`: what the page shows, accumulated from the messages,
  and how fresh it is;
- :mod:`~prex_ctrl.monitor.page`: the Bokeh document of one browser tab;
- :mod:`~prex_ctrl.monitor.server`: the Bokeh server on localhost (its JavaScript served from
  the installed package, nothing from the network).

The monitor meets the controller only through its status (docs/protocol.md section 6): it
imports neither the runtime nor the plant.
"""
