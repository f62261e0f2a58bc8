//! The walkthrough plan's section of `report.json` (docs/render-spec.md B9), built from the finished
//! [`WalkState`]:
//!
//! * `frames` — per frame its role (`keyframe`, `in-between`, `static copy`), the segment that
//!   produced it, and the % of its pixels ray traced per reason — slow motion (a), specular (b),
//!   holes (c: holes + item-buffer validation failures, the paper's "IBR occlusions"), keyframe
//!   (100 % for a keyframe) — and their total;
//! * `table1` — the mean over all frames of each percentage (the paper's Table 1);
//! * `specular_view_dependent_pct` — of Table 1's specular share, the % of pixels traced for
//!   their view-dependent part only (glossy, mirror, glass) over a warped view-independent part;
//! * `specular_warped_pct` — the % of pixels of selected specular objects kept from the warps
//!   because the frame's two predictions agree there (`quality.specular_pixel_contrast`; per
//!   frame under `pixels.specular_warped_px`); not part of Table 1;
//! * `segments` — every node of the split tree: k0, k1, mid, depth, d_global, the outcome
//!   (`split`, `assembled`, `leaf`, `static`, or `pending` while the job runs);
//! * `splits` — the AQM measure before and after each split: a parent's d_global and its two
//!   children's (Figure 6a; a child of 2 frames is never evaluated: `null`);
//! * `bottomed_out` — the segments where the recursion reached 2 frames;
//! * `tasks` — how many ray-trace, evaluate, assemble and antialias tasks the plan created.
//!
//! The section is the serde type [`WalkthroughReport`]: this module writes it, and its readers
//! (`glimpse_cli::report::walkthrough`, which draws Figures 6a and 6b, and `glimpse bench
//! walkthrough`, which reads `table1.total` as the job's % of pixels ray traced) parse it back
//! with [`WalkthroughReport::from_value`], so writer and readers share one definition. Every
//! field defaults, so a partial or older report still parses.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::{Segment, SegmentState, WalkState};
use glimpse_common::task::walk_measures as m;

/// The role of a frame in the walkthrough.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FrameRole {
    /// Ray traced in full.
    Keyframe,
    /// Derived from the two keyframes of its segment by warping (plus masked ray tracing).
    Inbetween,
    /// A frame of a static-camera segment: a copy of its keyframe.
    StaticCopy,
}

impl FrameRole {
    fn as_str(self) -> &'static str {
        match self {
            FrameRole::Keyframe => "keyframe",
            FrameRole::Inbetween => "in-between",
            FrameRole::StaticCopy => "static copy",
        }
    }
}

/// % of a frame's pixels ray traced, per reason (disjoint; B9's priority order).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct ReasonPct {
    slow_motion: f64,
    specular: f64,
    /// Holes and validation failures ("IBR occlusions").
    holes: f64,
    keyframe: f64,
}

impl ReasonPct {
    fn total(&self) -> f64 {
        self.slow_motion + self.specular + self.holes + self.keyframe
    }
}

/// `ReasonPct` as the report writes it, with its total.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RayTracedPct {
    pub slow_motion: f64,
    pub specular: f64,
    pub holes: f64,
    pub keyframe: f64,
    pub total: f64,
}

impl From<ReasonPct> for RayTracedPct {
    fn from(p: ReasonPct) -> Self {
        RayTracedPct {
            slow_motion: p.slow_motion,
            specular: p.specular,
            holes: p.holes,
            keyframe: p.keyframe,
            total: p.total(),
        }
    }
}

/// The walkthrough plan's section of `report.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WalkthroughReport {
    /// Always `walkthrough`.
    pub mode: String,
    pub config: ReportConfig,
    pub keyframes: Vec<u32>,
    frame_roles: RoleCounts,
    /// The paper's Table 1: the mean over all frames of each percentage.
    pub table1: RayTracedPct,
    specular_view_dependent_pct: f64,
    specular_warped_pct: f64,
    pub frames: Vec<FrameReport>,
    pub segments: Vec<SegmentReport>,
    splits: Vec<SplitReport>,
    /// `[k0, k1]` of the segments where the recursion reached 2 frames.
    bottomed_out: Vec<[u32; 2]>,
    tasks: TaskCounts,
}

impl WalkthroughReport {
    /// The report parsed back from `report.json`'s `plan` value.
    pub fn from_value(plan: &Value) -> serde_json::Result<WalkthroughReport> {
        WalkthroughReport::deserialize(plan)
    }
}

/// The walkthrough settings the plan ran with.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReportConfig {
    pub frames: u32,
    initial_segment: u32,
    pub split_threshold_pct: f64,
    antialias: bool,
    aa_radius: u32,
    specular_pixel_contrast: f64,
}

/// How many frames have each role.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
struct RoleCounts {
    keyframe: usize,
    #[serde(rename = "in-between")]
    inbetween: usize,
    #[serde(rename = "static copy")]
    static_copy: usize,
}

/// One frame: its role, the segment that produced it, the % of its pixels ray traced per
/// reason, and its pixel counts by measure name.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FrameReport {
    pub frame: u32,
    /// `keyframe`, `in-between` or `static copy` ([`FrameRole::as_str`]).
    pub role: String,
    /// `[k0, k1]`; `None` for a keyframe.
    segment: Option<[u32; 2]>,
    pub ray_traced_pct: RayTracedPct,
    pixels: BTreeMap<String, f64>,
}

/// One node of the split tree.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SegmentReport {
    pub k0: u32,
    pub k1: u32,
    pub mid: u32,
    pub depth: u32,
    /// The AQM's global measure of the segment's two predictions, %; `None` if not evaluated.
    pub d_global: Option<f64>,
    /// `split`, `assembled`, `leaf`, `static` or `pending`.
    outcome: String,
    specular_objects: Vec<u32>,
}

/// A split: the parent's measure and its two children's (`None` for a child never evaluated).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
struct SplitReport {
    k0: u32,
    k1: u32,
    mid: u32,
    depth: u32,
    d_global_before: Option<f64>,
    d_global_after: [Option<f64>; 2],
}

/// How many tasks of each kind the plan created.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
struct TaskCounts {
    /// Keyframes found in the cache were not traced again; they are counted here.
    ray_trace: usize,
    evaluate: usize,
    assemble: usize,
    antialias: usize,
}

fn outcome(state: SegmentState) -> &'static str {
    match state {
        SegmentState::Split => "split",
        SegmentState::Assembling => "assembled",
        SegmentState::Leaf => "leaf",
        SegmentState::Static => "static",
        SegmentState::Keys | SegmentState::Evaluating => "pending",
    }
}

/// The unsplit segment that produced non-key frame `f`: the one holding it strictly inside, or
/// a static segment ending at it (the job's last frame copies k0).
fn producing_segment(state: &WalkState, f: u32) -> Option<&Segment> {
    state
        .segments
        .iter()
        .filter(|s| s.state != SegmentState::Split)
        .find(|s| (s.k0 < f && f < s.k1) || (s.state == SegmentState::Static && f == s.k1))
}

/// The role of frame `f` and the segment that produced it (`None` for a keyframe).
fn frame_role(state: &WalkState, f: u32) -> (FrameRole, Option<&Segment>) {
    if state.frames[f as usize].is_key {
        return (FrameRole::Keyframe, None);
    }
    match producing_segment(state, f) {
        Some(s) if s.state == SegmentState::Static => (FrameRole::StaticCopy, Some(s)),
        seg => (FrameRole::Inbetween, seg),
    }
}

/// The % of frame `f`'s pixels ray traced per reason.
fn frame_pct(state: &WalkState, f: u32) -> ReasonPct {
    let slot = &state.frames[f as usize];
    if slot.is_key {
        return ReasonPct {
            keyframe: 100.0,
            ..ReasonPct::default()
        };
    }
    let count = |name: &str| slot.counts.get(name).copied().unwrap_or(0.0).max(0.0);
    let total = count(m::TOTAL_PX);
    if total <= 0.0 {
        // A static copy (or an in-between not assembled yet): nothing ray traced.
        return ReasonPct::default();
    }
    let pct = |px: f64| 100.0 * px / total;
    ReasonPct {
        slow_motion: pct(count(m::SLOW_PX)),
        specular: pct(count(m::SPECULAR_PX)),
        holes: pct(count(m::HOLES_PX) + count(m::VALIDATION_PX)),
        keyframe: 0.0,
    }
}

/// The mean over all frames of each percentage (Table 1).
fn table1(state: &WalkState) -> ReasonPct {
    let n = state.frames.len();
    if n == 0 {
        return ReasonPct::default();
    }
    let mut sum = ReasonPct::default();
    for f in 0..n as u32 {
        let p = frame_pct(state, f);
        sum.slow_motion += p.slow_motion;
        sum.specular += p.specular;
        sum.holes += p.holes;
        sum.keyframe += p.keyframe;
    }
    let n = n as f64;
    ReasonPct {
        slow_motion: sum.slow_motion / n,
        specular: sum.specular / n,
        holes: sum.holes / n,
        keyframe: sum.keyframe / n,
    }
}

/// A frame's pixel count by measure name (0 when absent).
type CountOf<'a> = dyn Fn(&str) -> f64 + 'a;

/// The mean over all frames of a per-frame share of the in-betweens' pixels, % (`part` of a
/// frame's counts, 0 for keyframes and static copies).
fn mean_inbetween_pct(state: &WalkState, part: &dyn Fn(&CountOf<'_>) -> f64) -> f64 {
    let n = state.frames.len();
    if n == 0 {
        return 0.0;
    }
    let sum: f64 = state
        .frames
        .iter()
        .filter(|s| !s.is_key)
        .map(|s| {
            let get = |k: &str| s.counts.get(k).copied().unwrap_or(0.0).max(0.0);
            let total = get(m::TOTAL_PX);
            if total > 0.0 {
                100.0 * part(&get) / total
            } else {
                0.0
            }
        })
        .sum();
    sum / n as f64
}

/// The mean over all frames of the % of pixels traced for their view-dependent part only (on
/// top of the warped view-independent part; a part of Table 1's specular share).
fn view_dependent_pct(state: &WalkState) -> f64 {
    mean_inbetween_pct(state, &|get| {
        get(m::VIEW_DEPENDENT_PX).min(get(m::SPECULAR_PX))
    })
}

/// The mean over all frames of the % of pixels of selected specular objects kept from the
/// warps because the two predictions agree there (per-pixel mask b; not in Table 1, whose
/// specular share counts the pixels actually traced).
fn specular_warped_pct(state: &WalkState) -> f64 {
    mean_inbetween_pct(state, &|get| get(m::SPECULAR_WARPED_PX).min(get(m::IBR_PX)))
}

/// The walkthrough section of `report.json` (see the module docs for its layout) as JSON.
pub(super) fn plan_report(state: &WalkState) -> Value {
    serde_json::to_value(build(state)).unwrap_or(Value::Null)
}

/// The walkthrough section of `report.json` of `state`.
fn build(state: &WalkState) -> WalkthroughReport {
    let frames: Vec<FrameReport> = (0..state.frames.len() as u32)
        .map(|f| {
            let (role, seg) = frame_role(state, f);
            FrameReport {
                frame: f,
                role: role.as_str().into(),
                segment: seg.map(|s| [s.k0, s.k1]),
                ray_traced_pct: frame_pct(state, f).into(),
                pixels: state.frames[f as usize].counts.clone(),
            }
        })
        .collect();
    let segments: Vec<SegmentReport> = state
        .segments
        .iter()
        .map(|s| SegmentReport {
            k0: s.k0,
            k1: s.k1,
            mid: s.mid(),
            depth: s.depth,
            d_global: s.d_global,
            outcome: outcome(s.state).into(),
            specular_objects: s.specular_objects.clone(),
        })
        .collect();
    let roles = |r: FrameRole| {
        (0..state.frames.len() as u32)
            .filter(|&f| frame_role(state, f).0 == r)
            .count()
    };
    WalkthroughReport {
        mode: "walkthrough".into(),
        config: ReportConfig {
            frames: state.config.frames,
            initial_segment: state.config.initial_segment,
            split_threshold_pct: state.config.split_threshold_pct,
            antialias: state.config.antialias,
            aa_radius: state.config.aa_radius,
            specular_pixel_contrast: state.config.specular_pixel_contrast,
        },
        keyframes: state.keyframes(),
        frame_roles: RoleCounts {
            keyframe: roles(FrameRole::Keyframe),
            inbetween: roles(FrameRole::Inbetween),
            static_copy: roles(FrameRole::StaticCopy),
        },
        table1: table1(state).into(),
        specular_view_dependent_pct: view_dependent_pct(state),
        specular_warped_pct: specular_warped_pct(state),
        frames,
        segments,
        splits: splits(state),
        bottomed_out: state.bottomed_out.iter().map(|&(a, b)| [a, b]).collect(),
        tasks: task_counts(state),
    }
}

/// Every split with the measure before and after it (Figure 6a).
fn splits(state: &WalkState) -> Vec<SplitReport> {
    let child_d = |a: u32, b: u32| {
        state
            .segments
            .iter()
            .find(|c| c.k0 == a && c.k1 == b)
            .and_then(|c| c.d_global)
    };
    state
        .segments
        .iter()
        .filter(|s| s.state == SegmentState::Split)
        .map(|s| {
            let mid = s.mid();
            SplitReport {
                k0: s.k0,
                k1: s.k1,
                mid,
                depth: s.depth,
                d_global_before: s.d_global,
                d_global_after: [child_d(s.k0, mid), child_d(mid, s.k1)],
            }
        })
        .collect()
}

/// How many tasks of each kind the plan created.
fn task_counts(state: &WalkState) -> TaskCounts {
    let count_frames =
        |p: &dyn Fn(&super::FrameSlot) -> bool| state.frames.iter().filter(|s| p(s)).count();
    let evaluate = state
        .segments
        .iter()
        .filter(|s| {
            matches!(
                s.state,
                SegmentState::Evaluating | SegmentState::Split | SegmentState::Assembling
            )
        })
        .count();
    let assemble = (0..state.frames.len() as u32)
        .filter(|&f| frame_role(state, f).0 == FrameRole::Inbetween)
        .filter(|&f| {
            producing_segment(state, f).is_some_and(|s| s.state == SegmentState::Assembling)
        })
        .count();
    TaskCounts {
        ray_trace: count_frames(&|s| s.trace_requested),
        evaluate,
        assemble,
        antialias: count_frames(&|s| s.aa_requested),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::super::{AA_RADIUS, FrameSlot, WalkConfig};
    use super::*;
    use crate::plan::test_support::key;
    use glimpse_common::cache::CacheKey;
    use serde_json::json;

    fn seg(k0: u32, k1: u32, depth: u32, state: SegmentState, d: Option<f64>) -> Segment {
        Segment {
            k0,
            k1,
            depth,
            state,
            d_global: d,
            specular_objects: Vec::new(),
            measures: BTreeMap::new(),
        }
    }

    fn counts(
        slow: f64,
        specular: f64,
        holes: f64,
        validation: f64,
        total: f64,
    ) -> BTreeMap<String, f64> {
        [
            (m::SLOW_PX, slow),
            (m::SPECULAR_PX, specular),
            (m::HOLES_PX, holes),
            (m::VALIDATION_PX, validation),
            (m::IBR_PX, total - slow - specular - holes - validation),
            (m::TOTAL_PX, total),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }

    /// 11 frames of 100 pixels. Tree: 0–8 (split, d 30) → 0–4 (assembled, d 4), 4–8 (split, d 12) → 4–6 (assembled,
    /// d 2), 6–8 (assembled, d 3); 8–10 static. Keyframes 0, 4, 6, 8.
    fn state() -> WalkState {
        let frames = 11;
        let mut slots: Vec<FrameSlot> = (0..frames)
            .map(|f| FrameSlot {
                assembled: Some(key(&format!("a{f}"))),
                final_key: Some(key(&format!("f{f}"))),
                aa_requested: f < 8,
                ..FrameSlot::new(key(&format!("k{f}")))
            })
            .collect();
        for k in [0, 4, 6, 8] {
            slots[k].is_key = true;
            slots[k].trace_requested = true;
        }
        slots[1].counts = counts(10.0, 20.0, 5.0, 5.0, 100.0);
        slots[2].counts = counts(0.0, 0.0, 0.0, 0.0, 100.0);
        slots[3].counts = counts(50.0, 0.0, 0.0, 0.0, 100.0);
        slots[5].counts = counts(0.0, 10.0, 0.0, 0.0, 100.0);
        slots[7].counts = counts(0.0, 0.0, 1.0, 0.0, 100.0);
        WalkState {
            config: WalkConfig {
                frames,
                initial_segment: 9,
                split_threshold_pct: 10.0,
                antialias: true,
                aa_radius: AA_RADIUS,
                ..WalkConfig::default()
            },
            camera_class: (0..frames).map(|f| f.min(8)).collect(),
            segments: vec![
                seg(0, 4, 1, SegmentState::Assembling, Some(4.0)),
                seg(0, 8, 0, SegmentState::Split, Some(30.0)),
                seg(4, 6, 2, SegmentState::Assembling, Some(2.0)),
                seg(4, 8, 1, SegmentState::Split, Some(12.0)),
                seg(6, 8, 2, SegmentState::Assembling, Some(3.0)),
                seg(8, 10, 0, SegmentState::Static, None),
            ],
            frames: slots,
            bottomed_out: Vec::new(),
        }
    }

    #[test]
    fn frames_get_their_roles_and_reasons() {
        let r = plan_report(&state());
        let f = &r["frames"];
        assert_eq!(f[0]["role"], "keyframe");
        assert_eq!(f[0]["ray_traced_pct"]["keyframe"], 100.0);
        assert_eq!(f[0]["ray_traced_pct"]["total"], 100.0);
        assert_eq!(f[1]["role"], "in-between");
        assert_eq!(f[1]["segment"], json!([0, 4]));
        assert_eq!(f[1]["ray_traced_pct"]["slow_motion"], 10.0);
        assert_eq!(f[1]["ray_traced_pct"]["specular"], 20.0);
        // Validation failures are reported with the holes.
        assert_eq!(f[1]["ray_traced_pct"]["holes"], 10.0);
        assert_eq!(f[1]["ray_traced_pct"]["total"], 40.0);
        assert_eq!(f[5]["segment"], json!([4, 6]));
        assert_eq!(f[7]["segment"], json!([6, 8]));
        assert_eq!(f[9]["role"], "static copy");
        assert_eq!(f[10]["role"], "static copy");
        assert_eq!(f[10]["segment"], json!([8, 10]));
        assert_eq!(f[10]["ray_traced_pct"]["total"], 0.0);
        assert_eq!(r["frame_roles"]["keyframe"], 4);
        assert_eq!(r["frame_roles"]["in-between"], 5);
        assert_eq!(r["frame_roles"]["static copy"], 2);
    }

    #[test]
    fn table1_averages_over_every_frame() {
        let t = table1(&state());
        let n = 11.0;
        assert!((t.keyframe - 400.0 / n).abs() < 1e-12);
        assert!((t.slow_motion - 60.0 / n).abs() < 1e-12);
        assert!((t.specular - 30.0 / n).abs() < 1e-12);
        assert!((t.holes - 11.0 / n).abs() < 1e-12);
        assert!((t.total() - 501.0 / n).abs() < 1e-12);
        let r = plan_report(&state());
        assert!((r["table1"]["total"].as_f64().unwrap() - 501.0 / n).abs() < 1e-12);
        assert_eq!(r["specular_view_dependent_pct"], 0.0);
    }

    #[test]
    fn the_view_dependent_share_is_part_of_the_specular_share() {
        let mut st = state();
        st.frames[1]
            .counts
            .insert(m::VIEW_DEPENDENT_PX.into(), 15.0);
        // Never more than the frame's specular pixels.
        st.frames[5]
            .counts
            .insert(m::VIEW_DEPENDENT_PX.into(), 50.0);
        let pct = view_dependent_pct(&st);
        assert!((pct - 25.0 / 11.0).abs() < 1e-12, "{pct}");
        assert!(pct <= table1(&st).specular);
    }

    #[test]
    fn splits_record_the_measure_before_and_after() {
        let r = plan_report(&state());
        let splits = r["splits"].as_array().unwrap();
        assert_eq!(splits.len(), 2);
        assert_eq!(splits[0]["k0"], 0);
        assert_eq!(splits[0]["mid"], 4);
        assert_eq!(splits[0]["d_global_before"], 30.0);
        assert_eq!(splits[0]["d_global_after"], json!([4.0, 12.0]));
        assert_eq!(splits[1]["d_global_before"], 12.0);
        assert_eq!(splits[1]["d_global_after"], json!([2.0, 3.0]));
        let segs = r["segments"].as_array().unwrap();
        assert_eq!(segs.len(), 6);
        let outcomes: Vec<&str> = segs
            .iter()
            .map(|s| s["outcome"].as_str().unwrap())
            .collect();
        assert_eq!(
            outcomes,
            [
                "assembled",
                "split",
                "assembled",
                "split",
                "assembled",
                "static"
            ]
        );
        assert_eq!(segs[5]["d_global"], Value::Null);
    }

    #[test]
    fn task_counts_follow_the_tree() {
        let r = plan_report(&state());
        assert_eq!(r["tasks"]["ray_trace"], 4);
        // 0–8, 0–4, 4–8, 4–6, 6–8 were evaluated; the static one was not.
        assert_eq!(r["tasks"]["evaluate"], 5);
        assert_eq!(r["tasks"]["assemble"], 5);
        assert_eq!(r["tasks"]["antialias"], 8);
        assert_eq!(r["keyframes"], json!([0, 4, 6, 8]));
    }

    #[test]
    fn bottomed_out_segments_are_leaves_with_no_measure() {
        // A 3-frame job: 0–2 split at 1 into two 2-frame segments, where the recursion ends.
        let mut st = state();
        st.config.frames = 3;
        st.frames.truncate(3);
        st.camera_class = vec![0, 1, 2];
        for s in &mut st.frames {
            s.is_key = true;
            s.trace_requested = true;
            s.counts.clear();
        }
        st.segments = vec![
            seg(0, 1, 1, SegmentState::Leaf, None),
            seg(0, 2, 0, SegmentState::Split, Some(50.0)),
            seg(1, 2, 1, SegmentState::Leaf, None),
        ];
        st.bottomed_out = vec![(0, 1), (1, 2)];
        let r = plan_report(&st);
        assert_eq!(r["bottomed_out"], json!([[0, 1], [1, 2]]));
        assert_eq!(r["splits"][0]["d_global_after"], json!([null, null]));
        assert_eq!(r["segments"][0]["outcome"], "leaf");
        assert_eq!(r["table1"]["total"], 100.0);
        assert_eq!(r["tasks"]["evaluate"], 1);
        assert_eq!(r["tasks"]["assemble"], 0);
    }

    /// Drive the real plan to the end with a mock AQM `d(k0, k1)`; every in-between reports
    /// 100 pixels of which `f % 7` slow and 10 specular.
    fn drive(frames: u32, class: Vec<u32>, d: impl Fn(u32, u32) -> f64) -> (WalkState, usize) {
        use glimpse_common::task::{TaskOutcome, TaskParams};
        let cfg = WalkConfig {
            frames,
            initial_segment: 9,
            split_threshold_pct: 10.0,
            antialias: true,
            aa_radius: AA_RADIUS,
            ..WalkConfig::default()
        };
        let keys = (0..frames).map(|f| key(&format!("full{f}"))).collect();
        let no_cache = |_: &CacheKey| false;
        let (mut st, step) = WalkState::start(cfg, keys, class, &no_cache);
        let mut pending: std::collections::VecDeque<_> = step.new_tasks.into();
        let mut tasks = 0;
        while let Some(task) = pending.pop_front() {
            tasks += 1;
            let measures = match &task.params {
                TaskParams::EvaluateSegment { k0, k1, .. } => {
                    [(m::D_GLOBAL.to_string(), d(*k0, *k1))]
                        .into_iter()
                        .collect()
                }
                TaskParams::AssembleInbetween { frame, .. } => {
                    counts(f64::from(frame % 7), 10.0, 0.0, 0.0, 100.0)
                }
                _ => BTreeMap::new(),
            };
            let outcome = TaskOutcome {
                measures,
                ..TaskOutcome::default()
            };
            let step = st.on_complete(&task.params, &task.output_keys, &outcome, &no_cache);
            pending.extend(step.new_tasks);
        }
        (st, tasks)
    }

    #[test]
    fn the_report_of_a_real_run_adds_up() {
        // 17 frames: 0–8 splits once (d 30), its halves and 8–16 pass.
        let (st, tasks) = drive(17, (0..17).collect(), |k0, k1| {
            if (k0, k1) == (0, 8) { 30.0 } else { 4.0 }
        });
        let r = plan_report(&st);
        assert_eq!(r["keyframes"], json!([0, 4, 8, 16]));
        assert_eq!(r["frame_roles"]["in-between"], 13);
        let t = &r["tasks"];
        let sum: u64 = ["ray_trace", "evaluate", "assemble", "antialias"]
            .iter()
            .map(|k| t[k].as_u64().unwrap())
            .sum();
        assert_eq!(sum as usize, tasks, "{t}");
        assert_eq!(t["evaluate"], 4);
        assert_eq!(r["splits"][0]["d_global_after"], json!([4.0, 4.0]));
        // Table 1 from the in-betweens' counts and 4 keyframes.
        let inbetweens: Vec<u32> = (0..17).filter(|f| ![0, 4, 8, 16].contains(f)).collect();
        assert_eq!(inbetweens.len(), 13);
        let slow: f64 = inbetweens.iter().map(|f| f64::from(f % 7)).sum::<f64>() / 17.0;
        let t1 = &r["table1"];
        assert!((t1["slow_motion"].as_f64().unwrap() - slow).abs() < 1e-9);
        assert!((t1["specular"].as_f64().unwrap() - 130.0 / 17.0).abs() < 1e-9);
        assert!((t1["keyframe"].as_f64().unwrap() - 400.0 / 17.0).abs() < 1e-9);
    }

    #[test]
    fn a_static_stretch_is_reported_as_copies() {
        // Frames 0–9 share one camera (longer than a segment), then the camera moves.
        let class: Vec<u32> = (0..20).map(|f| if f < 10 { 0 } else { f }).collect();
        let (st, _) = drive(20, class, |_, _| 1.0);
        let r = plan_report(&st);
        let roles: Vec<&str> = (0..20)
            .map(|f| r["frames"][f]["role"].as_str().unwrap())
            .collect();
        assert_eq!(roles[0], "keyframe");
        assert_eq!(&roles[1..9], ["static copy"; 8]);
        assert_eq!(r["frames"][5]["segment"], json!([0, 9]));
        assert_eq!(roles[10], "in-between");
        assert!(roles.iter().all(|&x| x != "pending"));
        let outcomes: Vec<&str> = r["segments"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["outcome"].as_str().unwrap())
            .collect();
        assert!(outcomes.contains(&"static"), "{outcomes:?}");
        assert!(!outcomes.contains(&"pending"), "{outcomes:?}");
    }

    #[test]
    fn an_unassembled_inbetween_counts_nothing_and_is_pending() {
        let mut st = state();
        st.frames[1].counts.clear();
        st.segments[0].state = SegmentState::Evaluating;
        let r = plan_report(&st);
        assert_eq!(r["frames"][1]["ray_traced_pct"]["total"], 0.0);
        assert_eq!(r["segments"][0]["outcome"], "pending");
        assert_eq!(r["tasks"]["assemble"], 2);
    }
}
