"""Size on the wire of one MBEV blob (docs/ARCHITECTURE.md §5), the communication volume (CV) of a transmission.

Layout (little-endian; runtime/codec.py writes exactly these bytes and docs/PROTOCOL.md specifies
them): a 32-byte header — magic "MBEV" (4), version (1), value dtype (1), cell encoding
(1), reserved (1), sender id (2), receiver id (2), frame time µs (8), grid Y (2), grid X (2),
channels (2), reserved (2), cell count (4) — then, for int8 values, one float32 scale per channel;
then the cells, as a bitmap of Y·X bits or as sorted uint32 indices, whichever is smaller; then the
values (cells × channels, fp16 = 2 bytes or int8 = 1 byte); then a CRC32 (4).
"""

from __future__ import annotations

HEADER_BYTES = 32
CRC_BYTES = 4
VALUE_BYTES = {"fp16": 2, "int8": 1}  # bytes per value of each value type a blob may carry
VALUE_DTYPES = tuple(VALUE_BYTES)
EMPTY_BLOB_BYTES = HEADER_BYTES + CRC_BYTES  # an fp16 blob with no cells (int8 adds 4 bytes per channel)


def cell_bytes(cells: int, grid_cells: int) -> int:
    """Bytes of the cell list: min(bitmap, indices)."""
    return min((grid_cells + 7) // 8, 4 * cells)


def blob_bytes(cells: int, channels: int, grid_cells: int, dtype: str = "fp16") -> int:
    """Bytes of one blob carrying `cells` of `channels` values from a grid of `grid_cells` cells."""
    if dtype not in VALUE_BYTES:
        raise ValueError(f"unknown value dtype {dtype!r}; choose one of {sorted(VALUE_BYTES)}")
    if not 0 <= cells <= grid_cells:
        raise ValueError(f"cells must be in 0..{grid_cells}, got {cells}")
    scales = 4 * channels if dtype == "int8" else 0
    return HEADER_BYTES + scales + cell_bytes(cells, grid_cells) + cells * channels * VALUE_BYTES[dtype] + CRC_BYTES


def cells_within(budget: int, channels: int, grid_cells: int, dtype: str = "fp16") -> int:
    """The most cells one blob can carry in `budget` bytes (0 when even an empty blob is larger)."""
    lo, hi = 0, grid_cells  # sizes grow with the cell count: the largest k with blob_bytes(k) <= budget
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if blob_bytes(mid, channels, grid_cells, dtype) <= budget:
            lo = mid
        else:
            hi = mid - 1
    return lo
