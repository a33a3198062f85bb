"""How often a history like the AEB set's lane changes goes on into a lane change, in the
training windows and in the AEB set itself.

The AEB false-positive lane changes (docs/aeb.md) are taken just as the manoeuvre starts:
the indicator is on, the path has barely turned yet, and the driver is 1.7 to 2.7 m to the
side 2 s later. This selects, in each .npz of windows given (training files, evaluation
sets, or the AEB fp.npz, whose lane changes are the `kind` 11 samples), the windows whose
history looks like that to the model:

- indicator on (left or right) at "now";
- speed at "now" in [7, 18] m/s (the AEB lane changes' range);
- heading change over the 1.2 s history (the sum of curvature × speed × 0.1 s) under
  0.015 rad: the path has barely turned;
- curvature at "now" toward the indicator's side, 0.001 to 0.008 1/m, larger in magnitude
  than 0.3 s before: the turn into the lane change has begun.

and prints how many there are and the lateral offset toward the indicator's side at 2 s
(10th / 50th / 90th percentile, the share at 1.5 m or more). NumPy only.

    models/python/.venv/bin/python models/python/lane_change_prior.py data/aeb/fp.npz \
        target/train-data6/synth-train/*.npz target/train-data6/ngsim-train.npz
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

LANE_CHANGE_KIND = 11  # aeb::scenario::Kind::LaneChange
SPEED = (7.0, 18.0)
HEADING_MAX = 0.015
CURV = (0.001, 0.008)
EARLIER = 3  # samples (0.3 s) back for "growing"
REACH_M = 1.5


def select(speed: np.ndarray, curvature: np.ndarray, indicator: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The windows in the context above, and the indicator's side (+1 left, -1 right, 0 off)."""
    side = np.where(indicator[:, -1] == 1, 1.0, np.where(indicator[:, -1] == 2, -1.0, 0.0))
    heading = np.abs((curvature * speed * 0.1).sum(axis=1))
    k = curvature[:, -1]
    m = (
        (side != 0)
        & (speed[:, -1] >= SPEED[0])
        & (speed[:, -1] <= SPEED[1])
        & (heading < HEADING_MAX)
        & (np.sign(k) == side)
        & (np.abs(k) >= CURV[0])
        & (np.abs(k) <= CURV[1])
        & (np.abs(k) > np.abs(curvature[:, -1 - EARLIER]))
    )
    return m, side


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="NPZ", help="windows (.npz with speed, curvature, indicator, future)")
    args = p.parse_args(argv)
    sets = []
    for path in args.files:
        if not os.path.exists(path):
            sys.exit(f"lane_change_prior.py: {path} not found")
        z = np.load(path)
        missing = [k for k in ("speed", "curvature", "indicator", "future") if k not in z.files]
        if missing:
            sys.exit(f"lane_change_prior.py: {path} has no {', '.join(missing)}")
        sets.append((path, z))
    print(f"lateral offset at 2 s toward the indicator, m: p10 / p50 / p90, share >= {REACH_M} m")
    print(f"{'file':<52} {'windows':>8} {'in context':>10}")
    for path, z in sets:
        speed, curv, fut = (z[k].astype(np.float64) for k in ("speed", "curvature", "future"))
        ind = z["indicator"]
        name = path
        if "kind" in z.files:  # an AEB set: its lane changes only
            keep = z["kind"] == LANE_CHANGE_KIND
            speed, curv, ind, fut = speed[keep], curv[keep], ind[keep], fut[keep]
            name += " (lane changes)"
        m, side = select(speed, curv, ind)
        y = fut[m, -1, 1] * side[m]
        if m.sum() == 0:
            print(f"{name:<52} {len(speed):>8} {0:>10}   -")
            continue
        p10, p50, p90 = np.percentile(y, [10, 50, 90])
        print(f"{name:<52} {len(speed):>8} {int(m.sum()):>10}   {p10:+.2f} / {p50:+.2f} / {p90:+.2f}, "
              f"{100.0 * float((y >= REACH_M).mean()):.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
