"""ZeroMQ link security: CURVE on every TCP endpoint, plain sockets only where allowed.

The policy of docs/protocol.md ("Security"): every TCP endpoint uses ZeroMQ CURVE
(elliptic-curve encryption and authentication, RFC 26 / ZMTP-CURVE) with keys read from
files named in the configuration; a plain (unencrypted, unauthenticated) socket is allowed
only on ``ipc://``, ``inproc://`` or TCP on a loopback address, and only when the
configuration says ``allow_plain``. A CURVE server authenticates its clients through a ZAP
handler (`start_authenticator`) that accepts only the public keys found in one directory.

Key files are ZeroMQ certificates as written by `zmq.auth.create_certificates`
(``<name>.key`` public, ``<name>.key_secret`` public + secret); `create_keys` makes them.
"""

from __future__ import annotations

import ipaddress
import os
import weakref
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

__all__ = [
    "LinkSecurity",
    "LinkSecurityError",
    "secure_server",
    "secure_client",
    "start_authenticator",
    "authenticator_for",
    "create_keys",
]

_LOOPBACK_NAMES = ("localhost",)
# The authenticator of each context (ZAP has one handler per context), and its directory.
_AUTHENTICATORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_AUTHORIZED_DIRS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_TRANSPORTS = ("tcp", "ipc", "inproc")


class LinkSecurityError(RuntimeError):
    """A socket that the security policy refuses, or key material that cannot be used."""


@dataclass(frozen=True)
class LinkSecurity:
    """Security settings of one ZeroMQ link (both ends read the same kind of record).

    Attributes
    ----------
    curve : bool
        Encrypt and authenticate with CURVE. Required on every TCP endpoint that is not
        loopback; a link without it must set ``allow_plain``.
    server_secret_key_file : str or Path, optional
        The server's certificate with its secret key (``<name>.key_secret``). Needed by the
        binding side (the RTC, an actuator node) when ``curve``.
    server_public_key_file : str or Path, optional
        The server's public certificate (``<name>.key``). Needed by the connecting side
        (the controller) to check it talks to the right server; a client with another
        server key completes no handshake and receives nothing.
    client_secret_key_file : str or Path, optional
        The client's certificate with its secret key. Needed by the connecting side.
    client_public_key_file : str or Path, optional
        The client's public certificate. Informational for the client (the secret file
        carries the public key too); it is the file an operator copies into the server's
        ``authorized_clients_dir``.
    authorized_clients_dir : str or Path, optional
        Directory of client public certificates (``*.key``) the server accepts; every
        other client is refused by the authenticator. Needed by the binding side.
    allow_plain : bool, default False
        Allow sockets without CURVE, and then only on ``ipc://``, ``inproc://`` or TCP on
        127.0.0.1, ::1 or localhost. Meant for tests and a single-host HIL bench.
    """

    curve: bool
    server_secret_key_file: str | Path | None = None
    server_public_key_file: str | Path | None = None
    client_secret_key_file: str | Path | None = None
    client_public_key_file: str | Path | None = None
    authorized_clients_dir: str | Path | None = None
    allow_plain: bool = False

    @classmethod
    def plain_local(cls) -> LinkSecurity:
        """No CURVE, local transports only (``allow_plain=True``): tests and single-host runs."""
        return cls(curve=False, allow_plain=True)


# ---------------------------------------------------------------------------- endpoints


def _transport(endpoint: str) -> tuple[str, str]:
    """``(transport, address)`` of an endpoint, or LinkSecurityError."""
    transport, sep, address = endpoint.partition("://")
    if not sep or transport not in _TRANSPORTS:
        raise LinkSecurityError(
            f"endpoint {endpoint!r}: transport must be one of "
            f"{', '.join(t + '://' for t in _TRANSPORTS)}"
        )
    return transport, address


def _is_loopback_tcp(address: str) -> bool:
    """True for ``host:port`` with host 127.x, ::1 or localhost (no source address, no wildcard)."""
    if ";" in address:  # "source;destination" form: judge the whole thing as non-local
        return False
    host, _, _port = address.rpartition(":")
    host = host.strip("[]")
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # "*", an interface name or a DNS name: not provably loopback
        return False


def _check_plain(endpoint: str, security: LinkSecurity) -> None:
    transport, address = _transport(endpoint)
    local = transport in ("ipc", "inproc") or _is_loopback_tcp(address)
    if not local:
        raise LinkSecurityError(
            f"endpoint {endpoint!r} is not loopback or ipc: it needs CURVE "
            "(set curve = true and the key files in the link's security config)"
        )
    if not security.allow_plain:
        raise LinkSecurityError(
            f"endpoint {endpoint!r} without CURVE: the link's security config must set "
            "allow_plain = true (local links only) or curve = true"
        )


# ---------------------------------------------------------------------------- keys


def _load(path: str | Path | None, field: str, *, secret: bool) -> tuple[bytes, bytes | None]:
    if path is None:
        raise LinkSecurityError(f"curve = true needs {field} in the link's security config")
    path = Path(path)
    try:
        public, secret_key = zmq.auth.load_certificate(os.fspath(path))
    except (OSError, ValueError) as exc:
        raise LinkSecurityError(f"{field}: cannot read key file {path}: {exc}") from exc
    if public is None or len(public) != 40:
        raise LinkSecurityError(f"{field}: no CURVE public key in {path}")
    if secret and (secret_key is None or len(secret_key) != 40):
        raise LinkSecurityError(f"{field}: no CURVE secret key in {path} (a .key_secret file is needed)")
    return public, secret_key


def secure_server(
    socket: zmq.Socket,
    endpoint: str,
    security: LinkSecurity,
    authenticator: ThreadAuthenticator | None = None,
) -> None:
    """Apply the security policy to a socket that will bind ``endpoint`` (before the bind).

    Only the socket's options are set; the caller binds (the endpoint is needed for the
    policy: plain sockets only on local endpoints).

    Parameters
    ----------
    socket : zmq.Socket
        A fresh, unbound socket.
    endpoint : str
        Where it will bind, e.g. ``"tcp://127.0.0.1:*"`` or ``"ipc:///tmp/rtc"``.
    security : LinkSecurity
        With ``curve``: ``server_secret_key_file`` is used. Without: the endpoint must be
        local and ``allow_plain`` set.
    authenticator : ThreadAuthenticator, optional
        The running ZAP handler of the socket's context; by default the one
        `start_authenticator` started for that context. Required with ``curve``: without
        one, libzmq would accept any client key.

    Raises
    ------
    LinkSecurityError
        Naming the endpoint and what the config must say, or the unreadable key file.
    """
    if security.curve:
        _transport(endpoint)
        if authenticator is None:
            authenticator = authenticator_for(socket.context)
        if authenticator is None or not authenticator.is_alive():
            raise LinkSecurityError(
                f"CURVE server on {endpoint!r} needs a running authenticator on its context "
                "(start_authenticator(context, security)); without it any client key is accepted"
            )
        if authenticator.context is not socket.context:
            raise LinkSecurityError(
                f"CURVE server on {endpoint!r}: the authenticator runs on another zmq.Context "
                "and would not see this socket's handshakes"
            )
        public, secret = _load(security.server_secret_key_file, "server_secret_key_file", secret=True)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_server = True
    else:
        _check_plain(endpoint, security)


def secure_client(socket: zmq.Socket, endpoint: str, security: LinkSecurity) -> None:
    """Apply the security policy to a socket that will connect to ``endpoint`` (before it does).

    Only the socket's options are set; the caller connects.

    Parameters
    ----------
    socket : zmq.Socket
        A fresh, unconnected socket.
    endpoint : str
        The server's endpoint.
    security : LinkSecurity
        With ``curve``: ``client_secret_key_file`` and ``server_public_key_file`` are used.
        Without: the endpoint must be local and ``allow_plain`` set.

    Raises
    ------
    LinkSecurityError
        Naming the endpoint and what the config must say, or the unreadable key file.
    """
    if security.curve:
        _transport(endpoint)
        public, secret = _load(security.client_secret_key_file, "client_secret_key_file", secret=True)
        server_public, _ = _load(security.server_public_key_file, "server_public_key_file", secret=False)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_serverkey = server_public
    else:
        _check_plain(endpoint, security)


def authenticator_for(context: zmq.Context) -> ThreadAuthenticator | None:
    """The running authenticator `start_authenticator` started on ``context``, if any."""
    auth = _AUTHENTICATORS.get(context)
    return auth if auth is not None and auth.is_alive() else None


def start_authenticator(context: zmq.Context, security: LinkSecurity) -> ThreadAuthenticator:
    """Start the ZAP handler that accepts only the client keys in ``authorized_clients_dir``.

    One per `zmq.Context` (ZAP is per context): a second call for the same context and
    directory returns the running one. It applies to every CURVE server socket of that
    context, domain ``'*'``. A client whose public key is not in the directory fails
    the handshake: it receives nothing and its messages are never delivered. Stop it with
    ``authenticator.stop()`` before terminating the context.

    Parameters
    ----------
    context : zmq.Context
        The context of the server sockets.
    security : LinkSecurity
        Its ``authorized_clients_dir`` must be an existing directory.

    Returns
    -------
    ThreadAuthenticator
        Running.

    Raises
    ------
    LinkSecurityError
        If ``authorized_clients_dir`` is missing or not a directory.
    """
    directory = security.authorized_clients_dir
    if directory is None:
        raise LinkSecurityError("a CURVE server needs authorized_clients_dir in the link's security config")
    directory = Path(directory)
    if not directory.is_dir():
        raise LinkSecurityError(f"authorized_clients_dir {directory} is not a directory")
    running = authenticator_for(context)
    if running is not None:  # ZAP is one handler per context: share it
        if _AUTHORIZED_DIRS.get(running) != directory.resolve():
            raise LinkSecurityError(
                f"an authenticator on this context already accepts the keys of "
                f"{_AUTHORIZED_DIRS.get(running)}, not {directory}"
            )
        return running
    auth = ThreadAuthenticator(context)
    auth.start()
    auth.configure_curve(domain="*", location=os.fspath(directory))
    _AUTHENTICATORS[context] = auth
    _AUTHORIZED_DIRS[auth] = directory.resolve()
    return auth


def create_keys(directory: str | Path, names: list[str] | tuple[str, ...]) -> dict[str, tuple[Path, Path]]:
    """Create one CURVE certificate pair per name (`zmq.auth.create_certificates`).

    Parameters
    ----------
    directory : str or Path
        Where to write ``<name>.key`` and ``<name>.key_secret``; created if missing.
    names : sequence of str
        Certificate names, e.g. ``("rtc", "controller")``.

    Returns
    -------
    dict
        ``name -> (public_file, secret_file)``.

    Notes
    -----
    The folder is made (or set) mode 0700 and every key file 0600, and the files are written
    under a umask of 077: a secret key is never readable by another user, not even between
    its creation and the ``chmod``.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(directory, 0o700)
    keys = {}
    previous = os.umask(0o077)
    try:
        for name in names:
            public, secret = zmq.auth.create_certificates(os.fspath(directory), name)
            for path in (public, secret):
                os.chmod(path, 0o600)
            keys[name] = (Path(public), Path(secret))
    finally:
        os.umask(previous)
    return keys
