//! The rim: where the height crosses half the floor depth between a surface sample and a
//! cavity sample (the rough circle's input), and the triangulation shadow (rays that returned
//! nothing between two surface samples of a profile).

use super::cavities::SampleGrid;

/// Neighbour steps (profile, pixel) searched for a surface-to-floor transition.
const RIM_STEPS: [(i64, i64); 8] = [(0, 1), (0, -1), (1, 0), (-1, 0), (0, 2), (0, -2), (2, 0), (-2, 0)];

/// What the rim-crossing search reads: the sample grid, each point's profile and pixel, height
/// `h` above the fitted cylinder (mm), the tangent coordinates (`s`, `y`) (mm; `y` given for the
/// points near the cavity), whether a point belongs to this cavity, the depth and surface
/// thresholds (mm) and the crossing level (half the floor depth, mm, negative).
pub(crate) struct RimContext<'a, Y: Fn(usize) -> f64, C: Fn(usize) -> bool> {
    pub grid: &'a SampleGrid,
    pub prof: &'a [i64],
    pub pix: &'a [i64],
    pub h: &'a [f64],
    pub s: &'a [f64],
    pub y: Y,
    pub cavity: C,
    pub depth_thr: f64,
    pub surface_tol: f64,
    pub level: f64,
}

/// Rim crossings in (s, y) mm: for each surface sample `a` of `cand` and each step, a sample
/// `b` of the cavity gives the point where the height crosses `level`, linearly between them; a
/// two-step pair only when the sample between is neither floor nor surface (then along
/// a -> mid -> b, on the segment that crosses the level).
pub(crate) fn rim_crossings<Y: Fn(usize) -> f64, C: Fn(usize) -> bool>(cand: &[usize], c: &RimContext<'_, Y, C>) -> Vec<[f64; 2]> {
    let lerp = |lo: usize, hi: usize, t: f64| [c.s[lo] + t * (c.s[hi] - c.s[lo]), (c.y)(lo) + t * ((c.y)(hi) - (c.y)(lo))];
    let mut rim = Vec::new();
    for &a in cand {
        let (pa, qa) = (c.prof[a], c.pix[a]);
        for (dp, dq) in RIM_STEPS {
            let Some(b) = c.grid.at(pa + dp, qa + dq) else { continue };
            if !(c.cavity)(b) {
                continue;
            }
            if dp.abs() + dq.abs() == 2 {
                if let Some(mid) = c.grid.at(pa + dp / 2, qa + dq / 2) {
                    let hm = c.h[mid];
                    if hm < -c.depth_thr || hm.abs() < c.surface_tol {
                        continue;
                    }
                    // a -> mid when the mid sample is already below the level, mid -> b otherwise
                    let (lo, hi) = if hm > c.level { (mid, b) } else { (a, mid) };
                    let (hl, hh) = (c.h[lo], c.h[hi]);
                    let t = if hl != hh { (hl - c.level) / (hl - hh) } else { 0.5 };
                    rim.push(lerp(lo, hi, t));
                    continue;
                }
            }
            let t = (c.h[a] - c.level) / (c.h[a] - c.h[b]);
            rim.push(lerp(a, b, t));
        }
    }
    rim
}

/// Tangent-plane positions (like `lat`, mm) where the rays of pixels that returned nothing cross
/// the surface, for pixels between two surface-level samples `surf` (indices into `prof`, `pix`,
/// `lat`) of one profile less than `max_gap_mm` apart.
///
/// A profile runs straight along the surface, so its rays cross the surface level at positions
/// linear in the pixel index between two surface samples. Near a hole a ray that returns nothing
/// went into the hole (the camera, off the laser plane, cannot see that part of the floor: the
/// triangulation shadow, on one side of every hole) or was a random dropout (rare; the soft
/// labels tolerate it). Counting these rays as "inside" keeps the labels symmetric about the
/// hole; leaving them out, the shadowed side has only surface labels and the posterior mean is
/// pulled toward the lit side (a common tangential bias, a rotation about the stage axis).
pub(crate) fn shadowed_rays(surf: &[usize], prof: &[i64], pix: &[i64], lat: &[[f64; 2]], grid: &SampleGrid, max_gap_mm: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    if surf.len() < 2 {
        return out;
    }
    let mut o = surf.to_vec();
    o.sort_by_key(|&k| (prof[k], pix[k]));
    for w in o.windows(2) {
        let (i, j) = (w[0], w[1]);
        let gap = pix[j] - pix[i];
        let apart = ((lat[j][0] - lat[i][0]).powi(2) + (lat[j][1] - lat[i][1]).powi(2)).sqrt();
        if prof[i] != prof[j] || gap <= 1 || apart >= max_gap_mm {
            continue;
        }
        for k in 1..gap {
            if grid.at(prof[i], pix[i] + k).is_none() {
                let t = k as f64 / gap as f64;
                out.push([lat[i][0] + t * (lat[j][0] - lat[i][0]), lat[i][1] + t * (lat[j][1] - lat[i][1])]);
            }
        }
    }
    out
}
