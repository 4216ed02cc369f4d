"""The wire format of collaboration (docs/ARCHITECTURE.md §5, specified byte by byte in docs/PROTOCOL.md):
the MBEV blob a peer sends (its selected BEV cells in the receiver's grid) and the MREQ request
message an ego sends to ask for them. Little-endian throughout; CRC32 (zlib) of everything before it.

Decoding is strict: every length is checked against the header before anything is allocated, the
header's grid against the caller's bound, and any inconsistency raises `CodecError` naming it.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from .blob_size import CRC_BYTES, HEADER_BYTES, VALUE_BYTES, VALUE_DTYPES, blob_bytes

BLOB_MAGIC = b"MBEV"
REQUEST_MAGIC = b"MREQ"
VERSION = 1
DTYPE_CODES = {dtype: code for code, dtype in enumerate(VALUE_DTYPES)}  # fp16 0, int8 1
BITMAP, INDICES = 0, 1
MAX_GRID_CELLS = 1 << 20  # default bound on Y·X a decoder accepts (the paper preset has 250² = 62,500)
MAX_CHANNELS = 4096
FINGERPRINT_BYTES = 16
MAX_VALUE = 65504.0  # |value| of any blob, fp16 or int8: the fp16 range (the features are far smaller)

_BLOB_HEADER = struct.Struct("<4sBBBBHHQHHHHI")  # 32 bytes, see docs/PROTOCOL.md
_REQUEST_HEADER = struct.Struct("<4sBBHQ4d16sHHI")  # 72 bytes
assert _BLOB_HEADER.size == HEADER_BYTES and _REQUEST_HEADER.size == 72


class CodecError(ValueError):
    """A message that is malformed, truncated, corrupted, or does not fit what the receiver expects."""


@dataclass(frozen=True)
class Blob:
    """A decoded MBEV blob: `values` [cells, C] float32 for the True cells of `cells` [Y, X] in
    row-major order (index y·X + x)."""

    sender: int
    receiver: int
    time_us: int
    cells: np.ndarray  # bool [Y, X]
    values: np.ndarray  # float32 [n, C]
    dtype: str  # fp16 | int8

    @property
    def channels(self) -> int:
        return self.values.shape[1]

    def dense(self) -> np.ndarray:
        """Features [C, Y, X], zero outside the sent cells."""
        Y, X = self.cells.shape
        out = np.zeros((self.channels, Y * X), dtype=np.float32)
        out[:, np.flatnonzero(self.cells)] = self.values.T
        return out.reshape(self.channels, Y, X)


@dataclass(frozen=True)
class Request:
    """A decoded MREQ message: who asks, for which frame, from where, with which model, for which cells."""

    ego: int
    time_us: int
    position: tuple[float, float, float]  # ego UAV in the world frame (ENU m)
    yaw: float  # heading of the ego grid's x axis (rad, counter-clockwise from east)
    fingerprint: bytes  # first 16 bytes of the model fingerprint
    request: np.ndarray  # bool [Y, X]
    budget: int | None  # byte budget for the answering blob


# ---- MBEV blob --------------------------------------------------------------------------------
def encode_blob(features: np.ndarray, cells: np.ndarray, sender: int, receiver: int, time_us: int,
                dtype: str = "fp16") -> bytes:
    """features [C, Y, X] (only the `cells` bool [Y, X] are sent) → MBEV bytes."""
    if dtype not in DTYPE_CODES:
        raise ValueError(f"unknown value dtype {dtype!r}; choose one of {VALUE_DTYPES}")
    cells = np.asarray(cells, dtype=bool)
    if features.ndim != 3 or features.shape[1:] != cells.shape:
        raise ValueError(f"features [C, Y, X] and cells [Y, X] disagree: {list(features.shape)} vs {list(cells.shape)}")
    C, Y, X = features.shape
    _check_ids(sender, receiver)
    _check_time(time_us)
    if not (1 <= C <= MAX_CHANNELS and 1 <= Y < 65536 and 1 <= X < 65536):
        raise ValueError(f"grid {Y}×{X}×{C} does not fit the header")
    sent = features[:, cells]
    if not np.all(np.isfinite(sent)) or (sent.size and np.abs(sent).max() > MAX_VALUE):
        raise ValueError(f"features to send must be finite and within ±{MAX_VALUE:g}")
    index = np.flatnonzero(cells)  # ascending
    n = index.size
    bitmap_bytes = (Y * X + 7) // 8
    encoding = BITMAP if bitmap_bytes <= 4 * n else INDICES
    values = features.reshape(C, Y * X)[:, index].T.astype(np.float32)  # [n, C]
    parts = [_BLOB_HEADER.pack(BLOB_MAGIC, VERSION, DTYPE_CODES[dtype], encoding, 0, sender, receiver, time_us, Y, X,
                               C, 0, n)]
    if dtype == "int8":
        scale = (np.abs(values).max(0) / 127.0 if n else np.zeros(C)).astype(np.float32)  # [C]
        safe = np.where(scale > 0, scale, 1.0)
        q = np.clip(np.rint(values / safe), -127, 127).astype(np.int8)
        parts += [scale.astype("<f4").tobytes()]
    parts.append(np.packbits(cells.reshape(-1), bitorder="little").tobytes() if encoding == BITMAP
                 else index.astype("<u4").tobytes())
    parts.append(q.tobytes() if dtype == "int8" else values.astype("<f2").tobytes())
    body = b"".join(parts)
    out = body + struct.pack("<I", zlib.crc32(body))
    assert len(out) == blob_bytes(n, C, Y * X, dtype)
    return out


def decode_blob(data: bytes, max_cells: int = MAX_GRID_CELLS, expect: tuple[int, int, int] | None = None) -> Blob:
    """MBEV bytes → Blob. `expect` (C, Y, X) rejects a blob for another grid; `max_cells` bounds
    Y·X before anything is allocated."""
    data = bytes(data)
    _, _, dcode, encoding, res0, sender, receiver, time_us, Y, X, C, res1, n = _open(data, _BLOB_HEADER, BLOB_MAGIC,
                                                                                      "blob")
    dtype = {v: k for k, v in DTYPE_CODES.items()}.get(dcode)
    if dtype is None or encoding not in (BITMAP, INDICES) or res0 or res1:
        raise CodecError(f"bad header fields: dtype {dcode}, cell encoding {encoding}, reserved {res0}/{res1}")
    if Y < 1 or X < 1 or C < 1 or Y * X > max_cells or C > MAX_CHANNELS:
        raise CodecError(f"grid {Y}×{X} with {C} channels is out of bounds (≤ {max_cells} cells, ≤ {MAX_CHANNELS} "
                         "channels)")
    if expect is not None and (C, Y, X) != tuple(expect):
        raise CodecError(f"blob is for a {C}×{Y}×{X} BEV; this model's is {'×'.join(map(str, expect))}")
    if n > Y * X:
        raise CodecError(f"cell count {n} exceeds the grid's {Y * X} cells")
    cell_len = (Y * X + 7) // 8 if encoding == BITMAP else 4 * n
    want = HEADER_BYTES + (4 * C if dtype == "int8" else 0) + cell_len + n * C * VALUE_BYTES[dtype] + CRC_BYTES
    _check_length_and_crc(data, want, "blob")
    off = HEADER_BYTES
    scale = None
    if dtype == "int8":
        scale = np.frombuffer(data, "<f4", C, off).astype(np.float32)
        off += 4 * C
        if not np.all(np.isfinite(scale)) or np.any(scale < 0) or np.any(scale * 127.0 > MAX_VALUE):
            raise CodecError(f"int8 scales must be non-negative and keep values within ±{MAX_VALUE:g} "
                             f"(scale ≤ {MAX_VALUE / 127:.1f})")
    if encoding == BITMAP:
        cells = _bitmap(data, off, Y * X, "bitmap")
        if int(cells.sum()) != n:
            raise CodecError(f"bitmap has {int(cells.sum())} cells set; the header says {n}")
    else:
        index = np.frombuffer(data, "<u4", n, off).astype(np.int64)
        if n and (index[-1] >= Y * X or np.any(np.diff(index) <= 0)):
            raise CodecError("cell indices must be strictly increasing and inside the grid")
        cells = np.zeros(Y * X, dtype=bool)
        cells[index] = True
    off += cell_len
    if dtype == "int8":
        values = np.frombuffer(data, np.int8, n * C, off).reshape(n, C).astype(np.float32) * scale
    else:
        values = np.frombuffer(data, "<f2", n * C, off).reshape(n, C).astype(np.float32)
        if not np.all(np.isfinite(values)):
            raise CodecError("fp16 values contain NaN or infinity")
    return Blob(sender, receiver, time_us, cells.reshape(Y, X), values, dtype)


# ---- MREQ request -----------------------------------------------------------------------------
def encode_request(ego: int, time_us: int, position: tuple[float, float, float], yaw: float, fingerprint: str | bytes,
                   request: np.ndarray, budget: int | None = None) -> bytes:
    """The ego's request for the cells `request` bool [Y, X] of its grid at `time_us`."""
    _check_ids(ego, 0)
    _check_time(time_us)
    request = np.asarray(request, dtype=bool)
    Y, X = request.shape
    fp = bytes.fromhex(fingerprint) if isinstance(fingerprint, str) else bytes(fingerprint)
    if len(fp) < FINGERPRINT_BYTES:
        raise ValueError(f"fingerprint must have at least {FINGERPRINT_BYTES} bytes")
    if budget is not None and not 0 < budget < 2**32:
        raise ValueError(f"byte budget must be in 1..{2**32 - 1}, got {budget}")
    if not all(math.isfinite(v) for v in (*position, yaw)):
        raise ValueError("pose contains NaN or infinity")
    body = _REQUEST_HEADER.pack(REQUEST_MAGIC, VERSION, 1 if budget else 0, ego, time_us, *position, yaw,
                                fp[:FINGERPRINT_BYTES], Y, X, budget or 0)
    body += np.packbits(request.reshape(-1), bitorder="little").tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def decode_request(data: bytes, max_cells: int = MAX_GRID_CELLS) -> Request:
    data = bytes(data)
    size = _REQUEST_HEADER.size
    _, _, flags, ego, time_us, x, y, z, yaw, fp, Y, X, budget = _open(data, _REQUEST_HEADER, REQUEST_MAGIC, "request")
    if flags & ~1 or (flags & 1) != (budget > 0):
        raise CodecError(f"bad flags {flags:#x} for byte budget {budget}")
    if Y < 1 or X < 1 or Y * X > max_cells:
        raise CodecError(f"grid {Y}×{X} is out of bounds (≤ {max_cells} cells)")
    _check_length_and_crc(data, size + (Y * X + 7) // 8 + CRC_BYTES, "request")
    if not all(math.isfinite(v) for v in (x, y, z, yaw)):
        raise CodecError("pose contains NaN or infinity")
    request = _bitmap(data, size, Y * X, "request bitmap").reshape(Y, X)
    return Request(ego, time_us, (x, y, z), yaw, fp, request, budget if flags & 1 else None)


def _open(data: bytes, header: struct.Struct, magic: bytes, kind: str) -> tuple:
    """The header fields of a message, after checking its length, magic and version."""
    if len(data) < header.size + CRC_BYTES:
        raise CodecError(f"{kind} of {len(data)} bytes is shorter than its header and CRC ({header.size + CRC_BYTES})")
    fields = header.unpack_from(data)
    name = magic.decode()
    if fields[0] != magic:
        raise CodecError(f"not an {name} {kind} (magic {fields[0]!r})")
    if fields[1] != VERSION:
        raise CodecError(f"{name} version {fields[1]}; this decoder reads version {VERSION}")
    return fields


def _check_length_and_crc(data: bytes, want: int, kind: str) -> None:
    if len(data) != want:
        raise CodecError(f"{kind} is {len(data)} bytes; its header describes {want}")
    (crc,) = struct.unpack_from("<I", data, len(data) - CRC_BYTES)
    if zlib.crc32(data[:-CRC_BYTES]) != crc:
        raise CodecError(f"CRC32 mismatch: the {kind} is corrupted")


def _bitmap(data: bytes, offset: int, cells: int, kind: str) -> np.ndarray:
    """bool [cells] of a little-endian bitmap at `offset`; bits past the grid must be clear."""
    bits = np.unpackbits(np.frombuffer(data, np.uint8, (cells + 7) // 8, offset), bitorder="little")
    if bits[cells:].any():
        raise CodecError(f"{kind} has bits set beyond the grid")
    return bits[:cells].astype(bool)


def _check_ids(*ids: int) -> None:
    for i in ids:
        if not 0 <= i < 65536:
            raise ValueError(f"UAV ids must be in 0..65535, got {i}")


def _check_time(time_us: int) -> None:
    if not 0 <= time_us < 2**64:
        raise ValueError(f"frame time must be in 0..2^64-1 µs, got {time_us}")
