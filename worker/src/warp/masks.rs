//! The pixels of an in-between frame that warping cannot do well, in the paper's order
//! (§4.1 step 4, docs/render-spec.md B5), and the split rule (B6).
//!
//! * (a) **slow pixel flow**: |PF| below [`MaskParams::slow_flow_deg_s`] (0.5 deg/s): the eye
//!   sees the resampling blur of slowly moving patterns.
//! * (b) **specular objects** whose two warped predictions differ visibly, decided once per
//!   segment at its middle frame by [`select_specular_objects`] and applied to that object's
//!   item-buffer pixels in every in-between of the segment — all of them (the paper's rule), or
//!   with [`MaskParams::specular_pixel_contrast`] > 0 only those where the frame's two
//!   predictions disagree (`specular_pixels_to_trace`).
//! * (c) **holes** that neither keyframe covers, plus item-buffer validation failures.
//!
//! [`InbetweenMasks::build`] assigns every pixel one reason in that priority (the report's
//! Table 1 counts); [`global_measure`] is the AQM share that decides a split.
//!
//! JND scale [docs/aqm-spec.md §3.14]: P(n JND) = 1 − 4⁻ⁿ, so 1 JND = 0.75, 2 JND = 0.9375.

use std::collections::{BTreeMap, VecDeque};

use glimpse_common::frame::{BACKGROUND_ID, Frame, PixelMask};

use crate::aqm::flow::VelocityMap;
use serde::{Deserialize, Serialize};

/// Denominator of the global measure (B6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SplitDenominator {
    /// All pixels of the frame, masked ones counting as no difference (default).
    #[default]
    AllPixels,
    /// Only the unmasked pixels.
    Unmasked,
}

/// Parameters of the masks and the split rule, with the seed's defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaskParams {
    /// Mask (a): pixel-flow speed below this is ray traced, deg/s.
    pub slow_flow_deg_s: f64,
    /// Mask (b) rule (i): a connected group over this many JND selects the object.
    pub specular_jnd: f64,
    /// Mask (b) rule (ii): more than this share of the object's pixels over 1 JND selects it.
    pub specular_fraction: f64,
    /// Smallest connected group (8-connected pixels) that counts for rule (i).
    pub specular_min_group_px: u32,
    /// Mask (b) per pixel (`specular_pixels_to_trace`): a selected object's pixels are ray
    /// traced only where the local contrast of its two predictions' difference exceeds this;
    /// 0 traces the whole object.
    pub specular_pixel_contrast: f64,
    /// Radius of the window the per-pixel test averages the difference over, pixels.
    pub specular_pixel_window_px: u32,
    /// Radius the per-pixel test's disagreeing pixels are dilated by, pixels. 0 by default:
    /// the test's window already reaches 2 px around a disagreement, and on the atrium
    /// (640×360, 101 frames, balanced) a 1-px ring cost 53 CPU s (2.89× → 3.17× less than
    /// `full` without it) for 0.3 points of mean d_AQM (2.68 → 2.99 %).
    pub specular_pixel_dilate_px: u32,
    /// A pixel of a selected object that only one warp covers is kept warped when the surface
    /// point is seen from that warp's keyframe under at most this angle to the frame's view
    /// direction, degrees (its view-dependent shading has barely changed); otherwise it is
    /// traced.
    pub specular_one_sided_max_deg: f64,
    /// Split a segment when the global measure exceeds this, percent.
    pub split_threshold_pct: f64,
    pub split_denominator: SplitDenominator,
}

impl Default for MaskParams {
    fn default() -> Self {
        MaskParams {
            slow_flow_deg_s: 0.5,
            specular_jnd: 2.0,
            specular_fraction: 0.25,
            specular_min_group_px: 1,
            specular_pixel_contrast: 0.0,
            specular_pixel_window_px: 2,
            specular_pixel_dilate_px: 0,
            specular_one_sided_max_deg: 2.0,
            split_threshold_pct: 10.0,
            split_denominator: SplitDenominator::AllPixels,
        }
    }
}

/// Detection probability of `jnd` just-noticeable differences: 1 − 4^−jnd.
pub fn probability_of_jnd(jnd: f64) -> f64 {
    1.0 - 0.25f64.powf(jnd)
}

/// JND of a detection probability: −log₄(1 − P), P clamped to ≤ 1 − 1e-12.
pub fn jnd_of_probability(p: f64) -> f64 {
    let p = if p.is_finite() {
        p.clamp(0.0, 1.0 - 1e-12)
    } else {
        0.0
    };
    ((1.0 - p).ln() / 0.25f64.ln()).max(0.0)
}

/// Mask (a) from the frame's pixel-flow velocity ([`crate::aqm::flow::pixel_flow`], deg/s):
/// pixels slower than `threshold_deg_s`.
pub fn slow_mask_from_velocity(
    velocity: &VelocityMap,
    width: u32,
    height: u32,
    threshold_deg_s: f64,
) -> PixelMask {
    let speed: Vec<f32> = velocity
        .data
        .iter()
        .map(|v| (v[0] * v[0] + v[1] * v[1]).sqrt())
        .collect();
    slow_mask(&speed, width, height, threshold_deg_s)
}

/// Mask (a): pixels whose flow speed (deg/s) is below `threshold_deg_s`. A non-finite speed
/// counts as slow (ray tracing is always safe).
pub fn slow_mask(speed_deg_s: &[f32], width: u32, height: u32, threshold_deg_s: f64) -> PixelMask {
    let mut m = PixelMask::empty(width, height);
    for (i, &s) in speed_deg_s.iter().enumerate().take(m.len_pixels()) {
        if s.is_nan() || (s as f64) < threshold_deg_s {
            m.set(i, true);
        }
    }
    m
}

/// Why a specular object was selected for ray tracing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpecularReason {
    /// (i): a connected group of its pixels is over [`MaskParams::specular_jnd`].
    GroupOverJnd,
    /// (ii): more than [`MaskParams::specular_fraction`] of its pixels are over 1 JND.
    FractionOver1Jnd,
}

/// The decision for one specular candidate at a segment's middle frame (logged).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpecularDecision {
    pub(crate) object_id: u32,
    /// The object's pixels the test looked at (not already taken by mask a).
    pub(crate) pixels: u64,
    /// Largest JND over those pixels.
    pub max_jnd: f64,
    /// Share of those pixels over 1 JND.
    pub fraction_over_1jnd: f64,
    /// `None`: the object stays image-based.
    pub reason: Option<SpecularReason>,
}

/// The specular objects of one segment that must be ray traced in all its in-betweens.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SpecularSelection {
    /// One entry per candidate object, by ascending id.
    pub decisions: Vec<SpecularDecision>,
}

impl SpecularSelection {
    pub fn is_selected(&self, object_id: u32) -> bool {
        self.decisions
            .binary_search_by_key(&object_id, |d| d.object_id)
            .is_ok_and(|i| self.decisions[i].reason.is_some())
    }

    #[cfg(test)]
    pub(crate) fn selected_ids(&self) -> Vec<u32> {
        self.decisions
            .iter()
            .filter(|d| d.reason.is_some())
            .map(|d| d.object_id)
            .collect()
    }

    /// Mask (b) of an in-between: its item-buffer pixels that show a selected object.
    pub fn mask(&self, item_buffer: &Frame) -> PixelMask {
        let mut m = PixelMask::empty(item_buffer.width(), item_buffer.height());
        if self.decisions.iter().all(|d| d.reason.is_none()) {
            return m;
        }
        for (i, &id) in item_buffer
            .object_id
            .iter()
            .enumerate()
            .take(m.len_pixels())
        {
            if id != BACKGROUND_ID && self.is_selected(id) {
                m.set(i, true);
            }
        }
        m
    }
}

/// True if the item buffer shows any specular material: otherwise the specular test is skipped.
pub fn has_specular_pixels(item_buffer: &Frame) -> bool {
    item_buffer.material_class.iter().any(|c| c.is_specular())
}

/// Decide mask (b) once per segment (B5): at the middle frame, with the AQM probability map
/// `pmap` of its two warped predictions, its item buffer, and mask (a) of that frame.
///
/// Candidates are objects with a specular material class in the item buffer. Per candidate,
/// over its pixels not in `slow`: (i) any 8-connected group of at least
/// `specular_min_group_px` pixels with P > P(`specular_jnd`) selects it; otherwise (ii) it is
/// selected if the share with P > 0.75 exceeds `specular_fraction`.
pub fn select_specular_objects(
    pmap: &[f32],
    item_buffer: &Frame,
    slow: &PixelMask,
    params: &MaskParams,
) -> SpecularSelection {
    let (w, h) = (item_buffer.width() as usize, item_buffer.height() as usize);
    let n = w * h;
    if pmap.len() != n || item_buffer.object_id.len() != n || slow.len_pixels() != n {
        tracing::warn!("specular test: PMap, item buffer and mask sizes differ; nothing selected");
        return SpecularSelection::default();
    }
    let ids = &item_buffer.object_id;
    let mut candidate: BTreeMap<u32, (u64, f64, u64)> = BTreeMap::new();
    for i in 0..n {
        if ids[i] != BACKGROUND_ID && item_buffer.material_class[i].is_specular() {
            candidate.entry(ids[i]).or_insert((0, 0.0, 0));
        }
    }
    if candidate.is_empty() {
        return SpecularSelection::default();
    }
    let p_group = probability_of_jnd(params.specular_jnd);
    let p_one = probability_of_jnd(1.0);
    let p = |i: usize| {
        let v = pmap[i] as f64;
        if v.is_finite() { v } else { 0.0 }
    };
    let considered_px: Vec<bool> = (0..n)
        .map(|i| candidate.contains_key(&ids[i]) && !slow.get(i))
        .collect();
    let considered = |i: usize| considered_px[i];
    for i in 0..n {
        if considered(i)
            && let Some(c) = candidate.get_mut(&ids[i])
        {
            c.0 += 1;
            c.1 = c.1.max(jnd_of_probability(p(i)));
            if p(i) > p_one {
                c.2 += 1;
            }
        }
    }
    // Rule (i): connected groups of over-threshold pixels of one object.
    let mut group_hit: BTreeMap<u32, bool> = BTreeMap::new();
    let over = |i: usize| considered(i) && p(i) > p_group;
    let min_group = params.specular_min_group_px.max(1) as usize;
    let mut seen = vec![false; n];
    let mut queue = VecDeque::new();
    for start in 0..n {
        if seen[start] || !over(start) || group_hit.get(&ids[start]).copied().unwrap_or(false) {
            continue;
        }
        let id = ids[start];
        let mut size = 0usize;
        seen[start] = true;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            size += 1;
            if size >= min_group {
                break;
            }
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && ids[j] == id && over(j) {
                        seen[j] = true;
                        queue.push_back(j);
                    }
                }
            }
        }
        queue.clear();
        if size >= min_group {
            group_hit.insert(id, true);
        }
    }
    let decisions = candidate
        .into_iter()
        .map(|(object_id, (pixels, max_jnd, over1))| {
            let fraction = if pixels > 0 {
                over1 as f64 / pixels as f64
            } else {
                0.0
            };
            let reason = if group_hit.get(&object_id).copied().unwrap_or(false) {
                Some(SpecularReason::GroupOverJnd)
            } else if pixels > 0 && fraction > params.specular_fraction {
                Some(SpecularReason::FractionOver1Jnd)
            } else {
                None
            };
            tracing::debug!(object_id, max_jnd, fraction, ?reason, "specular test");
            SpecularDecision {
                object_id,
                pixels,
                max_jnd,
                fraction_over_1jnd: fraction,
                reason,
            }
        })
        .collect();
    SpecularSelection { decisions }
}

/// Summed-area table of `v` (w × h, row-major): `(w+1)·(h+1)` entries, 0 on the first row and
/// column.
fn summed_area(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    let mut s = vec![0.0; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += v[y * w + x];
            s[(y + 1) * (w + 1) + x + 1] = s[y * (w + 1) + x + 1] + row;
        }
    }
    s
}

/// Σ of the window of radius `r` around (x, y), clipped to the image, from a summed-area table.
fn window_sum(s: &[f64], w: usize, h: usize, x: usize, y: usize, r: usize) -> f64 {
    let (x0, y0) = (x.saturating_sub(r), y.saturating_sub(r));
    let (x1, y1) = ((x + r + 1).min(w), (y + r + 1).min(h));
    let at = |xx: usize, yy: usize| s[yy * (w + 1) + xx];
    at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0)
}

/// Mask (b) per pixel in one in-between: of `object_mask` (the pixels of the segment's selected
/// specular objects), the ones to ray trace.
///
/// `vd_a`, `vd_b` are the view-dependent parts of the frame predicted from each keyframe (the
/// warp of its full radiance minus the warp of its view-independent part); `agree` marks the
/// pixels where both warps show the same surface; `near_one_sided` the pixels only one warp
/// covers, from a keyframe whose view of the point differs little from the frame's (kept
/// warped: the view-dependent shading has barely changed); `adapt` is the composited frame, whose local mean luminance is the
/// adaptation level. A pixel is traced when the two predictions cannot be compared there
/// (neither in `agree` nor in `near_one_sided`) or when |mean Δ| / L_adapt >
/// `specular_pixel_contrast`,
/// with Δ = Y(vd_a) − Y(vd_b) averaged over the object's comparable pixels in a window of radius
/// `specular_pixel_window_px` (independent keyframe noise averages out; a moved highlight or
/// reflection does not) and L_adapt the window's mean luminance (at least 5 % of the frame's
/// mean). Those pixels are dilated by `specular_pixel_dilate_px` within the object. Where the
/// predictions agree, the warped blend of the two is used. A contrast of 0 returns the whole
/// object.
pub(crate) fn specular_pixels_to_trace(
    object_mask: &PixelMask,
    vd_a: &[[f32; 3]],
    vd_b: &[[f32; 3]],
    agree: &PixelMask,
    near_one_sided: &PixelMask,
    adapt: &[[f32; 3]],
    params: &MaskParams,
) -> PixelMask {
    let (w, h) = (object_mask.width as usize, object_mask.height as usize);
    let n = w * h;
    let threshold = params.specular_pixel_contrast;
    if threshold.is_nan()
        || threshold <= 0.0
        || vd_a.len() != n
        || vd_b.len() != n
        || adapt.len() != n
        || agree.len_pixels() != n
        || near_one_sided.len_pixels() != n
        || object_mask.count() == 0
    {
        return object_mask.clone();
    }
    let finite = |v: f32| if v.is_finite() { v as f64 } else { 0.0 };
    let lum = |p: [f32; 3]| finite(crate::aqm::display::luminance(p));
    let comparable = |i: usize| object_mask.get(i) && agree.get(i);
    let diff: Vec<f64> = (0..n)
        .map(|i| {
            if comparable(i) {
                lum(vd_a[i]) - lum(vd_b[i])
            } else {
                0.0
            }
        })
        .collect();
    let count: Vec<f64> = (0..n).map(|i| f64::from(u8::from(comparable(i)))).collect();
    let y: Vec<f64> = adapt.iter().map(|&p| lum(p).max(0.0)).collect();
    let floor = (0.05 * y.iter().sum::<f64>() / n as f64).max(1e-12);
    let (sd, sc, sy) = (
        summed_area(&diff, w, h),
        summed_area(&count, w, h),
        summed_area(&y, w, h),
    );
    let r = params.specular_pixel_window_px as usize;
    let mut disagree = vec![0.0f64; n];
    for yy in 0..h {
        for x in 0..w {
            let i = yy * w + x;
            if !object_mask.get(i) {
                continue;
            }
            let hit = if !agree.get(i) {
                !near_one_sided.get(i)
            } else {
                let c = window_sum(&sc, w, h, x, yy, r).max(1.0);
                let mean_d = window_sum(&sd, w, h, x, yy, r) / c;
                let (x0, y0) = (x.saturating_sub(r), yy.saturating_sub(r));
                let area = (((x + r + 1).min(w) - x0) * ((yy + r + 1).min(h) - y0)) as f64;
                let l_adapt = (window_sum(&sy, w, h, x, yy, r) / area).max(floor);
                mean_d.abs() / l_adapt > threshold
            };
            disagree[i] = f64::from(u8::from(hit));
        }
    }
    let sdis = summed_area(&disagree, w, h);
    let dilate = params.specular_pixel_dilate_px as usize;
    let mut out = PixelMask::empty(object_mask.width, object_mask.height);
    for yy in 0..h {
        for x in 0..w {
            let i = yy * w + x;
            if object_mask.get(i) && window_sum(&sdis, w, h, x, yy, dilate) > 0.5 {
                out.set(i, true);
            }
        }
    }
    out
}

/// Pixels of one frame by the reason they are ray traced or derived (report Table 1, B9): each
/// pixel has exactly one reason, in the priority keyframe > slow > specular > holes >
/// validation > IBR-derived.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReasonCounts {
    /// All pixels of a keyframe.
    pub keyframe: u64,
    pub slow: u64,
    pub specular: u64,
    pub holes: u64,
    pub validation: u64,
    /// Derived by warping (not ray traced).
    pub ibr: u64,
}

impl ReasonCounts {
    /// A keyframe: every pixel ray traced, reason "keyframe".
    pub fn keyframe(pixels: u64) -> ReasonCounts {
        ReasonCounts {
            keyframe: pixels,
            ..ReasonCounts::default()
        }
    }
    pub fn total(&self) -> u64 {
        self.keyframe + self.slow + self.specular + self.holes + self.validation + self.ibr
    }
    pub fn ray_traced(&self) -> u64 {
        self.keyframe + self.slow + self.specular + self.holes + self.validation
    }
    /// Percentages of the frame: (keyframe, slow, specular, IBR occlusions = holes +
    /// validation, IBR-derived); they sum to 100 (0 for an empty frame).
    pub fn percentages(&self) -> [f64; 5] {
        let t = self.total();
        if t == 0 {
            return [0.0; 5];
        }
        let pct = |v: u64| 100.0 * v as f64 / t as f64;
        [
            pct(self.keyframe),
            pct(self.slow),
            pct(self.specular),
            pct(self.holes + self.validation),
            pct(self.ibr),
        ]
    }
}

/// The masks of one in-between, each pixel assigned one reason in the priority
/// slow > specular > holes > validation (the masks are disjoint).
#[derive(Clone, Debug, PartialEq)]
pub struct InbetweenMasks {
    pub slow: PixelMask,
    pub specular: PixelMask,
    pub holes: PixelMask,
    pub validation: PixelMask,
    /// Everything to ray trace: the union of the four.
    pub ray_trace: PixelMask,
    pub counts: ReasonCounts,
}

impl InbetweenMasks {
    /// Combine the raw masks (which may overlap) of one frame. All must have the same size.
    pub fn build(
        slow: &PixelMask,
        specular: &PixelMask,
        holes: &PixelMask,
        validation: &PixelMask,
    ) -> InbetweenMasks {
        let (w, h) = (slow.width, slow.height);
        let n = slow.len_pixels();
        let mut out = InbetweenMasks {
            slow: PixelMask::empty(w, h),
            specular: PixelMask::empty(w, h),
            holes: PixelMask::empty(w, h),
            validation: PixelMask::empty(w, h),
            ray_trace: PixelMask::empty(w, h),
            counts: ReasonCounts::default(),
        };
        let get = |m: &PixelMask, i: usize| m.len_pixels() == n && m.get(i);
        for i in 0..n {
            let (mask, count) = if get(slow, i) {
                (&mut out.slow, &mut out.counts.slow)
            } else if get(specular, i) {
                (&mut out.specular, &mut out.counts.specular)
            } else if get(holes, i) {
                (&mut out.holes, &mut out.counts.holes)
            } else if get(validation, i) {
                (&mut out.validation, &mut out.counts.validation)
            } else {
                out.counts.ibr += 1;
                continue;
            };
            mask.set(i, true);
            *count += 1;
            out.ray_trace.set(i, true);
        }
        out
    }
}

/// B6: the percentage of pixels not in `masked` with P > 0.75 (1 JND), over all pixels or over
/// the unmasked ones. 0 for an empty denominator.
pub fn global_measure(pmap: &[f32], masked: &PixelMask, denominator: SplitDenominator) -> f64 {
    let n = pmap.len().min(masked.len_pixels());
    let p_one = probability_of_jnd(1.0);
    let mut over = 0u64;
    let mut unmasked = 0u64;
    for (i, &p) in pmap.iter().enumerate().take(n) {
        if masked.get(i) {
            continue;
        }
        unmasked += 1;
        if (p as f64) > p_one {
            over += 1;
        }
    }
    let denom = match denominator {
        SplitDenominator::AllPixels => n as u64,
        SplitDenominator::Unmasked => unmasked,
    };
    if denom == 0 {
        0.0
    } else {
        100.0 * over as f64 / denom as f64
    }
}

/// Split the segment when the global measure exceeds the threshold.
pub fn should_split(global_measure_pct: f64, params: &MaskParams) -> bool {
    global_measure_pct > params.split_threshold_pct
}
