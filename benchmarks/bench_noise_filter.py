"""Benchmark: measured noise -> spike filter -> frame chain, at depth noise 0.005-0.2 mm while the
scanner's z_resolution_mm (quantisation) stays 0.01 mm.

Run: python benchmarks/bench_noise_filter.py [--profiles 2500] [--points 2048] [--repeats 3]

Synthetic scan: a 60 mm radius cylinder seen from above across +-40 mm (slopes up to 0.9),
P points per profile, 3 % dropouts, 0.2 % spikes of 10-25 sigma (at least 1 mm), depths quantised
to 0.01 mm, float32 as in an archive. For each noise level: the noise estimate
(`_native.estimate_noise`) against the truth sqrt(sigma^2 + q^2/12), the filter (with the
measured noise x 1.25 and the pitch-derived floor, as `reconstruct` uses them) followed by
`laser_to_frame` (frame "part"; abscissa and stretch as `reconstruct.filter_settings` sets them), the keep fraction of clean points and the spike recall; and,
on 1/10 of the profiles, the same filter given the old default noise z_resolution_mm / 2.
Points/s count all valid points; "estimate+filter+chain" is what `reconstruct` does when no noise
is given (the issue's "reconstruct + filter" budget). Wall clock and CPU time / threads (the idle-core estimate on
a shared machine) are both printed. (Not a test: timings depend on the machine and its load.)
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from _foundation_timing import best_of
from cvrepair_rs._native import estimate_noise, laser_to_frame, num_threads, spike_filter
from cvrepair_rs.frames import axis_angle, translation
from cvrepair_rs.reconstruct import STRETCH_NOISE_SPANS, FilterParams, _column_abscissa, model_floor_mm

Q = 0.01


def make_scan(m: int, p: int, sigma: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = np.tile(np.linspace(-40.0, 40.0, p), (m, 1))
    z = 60.0 + np.sqrt(60.0**2 - x**2) - 100.0 + rng.normal(0, sigma, (m, p))
    spike = rng.random((m, p)) < 0.002
    h = np.maximum(1.0, rng.uniform(10, 25, (m, p)) * sigma) * rng.choice([-1.0, 1.0], (m, p))
    z = np.where(spike, z + h, z)
    z = np.round(z / Q) * Q
    drop = rng.random((m, p)) < 0.03
    x[drop] = np.nan
    z[drop] = np.nan
    spike &= ~drop
    theta = np.linspace(0.0, 2 * np.pi, m)
    station = np.zeros(m, np.int32)
    T_tl = (translation(50.0, 0.0, 120.0) @ axis_angle(np.array([0.0, 1.0, 0.0]), 0.0))[None]
    T_ts = translation(0.0, 0.1, -0.2) @ axis_angle(np.array([0.0, 0.3, 1.0]), 0.002)
    T_sp = translation(0.4, 0.5, -0.2) @ axis_angle(np.array([0.0, 1.0, 0.2]), 0.01)
    return x.astype(np.float32), z.astype(np.float32), theta, station, T_tl, T_ts, T_sp, spike


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", type=int, default=2500)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    threads = num_threads()
    f = FilterParams()
    print(f"grid {args.profiles} x {args.points} = {args.profiles * args.points / 1e6:.2f} M points, {threads} rayon threads, "
          f"load average {os.getloadavg()[0]:.1f}")
    print("| noise mm | measured mm | truth mm | estimate ms | filter+chain M pts/s wall | idle-core est. "
          "| estimate+filter+chain M pts/s wall | kept clean | spike recall "
          "| old default (z_res/2) M pts/s wall | idle-core | old kept |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for sigma in (0.005, 0.02, 0.08, 0.2):
        x, z, theta, station, T_tl, T_ts, T_sp, spike = make_scan(args.profiles, args.points, sigma)
        valid = np.isfinite(x) & np.isfinite(z)
        n_valid = int(valid.sum())
        t_est, est = best_of(lambda: estimate_noise(x, z, station, 1, Q), args.repeats)
        s = est["scan"]
        noise = s["depth_noise_mm"] * f.spike_noise_margin
        floor = model_floor_mm(s["pitch_mm"], f.spike_min_radius_mm)
        stretch = max(1.0, STRETCH_NOISE_SPANS * s["depth_noise_mm"] / s["pitch_mm"])

        def run(noise_mm, floor_mm, rows=slice(None), st=stretch):
            xs = x[rows] if st == 1.0 else _column_abscissa(x[rows], z[rows], s["pitch_mm"] * st)
            keep = spike_filter(xs, z[rows], noise_mm, f.spike_k_sigma, floor_mm, f.spike_window, f.spike_max_index_span,
                                f.spike_k_mixed, f.spike_min_radius_mm * st * st)
            laser_to_frame(x[rows], z[rows], theta[rows], station[rows], T_tl, T_ts, T_sp, frame="part", keep=keep)
            return np.asarray(keep).reshape(x[rows].shape)

        t_new, keep = best_of(lambda: run(noise, floor), args.repeats)
        sub = slice(0, max(1, args.profiles // 10))
        t_old, keep_old = best_of(lambda: run(Q / 2, 0.02, sub, 1.0), 1)
        n_sub = int(valid[sub].sum())
        clean = valid & ~spike
        truth = float(np.hypot(sigma, Q / np.sqrt(12)))
        print(f"| {sigma} | {s['depth_noise_mm']:.4f} | {truth:.4f} | {t_est.wall * 1e3:.0f} | {n_valid / t_new.wall / 1e6:.1f} | "
              f"{n_valid / (t_new.cpu / threads) / 1e6:.1f} | {n_valid / (t_est.wall + t_new.wall) / 1e6:.1f} | {keep[clean].mean():.4f} | {(~keep[spike]).mean():.3f} | "
              f"{n_sub / t_old.wall / 1e6:.2f} | {n_sub / (t_old.cpu / threads) / 1e6:.2f} | {keep_old[clean[sub]].mean():.3f} |",
              flush=True)


if __name__ == "__main__":
    main()
