//! Temporal photon collection (docs/render-spec.md A5) and segmentation (A6).
//!
//! For each frame k and lighting-mesh element t the window W_t(k) of frames whose photons are
//! pooled grows k-1, k+1, k-2, … while the energy-based stochastic error metric finds no change
//! in the element's flux beyond the Monte Carlo noise (a z-test on pooled estimates with a
//! low-count continuity correction and a Weber-like tolerance). Static regions reach the cap
//! Fmax; elements whose lighting a moving object changes stop early. Windows never cross a
//! barrier (an emitter appearing or disappearing, Φ_Y = 0, a STEP jump).

use rayon::prelude::*;

use super::accum::FIXED_ONE;
use super::emit::EmitterKey;
use super::reconstruct::FrameData;

/// Parameters of the error metric.
#[derive(Clone, Debug)]
pub struct TemporalParams {
    /// z-score of the test (3.0).
    pub(crate) z: f64,
    /// Relative tolerance: changes below τ·x̂ never cut a window (0.02).
    tau_rel: f64,
    /// Below this many deposits in U there is no evidence: accept (4).
    n_min: u64,
}

impl Default for TemporalParams {
    fn default() -> Self {
        TemporalParams {
            z: 3.0,
            tau_rel: 0.02,
            n_min: 4,
        }
    }
}

/// Why a window stopped growing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cut {
    /// It reached Fmax.
    Cap,
    /// Both sides hit the frame range or a barrier.
    Range,
    /// The error metric rejected a candidate on at least one side.
    Test,
}

/// Windows of frames `first..first+count` for every element: frames `k+lo ..= k+hi`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Windows {
    pub n_elems: usize,
    pub first: usize,
    pub count: usize,
    pub lo: Vec<i16>,
    pub hi: Vec<i16>,
}

impl Windows {
    /// Frame range (inclusive) pooled for element `t` at frame `k`.
    pub fn range(&self, k: usize, t: usize) -> (usize, usize) {
        let i = (k - self.first) * self.n_elems + t;
        (
            (k as i64 + self.lo[i] as i64) as usize,
            (k as i64 + self.hi[i] as i64) as usize,
        )
    }

    pub fn len(&self, k: usize, t: usize) -> usize {
        let (a, b) = self.range(k, t);
        b - a + 1
    }
}

/// Per-frame diagnostics (A5.3), over active elements (Σ_W n ≥ 1).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WindowDiagnostics {
    /// `hist[s]` = number of active elements whose window has s frames.
    hist: Vec<u32>,
    pub active: u32,
    pub reached_cap: u32,
    cut_by_test: u32,
    cut_by_range: u32,
    /// Mean number of deposits collected per active element.
    pub mean_collected: f64,
}

#[derive(Clone, Copy, Default)]
struct Block {
    /// Σ Φ_Y·s
    a: f64,
    /// Σ Φ_Y²·q
    b: f64,
    /// Σ n (deposits)
    n: u64,
    /// Σ N_f (photons)
    np: u64,
}

impl Block {
    fn of(f: &FrameData, t: usize) -> Block {
        let e = &f.accum[t];
        Block {
            a: f.phi_y * e.s as f64 / FIXED_ONE,
            b: f.phi_y * f.phi_y * e.q as f64 / FIXED_ONE,
            n: e.n as u64,
            np: f.photons,
        }
    }
    fn plus(self, o: Block) -> Block {
        Block {
            a: self.a + o.a,
            b: self.b + o.b,
            n: self.n + o.n,
            np: self.np + o.np,
        }
    }
}

/// The A5.2 inequality for blocks R and C with union U.
fn consistent(r: Block, c: Block, u: Block, p: &TemporalParams) -> bool {
    if u.n < p.n_min || r.np == 0 || c.np == 0 {
        return true;
    }
    let xr = r.a / r.np as f64;
    let xc = c.a / c.np as f64;
    let xu = u.a / u.np as f64;
    let m2 = u.b / u.np as f64;
    let ybar = if u.n > 0 { u.a / u.n as f64 } else { 0.0 };
    let inv = 1.0 / r.np as f64 + 1.0 / c.np as f64;
    (xr - xc).abs() <= p.z * (m2 * inv).sqrt() + ybar * inv + p.tau_rel * xu
}

/// Grow the window of element `t` at frame `k` (A5.2). `range` (inclusive) clips the
/// candidates; `barrier_before[f]` marks a barrier between f-1 and f.
pub fn grow_window(
    frames: &[FrameData],
    barrier_before: &[bool],
    t: usize,
    k: usize,
    fmax: usize,
    range: (usize, usize),
    p: &TemporalParams,
) -> (i16, i16, Cut) {
    let fmax = fmax.max(1);
    let centre = Block::of(&frames[k], t);
    let (mut left, mut right) = (Block::default(), Block::default());
    let (mut lo, mut hi) = (k, k);
    let (mut left_open, mut right_open) = (true, true);
    let mut tested_out = false;
    let mut go_left = true;
    while hi - lo + 1 < fmax && (left_open || right_open) {
        let side_left = if go_left { left_open } else { !right_open };
        go_left = !go_left;
        if side_left {
            if lo == 0 || lo <= range.0 || barrier_before.get(lo).copied().unwrap_or(false) {
                left_open = false;
                continue;
            }
            let c = lo - 1;
            let cand = Block::of(&frames[c], t);
            let w = left.plus(centre).plus(right);
            let u = w.plus(cand);
            let ok =
                consistent(cand, w, u, p) && consistent(left.plus(cand), centre.plus(right), u, p);
            if ok {
                left = left.plus(cand);
                lo = c;
            } else {
                left_open = false;
                tested_out = true;
            }
        } else {
            if hi + 1 >= frames.len()
                || hi >= range.1
                || barrier_before.get(hi + 1).copied().unwrap_or(false)
            {
                right_open = false;
                continue;
            }
            let c = hi + 1;
            let cand = Block::of(&frames[c], t);
            let w = left.plus(centre).plus(right);
            let u = w.plus(cand);
            let ok =
                consistent(cand, w, u, p) && consistent(right.plus(cand), centre.plus(left), u, p);
            if ok {
                right = right.plus(cand);
                hi = c;
            } else {
                right_open = false;
                tested_out = true;
            }
        }
    }
    let cut = if hi - lo + 1 >= fmax {
        Cut::Cap
    } else if tested_out {
        Cut::Test
    } else {
        Cut::Range
    };
    (
        (lo as i64 - k as i64) as i16,
        (hi as i64 - k as i64) as i16,
        cut,
    )
}

/// Windows of every element for frames `ks`, with per-frame caps `fmax[k]` and optional
/// per-frame candidate ranges; plus per-frame diagnostics. Elements run in parallel; each
/// output slot is written by one element, so the result is independent of thread count.
pub fn collect_windows(
    frames: &[FrameData],
    barrier_before: &[bool],
    fmax: &[usize],
    ranges: Option<&[(usize, usize)]>,
    ks: std::ops::Range<usize>,
    p: &TemporalParams,
) -> (Windows, Vec<WindowDiagnostics>) {
    let ne = frames.first().map_or(0, |f| f.accum.len());
    let mut w = Windows {
        n_elems: ne,
        first: ks.start,
        count: ks.len(),
        lo: Vec::with_capacity(ne * ks.len()),
        hi: Vec::with_capacity(ne * ks.len()),
    };
    let mut diags = Vec::with_capacity(ks.len());
    for k in ks {
        let range = ranges.map_or((0, frames.len().saturating_sub(1)), |r| r[k]);
        let out: Vec<(i16, i16, Cut)> = (0..ne)
            .into_par_iter()
            .map(|t| grow_window(frames, barrier_before, t, k, fmax[k], range, p))
            .collect();
        let mut d = WindowDiagnostics {
            hist: vec![0; fmax[k].max(1) + 1],
            ..Default::default()
        };
        let mut collected = 0u64;
        for (t, &(lo, hi, cut)) in out.iter().enumerate() {
            let (a, b) = (
                (k as i64 + lo as i64) as usize,
                (k as i64 + hi as i64) as usize,
            );
            let n: u64 = frames[a..=b].iter().map(|f| f.accum[t].n as u64).sum();
            if n >= 1 {
                d.active += 1;
                collected += n;
                let len = b - a + 1;
                if len < d.hist.len() {
                    d.hist[len] += 1;
                }
                match cut {
                    Cut::Cap => d.reached_cap += 1,
                    Cut::Test => d.cut_by_test += 1,
                    Cut::Range => d.cut_by_range += 1,
                }
            }
            w.lo.push(lo);
            w.hi.push(hi);
        }
        d.mean_collected = if d.active > 0 {
            collected as f64 / d.active as f64
        } else {
            0.0
        };
        diags.push(d);
    }
    (w, diags)
}

/// Barriers (A5.4): `barrier_before[f]` is true when the change between f-1 and f is
/// discontinuous — the set of emitters changes (one appears or disappears), Φ_Y is zero on
/// either side, or the scene script jumps (`jumps[f]`: a STEP key in (t_{f-1}, t_f], see
/// `SceneAnimation::has_step_in`).
pub fn barriers(emitter_keys: &[Vec<EmitterKey>], phi_y: &[f64], jumps: &[bool]) -> Vec<bool> {
    let nf = phi_y.len();
    (0..nf)
        .map(|f| {
            f > 0
                && (phi_y[f] <= 0.0
                    || phi_y[f - 1] <= 0.0
                    || emitter_keys.get(f) != emitter_keys.get(f - 1)
                    || jumps.get(f).copied().unwrap_or(false))
        })
        .collect()
}

/// `jumps[f]` for frames at `fps`: does the animation jump (a STEP key) between f-1 and f?
pub fn animation_jumps(
    animation: &glimpse_common::animation::SceneAnimation,
    frames: usize,
    fps: f32,
) -> Vec<bool> {
    (0..frames)
        .map(|f| f > 0 && animation.has_step_in((f - 1) as f32 / fps, f as f32 / fps))
        .collect()
}

/// Segmentation parameters (A6).
#[derive(Clone, Debug)]
pub struct SegmentParams {
    pub initial_len: usize,
    pub min_len: usize,
    pub max_len: usize,
    pub c_split: f64,
    pub c_merge: f64,
    /// Elements with fewer deposits over the segment are ignored by the coverage.
    pub min_hits: u64,
}

impl Default for SegmentParams {
    fn default() -> Self {
        SegmentParams {
            initial_len: 30,
            min_len: 8,
            max_len: 45,
            c_split: 0.6,
            c_merge: 0.9,
            min_hits: 8,
        }
    }
}

/// A segment of frames `start..start+len`, its central frame K and its coverage.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub start: usize,
    pub len: usize,
    pub k: usize,
    pub coverage: f64,
}

impl Segment {
    /// Fmax of the segment's frames = its length.
    pub fn fmax(&self) -> usize {
        self.len
    }
}

/// Coverage c(S) (A6 step 2), from the initial photons.
pub(crate) fn coverage(
    frames: &[FrameData],
    barrier_before: &[bool],
    start: usize,
    len: usize,
    p: &TemporalParams,
    sp: &SegmentParams,
) -> f64 {
    let ne = frames.first().map_or(0, |f| f.accum.len());
    let k = start + len / 2;
    let range = (start, start + len - 1);
    let (num, den) = (0..ne)
        .into_par_iter()
        .map(|t| {
            let h: u64 = frames[start..start + len]
                .iter()
                .map(|f| f.accum[t].n as u64)
                .sum();
            if h < sp.min_hits {
                return (0.0, 0.0);
            }
            let (lo, hi, _) = grow_window(frames, barrier_before, t, k, len, range, p);
            let w = (hi as i64 - lo as i64 + 1) as f64;
            (h as f64 * w, h as f64)
        })
        .collect::<Vec<(f64, f64)>>()
        .into_iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    if den == 0.0 {
        1.0
    } else {
        num / (len as f64 * den)
    }
}

/// Segment frames 0..F (A6): initial cuts every `initial_len` frames and at barriers, split
/// while coverage is low, then one merge pass while it stays high.
pub fn segment_frames(
    frames: &[FrameData],
    barrier_before: &[bool],
    p: &TemporalParams,
    sp: &SegmentParams,
) -> Vec<Segment> {
    let nf = frames.len();
    let l0 = sp.initial_len.max(1);
    // 1. Initial cuts.
    let mut cuts: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    for f in 1..=nf {
        if f == nf || f - start == l0 || barrier_before[f] {
            // A trailing short piece joins its predecessor unless a barrier separates them.
            let len = f - start;
            let trailing = f == nf || barrier_before[f];
            if trailing
                && len < sp.min_len
                && let Some(prev) = cuts.last_mut()
                && prev.0 + prev.1 == start
                && !barrier_before[start]
            {
                prev.1 += len;
            } else {
                cuts.push((start, len));
            }
            start = f;
        }
    }
    // 2–3. Coverage and splits.
    let mut segs: Vec<Segment> = Vec::new();
    let mut stack: Vec<(usize, usize)> = cuts.into_iter().rev().collect();
    while let Some((s, l)) = stack.pop() {
        let c = coverage(frames, barrier_before, s, l, p, sp);
        if c < sp.c_split && l >= 2 * sp.min_len {
            let half = l / 2;
            stack.push((s + half, l - half));
            stack.push((s, half));
        } else {
            segs.push(Segment {
                start: s,
                len: l,
                k: s + l / 2,
                coverage: c,
            });
        }
    }
    // 4. Merge pass.
    let mut out: Vec<Segment> = Vec::new();
    for seg in segs {
        if let Some(cur) = out.last_mut()
            && cur.coverage >= sp.c_merge
            && seg.coverage >= sp.c_merge
            && !barrier_before[seg.start]
            && cur.len + seg.len <= sp.max_len
        {
            let len = cur.len + seg.len;
            let c = coverage(frames, barrier_before, cur.start, len, p, sp);
            if c >= sp.c_merge {
                *cur = Segment {
                    start: cur.start,
                    len,
                    k: cur.start + len / 2,
                    coverage: c,
                };
                continue;
            }
        }
        out.push(seg);
    }
    out
}
