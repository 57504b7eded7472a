"""Refuse, and record, any socket use that would reach beyond this host.

The test suite's rule: tests and HIL runs reach only addresses on this machine (loopback, Unix
sockets, ZeroMQ ipc/inproc) or network namespaces a test creates itself. :func:`install` wraps
the calls through which a process names a network address -- ``socket.socket``'s ``connect``,
``connect_ex``, ``bind``, ``sendto``, ``sendmsg`` and its multicast options, and ZeroMQ's
``bind``/``connect`` -- and refuses a non-local address before the system call, so nothing
leaves. Each refusal is appended to the log file named by ``PREX_NETWORK_GUARD_LOG`` (one JSON
line), where the test session finds it even when the code under test swallowed the error.

A process in another network namespace than the test session's (``PREX_NETWORK_GUARD_NETNS``)
is exempt: there the only interfaces are those the test made.

It lives beside ``sitecustomize.py`` in this folder, which the test session puts first on
``PYTHONPATH`` so that every Python process a test starts installs it too.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import struct
import sys
import traceback

LOG_VARIABLE = "PREX_NETWORK_GUARD_LOG"
NETNS_VARIABLE = "PREX_NETWORK_GUARD_NETNS"

_LOCAL_NAMES = {"localhost", "ip6-localhost", "ip6-loopback"}
_MULTICAST_OPTIONS = {
    (socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP): "IP_ADD_MEMBERSHIP",
    (socket.IPPROTO_IP, socket.IP_MULTICAST_IF): "IP_MULTICAST_IF",
    (socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP): "IPV6_JOIN_GROUP",
    (socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF): "IPV6_MULTICAST_IF",
}


class NonLocalAddressError(OSError):
    """A socket call named an address beyond this host (refused before the system call)."""


def current_network_namespace() -> str:
    """This process's network namespace, as ``/proc/self/ns/net`` names it ('' where unknown)."""
    try:
        return os.readlink("/proc/self/ns/net")
    except OSError:
        return ""


def is_local_host(host: object) -> bool:
    """Whether ``host`` (an IP literal or a name) is this machine's loopback."""
    if isinstance(host, bytes):
        host = host.decode(errors="replace")
    if not isinstance(host, str):
        return False
    host = host.strip("[]").split("%", 1)[0]
    if host.lower() in _LOCAL_NAMES:
        return True
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False  # a name other than localhost: resolving it may reach out
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def _exempt() -> bool:
    session = os.environ.get(NETNS_VARIABLE)
    return bool(session) and current_network_namespace() not in ("", session)


def _record(call: str, detail: str) -> None:
    entry = {"pid": os.getpid(), "argv": sys.argv[:4], "call": call, "address": detail,
             "stack": traceback.format_stack(limit=8)[:-2]}
    path = os.environ.get(LOG_VARIABLE)
    if path:
        with open(path, "a", encoding="utf-8") as log:
            log.write(json.dumps(entry) + "\n")


def refuse(call: str, detail: str) -> None:
    """Record a refused call and raise :class:`NonLocalAddressError`."""
    _record(call, detail)
    raise NonLocalAddressError(f"network guard: {call} to {detail} would leave this host "
                               "(tests reach only loopback, Unix sockets and ipc)")


def _check_address(call: str, family: int, address: object, *, binding: bool = False) -> None:
    if family not in (socket.AF_INET, socket.AF_INET6) or _exempt():
        return
    host = address[0] if isinstance(address, tuple) and address else address
    if binding and host in ("", "0.0.0.0", "::", b""):
        refuse(call, f"{address!r} (every interface)")
    if not is_local_host(host):
        refuse(call, repr(address))


def _check_multicast_option(level: int, option: int, value: object) -> None:
    name = _MULTICAST_OPTIONS.get((level, option))
    if name is None or _exempt() or not isinstance(value, (bytes, bytearray)):
        return
    if name == "IP_ADD_MEMBERSHIP":
        group, interface = socket.inet_ntoa(value[:4]), socket.inet_ntoa(value[4:8])
        refuse(f"setsockopt({name})", f"group {group} on interface {interface}")
    if name == "IPV6_JOIN_GROUP":
        group = socket.inet_ntop(socket.AF_INET6, bytes(value[:16]))
        refuse(f"setsockopt({name})", f"group {group} on interface index {struct.unpack('@I', value[16:20])[0]}")
    if name == "IP_MULTICAST_IF" and socket.inet_ntoa(value[:4]) != "127.0.0.1":
        refuse(f"setsockopt({name})", socket.inet_ntoa(value[:4]))
    if name == "IPV6_MULTICAST_IF" and struct.unpack("@I", value[:4])[0] != socket.if_nametoindex("lo"):
        refuse(f"setsockopt({name})", f"interface index {struct.unpack('@I', value[:4])[0]}")


def check_zmq_endpoint(call: str, endpoint: str) -> None:
    """Refuse a ZeroMQ endpoint that is neither ipc/inproc nor tcp on loopback."""
    if _exempt():
        return
    transport, _, rest = str(endpoint).partition("://")
    if transport in ("ipc", "inproc"):
        return
    if transport in ("tcp", "ws", "udp"):
        # tcp://[source;]host:port; a bind on "*" listens on every interface.
        host = rest.rsplit(";", 1)[-1].rsplit(":", 1)[0]
        if is_local_host(host):
            return
    refuse(call, endpoint)


def install() -> None:
    """Wrap the socket (and, when importable, ZeroMQ) calls of this process; idempotent."""
    if getattr(socket.socket, "_prex_network_guard", False):
        return
    base = socket.socket

    class GuardedSocket(base):
        _prex_network_guard = True

        def connect(self, address):
            _check_address("connect", self.family, address)
            return super().connect(address)

        def connect_ex(self, address):
            _check_address("connect_ex", self.family, address)
            return super().connect_ex(address)

        def bind(self, address):
            _check_address("bind", self.family, address, binding=True)
            return super().bind(address)

        def sendto(self, data, *args):
            _check_address("sendto", self.family, args[-1])
            return super().sendto(data, *args)

        def sendmsg(self, buffers, ancdata=(), flags=0, address=None):
            if address is not None:
                _check_address("sendmsg", self.family, address)
                return super().sendmsg(buffers, ancdata, flags, address)
            return super().sendmsg(buffers, ancdata, flags)

        def setsockopt(self, level, option, value, *rest):
            _check_multicast_option(level, option, value)
            return super().setsockopt(level, option, value, *rest)

    GuardedSocket.__name__ = GuardedSocket.__qualname__ = "socket"
    GuardedSocket.__module__ = "socket"
    socket.socket = GuardedSocket
    if "zmq" in sys.modules:
        _guard_zmq(sys.modules["zmq"])
    else:  # patched when first imported, so that the guard itself loads no ZeroMQ
        sys.meta_path.insert(0, _PatchOnImport("zmq", _guard_zmq))


def _guard_zmq(zmq) -> None:
    zmq_bind, zmq_connect = zmq.Socket.bind, zmq.Socket.connect

    def bind(self, addr):
        check_zmq_endpoint("zmq bind", addr)
        return zmq_bind(self, addr)

    def connect(self, addr):
        check_zmq_endpoint("zmq connect", addr)
        return zmq_connect(self, addr)

    zmq.Socket.bind, zmq.Socket.connect = bind, connect


class _PatchOnImport:
    """A meta-path finder that runs ``patch(module)`` once ``name`` has been imported."""

    def __init__(self, name: str, patch) -> None:
        self.name, self.patch = name, patch

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.name:
            return None
        import importlib.util

        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None:
            return spec
        exec_module, patch = spec.loader.exec_module, self.patch

        class Loader:
            def create_module(self, spec):
                return spec.loader_original.create_module(spec)

            def exec_module(self, module):
                exec_module(module)
                patch(module)

        spec.loader_original = spec.loader
        spec.loader = Loader()
        return spec
