"""Training / validation windows from the `.npz` files of `blind data`.

One file is one dataset. Arrays (C order): speed f32 [N,12] m/s, curvature f32
[N,12] 1/m, indicator i64 [N,12], vehicle_type i64 [N], future f32 [N,10,2]
(ego frame, metres, 0.2 ... 2.0 s), future_speed f32 [N,10], future_curvature
f32 [N,10] (per-step arcs that integrate to `future`), group i64 [N],
behaviour i64 [N], name u8 [L] (the dataset's name).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import numpy as np
import torch

import blind_model as bm

FIELDS = ("speed", "curvature", "indicator", "vehicle_type", "future", "future_speed", "future_curvature")
# Windows' tensors, in field order
ARRAYS = ("speed", "curvature", "indicator", "vehicle_type", "future", "speed_bin", "curvature_bin", "curvature_bin_mirror")


@dataclass
class Windows:
    name: str
    speed: torch.Tensor  # f32 [N,12]
    curvature: torch.Tensor  # f32 [N,12]
    indicator: torch.Tensor  # i64 [N,12]
    vehicle_type: torch.Tensor  # i64 [N]
    future: torch.Tensor  # f32 [N,10,2]
    speed_bin: torch.Tensor  # i64 [N,10]
    curvature_bin: torch.Tensor  # i64 [N,10]
    # the bins of the negated future curvature: `mirror` needs them, and 255 - bin is not
    # always that bin (a curvature on a bin edge, 0 among them, belongs to the bin above it)
    curvature_bin_mirror: torch.Tensor  # i64 [N,10]

    def __len__(self) -> int:
        return int(self.speed.shape[0])

    def take(self, idx: torch.Tensor) -> "Windows":
        return Windows(
            self.name,
            *(getattr(self, f)[idx] for f in ARRAYS),
        )

    def mirror(self, rows: torch.Tensor) -> "Windows":
        """These windows with the rows where `rows` (bool [N]) is true mirrored left to right:
        curvature negated, left and right indicators swapped, the future's lateral coordinate
        negated, and the curvature bins those of the negated curvature."""
        r = rows.unsqueeze(1)
        swapped = torch.where(self.indicator == 1, 2, torch.where(self.indicator == 2, 1, self.indicator))
        future = self.future.clone()
        future[rows, :, 1] = -future[rows, :, 1]
        return Windows(
            self.name,
            self.speed,
            torch.where(r, -self.curvature, self.curvature),
            torch.where(r, swapped, self.indicator),
            self.vehicle_type,
            future,
            self.speed_bin,
            torch.where(r, self.curvature_bin_mirror, self.curvature_bin),
            torch.where(r, self.curvature_bin, self.curvature_bin_mirror),
        )


def expand_paths(paths: list[str]) -> list[str]:
    """Files as given; a directory stands for its *.npz files (sorted)."""
    out: list[str] = []
    for p in paths:
        if os.path.isdir(p):
            out += sorted(glob.glob(os.path.join(p, "*.npz")))
        else:
            out.append(p)
    return out


def load(path: str) -> Windows:
    with np.load(path) as z:
        missing = [f for f in FIELDS if f not in z.files]
        if missing:
            raise SystemExit(f"{path}: missing arrays {missing}")
        a = {f: np.ascontiguousarray(z[f]) for f in FIELDS}
        name = bytes(z["name"]).decode() if "name" in z.files else os.path.splitext(os.path.basename(path))[0]
    n = a["speed"].shape[0]
    assert a["speed"].shape == (n, bm.HISTORY_LEN) and a["future"].shape == (n, bm.STEPS, 2), path
    for f in ("speed", "curvature", "future", "future_speed", "future_curvature"):
        if not np.isfinite(a[f]).all():
            raise SystemExit(f"{path}: non-finite values in {f}")
    return Windows(
        name=name or os.path.basename(path),
        speed=torch.from_numpy(a["speed"].astype(np.float32)),
        curvature=torch.from_numpy(a["curvature"].astype(np.float32)),
        indicator=torch.from_numpy(a["indicator"].astype(np.int64)),
        vehicle_type=torch.from_numpy(a["vehicle_type"].astype(np.int64)),
        future=torch.from_numpy(a["future"].astype(np.float32)),
        speed_bin=torch.from_numpy(bm.speed_to_bin(a["future_speed"])),
        curvature_bin=torch.from_numpy(bm.curvature_to_bin(a["future_curvature"])),
        curvature_bin_mirror=torch.from_numpy(bm.curvature_to_bin(-a["future_curvature"])),
    )


def concat(parts: list[Windows], name: str) -> Windows:
    return Windows(
        name,
        *(torch.cat([getattr(p, f) for p in parts]) for f in ARRAYS),
    )
