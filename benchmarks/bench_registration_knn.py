"""Benchmark: k-d tree build + nearest-neighbour query, cvrepair (kiddo, via ``_native.KdTree``)
against scipy's cKDTree, 2 threads each, on the ICP benchmark's clouds.

Run: python benchmarks/bench_registration_knn.py [--sizes 100000 1000000] [--repeats 3]

Build the tree on N target points, then query the nearest neighbour of N other points (what one
ICP iteration does). Results are checked to agree (same distances). Skips scipy cleanly when it
is not installed. (Not a test.)
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _foundation_timing import best_of as _best_of  # noqa: E402


def best_of(fn, repeats):
    """(best wall-clock time s, a result) of ``repeats`` runs."""
    timing, out = _best_of(fn, repeats)
    return timing.wall, out
from bench_registration_icp import surface  # noqa: E402

from cvrepair_rs import _native  # noqa: E402

THREADS = 2


def main(args) -> None:
    _native.set_num_threads(THREADS)
    try:
        from scipy.spatial import cKDTree
    except ImportError as exc:
        cKDTree = None
        print(f"scipy: skipped ({exc})")
    rng = np.random.default_rng(0)
    print(f"{'N':>9s} {'tool':10s} {'build ms':>9s} {'query ms':>9s} {'total ms':>9s} {'ratio':>6s}")
    for n in args.sizes:
        tgt, qry = surface(n, rng), surface(n, rng)
        tb, tree = best_of(lambda: _native.KdTree(tgt), args.repeats)
        tq, (d_ours, _) = best_of(lambda: tree.nearest(qry), args.repeats)
        ours = tb + tq
        print(f"{n:9d} {'cvrepair':10s} {tb * 1e3:9.1f} {tq * 1e3:9.1f} {ours * 1e3:9.1f} {1.0:6.2f}")
        if cKDTree is None:
            continue
        sb, stree = best_of(lambda: cKDTree(tgt), args.repeats)
        sq, (d_sp, _) = best_of(lambda: stree.query(qry, k=1, workers=THREADS), args.repeats)
        assert np.allclose(d_ours, d_sp, atol=1e-12), "nearest distances disagree"
        print(f"{n:9d} {'scipy':10s} {sb * 1e3:9.1f} {sq * 1e3:9.1f} {(sb + sq) * 1e3:9.1f} {(sb + sq) / ours:6.2f}")
    print("(ratio = peer total / cvrepair total; > 1 means cvrepair is faster)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    main(ap.parse_args())
