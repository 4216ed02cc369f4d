"""The codec against docs/PROTOCOL.md: messages built field by field with `struct.pack` from the
byte tables (never with the codec), compared byte for byte with what the encoder writes, and one
malformed message per decoding rule."""

import struct
import zlib

import numpy as np
import pytest

from mcop_edge.runtime import codec
from mcop_edge.runtime.codec import CodecError

FINGERPRINT = bytes(range(16))


def crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def blob_header(dtype=0, encoding=0, sender=3, receiver=7, time_us=123_456_789, Y=2, X=4, C=2, n=3,
                res0=0, res1=0, version=1, magic=b"MBEV") -> bytes:
    """PROTOCOL.md, MBEV: magic 4s, version u8, dtype u8, encoding u8, reserved u8, sender u16,
    receiver u16, time u64, Y u16, X u16, C u16, reserved u16, n u32."""
    return (magic + struct.pack("<BBBB", version, dtype, encoding, res0) + struct.pack("<HH", sender, receiver)
            + struct.pack("<Q", time_us) + struct.pack("<HHHH", Y, X, C, res1) + struct.pack("<I", n))


# A 2 × 4 grid, 2 channels, cells 0, 5 and 6 sent: bitmap bit i % 8 of byte i // 8, LSB first.
CELLS = np.zeros((2, 4), dtype=bool)
CELLS.flat[[0, 5, 6]] = True
FEATURES = np.zeros((2, 2, 4), dtype=np.float32)  # [C, Y, X]
FEATURES[:, 0, 0] = [1.0, -2.0]  # cell 0
FEATURES[:, 1, 1] = [0.5, 3.0]  # cell 5 = (y 1, x 1)
FEATURES[:, 1, 2] = [-0.25, 8.0]  # cell 6
VALUES_CELL_MAJOR = [1.0, -2.0, 0.5, 3.0, -0.25, 8.0]


def golden_fp16_bitmap() -> bytes:
    bitmap = bytes([0b0110_0001])  # bits 0, 5, 6
    values = struct.pack("<6e", *VALUES_CELL_MAJOR)
    return crc(blob_header() + bitmap + values)


def test_fp16_bitmap_blob_is_the_documented_bytes():
    golden = golden_fp16_bitmap()
    assert codec.encode_blob(FEATURES, CELLS, 3, 7, 123_456_789, "fp16") == golden
    blob = codec.decode_blob(golden)
    assert (blob.sender, blob.receiver, blob.time_us, blob.dtype) == (3, 7, 123_456_789, "fp16")
    assert np.array_equal(blob.cells, CELLS)
    assert np.array_equal(blob.dense(), FEATURES)


def test_indices_blob_is_the_documented_bytes():
    # 8 × 8 = 64 cells: a bitmap is 8 bytes, one index 4, so the indices win
    cells = np.zeros((8, 8), dtype=bool)
    cells[2, 5] = True  # index 2·8 + 5 = 21
    feats = np.zeros((2, 8, 8), dtype=np.float32)
    feats[:, 2, 5] = [1.5, -4.0]
    golden = crc(blob_header(encoding=1, Y=8, X=8, n=1) + struct.pack("<I", 21) + struct.pack("<2e", 1.5, -4.0))
    assert codec.encode_blob(feats, cells, 3, 7, 123_456_789) == golden
    assert np.array_equal(codec.decode_blob(golden).dense(), feats)


def test_bitmap_wins_a_tie():
    # 32 cells: the bitmap is 4 bytes, one index is 4 bytes: the bitmap is written
    cells = np.zeros((4, 8), dtype=bool)
    cells[0, 1] = True
    data = codec.encode_blob(np.ones((1, 4, 8), np.float32), cells, 1, 2, 0)
    assert data[6] == 0 and data[32:36] == bytes([0b10, 0, 0, 0])


def test_int8_blob_is_the_documented_bytes():
    feats = np.zeros((2, 2, 4), dtype=np.float32)
    feats[:, 0, 0] = [1.27, 0.0]
    feats[:, 1, 1] = [-0.5, 0.0]
    cells = np.zeros((2, 4), dtype=bool)
    cells.flat[[0, 5]] = True
    scale0 = np.float32(1.27) / np.float32(127.0)  # max |v| / 127 per channel; 0 for an all-zero channel
    q = [127, 0, -50, 0]  # cell-major: cell 0 (c0, c1), cell 5 (c0, c1)
    golden = crc(blob_header(dtype=1, n=2) + struct.pack("<2f", scale0, 0.0) + bytes([0b0010_0001])
                 + struct.pack("<4b", *q))
    assert codec.encode_blob(feats, cells, 3, 7, 123_456_789, "int8") == golden
    blob = codec.decode_blob(golden)
    assert blob.dtype == "int8"
    assert np.allclose(blob.dense(), feats, atol=scale0 / 2)


def golden_request(budget=1500, yaw=-2.5, flags=None) -> bytes:
    req = np.zeros((2, 4), dtype=bool)
    req.flat[[1, 2, 7]] = True
    flags = (1 if budget else 0) if flags is None else flags
    body = (b"MREQ" + struct.pack("<BBH", 1, flags, 9) + struct.pack("<Q", 42_000_000)
            + struct.pack("<4d", 10.5, -20.25, 61.0, yaw) + FINGERPRINT + struct.pack("<HHI", 2, 4, budget or 0)
            + bytes([0b1000_0110]))
    return crc(body)


@pytest.mark.parametrize("budget", [1500, None])
def test_request_is_the_documented_bytes(budget):
    req = np.zeros((2, 4), dtype=bool)
    req.flat[[1, 2, 7]] = True
    golden = golden_request(budget)
    assert codec.encode_request(9, 42_000_000, (10.5, -20.25, 61.0), -2.5, FINGERPRINT, req, budget) == golden
    r = codec.decode_request(golden)
    assert (r.ego, r.time_us, r.position, r.yaw, r.fingerprint, r.budget) == \
        (9, 42_000_000, (10.5, -20.25, 61.0), -2.5, FINGERPRINT, budget)
    assert np.array_equal(r.request, req)


def patched(data: bytes, offset: int, fmt: str, *values) -> bytes:
    """`data` with the field at `offset` rewritten and the CRC recomputed."""
    body = bytearray(data[:-4])
    struct.pack_into(fmt, body, offset, *values)
    return crc(bytes(body))


GOLDEN = golden_fp16_bitmap()
INT8 = crc(blob_header(dtype=1, n=3) + struct.pack("<2f", 0.01, 0.02) + bytes([0b0110_0001]) + bytes(6))
INDICES = crc(blob_header(encoding=1, n=2) + struct.pack("<2I", 1, 6) + struct.pack("<4e", 1, 2, 3, 4))

BLOB_RULES = {
    "1 too short": (GOLDEN[:30], "shorter than its header"),
    "2 magic": (patched(GOLDEN, 0, "4s", b"XBEV"), "not an MBEV"),
    "3 version": (patched(GOLDEN, 4, "B", 2), "version 2"),
    "4 dtype": (patched(GOLDEN, 5, "B", 2), "bad header fields"),
    "4 encoding": (patched(GOLDEN, 6, "B", 2), "bad header fields"),
    "4 reserved byte": (patched(GOLDEN, 7, "B", 1), "bad header fields"),
    "4 reserved u16": (patched(GOLDEN, 26, "<H", 1), "bad header fields"),
    "5 zero rows": (patched(GOLDEN, 20, "<H", 0), "out of bounds"),
    "5 channels": (patched(GOLDEN, 24, "<H", 4097), "out of bounds"),
    "7 cells past the grid": (patched(GOLDEN, 28, "<I", 9), "exceeds the grid"),
    "8 one byte more": (crc(GOLDEN[:-4] + b"\x00"), "its header describes"),
    "8 one value less": (crc(GOLDEN[:-6]), "its header describes"),
    "9 CRC": (GOLDEN[:-1] + bytes([GOLDEN[-1] ^ 1]), "CRC32 mismatch"),
    "10 fp16 NaN": (patched(GOLDEN, 33, "<e", float("nan")), "NaN or infinity"),
    "10 fp16 infinity": (patched(GOLDEN, 35, "<e", float("inf")), "NaN or infinity"),
    "10 int8 scale NaN": (patched(INT8, 32, "<f", float("nan")), "int8 scales"),
    "10 int8 scale negative": (patched(INT8, 32, "<f", -0.01), "int8 scales"),
    "10 int8 scale too large": (patched(INT8, 36, "<f", 516.0), "int8 scales"),
    "11 bitmap population": (patched(GOLDEN, 32, "B", 0b0110_0011), "bitmap has 4 cells set"),
    "11 duplicate indices": (patched(INDICES, 32, "<2I", 6, 6), "strictly increasing"),
    "11 decreasing indices": (patched(INDICES, 32, "<2I", 6, 1), "strictly increasing"),
    "11 index past the grid": (patched(INDICES, 32, "<2I", 1, 8), "inside the grid"),
    # a 2 × 3 grid: 6 cells in one bitmap byte; bit 7 set (past the grid) with the population right
    "11 bitmap bits past the grid": (crc(blob_header(Y=2, X=3, C=1, n=2) + bytes([0b1000_0001])
                                         + struct.pack("<2e", 1, 2)), "beyond the grid"),
}


def test_blob_bounds_given_by_the_caller():
    with pytest.raises(CodecError, match="out of bounds"):  # rule 5: the receiver's bound on Y·X
        codec.decode_blob(GOLDEN, max_cells=7)
    with pytest.raises(CodecError, match="this model's is 2×4×2"):  # rule 6
        codec.decode_blob(GOLDEN, expect=(2, 4, 2))
    codec.decode_blob(GOLDEN, max_cells=8, expect=(2, 2, 4))  # (C, Y, X): the blob's own grid


REQUEST = golden_request()
REQUEST_RULES = {
    "short": (REQUEST[:40], "shorter than its header"),
    "magic": (patched(REQUEST, 0, "4s", b"MBEV"), "not an MREQ"),
    "version": (patched(REQUEST, 4, "B", 0), "version 0"),
    "unknown flag": (patched(REQUEST, 5, "B", 3), "bad flags"),
    "flag without budget": (patched(REQUEST, 68, "<I", 0), "bad flags"),
    "budget without flag": (golden_request(budget=100, flags=0), "bad flags"),
    "zero grid": (patched(REQUEST, 64, "<H", 0), "out of bounds"),
    "length": (crc(REQUEST[:-4] + b"\x00"), "its header describes"),
    "CRC": (REQUEST[:-4] + b"\x00\x00\x00\x00", "CRC32 mismatch"),
    "NaN pose": (patched(REQUEST, 40, "<d", float("nan")), "NaN or infinity"),
    "bits past the grid": (crc(b"MREQ" + struct.pack("<BBH", 1, 0, 9) + struct.pack("<Q", 1)
                               + struct.pack("<4d", 0, 0, 50, 0) + FINGERPRINT + struct.pack("<HHI", 2, 3, 0)
                               + bytes([0b0100_0001])), "beyond the grid"),  # 6 cells; bit 6 set
}
# every decoding rule, each a malformed message and the error it must give
RULES = {**{f"blob {k}": (codec.decode_blob, *v) for k, v in BLOB_RULES.items()},
         **{f"request {k}": (codec.decode_request, *v) for k, v in REQUEST_RULES.items()}}


@pytest.mark.parametrize("rule", RULES)
def test_each_decoding_rule(rule):
    decode, data, message = RULES[rule]
    with pytest.raises(CodecError, match=message):
        decode(data)
