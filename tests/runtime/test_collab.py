"""The sender's byte budget: the highest-quality cells first, the blob within the budget."""

import numpy as np

from mcop_edge.runtime import codec
from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.collab import apply_budget


def test_budget_keeps_the_best_cells_and_fits():
    rng = np.random.default_rng(2)
    cells = rng.random((32, 32)) < 0.4
    quality = rng.random((32, 32))
    n = int(cells.sum())
    assert np.array_equal(apply_budget(cells, quality, 8, None), cells)
    assert np.array_equal(apply_budget(cells, quality, 8, blob_bytes(n, 8, 1024)), cells)  # fits already
    for budget in (600, 2000, 5000):
        kept = apply_budget(cells, quality, 8, budget)
        k = int(kept.sum())
        assert kept[~cells].sum() == 0 and blob_bytes(k, 8, 1024) <= budget < blob_bytes(k + 1, 8, 1024)
        assert quality[kept].min() >= quality[cells & ~kept].max()  # nothing better was left out
        blob = codec.encode_blob(np.ones((8, 32, 32), np.float32), kept, 1, 2, 0)
        assert len(blob) <= budget
    assert not apply_budget(cells, quality, 8, 40).any()  # room for an empty blob only
