//! The `walkthrough` plan (paper §4.1, docs/render-spec.md B1, B6, B9, B10): the coordinator owns the
//! keyframe-split tree.
//!
//! 1. The frames are cut into initial segments of at most `initial_segment` = N+1 frames
//!    (keyframes included), as few as that allows and of nearly equal length (101 frames with
//!    N = 24 give five segments of 21 frames, not four of 25 and one of 5).
//! 2. Every keyframe is ray traced once (a [`TaskParams::TraceKeyframe`] of the whole frame
//!    under the same content key as the `full` plan's frame, plus its view-independent part),
//!    even when two segments share it.
//! 3. When both keyframes of a segment are done, one [`TaskParams::EvaluateSegment`] task warps
//!    them to the middle frame ⌊(k0+k1)/2⌋ and reports the AQM global measure `d_global`.
//! 4. `d_global > split_threshold_pct`: split at the middle frame (which becomes a keyframe) and
//!    recurse; a segment of 2 frames has no in-between and ends the recursion (logged as where
//!    it bottomed out). Otherwise one [`TaskParams::AssembleInbetween`] per in-between frame,
//!    always from the two ray-traced keyframes.
//! 5. With `antialias` on, each frame gets a [`TaskParams::Antialias`] task once every frame of
//!    its window (±[`AA_RADIUS`]) is assembled; the job ends when every frame is final.
//!
//! A segment whose frames all have the same camera needs no warp and no AQM: every frame is its
//! first keyframe (logged as a decision); antialiasing is skipped where the whole window is
//! static (the filter is the identity there).
//!
//! The plan is pure: all state lives in [`WalkState`], serialised into `plan_state`. The tree
//! depends only on AQM results, never on the order tasks complete in: segments are identified
//! by their keyframes, and every output key is a content key of the task's inputs.

use std::collections::BTreeMap;
use std::path::Path;

use glimpse_common::cache::{CacheKey, camera_bytes};
use glimpse_common::job::JobSpec;
use glimpse_common::task::{TaskOutcome, TaskParams, view_independent_key, walk_measures};
use serde::{Deserialize, Serialize};

use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep, frame_in_cache};
use crate::model::{Decision, TaskKind};

/// Half-width of the antialiasing window, frames (docs/render-spec.md B8: M = 2).
const AA_RADIUS: u32 = 2;

/// What the tree needs of the job.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct WalkConfig {
    frames: u32,
    /// N+1, keyframes included (≥ 2).
    initial_segment: u32,
    split_threshold_pct: f64,
    antialias: bool,
    aa_radius: u32,
    /// The thresholds an in-between's assembly depends on beyond its inputs (mask a's speed,
    /// mask b's per-pixel contrast): they enter its cache key, so a job that changes them does
    /// not reuse another's in-betweens. (Older plan states lack them: 0.)
    #[serde(default)]
    slow_flow_deg_s: f64,
    #[serde(default)]
    specular_pixel_contrast: f64,
}

/// Where a segment is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum SegmentState {
    /// Waiting for its keyframes.
    Keys,
    /// Its evaluation task is out.
    Evaluating,
    /// Split at its middle frame into two children.
    Split,
    /// Its in-betweens are being (or have been) assembled.
    Assembling,
    /// Static camera: every frame is its first keyframe.
    Static,
    /// No in-between (2 frames): nothing to evaluate.
    Leaf,
}

/// One node of the split tree (also the Figure 6a record).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Segment {
    k0: u32,
    k1: u32,
    /// 0 for the initial segments.
    depth: u32,
    state: SegmentState,
    /// AQM global measure at `mid`, % (once evaluated).
    d_global: Option<f64>,
    /// Specular objects the evaluation selected (applied to every in-between).
    specular_objects: Vec<u32>,
    /// The evaluation's other measures (masked pixel counts at `mid`).
    measures: BTreeMap<String, f64>,
}

impl Segment {
    fn mid(&self) -> u32 {
        self.k0 + (self.k1 - self.k0) / 2
    }
    fn label(&self) -> String {
        format!("segment {}–{} (depth {})", self.k0, self.k1, self.depth)
    }
}

/// One frame of the job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct FrameSlot {
    /// Key of the fully ray-traced frame (the `full` plan's).
    full_key: CacheKey,
    /// A ray trace of this frame as a keyframe was asked for.
    trace_requested: bool,
    /// The frame is a ray-traced keyframe.
    is_key: bool,
    /// The frame before antialiasing (keyframe, assembled in-between or static copy).
    assembled: Option<CacheKey>,
    /// The antialias task was created.
    aa_requested: bool,
    /// The finished frame.
    final_key: Option<CacheKey>,
    /// Per-reason pixel counts reported by the assembly (Table 1; empty for keyframes and
    /// static copies).
    counts: BTreeMap<String, f64>,
}

/// The whole plan state (serialised into `JobRecord::plan_state`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct WalkState {
    config: WalkConfig,
    /// Per frame, the first frame of its run of identical cameras.
    camera_class: Vec<u32>,
    /// Every segment ever created, sorted by (k0, k1).
    segments: Vec<Segment>,
    frames: Vec<FrameSlot>,
    /// Segments where the recursion bottomed out (split to 2 frames), sorted.
    bottomed_out: Vec<(u32, u32)>,
}

impl FrameSlot {
    /// A frame whose full ray trace is `full_key`, nothing asked for yet.
    fn new(full_key: CacheKey) -> FrameSlot {
        FrameSlot {
            full_key,
            trace_requested: false,
            is_key: false,
            assembled: None,
            aa_requested: false,
            final_key: None,
            counts: BTreeMap::new(),
        }
    }
}

fn decision(stage: &str, message: String, detail: &[(&str, String)]) -> Decision {
    Decision {
        stage: stage.into(),
        message,
        detail: detail
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect(),
    }
}

impl WalkState {
    /// The initial state and first step. `full_keys[f]` is frame f's ray-trace key;
    /// `camera_class[f]` is equal for consecutive frames with identical cameras; `cached(key)`
    /// says a key is already in the frame cache.
    fn start(
        config: WalkConfig,
        full_keys: Vec<CacheKey>,
        camera_class: Vec<u32>,
        cached: &dyn Fn(&CacheKey) -> bool,
    ) -> (WalkState, PlanStep) {
        let n_frames = config.frames as usize;
        let mut state = WalkState {
            camera_class,
            segments: Vec::new(),
            frames: full_keys.into_iter().map(FrameSlot::new).collect(),
            bottomed_out: Vec::new(),
            config,
        };
        let mut step = PlanStep::default();
        if state.frames.len() != n_frames || state.camera_class.len() != n_frames || n_frames == 0 {
            step.done = Some(PlanEnd::Failed(format!(
                "walkthrough plan: {} frame keys and {} cameras for {n_frames} frames",
                state.frames.len(),
                state.camera_class.len()
            )));
            return (state, step);
        }
        let last = state.config.frames - 1;
        let n = state.config.initial_segment.max(2) - 1;
        let mut k0 = 0;
        if last == 0 {
            state.request_key(0, cached, &mut step);
        }
        while k0 < last {
            // The frames left are cut into as few segments of at most `n` steps as they need,
            // of (nearly) equal length: no short trailing segment spends a keyframe on a few
            // frames.
            let remaining = last - k0;
            let mut k1 = k0 + remaining.div_ceil(remaining.div_ceil(n));
            if state.static_span(k0, k1) {
                // A static stretch is one segment, however long: one keyframe for all of it.
                let c = state.camera_class[k0 as usize];
                while k1 < last && state.camera_class[k1 as usize + 1] == c {
                    k1 += 1;
                }
            }
            state.add_segment(k0, k1, 0, cached, &mut step);
            k0 = k1;
        }
        step.decisions.push(decision(
            "keyframes",
            format!(
                "{} initial segments of up to {} frames, split above {} %",
                state.segments.len().max(1),
                n + 1,
                state.config.split_threshold_pct
            ),
            &[("initial_segment", (n + 1).to_string())],
        ));
        state.after_changes(&mut step);
        (state, step)
    }

    fn static_span(&self, k0: u32, k1: u32) -> bool {
        let c = self.camera_class[k0 as usize];
        (k0..=k1).all(|f| self.camera_class[f as usize] == c)
    }

    fn segment_index(&self, k0: u32, k1: u32) -> Option<usize> {
        self.segments
            .binary_search_by(|s| (s.k0, s.k1).cmp(&(k0, k1)))
            .ok()
    }

    fn add_segment(
        &mut self,
        k0: u32,
        k1: u32,
        depth: u32,
        cached: &dyn Fn(&CacheKey) -> bool,
        step: &mut PlanStep,
    ) {
        let is_static = self.static_span(k0, k1);
        let seg = Segment {
            k0,
            k1,
            depth,
            state: if is_static {
                SegmentState::Static
            } else if k1 - k0 < 2 {
                SegmentState::Leaf
            } else {
                SegmentState::Keys
            },
            d_global: None,
            specular_objects: Vec::new(),
            measures: BTreeMap::new(),
        };
        let pos = self
            .segments
            .binary_search_by(|s| (s.k0, s.k1).cmp(&(k0, k1)))
            .unwrap_or_else(|p| p);
        if is_static {
            step.decisions.push(decision(
                "keyframes",
                format!(
                    "{}: static camera; frames {}–{} equal keyframe {k0} (no warps, no AQM)",
                    seg.label(),
                    k0 + 1,
                    k1
                ),
                &[("skipped", "warp, aqm, assembly".into())],
            ));
        }
        self.segments.insert(pos, seg);
        self.request_key(k0, cached, step);
        // The last frame of the job, ending a static segment, copies k0 (every other k1 is
        // the k0 of the next segment, or the parent's keyframe, and is traced anyway).
        if !(is_static && k1 == self.config.frames - 1) {
            self.request_key(k1, cached, step);
        }
    }

    fn request_key(&mut self, k: u32, cached: &dyn Fn(&CacheKey) -> bool, step: &mut PlanStep) {
        let slot = &mut self.frames[k as usize];
        if slot.trace_requested {
            return;
        }
        slot.trace_requested = true;
        slot.is_key = true;
        let key = slot.full_key.clone();
        let vi_key = view_independent_key(key.as_str());
        // In-betweens warp the keyframe's view-independent part too: reuse needs both.
        if cached(&key) && cached(&vi_key) {
            slot.assembled = Some(key);
            return;
        }
        step.new_tasks.push(NewTask {
            kind: TaskKind::RayTrace,
            stage: "keyframes".into(),
            params: TaskParams::TraceKeyframe {
                frame: k,
                output_key: key.to_string(),
                view_independent_key: vi_key.to_string(),
            },
            input_keys: Vec::new(),
            output_keys: vec![key, vi_key],
            priority_offset: 20,
        });
    }

    fn assembled(&self, f: u32) -> Option<&CacheKey> {
        self.frames[f as usize].assembled.as_ref()
    }

    /// Advance every segment whose inputs are ready, then antialiasing and the end.
    fn after_changes(&mut self, step: &mut PlanStep) {
        for i in 0..self.segments.len() {
            let s = self.segments[i].clone();
            let (Some(a), Some(b)) = (self.assembled(s.k0).cloned(), self.assembled(s.k1).cloned())
            else {
                if s.state == SegmentState::Static
                    && let Some(a) = self.assembled(s.k0).cloned()
                {
                    self.fill_static(s.k0, s.k1, &a);
                }
                continue;
            };
            match s.state {
                SegmentState::Keys => {
                    let mid = s.mid();
                    let output_key = CacheKey::derive(
                        "walk-eval",
                        &[a.as_bytes(), b.as_bytes(), &mid.to_le_bytes()],
                    );
                    step.new_tasks.push(NewTask {
                        kind: TaskKind::Aqm,
                        stage: "aqm".into(),
                        params: TaskParams::EvaluateSegment {
                            k0: s.k0,
                            k1: s.k1,
                            mid,
                            key_k0: a.to_string(),
                            key_k1: b.to_string(),
                            output_key: output_key.to_string(),
                        },
                        input_keys: vec![
                            view_independent_key(a.as_str()),
                            view_independent_key(b.as_str()),
                            a,
                            b,
                        ],
                        output_keys: vec![output_key],
                        priority_offset: 10,
                    });
                    self.segments[i].state = SegmentState::Evaluating;
                }
                SegmentState::Static => self.fill_static(s.k0, s.k1, &a),
                _ => {}
            }
        }
        self.antialias(step);
        if self.frames.iter().all(|f| f.final_key.is_some()) && step.done.is_none() {
            step.decisions.push(self.summary_decision());
            step.done = Some(PlanEnd::Succeeded);
        }
    }

    fn fill_static(&mut self, k0: u32, k1: u32, key: &CacheKey) {
        for f in k0 + 1..=k1 {
            let slot = &mut self.frames[f as usize];
            if !slot.trace_requested && slot.assembled.is_none() {
                slot.assembled = Some(key.clone());
            }
        }
    }

    fn antialias(&mut self, step: &mut PlanStep) {
        let last = self.config.frames - 1;
        let r = self.config.aa_radius;
        for f in 0..=last {
            let slot = &self.frames[f as usize];
            if slot.final_key.is_some() || slot.aa_requested {
                continue;
            }
            let Some(key) = slot.assembled.clone() else {
                continue;
            };
            if !self.config.antialias {
                self.finish(f, key, step);
                continue;
            }
            let (lo, hi) = (f.saturating_sub(r), (f + r).min(last));
            if (lo..=hi).any(|g| self.assembled(g).is_none()) {
                continue;
            }
            if self.static_span(lo, hi) {
                // The filter is the identity where no pixel moves.
                self.finish(f, key, step);
                continue;
            }
            let neighbour_keys: Vec<CacheKey> = (lo..=hi)
                .filter_map(|g| self.assembled(g).cloned())
                .collect();
            let mut parts: Vec<&[u8]> = vec![key.as_bytes()];
            let first = lo.to_le_bytes();
            parts.push(&first);
            parts.extend(neighbour_keys.iter().map(|k| k.as_bytes()));
            let output_key = CacheKey::derive("walk-antialias", &parts);
            self.frames[f as usize].aa_requested = true;
            step.new_tasks.push(NewTask {
                kind: TaskKind::Composite,
                stage: "antialias".into(),
                params: TaskParams::Antialias {
                    frame: f,
                    key: key.to_string(),
                    first_frame: lo,
                    neighbour_keys: neighbour_keys.iter().map(CacheKey::to_string).collect(),
                    output_key: output_key.to_string(),
                },
                input_keys: neighbour_keys,
                output_keys: vec![output_key],
                priority_offset: 0,
            });
        }
    }

    fn finish(&mut self, f: u32, key: CacheKey, step: &mut PlanStep) {
        self.frames[f as usize].final_key = Some(key.clone());
        step.frames_done.push((f, key));
    }

    fn summary_decision(&self) -> Decision {
        let keys = self.frames.iter().filter(|f| f.is_key).count();
        let splits = self
            .segments
            .iter()
            .filter(|s| s.state == SegmentState::Split)
            .count();
        decision(
            "keyframes",
            format!(
                "walkthrough done: {keys} keyframes of {} frames, {splits} splits, recursion \
                 bottomed out in {} segments",
                self.config.frames,
                self.bottomed_out.len()
            ),
            &[
                ("keyframes", keys.to_string()),
                ("splits", splits.to_string()),
                ("bottomed_out", format!("{:?}", self.bottomed_out)),
            ],
        )
    }

    /// One completed task: its parameters, the cache keys it wrote (its record's, first the
    /// frame) and its outcome.
    fn on_complete(
        &mut self,
        params: &TaskParams,
        outputs: &[CacheKey],
        outcome: &TaskOutcome,
        cached: &dyn Fn(&CacheKey) -> bool,
    ) -> PlanStep {
        let mut step = PlanStep::default();
        let output = outputs.first();
        match params {
            TaskParams::RayTrace { frame, .. } | TaskParams::TraceKeyframe { frame, .. } => {
                if let (Some(slot), Some(key)) = (self.frames.get_mut(*frame as usize), output) {
                    slot.assembled = Some(key.clone());
                }
            }
            TaskParams::EvaluateSegment { k0, k1, mid, .. } => {
                let Some(i) = self.segment_index(*k0, *k1) else {
                    return step;
                };
                if self.segments[i].state != SegmentState::Evaluating {
                    return step; // a duplicate result
                }
                let Some(d) = outcome
                    .measures
                    .get(walk_measures::D_GLOBAL)
                    .copied()
                    .filter(|d| d.is_finite())
                else {
                    step.done = Some(PlanEnd::Failed(format!(
                        "segment {k0}–{k1}: the evaluation reported no finite `{}`",
                        walk_measures::D_GLOBAL
                    )));
                    return step;
                };
                let seg = &mut self.segments[i];
                seg.d_global = Some(d);
                seg.specular_objects = walk_measures::specular_objects(&outcome.measures);
                seg.measures = outcome
                    .measures
                    .iter()
                    .filter(|(k, _)| !k.starts_with(walk_measures::SPECULAR_OBJECT_PREFIX))
                    .map(|(k, v)| (k.clone(), *v))
                    .collect();
                let seg = seg.clone();
                let detail = [
                    ("k0", k0.to_string()),
                    ("k1", k1.to_string()),
                    ("mid", mid.to_string()),
                    ("depth", seg.depth.to_string()),
                    ("d_global", format!("{d:.3}")),
                ];
                if d > self.config.split_threshold_pct {
                    self.segments[i].state = SegmentState::Split;
                    step.decisions.push(decision(
                        "aqm",
                        format!(
                            "{} split at {mid}, d_AQM {d:.1} % > {} %",
                            seg.label(),
                            self.config.split_threshold_pct
                        ),
                        &detail,
                    ));
                    for (a, b) in [(*k0, *mid), (*mid, *k1)] {
                        self.add_segment(a, b, seg.depth + 1, cached, &mut step);
                        if b - a < 2 {
                            self.bottomed_out.push((a, b));
                            self.bottomed_out.sort_unstable();
                            step.decisions.push(decision(
                                "aqm",
                                format!(
                                    "segment {a}–{b}: recursion bottomed out (2 frames, both \
                                     ray traced)"
                                ),
                                &[("k0", a.to_string()), ("k1", b.to_string())],
                            ));
                        }
                    }
                } else {
                    self.segments[i].state = SegmentState::Assembling;
                    step.decisions.push(decision(
                        "aqm",
                        format!(
                            "{} kept, d_AQM {d:.1} % ≤ {} %; {} in-betweens by warping, \
                             specular objects ray traced: {:?}",
                            seg.label(),
                            self.config.split_threshold_pct,
                            k1 - k0 - 1,
                            seg.specular_objects
                        ),
                        &detail,
                    ));
                    self.assembly_tasks(&seg, &mut step);
                }
            }
            TaskParams::AssembleInbetween { frame, .. } => {
                if let (Some(slot), Some(key)) = (self.frames.get_mut(*frame as usize), output)
                    && slot.assembled.is_none()
                {
                    slot.assembled = Some(key.clone());
                    slot.counts = outcome.measures.clone();
                }
            }
            TaskParams::Antialias { frame, .. } => {
                if let Some(key) = output
                    && self
                        .frames
                        .get(*frame as usize)
                        .is_some_and(|s| s.final_key.is_none())
                {
                    self.finish(*frame, key.clone(), &mut step);
                }
            }
            TaskParams::Noop | TaskParams::Dynamic(_) | TaskParams::WithIndirect { .. } => {}
        }
        self.after_changes(&mut step);
        step
    }

    fn assembly_tasks(&mut self, seg: &Segment, step: &mut PlanStep) {
        let (Some(a), Some(b)) = (
            self.assembled(seg.k0).cloned(),
            self.assembled(seg.k1).cloned(),
        ) else {
            return;
        };
        let spec = serde_json::to_vec(&seg.specular_objects).unwrap_or_default();
        let slow = self.config.slow_flow_deg_s.to_le_bytes();
        let contrast = self.config.specular_pixel_contrast.to_le_bytes();
        for j in seg.k0 + 1..seg.k1 {
            let slot = &self.frames[j as usize];
            if slot.trace_requested || slot.assembled.is_some() {
                continue;
            }
            let output_key = CacheKey::derive(
                // v3: kept specular pixels from the warped reflection layers, no dilation of mask (b).
                "walk-inbetween/v3",
                &[
                    slot.full_key.as_bytes(),
                    a.as_bytes(),
                    b.as_bytes(),
                    &seg.k0.to_le_bytes(),
                    &seg.k1.to_le_bytes(),
                    &spec,
                    &slow,
                    &contrast,
                ],
            );
            step.new_tasks.push(NewTask {
                kind: TaskKind::Composite,
                stage: "inbetweens".into(),
                params: TaskParams::AssembleInbetween {
                    frame: j,
                    k0: seg.k0,
                    k1: seg.k1,
                    key_k0: a.to_string(),
                    key_k1: b.to_string(),
                    specular_objects: seg.specular_objects.clone(),
                    output_key: output_key.to_string(),
                },
                input_keys: vec![
                    a.clone(),
                    b.clone(),
                    view_independent_key(a.as_str()),
                    view_independent_key(b.as_str()),
                ],
                output_keys: vec![output_key],
                priority_offset: 5,
            });
        }
    }

    /// The keyframes (ray-traced frames), ascending.
    fn keyframes(&self) -> Vec<u32> {
        (0..self.config.frames)
            .filter(|&f| self.frames[f as usize].is_key)
            .collect()
    }
}

/// The plan behind `mode = "walkthrough"`.
pub(super) struct WalkthroughPlan;

fn config_of(ctx: &JobContext<'_>) -> Result<(WalkConfig, Vec<u32>), String> {
    let job_path = Path::new(&ctx.job.base_dir).join("job.toml");
    let spec = JobSpec::parse(&ctx.job.job_toml, &job_path).map_err(|e| e.to_string())?;
    let q = spec.quality.walkthrough();
    let config = WalkConfig {
        frames: ctx.job.frames,
        initial_segment: q.initial_segment,
        split_threshold_pct: q.split_threshold_pct,
        antialias: q.antialias,
        aa_radius: AA_RADIUS,
        slow_flow_deg_s: q.slow_flow_deg_s,
        specular_pixel_contrast: q.specular_pixel_contrast,
    };
    let mut class = Vec::with_capacity(ctx.job.frames as usize);
    match spec.camera_path().map_err(|e| e.to_string())? {
        // The scene's camera: static.
        None => class.resize(ctx.job.frames as usize, 0),
        Some(path) => {
            let mut prev: Option<Vec<u8>> = None;
            for f in 0..ctx.job.frames {
                let cam = path
                    .camera_at(spec.frame_time(f), spec.size[0], spec.size[1])
                    .map_err(|e| format!("camera of frame {f}: {e}"))?;
                let bytes = camera_bytes(&cam);
                let c = match (&prev, class.last()) {
                    (Some(p), Some(&c)) if *p == bytes => c,
                    _ => f,
                };
                class.push(c);
                prev = Some(bytes);
            }
        }
    }
    Ok((config, class))
}

fn with_state(mut step: PlanStep, state: &WalkState) -> PlanStep {
    step.plan_state = Some(serde_json::to_string(state).expect("plan state serialises"));
    step
}

impl Plan for WalkthroughPlan {
    fn name(&self) -> &'static str {
        "walkthrough"
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        let (config, class) = match config_of(ctx) {
            Ok(c) => c,
            Err(e) => {
                return PlanStep {
                    done: Some(PlanEnd::Failed(format!("walkthrough plan: {e}"))),
                    ..PlanStep::default()
                };
            }
        };
        let cached = |k: &CacheKey| frame_in_cache(ctx.cache_dir, k);
        let (state, step) =
            WalkState::start(config, ctx.summary.frame_keys.clone(), class, &cached);
        with_state(step, &state)
    }

    fn on_task_complete(&self, ctx: &JobContext<'_>, done: &CompletedTask<'_>) -> PlanStep {
        let mut state: WalkState = match serde_json::from_str(&ctx.job.plan_state) {
            Ok(s) => s,
            Err(e) => {
                return PlanStep {
                    done: Some(PlanEnd::Failed(format!(
                        "walkthrough plan: unreadable plan state: {e}"
                    ))),
                    ..PlanStep::default()
                };
            }
        };
        let cached = |k: &CacheKey| frame_in_cache(ctx.cache_dir, k);
        let step = state.on_complete(&done.params, &done.task.output_keys, &done.outcome, &cached);
        with_state(step, &state)
    }

    fn report(&self, ctx: &JobContext<'_>) -> serde_json::Value {
        match serde_json::from_str::<WalkState>(&ctx.job.plan_state) {
            Ok(state) => report::plan_report(&state),
            Err(_) => serde_json::Value::Null,
        }
    }
}

pub(super) mod report;
#[cfg(test)]
mod tests;
