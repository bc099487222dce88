"""Conic fits: speed (fits per second, single and batched) and accuracy (radius and centre bias and
spread against the KCR bound) on 60, 120 and 360 degree arcs at noise 0.05 and 0.2 mm, against
OpenCV's fitEllipse / fitEllipseDirect / fitEllipseAMS and scikit-image's EllipseModel /
CircleModel on the same profiles (each peer skipped cleanly if not installed).

Run: python benchmarks/bench_calibration_conic.py [--trials N] [--points P]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cvrepair_rs import _native

R_TRUE = 25.0


def arcs(rng, trials, n, arc_deg, sigma):
    t = np.pi / 2 + np.radians(arc_deg) * (np.linspace(0, 1, n, endpoint=arc_deg < 360) - 0.5)
    x = R_TRUE * np.cos(t) + rng.normal(0, sigma, (trials, n))
    y = R_TRUE * np.sin(t) + rng.normal(0, sigma, (trials, n))
    return x, y, t


def ours(method):
    def fit(x, y):
        f = _native.fit_circle(np.ascontiguousarray(x), np.ascontiguousarray(y), method)
        return f["center"][0], f["center"][1], f["radius"]
    return fit


def peers():
    out = {}
    try:
        import cv2

        def cvfit(fn):
            def fit(x, y):
                pts = np.ascontiguousarray(np.c_[x, y], dtype=np.float32)
                (cx, cy), (w, h), _ = fn(pts)
                return cx, cy, (w + h) / 4.0
            return fit
        out["cv2.fitEllipse"] = cvfit(cv2.fitEllipse)
        out["cv2.fitEllipseDirect"] = cvfit(cv2.fitEllipseDirect)
        out["cv2.fitEllipseAMS"] = cvfit(cv2.fitEllipseAMS)
    except ImportError:
        print("# opencv not installed: cv2 peers skipped")
    try:
        from skimage.measure import CircleModel, EllipseModel

        def sk_circle(x, y):
            m = CircleModel()
            if not m.estimate(np.c_[x, y]):
                return np.nan, np.nan, np.nan
            return tuple(m.params)

        def sk_ellipse(x, y):
            m = EllipseModel()
            if not m.estimate(np.c_[x, y]):
                return np.nan, np.nan, np.nan
            xc, yc, a, b, _ = m.params
            return xc, yc, (a + b) / 2.0
        out["skimage.CircleModel"] = sk_circle
        out["skimage.EllipseModel"] = sk_ellipse
    except ImportError:
        print("# scikit-image not installed: skimage peers skipped")
    return out


def timing(fit, x, y, repeat):
    t0 = time.perf_counter()
    for i in range(repeat):
        fit(x[i % x.shape[0]], y[i % x.shape[0]])
    return (time.perf_counter() - t0) / repeat


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--points", type=int, default=500)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    methods = {f"cvrepair.{m}": ours(m) for m in ("kasa", "pratt", "taubin", "hyper", "geometric")}
    methods.update(peers())
    print(f"## accuracy: r = {R_TRUE} mm, {a.points} points per arc, {a.trials} trials (bias = mean error, sd = spread)")
    print("| arc deg | noise mm | method | radius bias mm (+- 1 s.e.) | radius sd mm | sd / KCR | centre-y bias mm | centre-y sd / KCR |")
    print("|---|---|---|---|---|---|---|---|")
    for arc in (60, 120, 360):
        for sigma in (0.05, 0.2):
            x, y, t = arcs(rng, a.trials, a.points, arc, sigma)
            kcr = _native.circle_kcr_std(t, sigma)
            for name, fit in methods.items():
                est = np.array([fit(x[i], y[i]) for i in range(a.trials)], dtype=float)
                ok = np.all(np.isfinite(est), axis=1)
                er, ey = est[ok, 2] - R_TRUE, est[ok, 1]
                print(f"| {arc} | {sigma} | {name} | {er.mean():+.4f} +- {er.std() / np.sqrt(er.size):.4f} | {er.std():.4f} | {er.std() / kcr[2]:.2f} | "
                      f"{ey.mean():+.4f} | {ey.std() / kcr[1]:.2f} |" + ("" if ok.all() else f" ({(~ok).sum()} failed)"))
    print()
    print(f"## speed: one {a.points}-point 120 degree profile (noise 0.05 mm), single calls")
    x, y, _ = arcs(rng, 64, a.points, 120, 0.05)
    times = {name: timing(fit, x, y, 2000) for name, fit in methods.items()}
    ref = times.get("cv2.fitEllipseDirect")
    for name, t in times.items():
        ratio = f", {ref / t:.2f}x the speed of cv2.fitEllipseDirect" if ref else ""
        print(f"- {name}: {t * 1e6:.1f} us per fit ({1 / t:,.0f} fits/s){ratio}")
    M = 2000
    X, Y, _ = arcs(rng, M, a.points, 120, 0.05)
    for method in ("hyper", "geometric"):
        t0 = time.perf_counter()
        out = _native.fit_circles_batch(np.ascontiguousarray(X), np.ascontiguousarray(Y), method)
        dt = time.perf_counter() - t0
        assert out["ok"].all()
        line = f"- cvrepair batched {method} ({M} profiles, {_native.num_threads()} threads): {dt / M * 1e6:.1f} us per profile ({M / dt:,.0f} fits/s)"
        if ref:
            line += f", {ref / (dt / M):.2f}x cv2.fitEllipseDirect single-call speed"
        print(line)


if __name__ == "__main__":
    main()
