"""The MBEV blob and MREQ request: round trips, sizes equal to the CV formula, strict decoding."""

import struct
import zlib

import numpy as np
import pytest

from mcop_edge.runtime import codec
from mcop_edge.runtime.blob_size import VALUE_DTYPES, blob_bytes

FP = "ab" * 32  # a model fingerprint (sha256 hex)


def features_and_cells(share: float, C=8, Y=32, X=32, seed=0):
    rng = np.random.default_rng(seed)
    cells = rng.random((Y, X)) < share
    feats = (rng.standard_normal((C, Y, X)) * 3).astype(np.float32) * cells[None]
    return feats, cells


@pytest.mark.parametrize("dtype", VALUE_DTYPES)
@pytest.mark.parametrize("share", [0.0, 0.01, 0.5, 1.0])  # 1 % → sorted indices, 50 % → bitmap
def test_round_trip_and_size(dtype, share):
    feats, cells = features_and_cells(share)
    blob = codec.encode_blob(feats, cells, sender=2, receiver=1, time_us=1_700_000_000_123_456, dtype=dtype)
    n = int(cells.sum())
    assert len(blob) == blob_bytes(n, 8, 32 * 32, dtype)
    assert blob[6] == (codec.BITMAP if 128 <= 4 * n else codec.INDICES)
    b = codec.decode_blob(blob, expect=(8, 32, 32))
    assert (b.sender, b.receiver, b.time_us, b.dtype) == (2, 1, 1_700_000_000_123_456, dtype)
    assert np.array_equal(b.cells, cells) and b.values.shape == (n, 8)
    tol = np.abs(feats).max(initial=0) / 127 / 2 + 1e-6 if dtype == "int8" else 2e-3 * np.abs(feats).max(initial=1)
    assert np.abs(b.dense() - feats).max(initial=0) <= tol


def corrupt(blob: bytes, offset: int, value: bytes, fix_crc: bool = True) -> bytes:
    body = blob[:offset] + value + blob[offset + len(value):-4]
    return body + (struct.pack("<I", zlib.crc32(body)) if fix_crc else blob[-4:])


def test_strict_decoding():
    feats, cells = features_and_cells(0.3)
    blob = codec.encode_blob(feats, cells, 1, 2, 5)
    first_free = int(np.flatnonzero(~cells.reshape(-1))[0])  # a cell not sent: setting its bit breaks the count
    cases = {
        "shorter than its header": blob[:20],
        "its header describes": blob[:-1],  # truncated
        "CRC32 mismatch": blob[:100] + bytes([blob[100] ^ 1]) + blob[101:],
        "not an MBEV blob": corrupt(blob, 0, b"XBEV"),
        "version 9": corrupt(blob, 4, b"\x09"),
        "bad header fields": corrupt(blob, 5, b"\x07"),
        "out of bounds": corrupt(blob, 20, struct.pack("<HH", 65535, 65535)),  # absurd grid, before allocating
        "exceeds the grid": corrupt(blob, 28, struct.pack("<I", 5000)),
        "bitmap has": corrupt(blob, 32 + first_free // 8, bytes([blob[32 + first_free // 8] | 1 << first_free % 8])),
    }
    for message, bad in cases.items():
        with pytest.raises(codec.CodecError, match=message):
            codec.decode_blob(bad)
    with pytest.raises(codec.CodecError, match="this model's is 5×32×32"):
        codec.decode_blob(blob, expect=(5, 32, 32))
    with pytest.raises(codec.CodecError, match="out of bounds"):
        codec.decode_blob(blob, max_cells=100)
    sparse = codec.encode_blob(*features_and_cells(0.01), 1, 2, 5)  # index coding
    assert sparse[6] == codec.INDICES and struct.unpack_from("<I", sparse, 28)[0] >= 2
    with pytest.raises(codec.CodecError, match="strictly increasing"):
        codec.decode_blob(corrupt(sparse, 32, struct.pack("<II", 7, 3)))  # indices out of order


def test_encoder_refuses_bad_arguments():
    feats, cells = features_and_cells(0.3)
    with pytest.raises(ValueError, match="disagree"):
        codec.encode_blob(feats[:, :16], cells, 1, 2, 0)
    with pytest.raises(ValueError, match="finite"):
        codec.encode_blob(np.where(cells, np.nan, 0.0)[None].astype(np.float32), cells, 1, 2, 0)
    with pytest.raises(ValueError, match="within ±65504"):
        codec.encode_blob(np.where(cells, 7e4, 0.0)[None].astype(np.float32), cells, 1, 2, 0)
    with pytest.raises(ValueError, match="UAV ids"):
        codec.encode_blob(feats, cells, 70000, 2, 0)
    with pytest.raises(ValueError, match="dtype"):
        codec.encode_blob(feats, cells, 1, 2, 0, dtype="bf16")


@pytest.mark.parametrize("budget", [None, 4000])
def test_request_round_trip(budget):
    req = np.random.default_rng(1).random((32, 32)) < 0.7
    data = codec.encode_request(3, 123456789, (10.5, -4.0, 55.0), 0.75, FP, req, budget)
    assert len(data) == 72 + 128 + 4
    r = codec.decode_request(data)
    assert (r.ego, r.time_us, r.position, r.yaw, r.budget) == (3, 123456789, (10.5, -4.0, 55.0), 0.75, budget)
    assert r.fingerprint == bytes.fromhex(FP)[:16] and np.array_equal(r.request, req)
    with pytest.raises(codec.CodecError, match="CRC32"):
        codec.decode_request(data[:-5] + bytes([data[-5] ^ 4]) + data[-4:])
    with pytest.raises(codec.CodecError, match="header describes"):
        codec.decode_request(data + b"\0")
    with pytest.raises(codec.CodecError, match="not an MREQ"):
        codec.decode_request(codec.encode_blob(*features_and_cells(0.3), 1, 2, 0))
    absurd = data[:64] + struct.pack("<HH", 65535, 65535) + data[68:-4]  # grid Y, X sit at bytes 64..67
    with pytest.raises(codec.CodecError, match="out of bounds"):
        codec.decode_request(absurd + struct.pack("<I", zlib.crc32(absurd)))
