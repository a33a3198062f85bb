"""Checks of dataset.Windows.mirror (train.py --mirror). Run from the repository root:

    models/python/.venv/bin/python models/python/test_dataset.py

Exits non-zero with the failed check's message.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

import blind_model as bm
import dataset


def windows(n: int, seed: int) -> tuple[dataset.Windows, np.ndarray]:
    rng = np.random.default_rng(seed)
    fc = rng.normal(0.0, 0.02, (n, bm.STEPS)).astype(np.float32)
    fc[:5] = 0.0  # straight driving: a bin edge
    fc[5, 3] = np.float32(bm.curvature_bin_edges()[100])
    w = dataset.Windows(
        "check",
        torch.rand(n, bm.HISTORY_LEN),
        torch.randn(n, bm.HISTORY_LEN) * 0.01,
        torch.randint(0, bm.N_INDICATOR, (n, bm.HISTORY_LEN)),
        torch.randint(0, bm.N_VEHICLE_TYPES, (n,)),
        torch.randn(n, bm.STEPS, 2),
        torch.randint(0, bm.N_SPEED_BINS, (n, bm.STEPS)),
        torch.from_numpy(bm.curvature_to_bin(fc)),
        torch.from_numpy(bm.curvature_to_bin(-fc)),
    )
    return w, fc


def main() -> int:
    w, fc = windows(64, 0)
    rows = torch.arange(64) % 3 != 0
    m = w.mirror(rows)
    twice = m.mirror(rows)
    for f in dataset.ARRAYS:
        assert torch.equal(getattr(twice, f), getattr(w, f)), f"mirroring twice changed {f}"
    keep = ~rows
    for f in dataset.ARRAYS:
        assert torch.equal(getattr(m, f)[keep], getattr(w, f)[keep]), f"rows not mirrored changed {f}"
    assert torch.equal(m.curvature[rows], -w.curvature[rows]), "curvature not negated"
    assert torch.equal(m.future[rows][..., 0], w.future[rows][..., 0]), "longitudinal coordinate changed"
    assert torch.equal(m.future[rows][..., 1], -w.future[rows][..., 1]), "lateral coordinate not negated"
    assert torch.equal(m.speed, w.speed) and torch.equal(m.speed_bin, w.speed_bin), "speed changed"
    assert torch.equal(m.vehicle_type, w.vehicle_type), "vehicle type changed"
    swap = torch.tensor([0, 2, 1])
    assert torch.equal(m.indicator[rows], swap[w.indicator[rows]]), "indicators not swapped left/right"
    want = torch.from_numpy(bm.curvature_to_bin(-fc))
    assert torch.equal(m.curvature_bin[rows], want[rows]), "curvature bins are not those of the negated curvature"
    # 255 - bin would put straight driving (curvature 0, an edge) one bin off
    assert not torch.equal(want[:5], bm.N_CURV_BINS - 1 - w.curvature_bin[:5]), "the edge case is not exercised"
    print("test_dataset: mirror ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
