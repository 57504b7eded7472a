"""The general rules of prex-wire 1, once, for every codec (docs/protocol.md "General rules").

What every message kind shares lives here: the protocol name and version, the magic and
version check (done before anything that depends on the layout, so that a message of a later
version is counted as ``unknown version``), how a received part becomes bytes, the array
frames (dtype codes, descriptors, zero-copy mapping), integer field checks of the encoders,
and the decode safety net: a decoder's contract is that nothing but `WireError` escapes, and
`decoder_safety_net` enforces it for every decoder of `drivers.wire`.

Nothing here opens a socket or knows a message layout beyond the shared header start
(magic, uint16 version).
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

from drivers.wire.errors import WireError

__all__ = [
    "PROTOCOL",
    "VERSION",
    "DTYPE_CODES",
    "FLOAT_CODES",
    "FLAT_TYPES",
    "WireError",
    "decoder_safety_net",
    "check_version",
    "check_int",
    "require_parts",
    "as_buffer",
    "as_bytes",
    "part_bytes",
    "wire_array",
    "descriptor",
    "read_descriptors",
    "map_array",
    "byte_view",
]

PROTOCOL = "prex-wire 1"
VERSION = 1

#: dtype code (uint8 on the wire) -> little-endian numpy dtype.
DTYPE_CODES: dict[int, np.dtype] = {
    1: np.dtype("<f4"),
    2: np.dtype("<f8"),
    3: np.dtype("u1"),
}
#: The codes of the float dtypes (telemetry arrays).
FLOAT_CODES = (1, 2)
_CODE_OF = {dt: code for code, dt in DTYPE_CODES.items()}

_DESC = struct.Struct("<BB")  # dtype code, ndim
_VERSION_AT = struct.Struct("<H")  # every binary header: 4-byte magic, then this
_SHAPES = {n: struct.Struct(f"<{n}I") for n in range(4)}  # uint32 shapes of the usual ndims

_F = TypeVar("_F", bound=Callable[..., Any])


# ---------------------------------------------------------------------------- safety net


def decoder_safety_net(decode: _F) -> _F:
    """Make ``decode`` raise nothing but `WireError`.

    A `WireError` passes unchanged; any other exception (a bug, or an input no check
    anticipated) becomes ``WireError("internal error", "<type>: <message>")``, chained to
    the original, so that a receiver counts the message as dropped instead of crashing.

    Parameters
    ----------
    decode : callable
        A decoder (function or method).

    Returns
    -------
    callable
        The wrapped decoder, with ``decode``'s name and docstring.
    """

    @functools.wraps(decode)
    def guarded(*args: Any, **kwargs: Any) -> Any:
        try:
            return decode(*args, **kwargs)
        except WireError:
            raise
        except Exception as exc:  # the contract is "only WireError escapes"
            raise WireError("internal error", f"{type(exc).__name__}: {exc}") from exc

    return guarded  # type: ignore[return-value]


# ---------------------------------------------------------------------------- header


def check_version(header: memoryview | bytes, magic: bytes) -> int:
    """Check a binary header's magic and version, in the documented order.

    Parameters
    ----------
    header : memoryview or bytes
        The header (or payload) frame.
    magic : bytes
        The 4-byte magic of the expected message.

    Returns
    -------
    int
        The version (= `VERSION`).

    Raises
    ------
    WireError
        ``truncated`` (shorter than magic or version), ``bad magic``, ``unknown version``.
    """
    if len(header) < 4:
        raise WireError("truncated", "header shorter than its magic")
    if bytes(header[:4]) != magic:
        raise WireError("bad magic", repr(bytes(header[:4])))
    if len(header) < 6:
        raise WireError("truncated", "header shorter than its version")
    (version,) = _VERSION_AT.unpack_from(header, 4)
    if version != VERSION:
        raise WireError("unknown version", str(version))
    return version


def check_int(value: Any, name: str, low: int, high: int) -> int:
    """An encoder's integer field, refused (never wrapped or truncated) outside ``[low, high]``.

    Parameters
    ----------
    value : int or integral number
        The value; a float is accepted only if it is an integer (``2.0``, not ``2.5``).
    name : str
        Field name for the message.
    low, high : int
        Inclusive bounds the layout can carry.

    Returns
    -------
    int

    Raises
    ------
    ValueError
        For a bool, a non-integer, NaN, infinity or a value out of range.
    """
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        number = int(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be an integer, got {value!r}") from exc
    if number != value or not low <= number <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return number


# ---------------------------------------------------------------------------- parts

try:  # a received part is a zmq.Frame; pyzmq is needed only by the transports
    from zmq import Frame as _ZmqFrame
except ImportError:  # pragma: no cover - the package depends on pyzmq
    _ZmqFrame = bytes
#: Part types whose len() is their byte count and whose buffer is flat bytes (format "B").
FLAT_TYPES = frozenset({bytes, _ZmqFrame})


def require_parts(parts: Any) -> None:
    """Refuse a message that is not a sequence of parts (``not bytes``).

    Raises
    ------
    WireError
        ``not bytes`` for a single buffer, a string, or anything without a length.
    """
    if isinstance(parts, (bytes, bytearray, memoryview, str)) or not hasattr(parts, "__len__"):
        raise WireError("not bytes", "a multipart message is a sequence of byte buffers")


def part_bytes(part: Any) -> bytes:
    """The bytes of a part of a `FLAT_TYPES` type (a zmq.Frame caches its copy)."""
    return part if type(part) is bytes else part.bytes


def as_buffer(part: Any) -> memoryview:
    """A received part as a flat byte memoryview, without copying; ``zmq.Frame`` via its buffer.

    Raises
    ------
    WireError
        ``not bytes`` for anything without a contiguous buffer.
    """
    if isinstance(part, (bytes, bytearray)):
        return memoryview(part)
    buf = getattr(part, "buffer", part)  # zmq.Frame exposes .buffer
    try:
        view = memoryview(buf)
    except TypeError as exc:
        raise WireError("not bytes", type(part).__name__) from exc
    if not view.contiguous:
        raise WireError("not bytes", "non-contiguous buffer")
    return view.cast("B") if (view.format != "B" or view.ndim != 1) else view


def as_bytes(part: Any) -> bytes:
    """A received part as bytes (a copy unless it is bytes): for small fixed payloads.

    Raises
    ------
    WireError
        ``not bytes`` for a string or anything without a buffer.
    """
    if isinstance(part, bytes):
        return part
    buf = getattr(part, "buffer", part)  # zmq.Frame exposes .buffer
    if isinstance(buf, str):
        raise WireError("not bytes", "str")
    try:
        return memoryview(buf).tobytes()
    except TypeError:
        raise WireError("not bytes", type(part).__name__) from None


# ---------------------------------------------------------------------------- arrays


def wire_array(array: Any, name: str, codes: Sequence[int]) -> tuple[int, np.ndarray]:
    """An array ready to travel: (dtype code, C-contiguous little-endian array).

    Copies only when the array is not already C-contiguous little-endian.

    Raises
    ------
    ValueError
        If the array's dtype has no code among ``codes``.
    """
    arr = np.asarray(array)
    le = arr.dtype.newbyteorder("<")
    code = _CODE_OF.get(np.dtype(le))
    if code is None or code not in codes:
        allowed = ", ".join(str(DTYPE_CODES[c]) for c in codes)
        raise ValueError(f"{name}: dtype {arr.dtype} not allowed on the wire ({allowed})")
    if arr.dtype != le or not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr, dtype=le)
    return code, arr


def descriptor(code: int, shape: tuple[int, ...]) -> bytes:
    """The header descriptor of one array: uint8 dtype code, uint8 ndim, uint32 per dimension.

    Raises
    ------
    ValueError
        If a dimension does not fit a uint32.
    """
    for n in shape:
        if not 0 <= n < 2**32:
            raise ValueError(f"array dimension {n} does not fit a uint32")
    return _DESC.pack(code, len(shape)) + struct.pack(f"<{len(shape)}I", *shape)


def read_descriptors(
    header: memoryview, offset: int, count: int
) -> tuple[list[tuple[int, tuple[int, ...]]], int]:
    """Read ``count`` array descriptors from ``offset``.

    Returns
    -------
    descriptors : list of (int, tuple of int)
        (dtype code, shape) per array.
    end : int
        Offset after the last descriptor.

    Raises
    ------
    WireError
        ``truncated`` if the header ends inside a descriptor.
    """
    out = []
    for _ in range(count):
        if len(header) < offset + _DESC.size:
            raise WireError("truncated", "array descriptor")
        code, ndim = _DESC.unpack_from(header, offset)
        offset += _DESC.size
        if len(header) < offset + 4 * ndim:
            raise WireError("truncated", "array shape")
        layout = _SHAPES.get(ndim) or struct.Struct(f"<{ndim}I")
        shape = layout.unpack_from(header, offset)
        offset += 4 * ndim
        out.append((code, tuple(shape)))
    return out, offset


def map_array(part: memoryview, code: int, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A received array frame as a read-only numpy view (no copy).

    Raises
    ------
    WireError
        ``shape mismatch`` if the frame's length is not prod(shape) x itemsize.
    """
    dtype = DTYPE_CODES[code]
    count = 1
    for n in shape:
        count *= n
    if len(part) != count * dtype.itemsize:
        raise WireError(
            "shape mismatch", f"{name}: {len(part)} bytes for shape {shape} of {dtype}"
        )
    return np.frombuffer(part, dtype=dtype, count=count).reshape(shape)


def byte_view(arr: np.ndarray) -> memoryview:
    """Flat byte memoryview of a C-contiguous array (zero-copy)."""
    return memoryview(arr).cast("B") if arr.size else memoryview(b"")
