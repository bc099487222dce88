"""The previous (pure Python) marker-hole detection, kept as the reference the native detector
(``cvrepair::handeye::holes``) is tested against (tests/test_handeye_holes.py). Moved verbatim
from ``cvrepair_rs/handeye.py`` as it was before the port; not used by the package. The centre
posterior itself was already native (``_native.hole_centre_posterior``)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from cvrepair_rs import _native
from cvrepair_rs.errors import InputError
from cvrepair_rs.handeye import HandEyeParams


def _fit_cylinder(P: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust cylinder about an axis near +x: point on the axis at x = 0, unit direction,
    radius. Gauss-Newton with Tukey weights (holes and spikes get weight 0)."""
    y0, z0 = 0.0, 0.0
    ay, az = 0.0, 0.0
    r = float(np.median(np.hypot(P[:, 1], P[:, 2])))
    scale = 1.0
    for _ in range(iters):
        c = np.array([0.0, y0, z0])
        u = np.array([1.0, ay, az]) / math.sqrt(1 + ay * ay + az * az)
        d = P - c
        perp = d - np.outer(d @ u, u)
        rad = np.linalg.norm(perp, axis=1)
        res = rad - r
        scale = max(1.4826 * float(np.median(np.abs(res))), 0.02)
        t = res / (4.685 * scale)
        w = np.where(np.abs(t) < 1, (1 - t * t) ** 2, 0.0)
        nrm = perp / np.maximum(rad, 1e-12)[:, None]
        x = P[:, 0]
        # d(rad)/d(params): moving the axis point by (0, dy, dz) changes rad by -n.(0,dy,dz);
        # tilting by (day, daz) at height x moves the axis point there by x (0, day, daz).
        J = np.stack([-nrm[:, 1], -nrm[:, 2], -nrm[:, 1] * x, -nrm[:, 2] * x, -np.ones(len(P))], axis=1)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * res)
        step = np.linalg.solve(A + 1e-9 * np.eye(5), -g)
        y0, z0, ay, az, r = y0 + step[0], z0 + step[1], ay + step[2], az + step[3], r + step[4]
        if np.abs(step).max() < 1e-9:
            break
    u = np.array([1.0, ay, az]) / math.sqrt(1 + ay * ay + az * az)
    return np.array([0.0, y0, z0]), u, float(r)


def _cylinder_frame(u: np.ndarray) -> np.ndarray:
    """Rotation whose columns are (u, e1, e2): u the axis, e1 ~ +y, e2 = u x e1."""
    e1 = np.array([0.0, 1.0, 0.0]) - u[1] * u
    e1 /= np.linalg.norm(e1)
    return np.stack([u, e1, np.cross(u, e1)], axis=1)


def _circle_fit(pts: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Geometric circle fit (Kasa start, Gauss-Newton with Tukey weights). Returns centre,
    radius and the residuals."""
    x, y = pts[:, 0], pts[:, 1]
    A = np.stack([x, y, np.ones_like(x)], 1)
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    c = np.array([sol[0] / 2, sol[1] / 2])
    r = math.sqrt(max(sol[2] + c @ c, 1e-12))
    w = np.ones(len(pts))
    for _ in range(30):
        d = pts - c
        dist = np.linalg.norm(d, axis=1)
        res = dist - r
        s = max(1.4826 * float(np.median(np.abs(res))), 0.03)
        t = res / (4.685 * s)
        w = np.where(np.abs(t) < 1, (1 - t * t) ** 2, 0.0)
        J = np.column_stack([-d / np.maximum(dist, 1e-12)[:, None], -np.ones(len(pts))])
        H = J.T @ (J * w[:, None])
        step = np.linalg.solve(H + 1e-12 * np.eye(3), -(J.T @ (w * res)))
        c, r = c + step[:2], r + step[2]
        if np.abs(step).max() < 1e-10:
            break
    return c, float(r), np.linalg.norm(pts - c, axis=1) - r


def _clusters(ij: np.ndarray) -> np.ndarray:
    """Connected components (8-neighbourhood) of integer grid cells; returns a label per row."""
    cells: dict[tuple[int, int], int] = {}
    keys = list(map(tuple, ij))
    for k in keys:
        cells.setdefault(k, -1)
    lab = 0
    for start in cells:
        if cells[start] >= 0:
            continue
        stack = [start]
        cells[start] = lab
        while stack:
            a, b = stack.pop()
            for da in (-1, 0, 1):
                for db in (-1, 0, 1):
                    nb = (a + da, b + db)
                    if nb in cells and cells[nb] < 0:
                        cells[nb] = lab
                        stack.append(nb)
        lab += 1
    return np.array([cells[k] for k in keys], dtype=np.int64)


#: Assumed std of a hole centre along the part's surface normal (the fitted cylinder's radius
#: error, common to all holes; thousands of points fix it to a few micrometres), mm.
RADIAL_STD_MM = 0.005


#: Labels of each kind per hole in the wide (+-1 mm) posterior stages and the radius evidence:
#: they only place the fine stages' windows and pick one radius for all holes, so a dense
#: scanner's thousands are thinned there (the fine stages use them all).
COARSE_LABELS = 1500

#: The label budgets of ``fast_paths`` (per kind per hole: wide stages and radius evidence, fine
#: stages; the reference keeps COARSE_LABELS and the 5000 of :func:`_thin`). The posterior cost
#: is proportional to the labels, and on a 0.1 mm scanner 2000 of each kind still give a centre
#: std of ~0.01 mm, half the robot's 0.02 mm drilling error that the fit adds to it; a scan with
#: fewer labels (the paper cell: ~40 inside, ~70 outside per hole) is not affected at all.
COARSE_LABELS_FAST = 500
FINE_LABELS_FAST = 2000


#: Floor (mm) of the distance beyond which a label contradicts a round rim (``mislabel_tol``).
MISLABEL_TOL_MM = 0.3


#: Largest distance (mm) of the rim crossings' circle from the cavity centroid for it to seed
#: the labels (else the centroid and the nominal radius do).
ROUGH_CENTRE_TOL_MM = 1.5


class _RimContext(NamedTuple):
    """What the rim-crossing search needs: the (profile, pixel) grid of point indices (-1 where
    no point), each point's profile, pixel, height ``h`` above the fitted cylinder (mm), the
    cavity's own samples (mask; a deep spike nearby is not a floor sample), tangent coordinates (``s``, ``y``) (mm), the depth and surface
    thresholds (mm) and the crossing level (half the floor depth, mm, negative)."""

    grid: np.ndarray
    prof: np.ndarray
    pix: np.ndarray
    h: np.ndarray
    cavity: np.ndarray
    s: np.ndarray
    y: np.ndarray
    depth_thr: float
    surface_tol: float
    level: float


#: Neighbour steps (profile, pixel) searched for a surface-to-floor transition.
_RIM_STEPS = ((0, 1), (0, -1), (1, 0), (-1, 0), (0, 2), (0, -2), (2, 0), (-2, 0))


def _rim_crossings_reference(cand: np.ndarray, c: _RimContext) -> np.ndarray:
    """Rim crossings (k, 2) in (s, y) mm, one sample pair at a time: the reference that
    :func:`_rim_crossings` (vectorised) is tested against. For each surface sample ``a`` in
    ``cand`` and each step, a sample ``b`` of the cavity gives the point where the height
    crosses ``level``, linearly between them; a two-step pair only when the sample between is
    neither floor nor surface (then along a -> mid -> b)."""
    M, Pn = c.grid.shape
    rim: list[tuple[float, float]] = []
    for a in cand:
        pa_, qa_ = int(c.prof[a]), int(c.pix[a])
        for dp, dq in _RIM_STEPS:
            if not (0 <= pa_ + dp < M and 0 <= qa_ + dq < Pn):
                continue
            b = int(c.grid[pa_ + dp, qa_ + dq])
            if b < 0 or not c.cavity[b]:
                continue
            pa, pb = np.array([c.s[a], c.y[a]]), np.array([c.s[b], c.y[b]])
            if abs(dp) + abs(dq) == 2:
                mid = int(c.grid[pa_ + dp // 2, qa_ + dq // 2])
                if mid >= 0:
                    if c.h[mid] < -c.depth_thr or abs(c.h[mid]) < c.surface_tol:
                        continue
                    pm = np.array([c.s[mid], c.y[mid]])
                    if c.h[mid] > c.level:
                        t = (c.h[mid] - c.level) / (c.h[mid] - c.h[b]) if c.h[mid] != c.h[b] else 0.5
                        q = pm + t * (pb - pm)
                    else:
                        t = (c.h[a] - c.level) / (c.h[a] - c.h[mid]) if c.h[a] != c.h[mid] else 0.5
                        q = pa + t * (pm - pa)
                    rim.append((float(q[0]), float(q[1])))
                    continue
            t = (c.h[a] - c.level) / (c.h[a] - c.h[b])
            q = pa + t * (pb - pa)
            rim.append((float(q[0]), float(q[1])))
    return np.array(rim, dtype=float).reshape(-1, 2)


def _rim_crossings(cand: np.ndarray, c: _RimContext) -> np.ndarray:
    """Rim crossings (k, 2) in (s, y) mm: :func:`_rim_crossings_reference` over all candidate
    pairs at once (same crossings, in step order instead of sample order)."""
    M, Pn = c.grid.shape
    cand = np.asarray(cand, np.int64)
    out = []
    for dp, dq in _RIM_STEPS:
        pb_, qb_ = c.prof[cand] + dp, c.pix[cand] + dq
        inb = (pb_ >= 0) & (pb_ < M) & (qb_ >= 0) & (qb_ < Pn)
        a = cand[inb]
        b = c.grid[pb_[inb], qb_[inb]]
        ok = b >= 0
        a, b = a[ok], b[ok]
        ok = c.cavity[b]
        a, b = a[ok], b[ok]
        if abs(dp) + abs(dq) == 2:
            mid = c.grid[c.prof[a] + dp // 2, c.pix[a] + dq // 2]
            has = mid >= 0
            hm = np.where(has, c.h[np.maximum(mid, 0)], 0.0)
            three = has & ~((hm < -c.depth_thr) | (np.abs(hm) < c.surface_tol))
            m3, a3, b3, h3 = mid[three], a[three], b[three], hm[three]
            upper = h3 > c.level
            # a -> mid when the mid sample is already below the level, mid -> b otherwise
            lo_i = np.where(upper, m3, a3)
            hi_i = np.where(upper, b3, m3)
            hl, hh = c.h[lo_i], c.h[hi_i]
            t = np.where(hl != hh, (hl - c.level) / np.where(hl != hh, hl - hh, 1.0), 0.5)
            out.append(np.stack([c.s[lo_i] + t * (c.s[hi_i] - c.s[lo_i]), c.y[lo_i] + t * (c.y[hi_i] - c.y[lo_i])], 1))
            a, b = a[~has], b[~has]
        t = (c.h[a] - c.level) / (c.h[a] - c.h[b])
        out.append(np.stack([c.s[a] + t * (c.s[b] - c.s[a]), c.y[a] + t * (c.y[b] - c.y[a])], 1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def detect_holes(cloud: Any, params: HandEyeParams | None = None, *, rays: np.ndarray | None = None,
                 noise: dict[str, float] | None = None) -> dict[str, Any]:
    """Find drilled holes in a reconstructed cloud (S0 frame; needs ``profile`` and ``index``
    provenance). ``rays`` (N, 3): unit direction of each point's laser ray toward the scanner, in
    the cloud's frame (:func:`laser_ray_directions`); with it (and ``entry_labels``) every floor
    sample also labels, as inside, the point where its ray crosses the surface level. Returns ``holes`` (list of dicts: ``centre_S0`` (3,), ``status`` "ok" or
    "rejected", ``reason``, ``n_rim``, ``rim_rms_mm``, ``radius_mm``, ``coverage_deg``,
    ``axial_mm``, ``arc_mm``) and the fitted cylinder, and ``thresholds`` (what the tests used).
    ``noise``: ``depth_noise_mm`` and ``lateral_jitter_mm`` of the scan (:func:`scan_noise`);
    the depth, surface and mislabel tests scale with them (None: the paper cell's 0.08 mm)."""
    p = params or HandEyeParams()
    sig_z = float((noise or {}).get("depth_noise_mm", 0.08))
    sig_lat = float((noise or {}).get("lateral_jitter_mm", 0.0))
    # A cavity sample lies deeper than depth_sigma noise levels (never less than the floor: the
    # part's own form error is not noise); surface and floor samples lie within surface_sigma.
    depth_thr = max(p.depth_sigma * sig_z, p.hole_depth_threshold_mm)
    surface_tol = max(p.surface_sigma * sig_z, p.surface_tol_mm)
    # A label contradicts a round rim beyond this distance from it: the labels' own position
    # noise (lateral jitter) at 4 sigma, never below MISLABEL_TOL_MM (a real rim's burrs and mixed
    # pixels straddle it by that much even with exact positions).
    mislabel_tol = max(MISLABEL_TOL_MM, 4.0 * sig_lat)
    P = np.asarray(cloud.points, float)
    # The cylinder has 5 parameters: 200 k points fix them far below the scanner noise.
    c0, u, r = _fit_cylinder(P[:: max(1, len(P) // 200_000)])
    Rf = _cylinder_frame(u)
    L = (P - c0) @ Rf  # (s, e1, e2) coordinates
    s, phi = L[:, 0], np.arctan2(L[:, 2], L[:, 1])
    rho = np.hypot(L[:, 1], L[:, 2])
    h = rho - r
    deep = h < -depth_thr
    # Where the laser ray of every point below the surface crosses the fitted cylinder (surface
    # level), as (s, phi); NaN where unknown. A ray that reached a hole floor travelled through
    # air, so it entered the hole inside the rim: an "inside" label at the surface, exact for any
    # wall geometry. On the side of a hole nearer the scanner's fan centre the ray leaves the
    # floor sample ~ depth * tan(fan angle) further from the rim than it entered (0.45 mm for 3 mm
    # at 8.5 deg on the paper cell), so the floor samples alone leave that side loosely bounded;
    # across the arc the entry is also at the surface radius, not compressed by (R - depth) / R.
    ent_s = np.full(len(P), np.nan)
    ent_phi = np.full(len(P), np.nan)
    if rays is not None and p.entry_labels:
        j = np.flatnonzero(deep)
        Ld = np.asarray(rays, float)[j] @ Rf
        Lp = L[j]
        a = Ld[:, 1] ** 2 + Ld[:, 2] ** 2
        b = 2 * (Lp[:, 1] * Ld[:, 1] + Lp[:, 2] * Ld[:, 2])
        c = Lp[:, 1] ** 2 + Lp[:, 2] ** 2 - r * r  # < 0: the point is inside the cylinder
        disc = b * b - 4 * a * c
        good = (a > 1e-12) & (disc >= 0) & (c < 0)
        tq = np.where(good, (-b + np.sqrt(np.where(good, disc, 0.0))) / (2 * np.where(good, a, 1.0)), np.nan)
        Q = Lp + tq[:, None] * Ld
        ent_s[j] = Q[:, 0]
        ent_phi[j] = np.arctan2(Q[:, 2], Q[:, 1])
    holes: list[dict[str, Any]] = []
    # int64: the (profile, pixel) keys below are profile * 1e6 + pixel, past int32 at profile 2147.
    prof = np.asarray(cloud.profile).astype(np.int64)
    pix = np.asarray(cloud.index).astype(np.int64)
    grid = np.full((int(prof.max()) + 1 if len(prof) else 1, int(pix.max()) + 1 if len(pix) else 1), -1, dtype=np.int64)
    grid[prof, pix] = np.arange(len(prof))
    spacing = _sample_spacing(s, phi, r, grid)
    # A cavity must cover min_hole_area_mm2 (in samples at this scan's spacing); an isolated
    # deep sample (a spike) is not a cavity: cavity samples need 3 deep neighbours of 8.
    min_points = max(p.min_hole_points, int(math.ceil(p.min_hole_area_mm2 / (spacing[0] * spacing[1]))))
    deep_grid = np.zeros(grid.shape, dtype=bool)
    deep_grid[prof[deep], pix[deep]] = True
    thresholds = {"depth_noise_mm": sig_z, "lateral_jitter_mm": sig_lat, "depth_threshold_mm": depth_thr,
                  "surface_tol_mm": surface_tol, "mislabel_tol_mm": mislabel_tol, "min_cavity_points": min_points,
                  "sample_spacing_mm": [float(spacing[0]), float(spacing[1])]}
    cyl = {"point": c0, "axis": u, "radius_mm": r}
    seed = deep & (_neighbour_count(deep_grid, 1)[prof, pix] >= 3)
    # surface samples within 2 steps of a cavity sample: the only ones that can cross the rim
    deep_near = _neighbour_count(deep_grid, 2)[prof, pix] > 0
    if seed.sum() < min_points:
        return {"holes": holes, "cylinder": cyl, "thresholds": thresholds}
    # Cluster the cavity points on the unwrapped surface (the seam at phi = +-pi is handled by
    # clustering twice with the seam moved and keeping the partition that splits less).
    idx = np.flatnonzero(seed)
    best_labels = None
    for shift in (0.0, math.pi):
        ph = (phi[idx] + shift + math.pi) % (2 * math.pi) - math.pi
        ij = np.stack([np.floor(s[idx] / p.cluster_cell_mm), np.floor(ph * r / p.cluster_cell_mm)], 1).astype(np.int64)
        labels = _clusters(ij)
        if best_labels is None or labels.max() < best_labels.max():
            best_labels = labels
    labels = best_labels
    s_lo, s_hi = np.quantile(s, [0.001, 0.999])
    s_order = np.argsort(s, kind="stable")
    s_sorted = s[s_order]
    # Neighbour lookup by (profile, pixel) for the rim transitions.
    order = np.lexsort((pix, prof))
    key = prof.astype(np.int64) * 1_000_000 + pix.astype(np.int64)
    skey = key[order]
    for lab in range(labels.max() + 1):
        members = idx[labels == lab]
        if len(members) < min_points:
            continue
        phc = math.atan2(np.sin(phi[members]).mean(), np.cos(phi[members]).mean())
        sc = float(s[members].mean())
        floor = float(np.median(h[members]))
        level = 0.5 * floor
        # Coordinates across the (radial) hole axis: (s, rho sin(dphi)), rho each point's own
        # radius, so floor points are not pushed outward by R / (R - depth).
        # The samples within 8 mm of the cavity (J, in point order), found through the points
        # sorted by s: a dense scan has millions, a hole's window a few ten thousand.
        Jw = s_order[np.searchsorted(s_sorted, sc - 8.0, "right"):np.searchsorted(s_sorted, sc + 8.0, "left")]
        dphi_w = (phi[Jw] - phc + math.pi) % (2 * math.pi) - math.pi
        sel = (np.abs(s[Jw] - sc) < 8.0) & (np.abs(dphi_w) * r < 8.0) & (np.cos(dphi_w) > 0)
        J = np.sort(Jw[sel])
        dphi = np.zeros(len(P))
        dphi[J] = (phi[J] - phc + math.pi) % (2 * math.pi) - math.pi
        dphi[members] = (phi[members] - phc + math.pi) % (2 * math.pi) - math.pi
        y_t = np.zeros(len(P))
        y_t[J] = rho[J] * np.sin(dphi[J])
        y_t[members] = rho[members] * np.sin(dphi[members])
        # Every surface sample next to (within 2 samples of) a cavity sample: the only ones that
        # can give a crossing.
        cand = J[(np.abs(h[J]) < surface_tol) & deep_near[J]]
        in_cavity = np.zeros(len(P), dtype=bool)
        in_cavity[members] = True
        ctx = _RimContext(grid, prof, pix, h, in_cavity, s, y_t, depth_thr, surface_tol, level)
        rim = _rim_crossings(cand, ctx) if p.fast_paths else _rim_crossings_reference(cand, ctx)
        rim_a = np.unique(np.round(rim, 9), axis=0)
        rec: dict[str, Any] = {"axial_mm": sc, "arc_mm": phc * r, "n_rim": int(len(rim_a)), "n_points": int(len(members)),
                               "status": "ok", "reason": ""}
        # Rough centre and radius: the rim crossings' circle when there are enough of them (stage
        # 1), else the cavity's centroid; stage 2 below refines from every labelled sample.
        centroid = np.array([sc, float(np.mean(rho[members] * np.sin(dphi[members])))])
        cc = centroid
        rr = p.hole_diameter_mm / 2 if p.hole_diameter_mm else 2.5
        rms: float | None = None
        rec["rim_fit"] = f"not fitted: {len(rim_a)} rim crossings (< {p.min_rim_points}); the cavity's centroid seeds the labels"
        if len(rim_a) >= p.min_rim_points:
            cc_fit, rr_fit, res = _circle_fit(rim_a)
            rms = float(np.sqrt(np.mean(res[np.abs(res) < 3 * max(np.median(np.abs(res)) * 1.4826, 0.05)] ** 2)))
            # A circle through ~25 crossings, some of them spurious (mixed pixels, spikes), can
            # lock onto a wrong arc (seed 0 of the paper cell: two centres 9-11 mm off, rim RMS
            # 0.9 mm); the labels would then be taken far from the hole and it would be lost as
            # "occluded". The cavity's own centroid is off by at most the shadowed part of its
            # floor (< 1 mm), so a circle farther than ROUGH_CENTRE_TOL_MM from it is not used.
            rec["rim_fit"] = (f"not used: the rim circle is off the cavity's centroid by more than {ROUGH_CENTRE_TOL_MM} mm; "
                              "the centroid seeds the labels")
            if not math.isfinite(rms):
                rms = None
            if np.all(np.isfinite(cc_fit)) and np.linalg.norm(cc_fit - centroid) <= ROUGH_CENTRE_TOL_MM:
                cc, rr = cc_fit, rr_fit
                rec["rim_fit"] = "used"
        if not (0.3 < rr < 8.0):
            rr = p.hole_diameter_mm / 2 if p.hole_diameter_mm else 2.5
        rec.update(rim_rms_mm=rms, axial_mm=float(cc[0]))
        # Labelled samples around the rim (points between the surface and the floor: walls seen
        # obliquely, mixed pixels, carry no clean label). Inside labels only at the floor depth: a
        # mixed pixel straddling the rim reports a depth between surface and floor, and would
        # otherwise label a point outside the rim "inside".
        # Everything below works on the samples near this cavity only (a dense scan has millions).
        sJ, hJ, yJ = s[J], h[J], rho[J] * np.sin(dphi[J])
        latJ = np.stack([sJ, yJ], 1)
        latJ_in = latJ if p.hole_walls != "radial" else np.stack([sJ, r * np.sin(dphi[J])], 1)
        profJ, pixJ = prof[J], pix[J]

        def rim_labels(cc: np.ndarray, rr: float, phc: float = phc, floor: float = floor, J: np.ndarray = J,
                       sJ: np.ndarray = sJ, hJ: np.ndarray = hJ, yJ: np.ndarray = yJ, latJ: np.ndarray = latJ,
                       latJ_in: np.ndarray = latJ_in, profJ: np.ndarray = profJ,
                       pixJ: np.ndarray = pixJ) -> tuple[np.ndarray, np.ndarray, int, int]:
            """Inside and outside labels within 1.6 mm of the rim circle (cc, rr), and how many of
            the inside ones are shadow and ray-entry labels."""
            dist = np.hypot(sJ - cc[0], yJ - cc[1])
            win = dist < rr + 1.8
            ring = win & (np.abs(dist - rr) < 1.6)
            is_floor = win & (np.abs(hJ - floor) < surface_tol)
            inside = latJ_in[ring & is_floor]
            entry = np.zeros((0, 2))
            if rays is not None and p.entry_labels:
                k = J[np.flatnonzero(is_floor & np.isfinite(ent_s[J]))]
                dph = (ent_phi[k] - phc + math.pi) % (2 * math.pi) - math.pi
                entry = np.stack([ent_s[k], r * np.sin(dph)], 1)
                entry = entry[np.abs(np.hypot(entry[:, 0] - cc[0], entry[:, 1] - cc[1]) - rr) < 1.6]
                inside = np.concatenate([inside, entry])
            shadow = np.zeros((0, 2))
            surface = np.abs(hJ) < surface_tol
            if p.shadow_labels:
                shadow = _shadowed_rays(np.flatnonzero(win & surface), profJ, pixJ, latJ, skey, 2 * rr + 3.0)
                if len(shadow):
                    shadow = shadow[np.abs(np.hypot(shadow[:, 0] - cc[0], shadow[:, 1] - cc[1]) - rr) < 1.6]
                    inside = np.concatenate([inside, shadow])
            return _thin(inside), _thin(latJ[ring & surface]), len(shadow), len(entry)

        rec["_inside"], rec["_outside"], n_shadow, n_entry = rim_labels(cc, rr)
        rec["_labels"] = rim_labels
        rec["_rough_radius"] = rr
        rec["n_entry_labels"] = n_entry
        if p.shadow_labels:
            rec["n_shadow_labels"] = n_shadow
        rec["_frame"] = (phc, cc.copy())
        if s[members].min() < s_lo + 1.0 or s[members].max() > s_hi - 1.0:
            rec.update(status="rejected", reason="partial: the hole touches the end of the scanned surface")
        holes.append(rec)
    ok = [h_ for h_ in holes if h_["status"] == "ok"]
    coarse_n, fine_n = (COARSE_LABELS_FAST, FINE_LABELS_FAST) if p.fast_paths else (COARSE_LABELS, 5000)
    if ok:
        # Stage 2: the rim radius shared by all holes (one drill) by maximum evidence, then each
        # centre as the posterior mean given every classified sample.
        radii = np.arange(1.5, 4.0, 0.05) if p.hole_diameter_mm is None else np.array([p.hole_diameter_mm / 2])
        cache: dict[int, float] = {}

        def evidence(k: int) -> float:
            if k not in cache:
                cache[k] = sum(_radius_evidence(_thin(h_["_inside"], coarse_n), _thin(h_["_outside"], coarse_n),
                                                radii[k], h_["_frame"][1], p.fast_paths)
                               for h_ in ok)
            return cache[k]

        # The evidence is unimodal in the radius: every 5th radius, then a climb on the 0.05 mm
        # grid from the best of them (a sixth of the evaluations of the whole grid, same maximum).
        k = max(range(0, len(radii), 5), key=evidence) if len(radii) > 1 else 0
        while True:
            up = [j for j in (k - 1, k + 1) if 0 <= j < len(radii) and evidence(j) > evidence(k)]
            if not up:
                break
            k = max(up, key=evidence)
        r_hole = float(radii[k])
        if p.hole_diameter_mm is None and 0 < k < len(radii) - 1:
            a, b, c = evidence(k - 1), evidence(k), evidence(k + 1)
            den = a - 2 * b + c
            if den < 0:
                r_hole += 0.05 * 0.5 * (a - c) / den
        for h_ in ok:
            mean, cov = _wide_posterior(_thin(h_["_inside"], coarse_n), _thin(h_["_outside"], coarse_n), r_hole,
                                        h_["_frame"][1], p.fast_paths)
            # The labels were taken within 1.6 mm of the rough rim circle; where that circle is off
            # (a poor stage-1 rim fit) part of the real rim falls outside the band and the labels
            # are one-sided (seed 12 of the paper cell: a centre 0.43 mm off with a posterior std
            # of 0.04 mm). Take them again about the posterior centre and the common radius.
            phc, cc0 = h_["_frame"]
            centre_labels, moved = cc0, np.linalg.norm(mean - cc0) > 0.1 or abs(h_["_rough_radius"] - r_hole) > 0.1
            for _ in range(3):
                if not moved:
                    break
                centre_labels = mean
                h_["_inside"], h_["_outside"], n_shadow, n_entry = h_["_labels"](mean, r_hole)
                h_["n_entry_labels"] = n_entry
                if p.shadow_labels:
                    h_["n_shadow_labels"] = n_shadow
                mean, cov = _wide_posterior(_thin(h_["_inside"], coarse_n), _thin(h_["_outside"], coarse_n), r_hole,
                                            mean, p.fast_paths)
                moved = np.linalg.norm(mean - centre_labels) > 0.05
            fine_in, fine_out = _thin(h_["_inside"], fine_n), _thin(h_["_outside"], fine_n)
            mean, cov = _fine_posterior(fine_in, fine_out, r_hole, mean, 0.3, 0.015, p.fast_paths)
            mean, cov = _fine_posterior(fine_in, fine_out, r_hole, mean, 0.12, 0.004, p.fast_paths)
            phc, _ = h_["_frame"]
            phi_c = phc + math.asin(max(-1.0, min(1.0, mean[1] / r)))
            centre_local = np.array([mean[0], r * math.cos(phi_c), r * math.sin(phi_c)])
            std = float(math.sqrt(max(np.trace(cov), 0.0)))
            # Covariance in S0: the posterior's (s, y) mapped by d(centre)/d(s, y); along the
            # surface normal the centre is the fitted cylinder's, shared by every hole and far
            # better known than the rim (RADIAL_STD_MM).
            J = np.stack([Rf[:, 0], Rf @ np.array([0.0, -math.sin(phi_c), math.cos(phi_c)]) / math.cos(phi_c - phc)], 1)
            n_out = Rf @ np.array([0.0, math.cos(phi_c), math.sin(phi_c)])
            cov3 = J @ cov @ J.T + RADIAL_STD_MM**2 * np.outer(n_out, n_out)
            h_.update(centre_S0=c0 + Rf @ centre_local, axial_mm=float(mean[0]), arc_mm=phi_c * r, radius_mm=r_hole,
                      centre_std_mm=std, centre_cov_S0=cov3, crossing_centre_shift_mm=float(np.linalg.norm(mean - h_["_frame"][1])))
            out_rel = h_["_outside"] - mean
            close = np.abs(np.linalg.norm(out_rel, axis=1) - r_hole) < 0.8
            ang = np.sort(np.degrees(np.arctan2(out_rel[close, 1], out_rel[close, 0])))
            coverage = 360.0 - float(np.diff(np.concatenate([ang, ang[:1] + 360.0])).max()) if len(ang) > 1 else 0.0
            h_["coverage_deg"] = coverage
            if len(h_["_inside"]) < 4 or len(h_["_outside"]) < 8:
                h_.update(status="rejected", reason=f"occluded: {len(h_['_inside'])} floor and {len(h_['_outside'])} rim-surface samples")
            elif coverage < p.min_rim_coverage_deg:
                h_.update(status="rejected", reason=f"partial/occluded: the surface around the rim is seen over {coverage:.0f} deg "
                                                    f"(< {p.min_rim_coverage_deg:.0f} deg)")
            elif std > p.max_centre_std_mm:
                h_.update(status="rejected", reason=f"ill-constrained: centre std {std:.3f} mm (> {p.max_centre_std_mm} mm)")
            else:
                bad_in = np.linalg.norm(h_["_inside"] - mean, axis=1) > r_hole + mislabel_tol
                bad_out = np.linalg.norm(h_["_outside"] - mean, axis=1) < r_hole - mislabel_tol
                frac = (bad_in.sum() + bad_out.sum()) / max(1, len(h_["_inside"]) + len(h_["_outside"]))
                h_["mislabelled_fraction"] = float(frac)
                if frac > p.max_mislabelled_fraction:
                    h_.update(status="rejected", reason=f"spiky: {100 * frac:.0f}% of the samples around the rim contradict a "
                                                        f"round hole (> {100 * p.max_mislabelled_fraction:.0f}%)")
    for h_ in holes:
        for key in ("_inside", "_outside", "_frame", "_labels", "_rough_radius"):
            h_.pop(key, None)
    return {"holes": holes, "cylinder": cyl, "thresholds": thresholds}


def _neighbour_count(mask: np.ndarray, reach: int) -> np.ndarray:
    """For each cell of a (profile, pixel) grid, how many of the cells within ``reach`` steps
    (Chebyshev; the cell itself excluded) are set."""
    M, Pn = mask.shape
    pad = np.pad(mask, reach).astype(np.int16)
    out = np.zeros((M, Pn), dtype=np.int16)
    for dp in range(-reach, reach + 1):
        for dq in range(-reach, reach + 1):
            if dp or dq:
                out += pad[reach + dp:reach + dp + M, reach + dq:reach + dq + Pn]
    return out


def _sample_spacing(s: np.ndarray, phi: np.ndarray, radius: float, grid: np.ndarray) -> tuple[float, float]:
    """Median distance (mm) on the unwrapped surface (axial ``s`` mm, arc ``radius * phi``; the
    depth noise left out) between neighbouring samples along a profile and between neighbouring
    profiles (same pixel), from at most ~100 k pairs of the (profile, pixel) grid."""
    out = []
    for a, b in ((grid[:, :-1], grid[:, 1:]), (grid[:-1, :], grid[1:, :])):
        a, b = a.ravel(), b.ravel()
        ok = np.flatnonzero((a >= 0) & (b >= 0))
        ok = ok[:: max(1, len(ok) // 100_000)]
        dphi = (phi[a[ok]] - phi[b[ok]] + math.pi) % (2 * math.pi) - math.pi
        out.append(float(np.median(np.hypot(s[a[ok]] - s[b[ok]], radius * dphi))) if len(ok) else 1.0)
    return out[0], out[1]




def _shadowed_rays(surf: np.ndarray, prof: np.ndarray, pix: np.ndarray, lat: np.ndarray, skey: np.ndarray,
                   max_gap_mm: float) -> np.ndarray:
    """Tangent-plane positions (like ``lat``, mm) where the rays of pixels that returned nothing
    cross the surface, for pixels between two surface-level samples ``surf`` of one profile.

    A profile runs straight along the surface, so its rays cross the surface level at positions
    linear in the pixel index between two surface samples. Near a hole a ray that returns nothing
    went into the hole (the camera, off the laser plane, cannot see that part of the floor: the
    triangulation shadow, on one side of every hole) or was a random dropout (rare; the soft
    labels tolerate it). Counting these rays as "inside" keeps the labels symmetric about the
    hole; leaving them out, the shadowed side has only surface labels and the posterior mean is
    pulled toward the lit side (a common tangential bias, i.e. a rotation about the stage axis)."""
    if len(surf) < 2:
        return np.zeros((0, 2))
    o = surf[np.lexsort((pix[surf], prof[surf]))]
    a, b = o[:-1], o[1:]
    gap = pix[b].astype(np.int64) - pix[a].astype(np.int64)
    sel = (prof[a] == prof[b]) & (gap > 1) & (np.linalg.norm(lat[b] - lat[a], axis=1) < max_gap_mm)
    out = []
    for i, j, g in zip(a[sel], b[sel], gap[sel]):
        ks = np.arange(1, g)
        keys = int(prof[i]) * 1_000_000 + int(pix[i]) + ks
        pos = np.clip(np.searchsorted(skey, keys), 0, len(skey) - 1)
        missing = skey[pos] != keys
        if missing.any():
            t = (ks[missing] / g)[:, None]
            out.append(lat[i] + t * (lat[j] - lat[i]))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _thin(pts: np.ndarray, most: int = 5000) -> np.ndarray:
    """At most ``most`` samples, evenly thinned (dense scanners put thousands around each rim;
    a few thousand already pin the centre far below the pitch)."""
    if len(pts) <= most:
        return pts
    return pts[np.linspace(0, len(pts) - 1, most).astype(np.int64)]


def _centre_posterior(inside: np.ndarray, outside: np.ndarray, radius: float, guess: np.ndarray, half: float,
                      step: float, tau: float = 0.03, eps: float = 0.01) -> tuple[np.ndarray, np.ndarray, float]:
    """Posterior over the hole centre (tangent coordinates, mm) on a grid of +-``half`` around
    ``guess``: every floor sample must lie within ``radius`` of the centre and every surface
    sample outside it, each as a soft constraint ``eps + (1 - eps) sigmoid(margin / tau)``
    (``eps`` tolerates a mislabelled sample). Uniform prior. Returns the posterior mean, its
    covariance and the log evidence (for choosing the radius). Samples are exact positions on a
    lattice, so this is the minimum-mean-square-error centre given the labels; a rim-crossing
    fit would place each crossing halfway between lattice points and inherit the shadowing's
    one-sided gaps. Computed in Rust (``cvrepair::rim``, in parallel, with labels that cannot
    change the posterior over the grid pruned exactly)."""
    labels = []
    for name, a in (("inside", inside), ("outside", outside)):
        a = np.asarray(a, float)
        if a.size == 0:
            a = a.reshape(0, 2)
        if a.ndim != 2 or a.shape[1] != 2:
            raise InputError(f"hole centre posterior: {name} labels have shape {a.shape}; expected (n, 2) tangent-frame mm")
        labels.append(np.ascontiguousarray(a))
    mean, cov, log_evidence = _native.hole_centre_posterior(
        *labels, float(radius), (float(guess[0]), float(guess[1])), float(half), float(step), float(tau), float(eps))
    return np.asarray(mean), np.asarray(cov), float(log_evidence)


def _wide_posterior(inside: np.ndarray, outside: np.ndarray, radius: float, guess: np.ndarray,
                    fast: bool) -> tuple[np.ndarray, np.ndarray]:
    """The wide stage: posterior mean and covariance over +-1.2 mm at 0.04 mm about ``guess``
    (tangent mm). ``fast``: first every third candidate of that lattice (0.12 mm), then only the
    candidates within 0.36 mm of the best of them (a subset of the same lattice, so for a
    posterior with one mode narrower than that window, which a few hundred labels give, the
    result is the full grid's but for the mass beyond the window). Only for a dense scan's
    holes (both kinds of labels at the fast budget): with fewer labels the posterior is wide
    enough (the paper cell: 0.045 mm) that the full grid is cheap and used."""
    if not (fast and min(len(inside), len(outside)) >= COARSE_LABELS_FAST):
        mean, cov, _ = _centre_posterior(inside, outside, radius, guess, 1.2, 0.04)
        return mean, cov
    coarse, _, _ = _centre_posterior(inside, outside, radius, guess, 1.2, 0.12)
    k = np.clip(np.round((np.asarray(coarse) - guess) / 0.04), -21, 21)  # stay inside the +-1.2 mm lattice
    mean, cov, _ = _centre_posterior(inside, outside, radius, np.asarray(guess, float) + 0.04 * k, 0.36, 0.04)
    return mean, cov


def _fine_posterior(inside: np.ndarray, outside: np.ndarray, radius: float, guess: np.ndarray, half: float, step: float,
                    fast: bool) -> tuple[np.ndarray, np.ndarray]:
    """A fine stage: posterior mean and covariance over +-``half`` at ``step`` (mm) about
    ``guess``. ``fast``: every third candidate of that lattice first; when its posterior std is
    below a tenth of ``half`` (a dense scan's hole: ~0.01 mm), only the candidates within
    0.6 ``half`` of its mean (a subset of the same lattice, at least 6 std each way: the mass
    left out is below 1e-8) are evaluated."""
    if fast:
        c_mean, c_cov, _ = _centre_posterior(inside, outside, radius, guess, half, 3 * step)
        w = round(0.6 * half / step)  # window half-width in steps
        if math.sqrt(max(float(np.linalg.eigvalsh(c_cov).max()), 0.0)) <= w * step / 6:
            n_half = round(half / step)
            k = np.clip(np.round((np.asarray(c_mean) - guess) / step), -(n_half - w), n_half - w)
            mean, cov, _ = _centre_posterior(inside, outside, radius, np.asarray(guess, float) + step * k, w * step, step)
            return mean, cov
    mean, cov, _ = _centre_posterior(inside, outside, radius, guess, half, step)
    return mean, cov


def _radius_evidence(inside: np.ndarray, outside: np.ndarray, radius: float, guess: np.ndarray, fast: bool) -> float:
    """Log evidence of ``radius`` over +-1 mm at 0.1 mm about ``guess`` (tangent mm). ``fast``:
    every third candidate of that lattice first, then the candidates within 0.3 mm of the best
    (the same lattice; the mass beyond that window is what it leaves out). Only for a dense
    scan's holes, as :func:`_wide_posterior`."""
    if not (fast and min(len(inside), len(outside)) >= COARSE_LABELS_FAST):
        return _centre_posterior(inside, outside, radius, guess, 1.0, 0.1)[2]
    coarse, _, _ = _centre_posterior(inside, outside, radius, guess, 1.0, 0.3)
    k = np.clip(np.round((np.asarray(coarse) - guess) / 0.1), -7, 7)
    return _centre_posterior(inside, outside, radius, np.asarray(guess, float) + 0.1 * k, 0.3, 0.1)[2]


