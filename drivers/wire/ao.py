"""AO telemetry on the wire (prex-wire 1): encode and decode one multipart message.

The contract is ``docs/protocol.md``, sections 1 (AO telemetry), 2 (static data) and
"Receiver obligations". One AO frame of one telescope travels as four ZeroMQ frames::

    [b"ao/<telescope>", header (46 bytes for fixed ndim), residual slopes (2, N, N), DM commands (A,)]

The header is a fixed little-endian struct (magic ``b"PRXT"``, version, telescope id, int64
frame counter, int64 timestamp in ns, then dtype code, ndim and uint32 shape of each array).
Arrays travel as raw little-endian buffers: the encoder hands out memoryviews of the caller's
arrays (no copy when they are C-contiguous little-endian float32/float64), the decoder maps
the received buffers with `numpy.frombuffer` (no copy either).

Nothing here opens a socket: the transport lives in the RTC client and emulator.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.wire.protocol import (
    DTYPE_CODES,
    FLAT_TYPES,
    FLOAT_CODES,
    PROTOCOL,
    VERSION,
    WireError,
    as_buffer,
    byte_view,
    check_version,
    decoder_safety_net,
    descriptor,
    map_array,
    part_bytes,
    read_descriptors,
    require_parts,
    wire_array,
)

__all__ = [
    "PROTOCOL",
    "VERSION",
    "AO_MAGIC",
    "STATIC_MAGIC",
    "ERROR_MAGIC",
    "DTYPE_CODES",
    "WireError",
    "AOWireFrame",
    "StaticData",
    "encode_ao_frame",
    "AOFrameEncoder",
    "decode_ao_frame",
    "AOFrameDecoder",
    "encode_static_request",
    "decode_static_request",
    "encode_static_reply",
    "encode_error_reply",
    "decode_static_reply",
]

AO_MAGIC = b"PRXT"
STATIC_MAGIC = b"PRXS"
ERROR_MAGIC = b"PRXE"

_AO_FIXED = struct.Struct("<4sHHqqBB")  # magic, version, telescope, counter, t_ns, n_arrays, flags
_STATIC_FIXED = struct.Struct("<4sHHIddBB")  # magic, version, telescope, delay, pitch, rate, n, units_len
_VERSION_AT = struct.Struct("<H")
_COUNTER_TIME = struct.Struct("<qq")  # the two fields of the AO header that change every frame
_COUNTER_AT = 8  # byte offset of the frame counter in the AO header
# Printable ASCII without space (0x21-0x7E): a name is valid when deleting these leaves nothing.
_PRINTABLE = bytes(range(0x21, 0x7F))
_AO_PARTS = 4
_STATIC_PARTS = 3


@dataclass(frozen=True)
class AOWireFrame:
    """One decoded AO telemetry frame of one telescope.

    The arrays are read-only views on the received buffers (no copy); they stay valid as
    long as those buffers do (numpy keeps a reference).

    Attributes
    ----------
    telescope : str
        Telescope name from the topic (``ao/<telescope>``).
    telescope_id : int
        Numeric telescope id from the header.
    counter : int
        AO frame counter (authoritative time base).
    timestamp_ns : int
        Sender's time of the frame, ns since the Unix epoch.
    residual_slopes : ndarray, shape (2, N, N)
        Residual slopes in the static data's ``slope_units``; NaN outside the mask.
    commands : ndarray, shape (A,)
        DM commands.
    version : int
        Wire version of the message.
    """

    telescope: str
    telescope_id: int
    counter: int
    timestamp_ns: int
    residual_slopes: np.ndarray
    commands: np.ndarray
    version: int = VERSION


@dataclass(frozen=True)
class StaticData:
    """The static data of one telescope's AO loop (docs/protocol.md section 2).

    Attributes
    ----------
    telescope_id : int
        Numeric telescope id.
    subap_mask : ndarray of bool, shape (N, N)
        Valid subapertures.
    interaction_matrix : ndarray, shape (2V, A)
        Slopes per unit command; rows x-slopes (valid, row-major) then y-slopes.
    subap_pitch_m : float
        Subaperture size on the pupil, m.
    frame_rate_hz : float
        AO frame rate, Hz.
    loop_delay_frames : int
        Loop delay k, frames.
    slope_units : str
        ``"rad"``, ``"arcsec"`` or ``"pixel"``.
    """

    telescope_id: int
    subap_mask: np.ndarray
    interaction_matrix: np.ndarray
    subap_pitch_m: float
    frame_rate_hz: float
    loop_delay_frames: int
    slope_units: str


# ---------------------------------------------------------------------------- helpers


def _telescope_name(topic: memoryview, prefix: bytes) -> str:
    raw = bytes(topic)
    if not raw.startswith(prefix) or len(raw) == len(prefix):
        raise WireError("bad topic", repr(raw[:40]))
    name = raw[len(prefix):]
    if name.translate(None, _PRINTABLE):
        raise WireError("bad topic", repr(raw[:40]))
    return name.decode("ascii")


# ---------------------------------------------------------------------------- AO frames


def encode_ao_frame(
    telescope_id: int,
    counter: int,
    timestamp_ns: int,
    residual_slopes: np.ndarray,
    commands: np.ndarray,
    *,
    telescope: str | None = None,
) -> list[bytes | memoryview]:
    """Encode one AO frame as a prex-wire 1 multipart message.

    Parameters
    ----------
    telescope_id : int
        Numeric telescope id, 0 to 65535.
    counter : int
        AO frame counter, 0 to 2**63 - 1.
    timestamp_ns : int
        Frame time, ns since the Unix epoch (int64).
    residual_slopes : ndarray, shape (2, N, N), float32 or float64
        Residual slopes, NaN outside the subaperture mask.
    commands : ndarray, shape (A,), float32 or float64
        DM commands.
    telescope : str, optional
        Telescope name for the topic ``ao/<telescope>`` (printable ASCII, no spaces);
        by default the decimal ``telescope_id``.

    Returns
    -------
    list of bytes or memoryview
        ``[topic, header, slopes, commands]`` for ``zmq.Socket.send_multipart(..., copy=False)``.
        The array parts are memoryviews on the caller's arrays when these are C-contiguous
        and little-endian (zero-copy: do not modify them until the message is sent),
        otherwise on a little-endian contiguous copy.

    Raises
    ------
    ValueError
        On a bad shape, dtype, name or out-of-range integer.
    """
    if telescope is None:
        telescope = str(int(telescope_id))
    name = telescope.encode("ascii", "replace") if isinstance(telescope, str) else b""
    if not name or not all(0x21 <= b <= 0x7E for b in name):
        raise ValueError(f"telescope name {telescope!r} must be non-empty printable ASCII")
    if not 0 <= int(telescope_id) < 2**16:
        raise ValueError(f"telescope_id {telescope_id} does not fit a uint16")
    if not 0 <= int(counter) < 2**63:
        raise ValueError(f"frame counter {counter} must be a non-negative int64")
    if not -(2**63) <= int(timestamp_ns) < 2**63:
        raise ValueError(f"timestamp_ns {timestamp_ns} does not fit an int64")
    s_code, slopes = wire_array(residual_slopes, "residual_slopes", FLOAT_CODES)
    c_code, cmds = wire_array(commands, "commands", FLOAT_CODES)
    if slopes.ndim != 3 or slopes.shape[0] != 2 or slopes.shape[1] != slopes.shape[2] or slopes.shape[1] < 1:
        raise ValueError(f"residual_slopes must be (2, N, N), got {slopes.shape}")
    if cmds.ndim != 1:
        raise ValueError(f"commands must be (A,), got {cmds.shape}")
    header = (
        _AO_FIXED.pack(AO_MAGIC, VERSION, int(telescope_id), int(counter), int(timestamp_ns), 2, 0)
        + descriptor(s_code, slopes.shape)
        + descriptor(c_code, cmds.shape)
    )
    return [b"ao/" + name, header, byte_view(slopes), byte_view(cmds)]


class AOFrameEncoder:
    """`encode_ao_frame` prepared for one telescope's stream of frames of one shape and dtype.

    A real-time publisher sends the same telescope's frames, of the same shapes, thousands
    of times a second: the name, the id and the array descriptors are checked and encoded
    once, here, and each frame then costs one header pack. The messages are byte for byte
    those of `encode_ao_frame`.

    Parameters
    ----------
    telescope_id : int
        Numeric telescope id, 0 to 65535.
    telescope : str
        Telescope name for the topic ``ao/<telescope>`` (printable ASCII, no spaces).
    slopes_shape : tuple of int
        ``(2, N, N)``.
    n_commands : int
        Number of DM commands, A.
    dtype : numpy dtype
        float32 or float64, of both arrays.

    Raises
    ------
    ValueError
        As `encode_ao_frame`, on a bad name, id, shape or dtype.
    """

    def __init__(self, telescope_id: int, telescope: str, slopes_shape: tuple[int, ...], n_commands: int,
                 dtype: Any) -> None:
        # The checks and the descriptors are encode_ao_frame's own, run on an empty frame.
        probe = encode_ao_frame(telescope_id, 0, 0, np.zeros(slopes_shape, dtype=dtype),
                                np.zeros(int(n_commands), dtype=dtype), telescope=telescope)
        self.telescope_id = int(telescope_id)
        self.dtype = np.dtype(dtype).newbyteorder("<")
        self.slopes_shape = tuple(int(n) for n in slopes_shape)
        self.commands_shape = (int(n_commands),)
        self._topic = bytes(probe[0])
        self._descriptors = bytes(probe[1])[_AO_FIXED.size:]

    def encode(self, counter: int, timestamp_ns: int, residual_slopes: np.ndarray,
               commands: np.ndarray) -> list[bytes | memoryview]:
        """The message of one frame, as `encode_ao_frame` (same parts, same bytes).

        ``residual_slopes`` and ``commands`` must have the prepared shapes and dtype
        (anything else is passed to `encode_ao_frame`'s checks, and raises there).
        """
        counter, timestamp_ns = int(counter), int(timestamp_ns)
        if (type(residual_slopes) is not np.ndarray or type(commands) is not np.ndarray
                or residual_slopes.dtype != self.dtype or commands.dtype != self.dtype
                or residual_slopes.shape != self.slopes_shape or commands.shape != self.commands_shape
                or not (residual_slopes.flags.c_contiguous and commands.flags.c_contiguous)
                or not 0 <= counter < 2**63 or not -(2**63) <= timestamp_ns < 2**63):
            # Not the prepared layout, or out of range: the general encoder converts or raises.
            return encode_ao_frame(self.telescope_id, counter, timestamp_ns, residual_slopes, commands,
                                   telescope=self._topic[3:].decode("ascii"))
        header = _AO_FIXED.pack(AO_MAGIC, VERSION, self.telescope_id, counter, timestamp_ns, 2, 0) + self._descriptors
        return [self._topic, header, byte_view(residual_slopes), byte_view(commands)]


@decoder_safety_net
def decode_ao_frame(parts: Sequence[Any]) -> AOWireFrame:
    """Decode one prex-wire 1 AO telemetry message, without copying the arrays.

    Checks follow docs/protocol.md ("Receiver obligations"): parts are byte buffers; a topic
    and a header are present; topic; magic and version (before the frame count, so that a
    message of a later version with another layout is counted as ``unknown version``);
    frame count; header fields; dtypes; shapes and buffer lengths.

    Parameters
    ----------
    parts : sequence of bytes-like or zmq.Frame
        The received multipart message.

    Returns
    -------
    AOWireFrame
        With read-only array views on ``parts``' buffers.

    Raises
    ------
    WireError
        On any malformed input, with its ``reason``; never any other exception.
    """
    require_parts(parts)
    bufs = [as_buffer(p) for p in parts]
    if len(bufs) < 2:
        raise WireError("missing frames", f"{len(bufs)} of {_AO_PARTS}")
    telescope = _telescope_name(bufs[0], b"ao/")
    header = bufs[1]
    version = check_version(header, AO_MAGIC)
    if len(bufs) < _AO_PARTS:
        raise WireError("missing frames", f"{len(bufs)} of {_AO_PARTS}")
    if len(bufs) > _AO_PARTS:
        raise WireError("extra frames", f"{len(bufs)} of {_AO_PARTS}")
    if len(header) < _AO_FIXED.size:
        raise WireError("truncated", f"header {len(header)} bytes < {_AO_FIXED.size}")
    _, _, telescope_id, counter, timestamp_ns, n_arrays, _flags = _AO_FIXED.unpack_from(header, 0)
    if n_arrays != 2:
        raise WireError("bad header", f"n_arrays {n_arrays} != 2")
    if counter < 0:
        raise WireError("bad header", f"negative frame counter {counter}")
    (s_desc, c_desc), end = read_descriptors(header, _AO_FIXED.size, 2)
    if end != len(header):
        raise WireError("bad header", f"{len(header) - end} trailing header bytes")
    (s_code, s_shape), (c_code, c_shape) = s_desc, c_desc
    if len(s_shape) != 3 or len(c_shape) != 1:
        raise WireError("bad header", f"ndim {len(s_shape)}, {len(c_shape)} != 3, 1")
    if s_code not in FLOAT_CODES or c_code not in FLOAT_CODES:
        raise WireError("dtype", f"dtype codes {s_code}, {c_code}")
    if s_shape[0] != 2 or s_shape[1] != s_shape[2] or s_shape[1] < 1:
        raise WireError("shape mismatch", f"slopes {s_shape} not (2, N, N)")
    slopes = map_array(bufs[2], s_code, s_shape, "residual_slopes")
    commands = map_array(bufs[3], c_code, c_shape, "commands")
    return AOWireFrame(telescope, telescope_id, counter, timestamp_ns, slopes, commands, version)


class AOFrameDecoder:
    """`decode_ao_frame` for one stream, remembering the layout of the last valid message.

    A telescope's topic, telescope id, array count, dtypes and shapes do not change from
    frame to frame; only the counter and the timestamp do. Once a message has passed every
    check of `decode_ao_frame`, a later message whose topic and header bytes other than
    counter and timestamp are identical to it would pass the same checks, so only what can
    still differ is checked: the number of frames, the counter's sign and the two buffer
    lengths. Anything else - or any of those failing - goes through `decode_ao_frame`,
    which gives the reason, so the result and the `WireError` are always exactly
    `decode_ao_frame`'s.

    Not thread-safe: one decoder per receive loop (the RTC client gives each telescope's
    `drivers.wire.ledger.MessageLedger` one).
    """

    __slots__ = ("_topic", "_head", "_tail", "_header_len", "_name", "_telescope_id", "_arrays")

    def __init__(self) -> None:
        self._topic: bytes | None = None  # None: nothing validated yet, every message takes the full path

    def decode(self, parts: Sequence[Any]) -> AOWireFrame:
        """Decode one AO telemetry message, as `decode_ao_frame`.

        Parameters
        ----------
        parts : sequence of bytes-like or zmq.Frame
            The received multipart message.

        Returns
        -------
        AOWireFrame
            With array views on ``parts``' buffers (no copy).

        Raises
        ------
        WireError
            On any malformed input, with its ``reason``; never any other exception.
        """
        if self._topic is not None and type(parts) in (list, tuple) and len(parts) == _AO_PARTS:
            try:
                frame = self._decode_known(parts)
            except Exception:  # whatever the shortcut trips on, the full decoder names it
                frame = None
            if frame is not None:
                return frame
        frame = decode_ao_frame(parts)
        self._remember(parts)
        return frame

    def _decode_known(self, parts: Sequence[Any]) -> AOWireFrame | None:
        """The frame if ``parts`` has the remembered layout and valid lengths, else None."""
        topic, header, slopes, commands = parts
        # Only parts whose len() is their byte count and whose buffer is those bytes, as
        # `_as_buffer` would see them; any other type takes the full path.
        flat = FLAT_TYPES
        if type(topic) not in flat or type(header) not in flat or type(slopes) not in flat or type(commands) not in flat:
            return None
        if part_bytes(topic) != self._topic:
            return None
        raw = part_bytes(header)
        if len(raw) != self._header_len or raw[:_COUNTER_AT] != self._head or raw[_COUNTER_AT + 16:] != self._tail:
            return None
        counter, timestamp_ns = _COUNTER_TIME.unpack_from(raw, _COUNTER_AT)
        (s_dtype, s_count, s_shape, s_bytes), (c_dtype, c_count, c_shape, c_bytes) = self._arrays
        if counter < 0 or len(slopes) != s_bytes or len(commands) != c_bytes:
            return None
        return AOWireFrame(
            self._name, self._telescope_id, counter, timestamp_ns,
            np.frombuffer(slopes, dtype=s_dtype, count=s_count).reshape(s_shape),
            np.frombuffer(commands, dtype=c_dtype, count=c_count).reshape(c_shape),
            VERSION,
        )

    def _remember(self, parts: Sequence[Any]) -> None:
        """Keep the layout of a message that `decode_ao_frame` has just accepted."""
        bufs = [as_buffer(p) for p in parts]
        raw = bufs[1].tobytes()
        (s_desc, c_desc), _ = read_descriptors(memoryview(raw), _AO_FIXED.size, 2)
        arrays = []
        for code, shape in (s_desc, c_desc):
            dtype = DTYPE_CODES[code]
            count = int(np.prod(shape, dtype=np.int64))
            arrays.append((dtype, count, shape, count * dtype.itemsize))
        self._head, self._tail, self._header_len = raw[:_COUNTER_AT], raw[_COUNTER_AT + 16:], len(raw)
        self._name = _telescope_name(bufs[0], b"ao/")
        (self._telescope_id,) = struct.unpack_from("<H", raw, 6)
        self._arrays = tuple(arrays)
        self._topic = bufs[0].tobytes()


# ---------------------------------------------------------------------------- static data


def encode_static_request(telescope: str) -> bytes:
    """The static-data request ``b"static <telescope>"``."""
    return b"static " + telescope.encode("ascii")


def decode_static_request(request: Any) -> str:
    """Telescope name from a static-data request.

    Raises
    ------
    WireError
        ``"bad request"`` unless the request is ``b"static <printable ASCII name>"``.
    """
    try:
        raw = bytes(as_buffer(request))
    except WireError:
        raise WireError("bad request", "not bytes") from None
    if not raw.startswith(b"static ") or len(raw) == 7 or not all(0x21 <= b <= 0x7E for b in raw[7:]):
        raise WireError("bad request", repr(raw[:40]))
    return raw[7:].decode("ascii")


def encode_static_reply(static: StaticData) -> list[bytes | memoryview]:
    """Encode the static-data reply (docs/protocol.md section 2).

    Parameters
    ----------
    static : StaticData
        The loop's static data.

    Returns
    -------
    list of bytes or memoryview
        ``[header, mask (uint8, N x N), interaction matrix (float64, 2V x A)]``.

    Raises
    ------
    ValueError
        If the interaction matrix rows are not twice the number of valid subapertures.
    """
    mask = np.ascontiguousarray(np.asarray(static.subap_mask, dtype=bool).astype(np.uint8))
    im = np.ascontiguousarray(static.interaction_matrix, dtype="<f8")
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1] or im.ndim != 2:
        raise ValueError(f"mask {mask.shape} must be (N, N) and IM {im.shape} 2-D")
    if im.shape[0] != 2 * int(mask.sum()):
        raise ValueError(f"IM has {im.shape[0]} rows for {int(mask.sum())} valid subapertures")
    units = static.slope_units.encode("utf-8")
    if len(units) > 255:
        raise ValueError("slope_units longer than 255 bytes")
    header = (
        _STATIC_FIXED.pack(
            STATIC_MAGIC, VERSION, int(static.telescope_id), int(static.loop_delay_frames),
            float(static.subap_pitch_m), float(static.frame_rate_hz), 2, len(units),
        )
        + descriptor(3, mask.shape)
        + descriptor(2, im.shape)
        + units
    )
    return [header, byte_view(mask), byte_view(im)]


def encode_error_reply(reason: str) -> list[bytes]:
    """A one-frame error reply ``b"PRXE" + uint16 version + UTF-8 reason``."""
    return [ERROR_MAGIC + _VERSION_AT.pack(VERSION) + reason.encode("utf-8")]


@decoder_safety_net
def decode_static_reply(parts: Sequence[Any]) -> StaticData:
    """Decode the static-data reply.

    Raises
    ------
    WireError
        On any malformed reply; an error reply raises with reason ``"error reply"`` and
        the server's reason as detail. Never any other exception.
    """
    require_parts(parts)
    bufs = [as_buffer(p) for p in parts]
    if not bufs:
        raise WireError("missing frames", "empty reply")
    header = bufs[0]
    if bytes(header[:4]) == ERROR_MAGIC:
        check_version(header, ERROR_MAGIC)
        raise WireError("error reply", bytes(header[6:]).decode("utf-8", "replace"))
    check_version(header, STATIC_MAGIC)
    if len(bufs) < _STATIC_PARTS:
        raise WireError("missing frames", f"{len(bufs)} of {_STATIC_PARTS}")
    if len(bufs) > _STATIC_PARTS:
        raise WireError("extra frames", f"{len(bufs)} of {_STATIC_PARTS}")
    if len(header) < _STATIC_FIXED.size:
        raise WireError("truncated", f"header {len(header)} bytes < {_STATIC_FIXED.size}")
    _, _, tel_id, delay, pitch, rate, n_arrays, units_len = _STATIC_FIXED.unpack_from(header, 0)
    if n_arrays != 2:
        raise WireError("bad header", f"n_arrays {n_arrays} != 2")
    (m_desc, i_desc), end = read_descriptors(header, _STATIC_FIXED.size, 2)
    if len(header) < end + units_len:
        raise WireError("truncated", "slope units string")
    if len(header) != end + units_len:
        raise WireError("bad header", "trailing header bytes")
    try:
        units = bytes(header[end:]).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("bad header", "slope units not UTF-8") from None
    (m_code, m_shape), (i_code, i_shape) = m_desc, i_desc
    if m_code != 3 or i_code != 2:
        raise WireError("dtype", f"dtype codes {m_code}, {i_code} != 3, 2")
    if len(m_shape) != 2 or m_shape[0] != m_shape[1] or len(i_shape) != 2:
        raise WireError("shape mismatch", f"mask {m_shape}, IM {i_shape}")
    mask = map_array(bufs[1], 3, m_shape, "subap_mask")
    im = map_array(bufs[2], 2, i_shape, "interaction_matrix")
    if mask.size and int(mask.max()) > 1:
        raise WireError("bad value", "mask values not in {0, 1}")
    if i_shape[0] != 2 * int(mask.sum()):
        raise WireError("shape mismatch", f"IM rows {i_shape[0]} != 2 x {int(mask.sum())} valid")
    return StaticData(tel_id, mask.astype(bool), im, pitch, rate, delay, units)
