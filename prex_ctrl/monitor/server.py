"""The monitor's web server: a Bokeh server on localhost, fed by one status subscriber.

Bokeh's server keeps each tab's document in Python and pushes the changes over a websocket;
its JavaScript (BokehJS) comes from the installed package, served by this server under
``/static`` (``resources = "server"``), so the page needs nothing from the network. It binds the
loopback address only: the page is for the control room's own machine (an ssh tunnel reaches it
from elsewhere).
"""

from __future__ import annotations

import dataclasses
import signal
from typing import Any

from bokeh.application import Application
from bokeh.application.handlers.function import FunctionHandler
from bokeh.server.server import Server
from bokeh.settings import settings

from drivers.zmq_security import LinkSecurity
from prex_ctrl.monitor.page import build_document
from prex_ctrl.monitor.subscriber import StatusSubscriber
from prex_ctrl.monitor.view_state import MonitorState, stale_after_s

__all__ = ["ADDRESS", "Monitor"]

#: The only address the page is served on.
ADDRESS = "127.0.0.1"


class Monitor:
    """Subscribe to a controller's status and serve its page on ``http://127.0.0.1:<port>/``.

    Parameters
    ----------
    links : prex_ctrl.config.LinksConfig
        The config's ``[links]``: ``status_endpoint``, ``status_rate_hz`` (the stale threshold,
        :func:`~prex_ctrl.monitor.view_state.stale_after_s`) and ``security``.
    port : int
        TCP port of the page, 1 to 65535.
    history_s : float
        Span of the plotted histories, s.

    Raises
    ------
    drivers.zmq_security.LinkSecurityError
        If the security policy refuses the status endpoint or its keys.
    OSError
        If the port is taken.
    """

    def __init__(self, links: Any, port: int, history_s: float = 20.0) -> None:
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"--port {port}: must be 1 to 65535")
        settings.resources.set_value("server")  # BokehJS from this server, never a CDN
        self.endpoint = links.status_endpoint
        self.state = MonitorState(stale_after_s(links.status_rate_hz), history_s=history_s)
        security = LinkSecurity(**dataclasses.asdict(links.security))
        self.subscriber = StatusSubscriber(self.endpoint, security, self.state.ingest)
        try:
            app = Application(FunctionHandler(self._document))
            self.server = Server({"/": app}, port=int(port), address=ADDRESS, num_procs=1,
                                 allow_websocket_origin=[f"{ADDRESS}:{port}", f"localhost:{port}"])
            self.server.start()
        except BaseException:
            self.subscriber.close()
            raise

    @property
    def port(self) -> int:
        """The TCP port the page is served on."""
        return int(self.server.port)

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{ADDRESS}:{self.port}/"

    def _document(self, doc) -> None:
        build_document(doc, self.state, self.subscriber.ledger, self.endpoint)

    def run(self, seconds: float | None = None) -> None:
        """Serve until SIGINT or SIGTERM (Ctrl-C), or for ``seconds``; returns, no traceback."""
        loop = self.server.io_loop
        aio = loop.asyncio_loop
        for sig in (signal.SIGINT, signal.SIGTERM):
            aio.add_signal_handler(sig, loop.stop)
        if seconds is not None:
            loop.call_later(float(seconds), loop.stop)
        try:
            loop.start()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                aio.remove_signal_handler(sig)

    def close(self) -> None:
        """Stop the server and the subscriber."""
        try:
            self.server.stop()
            self.server.unlisten()
        finally:
            self.subscriber.close()
