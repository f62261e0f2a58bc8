//! Compositing the two warped keyframes k′ (from k0) and k″ (from kN) into in-between j
//! (docs/render-spec.md B4), with validation against frame j's item buffer (B3.5) and the identical hole
//! filling the AQM needs (B6).
//!
//! Per pixel: both holes → hole; one hole → the other; the two *agree* (same id, depths within
//! 1 %) → blend by w = t / max(stretch, 1), so shading passes smoothly from one keyframe to the
//! other and the less magnified source counts more; they *disagree* → the nearer surface (the
//! farther one is hidden in the target view), or at a contact line (depths agree, ids differ)
//! the larger w. The segment ends (t_B = 0 or 1) return that keyframe's warp verbatim.

use glimpse_common::camera::Camera;
use glimpse_common::frame::{BACKGROUND_ID, Frame, MaterialClass, PixelMask};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::reproject::WarpedFrame;

/// Parameters of compositing and validation, with the docs/render-spec.md defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CompositeParams {
    /// Two samples are the same surface when their depths differ by at most this fraction of
    /// the smaller one (and their ids match).
    pub depth_agree: f64,
    /// Check the composite against the in-between's item buffer (B3.5).
    pub validate: bool,
    /// Validation fails when the depth differs from the item buffer's by more than this
    /// fraction.
    pub validate_depth_rel: f64,
}

impl Default for CompositeParams {
    fn default() -> Self {
        CompositeParams {
            depth_agree: 0.01,
            validate: true,
            validate_depth_rel: 0.02,
        }
    }
}

/// An in-between frame predicted from its two keyframes.
#[derive(Clone, Debug, PartialEq)]
pub struct Composited {
    pub(crate) camera: Camera,
    /// Linear RGB radiance (0 in holes).
    pub radiance: Vec<[f32; 3]>,
    /// View depth, +∞ for background and holes.
    pub depth: Vec<f32>,
    pub object_id: Vec<u32>,
    pub material_class: Vec<MaterialClass>,
    /// Share of k′ (from k0) in each pixel; k″ has 1 − it. 0 in holes.
    pub weight_a: Vec<f32>,
    /// Pixels neither keyframe could supply (mask reason c, "holes").
    pub holes: PixelMask,
    /// Pixels whose id or depth disagree with the item buffer (reason c, "validation").
    pub validation: PixelMask,
}

impl Composited {
    pub fn pixel_count(&self) -> usize {
        self.radiance.len()
    }

    /// The composite as a frame, e.g. the base a masked ray-trace task starts from. Hole and
    /// validation pixels are black background (they are in the mask to be traced).
    pub(crate) fn to_frame(&self) -> Frame {
        let mut frame = Frame {
            camera: self.camera,
            radiance: self.radiance.clone(),
            depth: self.depth.clone(),
            object_id: self.object_id.clone(),
            material_class: self.material_class.clone(),
        };
        for i in self.holes.indices().chain(self.validation.indices()) {
            frame.radiance[i] = [0.0; 3];
            frame.depth[i] = f32::INFINITY;
            frame.object_id[i] = BACKGROUND_ID;
            frame.material_class[i] = MaterialClass::Diffuse;
        }
        frame
    }
}

/// Temporal weight t_B = j/N of kN for in-between j of segment (0..N); t_A = 1 − t_B.
pub fn time_weight_b(j: u32, n: u32) -> f64 {
    if n == 0 {
        0.0
    } else {
        (j.min(n) as f64) / n as f64
    }
}

/// Two samples are the same surface.
fn depths_agree(a: f32, b: f32, tol: f64) -> bool {
    if a == f32::INFINITY || b == f32::INFINITY {
        return a == b;
    }
    let (a, b) = (a as f64, b as f64);
    (a - b).abs() <= tol * a.min(b)
}

/// Composite `a` = k′ (warp of k0) and `b` = k″ (warp of kN) for an in-between with
/// t_B = `t_b` ([`time_weight_b`]). When `item_buffer` is given and `params.validate` is on,
/// pixels that disagree with it go to [`Composited::validation`].
///
/// If `b` does not have `a`'s size it is ignored (treated as all holes).
pub fn composite(
    a: &WarpedFrame,
    b: &WarpedFrame,
    t_b: f64,
    item_buffer: Option<&Frame>,
    params: &CompositeParams,
) -> Composited {
    let n = a.pixel_count();
    let b_usable = b.pixel_count() == n && b.width() == a.width();
    if !b_usable {
        tracing::warn!("composite: the two warps differ in size; using the first only");
    }
    let t_b = if t_b.is_finite() {
        t_b.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let t_a = 1.0 - t_b;

    struct Px {
        rgb: [f32; 3],
        depth: f32,
        id: u32,
        class: MaterialClass,
        weight_a: f32,
        hole: bool,
    }
    let from = |w: &WarpedFrame, i: usize, weight_a: f32| Px {
        rgb: w.radiance[i],
        depth: w.depth[i],
        id: w.object_id[i],
        class: w.material_class[i],
        weight_a,
        hole: false,
    };
    let pixels: Vec<Px> = (0..n)
        .into_par_iter()
        .map(|i| {
            let ha = a.holes.get(i);
            let hb = !b_usable || b.holes.get(i);
            // Segment ends: that keyframe's warp exactly (its holes stay holes).
            if t_b == 0.0 || !b_usable {
                return if ha { hole_px() } else { from(a, i, 1.0) };
            }
            if t_b == 1.0 {
                return if hb { hole_px() } else { from(b, i, 0.0) };
            }
            match (ha, hb) {
                (true, true) => return hole_px(),
                (false, true) => return from(a, i, 1.0),
                (true, false) => return from(b, i, 0.0),
                (false, false) => {}
            }
            let wa = t_a / (a.stretch[i] as f64).max(1.0);
            let wb = t_b / (b.stretch[i] as f64).max(1.0);
            let same_depth = depths_agree(a.depth[i], b.depth[i], params.depth_agree);
            if same_depth && a.object_id[i] == b.object_id[i] && wa + wb > 0.0 {
                let sa = wa / (wa + wb);
                let sb = 1.0 - sa;
                let (ca, cb) = (a.radiance[i], b.radiance[i]);
                let mix = |k: usize| (sa * ca[k] as f64 + sb * cb[k] as f64) as f32;
                let depth = if a.depth[i].is_finite() {
                    (sa * a.depth[i] as f64 + sb * b.depth[i] as f64) as f32
                } else {
                    a.depth[i]
                };
                return Px {
                    rgb: [mix(0), mix(1), mix(2)],
                    depth,
                    id: a.object_id[i],
                    class: if wa >= wb {
                        a.material_class[i]
                    } else {
                        b.material_class[i]
                    },
                    weight_a: sa as f32,
                    hole: false,
                };
            }
            let take_a = if same_depth {
                wa >= wb
            } else {
                a.depth[i] <= b.depth[i]
            };
            if take_a {
                from(a, i, 1.0)
            } else {
                from(b, i, 0.0)
            }
        })
        .collect();
    fn hole_px() -> Px {
        Px {
            rgb: [0.0; 3],
            depth: f32::INFINITY,
            id: BACKGROUND_ID,
            class: MaterialClass::Diffuse,
            weight_a: 0.0,
            hole: true,
        }
    }

    let (w, h) = (a.width(), a.height());
    let mut out = Composited {
        camera: a.camera,
        radiance: Vec::with_capacity(n),
        depth: Vec::with_capacity(n),
        object_id: Vec::with_capacity(n),
        material_class: Vec::with_capacity(n),
        weight_a: Vec::with_capacity(n),
        holes: PixelMask::empty(w, h),
        validation: PixelMask::empty(w, h),
    };
    for (i, p) in pixels.into_iter().enumerate() {
        out.radiance.push(p.rgb);
        out.depth.push(p.depth);
        out.object_id.push(p.id);
        out.material_class.push(p.class);
        out.weight_a.push(p.weight_a);
        if p.hole {
            out.holes.set(i, true);
        }
    }
    if params.validate
        && let Some(item) = item_buffer
    {
        out.validation = validation_failures(&out, item, params.validate_depth_rel);
    }
    out
}

/// B3.5: non-hole pixels whose id differs from the item buffer's, or whose depth differs by
/// more than `depth_rel` of the item buffer's depth. An item buffer of another size fails every
/// pixel (the composite cannot be trusted against it).
fn validation_failures(c: &Composited, item: &Frame, depth_rel: f64) -> PixelMask {
    let (w, h) = (c.camera.width, c.camera.height);
    let n = c.pixel_count();
    if item.pixel_count() != n || item.width() != w || item.depth.len() != n {
        return c.holes.complement();
    }
    let bad: Vec<bool> = (0..n)
        .into_par_iter()
        .map(|i| {
            if c.holes.get(i) {
                return false;
            }
            if c.object_id[i] != item.object_id[i] {
                return true;
            }
            let (d, e) = (c.depth[i], item.depth[i]);
            if d == f32::INFINITY || e == f32::INFINITY {
                return d != e;
            }
            let within = (d as f64 - e as f64).abs() <= depth_rel * e as f64;
            !within
        })
        .collect();
    let mut mask = PixelMask::empty(w, h);
    for (i, b) in bad.into_iter().enumerate() {
        if b {
            mask.set(i, true);
        }
    }
    mask
}

/// The two warps as AQM inputs (B6): holes filled identically in both, so that a hole in one
/// warp cannot create a difference. A pixel missing in one warp takes the other's value; a
/// pixel missing in both takes, in both, the push–pull average of the valid neighbours of the
/// mean of the two.
pub fn fill_holes_for_aqm(a: &WarpedFrame, b: &WarpedFrame) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let n = a.pixel_count();
    let b_ok = b.pixel_count() == n;
    let mut ra = a.radiance.clone();
    let mut rb = if b_ok {
        b.radiance.clone()
    } else {
        a.radiance.clone()
    };
    let mut known = vec![false; n];
    let mut mean = vec![[0.0f32; 3]; n];
    for i in 0..n {
        let ha = a.holes.get(i);
        let hb = !b_ok || b.holes.get(i);
        match (ha, hb) {
            (true, false) => ra[i] = rb[i],
            (false, true) => rb[i] = ra[i],
            _ => {}
        }
        if !(ha && hb) {
            known[i] = true;
            for k in 0..3 {
                mean[i][k] = 0.5 * (ra[i][k] + rb[i][k]);
            }
        }
    }
    let filled = push_pull(&mean, &known, a.width() as usize, a.height() as usize);
    for i in 0..n {
        if !known[i] {
            ra[i] = filled[i];
            rb[i] = filled[i];
        }
    }
    (ra, rb)
}

/// 3×3 median per channel (borders clamped), row-parallel and deterministic. Applied to both
/// AQM inputs of a segment evaluation, it removes isolated Monte-Carlo outliers (fireflies of
/// glossy and area-light sampling, which differ between the two keyframes' noise) so that the
/// AQM measures warping error rather than sampling noise, while edges, highlights and
/// reflections wider than a pixel survive.
pub(crate) fn median3x3(values: &[[f32; 3]], w: usize, h: usize) -> Vec<[f32; 3]> {
    let mut out = vec![[0.0f32; 3]; values.len()];
    if w == 0 || h == 0 || values.len() != w * h {
        return values.to_vec();
    }
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let ys = [y.saturating_sub(1), y, (y + 1).min(h - 1)];
        for (x, o) in row.iter_mut().enumerate() {
            let xs = [x.saturating_sub(1), x, (x + 1).min(w - 1)];
            for c in 0..3 {
                let mut v = [0.0f32; 9];
                let mut k = 0;
                for &yy in &ys {
                    for &xx in &xs {
                        v[k] = values[yy * w + xx][c];
                        k += 1;
                    }
                }
                v.sort_unstable_by(f32::total_cmp);
                o[c] = v[4];
            }
        }
    });
    out
}

/// Push–pull hole filling: average the known pixels down a 2×2 pyramid, then fill each unknown
/// pixel from the coarsest level that has a value there. All unknown → zeros.
pub fn push_pull(
    values: &[[f32; 3]],
    known: &[bool],
    width: usize,
    height: usize,
) -> Vec<[f32; 3]> {
    // Level 0.
    // (width, height, values, weights) per pyramid level.
    type Level = (usize, usize, Vec<[f64; 3]>, Vec<f64>);
    let mut levels: Vec<Level> = Vec::new();
    let v0: Vec<[f64; 3]> = values
        .iter()
        .zip(known)
        .map(|(c, &k)| {
            if k {
                [c[0] as f64, c[1] as f64, c[2] as f64]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    let w0: Vec<f64> = known.iter().map(|&k| if k { 1.0 } else { 0.0 }).collect();
    levels.push((width, height, v0, w0));
    while {
        let (w, h, _, _) = levels.last().expect("level 0 exists");
        *w > 1 || *h > 1
    } {
        let (w, h, v, wt) = levels.last().expect("level exists");
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        let mut nv = vec![[0.0; 3]; nw * nh];
        let mut nwt = vec![0.0; nw * nh];
        for y in 0..*h {
            for x in 0..*w {
                let (i, j) = (y * w + x, (y / 2) * nw + x / 2);
                for k in 0..3 {
                    nv[j][k] += wt[i] * v[i][k];
                }
                nwt[j] += wt[i];
            }
        }
        for j in 0..nw * nh {
            if nwt[j] > 0.0 {
                for k in 0..3 {
                    nv[j][k] /= nwt[j];
                }
                nwt[j] = 1.0;
            }
        }
        levels.push((nw, nh, nv, nwt));
    }
    // Pull: fill unknowns from the parent, coarse to fine.
    for l in (0..levels.len() - 1).rev() {
        let (upper, lower) = levels.split_at_mut(l + 1);
        let (w, h, v, wt) = &mut upper[l];
        let (pw, _, pv, pwt) = &lower[0];
        for y in 0..*h {
            for x in 0..*w {
                let i = y * *w + x;
                let j = (y / 2) * pw + x / 2;
                if wt[i] == 0.0 && pwt[j] > 0.0 {
                    v[i] = pv[j];
                    wt[i] = 1.0;
                }
            }
        }
    }
    levels[0]
        .2
        .iter()
        .zip(&levels[0].3)
        .map(|(c, &w)| {
            if w > 0.0 {
                [c[0] as f32, c[1] as f32, c[2] as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}
