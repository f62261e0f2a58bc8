//! The `dynamic` plan: the photon-budget loop of docs/render-spec.md A1/A6/A7 (paper §5.1–5.2) as a
//! pure state machine whose state lives in `JobRecord::plan_state`.
//!
//! 1. Initial pass: N0 photons for every frame, one [`DynamicTask::PhotonBatch`] task per
//!    frame tracing its batches (size B) in parallel on its worker; every batch is its own
//!    record under its own content key, seeded by the worker from (job seed, frame, batch).
//! 2. One [`DynamicTask::Segment`] task segments the frames from those photons (A6); a static
//!    scene becomes one segment for all frames.
//! 3. Per segment (independently): a [`DynamicTask::NoiseTest`] at the central frame K with the
//!    segment's N_frame. If d_AQM ≥ d_thr, N_frame doubles for the whole segment (only the
//!    missing batches `[N_old/B, N/B)` of its frames are traced, one task per frame) and the
//!    test repeats, up to `max_doublings`; at the cap the segment keeps N_max and is flagged
//!    `noise_floor_not_reached` with its stop reason.
//! 4. When every segment has its N_frame: one [`DynamicTask::RenderFrame`] per frame.
//!
//! A **static scene** (known at submission: no animation, no `[[motion]]`) with `temporal` on
//! (off means every frame only its own photons) skips the initial pass and the
//! segmentation: one segment holds every frame, its photon batches are traced
//! once (photon frame 0, keys from [`DynamicTask::shared_batch_key`], which name no frame),
//! the noise test runs at the central frame on that one set, one [`DynamicTask::Solve`] task
//! stores the mesh solution, and every frame's render reads it. The same phase
//! ([`DynamicState::start_shared`], [`DynamicPlan::advance`]) gives walkthrough and full
//! jobs with `indirect = "photons"` their global illumination (`super::indirect`).
//!
//! The state ([`DynamicState`]) records the paper's Table 2 (per segment N_frame, length, mean
//! window) and Figure 8b (d_AQM against N_frame at each K). Every quantity it records depends
//! only on task results, never on their completion order. Every key is a content key
//! ([`job_scope`]: the canonical job and every frame's ray-trace key, which covers the scene and
//! animation digest), so a re-run of the same job reuses the cached batches and frames and the
//! frames are bit-identical however the tasks were spread.

use glimpse_common::cache::CacheKey;
use glimpse_common::photon_settings::PhotonSettings;
use glimpse_common::task::TaskParams;
use glimpse_common::task_dynamic::{
    BatchInputs, DynamicTask, FrameBudget, MEASURE_D_AQM, MEASURE_DARK_FRAMES, MEASURE_MEAN_WINDOW,
    MEASURE_SEG_LEN, MEASURE_SEGMENTS, MEASURE_STATIC,
};
use serde::{Deserialize, Serialize};

use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep};
use crate::model::{Decision, TaskKind};

pub(super) struct DynamicPlan;

/// Where the job is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(super) enum Phase {
    #[default]
    Initial,
    Segmenting,
    Budget,
    /// Shared photons: the mesh solution is being stored.
    Solve,
    Render,
    Done,
}

/// A segment's budget status.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum SegStatus {
    /// Waiting for its frames' batches.
    Tracing,
    /// A noise test is out.
    Testing,
    /// d_AQM < d_thr at the current N_frame.
    Accepted,
    /// The cap was reached without passing.
    NoiseFloorNotReached,
}

/// One noise test: N_frame and its d_AQM (Figure 8b).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct NoisePoint {
    pub(super) photons_per_frame: u64,
    pub(super) d_aqm: f64,
    /// Mean temporal window at K (frames), when the worker reported it.
    mean_window: Option<f64>,
}

/// One segment (a row of Table 2). Serde-stable: report code reads these fields from
/// `plan_state`.
///
/// * N_frame chosen = `batches × DynamicState::batch` photons per frame (final once `status`
///   is `accepted` or `noise_floor_not_reached`);
/// * length = `len` frames from `start`, central frame `k`;
/// * window sizes: `history[i].mean_window` (mean temporal window at K, frames, per test);
/// * d_AQM per N_frame tried: `history` (one [`NoisePoint`] per noise test, in order);
/// * photons traced: `photons_traced` (all frames of the segment, once finished);
/// * stop reason: `stop_reason` (a sentence; empty while the loop runs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct SegmentState {
    start: u32,
    len: u32,
    pub(super) k: u32,
    /// Current (final once accepted or capped) batches per frame.
    pub(super) batches: u32,
    pub(super) doublings: u32,
    status: SegStatus,
    pub(super) history: Vec<NoisePoint>,
    /// Photons traced for the segment's frames (N_frame × len), set when it finishes.
    #[serde(default)]
    photons_traced: u64,
    /// Why the budget loop stopped for this segment (empty while it runs).
    #[serde(default)]
    pub(super) stop_reason: String,
}

impl SegmentState {
    fn end(&self) -> u32 {
        self.start + self.len
    }
    fn finished(&self) -> bool {
        matches!(
            self.status,
            SegStatus::Accepted | SegStatus::NoiseFloorNotReached
        )
    }
}

/// The plan's state in `JobRecord::plan_state` (serde-stable; report code reads it).
///
/// Per segment see `SegmentState`. Job-wide: `photons_total()` photons traced,
/// `completed[f] × batch` photons traced for frame f, `static_scene` when the scene does not
/// move (one segment, photons valid for every frame), `phase` where the job is.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct DynamicState {
    pub(super) phase: Phase,
    frames: u32,
    /// Effective batch size B (photons).
    pub(super) batch: u64,
    pub(super) initial_batches: u32,
    max_doublings: u32,
    pub(super) d_thr: f64,
    max_window: u32,
    /// Prefix of every photon-batch cache key (hash of the job's canonical form).
    scope: String,
    /// Per frame: batches `0..requested[f]` asked for, `completed[f]` of them done.
    requested: Vec<u32>,
    completed: Vec<u32>,
    static_scene: bool,
    /// One photon set for all frames (a static scene known at submission): `requested` and
    /// `completed` have one entry (photon frame 0) and batch keys name no frame.
    #[serde(default)]
    shared: bool,
    /// Shared photons: the stored mesh solution's key, once asked for.
    #[serde(default)]
    pub(super) solution_key: Option<CacheKey>,
    /// Shared photons: render the frames from the solution (dynamic jobs) or stop there (the
    /// photon phase of a walkthrough or full job).
    #[serde(default)]
    render_frames: bool,
    pub(super) segments: Vec<SegmentState>,
    frames_rendered: u32,
    /// Completed tasks and their worker time by task stage (`photons`, `segments`,
    /// `noise_test`, `frames`), for the report's time per frame. Summed in completion order,
    /// so only these sums may differ (in their last bits) between runs.
    #[serde(default)]
    pub(super) stage_times: std::collections::BTreeMap<String, StageTally>,
}

/// Completed tasks of one stage and their summed CPU and wall seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct StageTally {
    pub(super) tasks: u32,
    pub(super) cpu_seconds: f64,
    pub(super) wall_seconds: f64,
}

impl DynamicState {
    /// Photons traced so far, all frames.
    pub(super) fn photons_total(&self) -> u64 {
        self.completed.iter().map(|&c| c as u64 * self.batch).sum()
    }

    fn photons(&self, batches: u32) -> u64 {
        batches as u64 * self.batch
    }

    /// The photon frame whose batches frame `f` reads (itself, or 0 with shared photons).
    fn photon_frame(&self, f: u32) -> usize {
        if self.shared { 0 } else { f as usize }
    }

    /// The photon frames of `frames`.
    fn photon_frames(&self, frames: std::ops::Range<u32>) -> std::ops::Range<u32> {
        if self.shared { 0..1 } else { frames }
    }

    fn batch_key(&self, frame: u32, batch: u32) -> CacheKey {
        if self.shared {
            DynamicTask::shared_batch_key(&self.scope, batch, self.batch)
        } else {
            DynamicTask::batch_key(&self.scope, frame, batch, self.batch)
        }
    }

    fn frame_ready(&self, f: u32, batches: u32) -> bool {
        let f = self.photon_frame(f);
        self.completed[f] == self.requested[f] && self.completed[f] >= batches
    }

    /// One task tracing batches `batches` of `frame` (in parallel on its worker).
    fn batch_task(&self, frame: u32, batches: std::ops::Range<u32>) -> NewTask {
        let output_keys: Vec<CacheKey> =
            batches.clone().map(|b| self.batch_key(frame, b)).collect();
        NewTask {
            kind: TaskKind::Photon,
            stage: "photons".into(),
            params: TaskParams::Dynamic(DynamicTask::PhotonBatch {
                frame,
                batch: batches.start,
                count: batches.len() as u32,
                photons: self.batch,
                output_keys: output_keys.iter().map(CacheKey::to_string).collect(),
            }),
            input_keys: Vec::new(),
            output_keys,
            priority_offset: 0,
        }
    }

    /// The batches asked for so far of the photon frames of `frames`, as ranges.
    fn batch_inputs(&self, frames: std::ops::Range<u32>) -> BatchInputs {
        let frames = self.photon_frames(frames);
        BatchInputs {
            scope: self.scope.clone(),
            photons: self.batch,
            shared: self.shared,
            first_frame: frames.start,
            batches: frames.map(|f| self.requested[f as usize]).collect(),
        }
    }

    fn noise_task(&self, i: usize) -> NewTask {
        let s = &self.segments[i];
        NewTask {
            kind: TaskKind::Aqm,
            stage: "noise_test".into(),
            params: TaskParams::Dynamic(DynamicTask::NoiseTest {
                segment: i as u32,
                start: s.start,
                len: s.len,
                k: s.k,
                batches: s.batches,
                shared: self.shared,
                inputs: self.batch_inputs(s.start..s.end()),
            }),
            input_keys: Vec::new(),
            output_keys: Vec::new(),
            priority_offset: 10,
        }
    }

    fn segment_of(&self, f: u32) -> Option<usize> {
        self.segments
            .iter()
            .position(|s| (s.start..s.end()).contains(&f))
    }

    fn label(&self, i: usize) -> String {
        let s = &self.segments[i];
        format!(
            "segment {} (frames {}–{})",
            i + 1,
            s.start,
            s.end().saturating_sub(1)
        )
    }
}

/// Cache key of dynamic frame `frame`'s final image: a content key of the job scope, the
/// frame and the photon budgets of its window (which batches its reconstruction reads).
fn frame_key(scope: &str, frame: u32, budgets: &[FrameBudget]) -> CacheKey {
    let budgets = serde_json::to_vec(budgets).expect("budgets serialise");
    CacheKey::derive(
        "dynamic-frame",
        &[scope.as_bytes(), &frame.to_le_bytes(), &budgets],
    )
}

/// The content scope of a dynamic job's photons and frames: the job as written (canonical
/// form: settings, seed, fps, size) and every frame's ray-trace key (scene and animation
/// digest, camera, render settings, seed, code version). Equal jobs on equal scenes share it,
/// so a re-run reuses every cached batch and frame.
fn job_scope(canonical: &serde_json::Value, frame_keys: &[CacheKey]) -> String {
    let canonical = canonical.to_string();
    let mut parts: Vec<&[u8]> = vec![canonical.as_bytes()];
    parts.extend(frame_keys.iter().map(|k| k.as_str().as_bytes()));
    CacheKey::derive("dynamic-scope", &parts).to_string()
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

fn fail(msg: String) -> PlanStep {
    PlanStep {
        done: Some(PlanEnd::Failed(msg)),
        ..Default::default()
    }
}

impl DynamicPlan {
    fn load(ctx: &JobContext<'_>) -> Result<DynamicState, String> {
        serde_json::from_str(&ctx.job.plan_state)
            .map_err(|e| format!("dynamic plan state unreadable: {e}"))
    }

    fn save(state: &DynamicState, step: &mut PlanStep) {
        step.plan_state = Some(serde_json::to_string(state).expect("plan state serialises"));
    }

    fn on_batch(state: &mut DynamicState, frame: u32, count: u32, step: &mut PlanStep) {
        if let Some(c) = state.completed.get_mut(frame as usize) {
            *c += count;
        }
        match state.phase {
            Phase::Initial
                if (0..state.frames).all(|f| state.frame_ready(f, state.initial_batches)) =>
            {
                state.phase = Phase::Segmenting;
                step.new_tasks.push(NewTask {
                    kind: TaskKind::Reconstruct,
                    stage: "segments".into(),
                    params: TaskParams::Dynamic(DynamicTask::Segment {
                        frames: state.frames,
                        batches: state.initial_batches,
                        max_len: state.max_window,
                        inputs: state.batch_inputs(0..state.frames),
                    }),
                    input_keys: Vec::new(),
                    output_keys: Vec::new(),
                    priority_offset: 10,
                });
            }
            Phase::Budget => {
                if let Some(i) = state.segment_of(frame) {
                    Self::maybe_test(state, i, step);
                }
            }
            _ => {}
        }
    }

    fn maybe_test(state: &mut DynamicState, i: usize, step: &mut PlanStep) {
        let s = &state.segments[i];
        if s.status == SegStatus::Tracing
            && (s.start..s.end()).all(|f| state.frame_ready(f, s.batches))
        {
            step.new_tasks.push(state.noise_task(i));
            state.segments[i].status = SegStatus::Testing;
        }
    }

    fn on_segments(
        state: &mut DynamicState,
        done: &CompletedTask<'_>,
        step: &mut PlanStep,
    ) -> Result<(), String> {
        let m = &done.outcome.measures;
        state.static_scene = m.get(MEASURE_STATIC).copied().unwrap_or(0.0) > 0.5;
        let mut lens = Vec::new();
        if state.static_scene {
            lens.push(state.frames);
        } else {
            let n = m
                .get(MEASURE_SEGMENTS)
                .copied()
                .ok_or("segmentation reported no `segments`")?;
            for i in 0..n as usize {
                let len = m
                    .get(&format!("{MEASURE_SEG_LEN}.{i}"))
                    .copied()
                    .ok_or_else(|| format!("segmentation reported no `{MEASURE_SEG_LEN}.{i}`"))?;
                if !(len >= 1.0 && len.fract() == 0.0) {
                    return Err(format!("segmentation: segment {i} has length {len}"));
                }
                lens.push(len as u32);
            }
            if lens.iter().sum::<u32>() != state.frames {
                return Err(format!(
                    "segmentation: lengths {lens:?} do not cover {} frames",
                    state.frames
                ));
            }
        }
        let mut start = 0;
        for len in lens {
            state.segments.push(SegmentState {
                start,
                len,
                k: start + len / 2,
                batches: state.initial_batches,
                doublings: 0,
                status: SegStatus::Tracing,
                history: Vec::new(),
                photons_traced: 0,
                stop_reason: String::new(),
            });
            start += len;
        }
        let list: Vec<String> = state
            .segments
            .iter()
            .map(|s| format!("{}–{} (K {})", s.start, s.end() - 1, s.k))
            .collect();
        step.decisions.push(decision(
            "segments",
            format!(
                "{} segment(s){}: {}",
                state.segments.len(),
                if state.static_scene {
                    ", static scene: photons valid for every frame"
                } else {
                    ""
                },
                list.join(", ")
            ),
            &[
                ("segments", state.segments.len().to_string()),
                ("static", state.static_scene.to_string()),
            ],
        ));
        let dark = m.get(MEASURE_DARK_FRAMES).copied().unwrap_or(0.0) as u32;
        if dark > 0 {
            step.decisions.push(decision(
                "segments",
                format!(
                    "{dark} of {} frame(s) have lights of zero power: no photons are emitted there and those frames render black",
                    state.frames
                ),
                &[("dark_frames", dark.to_string())],
            ));
        }
        state.phase = Phase::Budget;
        for i in 0..state.segments.len() {
            Self::maybe_test(state, i, step);
        }
        Ok(())
    }

    fn on_noise(
        state: &mut DynamicState,
        i: usize,
        batches: u32,
        done: &CompletedTask<'_>,
        step: &mut PlanStep,
    ) -> Result<(), String> {
        let label = state.label(i);
        let Some(seg) = state.segments.get(i) else {
            return Err(format!("noise test of unknown segment {i}"));
        };
        if seg.status != SegStatus::Testing || seg.batches != batches {
            return Ok(()); // a stale result (cannot happen with one result per task)
        }
        let d = done
            .outcome
            .measures
            .get(MEASURE_D_AQM)
            .copied()
            .filter(|d| d.is_finite() && *d >= 0.0)
            .ok_or_else(|| format!("noise test of {label} reported no valid `{MEASURE_D_AQM}`"))?;
        let n = state.photons(batches);
        let mean_window = done.outcome.measures.get(MEASURE_MEAN_WINDOW).copied();
        let (d_thr, max_doublings) = (state.d_thr, state.max_doublings);
        let seg = &mut state.segments[i];
        seg.history.push(NoisePoint {
            photons_per_frame: n,
            d_aqm: d,
            mean_window,
        });
        let detail = [
            ("segment", (i + 1).to_string()),
            ("k", seg.k.to_string()),
            ("n_frame", n.to_string()),
            ("d_aqm_pct", format!("{:.2}", d * 100.0)),
        ];
        let traced_frames = if state.shared { 1 } else { seg.len as u64 };
        if d < d_thr {
            seg.status = SegStatus::Accepted;
            seg.photons_traced = n * traced_frames;
            seg.stop_reason = format!(
                "accepted: d_AQM {:.2} % < d_thr {:.2} % at N_frame {n}",
                d * 100.0,
                d_thr * 100.0
            );
            step.decisions.push(decision(
                "noise_test",
                format!(
                    "{label}: N_frame {n} accepted, d_AQM {:.1} % < {:.1} %",
                    d * 100.0,
                    d_thr * 100.0
                ),
                &detail,
            ));
        } else if seg.doublings >= max_doublings {
            seg.status = SegStatus::NoiseFloorNotReached;
            seg.photons_traced = n * traced_frames;
            seg.stop_reason = format!(
                "cap: max_doublings {max_doublings} reached at N_frame {n} with d_AQM {:.2} % ≥ d_thr {:.2} % (noise_floor_not_reached)",
                d * 100.0,
                d_thr * 100.0
            );
            step.decisions.push(decision(
                "noise_test",
                format!(
                    "{label}: cap reached (noise_floor_not_reached) — N_frame {n} after {} doubling(s), d_AQM {:.1} % ≥ {:.1} %",
                    seg.doublings,
                    d * 100.0,
                    d_thr * 100.0
                ),
                &detail,
            ));
        } else {
            seg.doublings += 1;
            seg.batches = batches * 2;
            seg.status = SegStatus::Tracing;
            let (start, end, new) = (seg.start, seg.end(), seg.batches);
            step.decisions.push(decision(
                "noise_test",
                format!(
                    "{label}: N_frame {n} → {}, d_AQM {:.1} %",
                    state.photons(new),
                    d * 100.0
                ),
                &detail,
            ));
            for f in state.photon_frames(start..end) {
                let have = state.requested[f as usize];
                if have < new {
                    step.new_tasks.push(state.batch_task(f, have..new));
                }
                state.requested[f as usize] = have.max(new);
            }
            Self::maybe_test(state, i, step);
        }
        if state.segments.iter().all(SegmentState::finished) {
            if state.shared {
                Self::start_solve(state, step);
            } else {
                Self::start_render(state, step);
            }
        }
        Ok(())
    }

    /// Shared photons: one task reconstructs the mesh solution from the accepted batches.
    fn start_solve(state: &mut DynamicState, step: &mut PlanStep) {
        state.phase = Phase::Solve;
        let batches = state.segments[0].batches;
        let key = DynamicTask::solution_key(&state.scope, batches, state.batch);
        state.solution_key = Some(key.clone());
        step.new_tasks.push(NewTask {
            kind: TaskKind::Reconstruct,
            stage: "solution".into(),
            params: TaskParams::Dynamic(DynamicTask::Solve {
                batches,
                output_key: key.to_string(),
                inputs: state.batch_inputs(0..1),
            }),
            input_keys: Vec::new(),
            output_keys: vec![key],
            priority_offset: 10,
        });
    }

    fn on_solved(state: &mut DynamicState, step: &mut PlanStep) {
        if state.phase != Phase::Solve {
            return; // a duplicate result
        }
        if state.render_frames {
            Self::start_render(state, step);
        } else {
            state.phase = Phase::Done;
        }
    }

    fn start_render(state: &mut DynamicState, step: &mut PlanStep) {
        state.phase = Phase::Render;
        if let (true, Some(solution)) = (state.shared, state.solution_key.clone()) {
            // Every frame renders from the one stored solution.
            let budgets = vec![FrameBudget {
                frame: 0,
                batches: state.segments[0].batches,
                fmax: 1,
            }];
            for f in 0..state.frames {
                let key = frame_key(&state.scope, f, &budgets);
                step.new_tasks.push(NewTask {
                    kind: TaskKind::RayTrace,
                    stage: "frames".into(),
                    params: TaskParams::Dynamic(DynamicTask::RenderFrame {
                        frame: f,
                        budgets: budgets.clone(),
                        output_key: key.to_string(),
                        solution_key: Some(solution.to_string()),
                        inputs: BatchInputs::default(),
                    }),
                    input_keys: vec![solution.clone()],
                    output_keys: vec![key],
                    priority_offset: 0,
                });
            }
            return;
        }
        let mut budgets = Vec::with_capacity(state.frames as usize);
        for s in &state.segments {
            for f in s.start..s.end() {
                budgets.push(FrameBudget {
                    frame: f,
                    batches: s.batches,
                    fmax: s.len,
                });
            }
        }
        for f in 0..state.frames {
            let lo = f.saturating_sub(state.max_window) as usize;
            let hi = (f + state.max_window + 1).min(state.frames) as usize;
            let key = frame_key(&state.scope, f, &budgets[lo..hi]);
            step.new_tasks.push(NewTask {
                kind: TaskKind::RayTrace,
                stage: "frames".into(),
                params: TaskParams::Dynamic(DynamicTask::RenderFrame {
                    frame: f,
                    budgets: budgets[lo..hi].to_vec(),
                    output_key: key.to_string(),
                    solution_key: None,
                    inputs: state.batch_inputs(lo as u32..hi as u32),
                }),
                input_keys: Vec::new(),
                output_keys: vec![key],
                priority_offset: 0,
            });
        }
    }
}

impl Plan for DynamicPlan {
    fn name(&self) -> &'static str {
        "dynamic"
    }

    fn report(&self, ctx: &JobContext<'_>) -> serde_json::Value {
        match Self::load(ctx) {
            Ok(state) => report::plan_report(&state),
            Err(_) => serde_json::Value::Null,
        }
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        let settings = ctx.summary.spec.photon_settings();
        let frames = ctx.job.frames;
        if frames == 0 {
            return fail("a dynamic job needs at least one frame".into());
        }
        let scope = job_scope(&ctx.summary.canonical, &ctx.summary.frame_keys);
        // `temporal = false` means every frame only its own photons, even in a static scene
        // (the baseline of `glimpse bench dynamic`); sharing one set across frames is temporal
        // collection at its widest.
        if ctx.summary.static_scene && settings.temporal {
            let (mut state, mut step) =
                DynamicState::start_shared(&settings, frames, scope, frames / 2, true);
            step.decisions.push(decision(
                "segments",
                format!(
                    "static scene: one segment of {frames} frame(s) (K {}); its photons are traced once and serve every frame",
                    frames / 2
                ),
                &[("segments", "1".into()), ("static", "true".into())],
            ));
            state.static_scene = true;
            Self::save(&state, &mut step);
            return step;
        }
        let mut state = DynamicState::new(&settings, frames, scope);
        let mut step = PlanStep::default();
        state.note_rounding(&settings, &mut step);
        for f in 0..frames {
            step.new_tasks
                .push(state.batch_task(f, 0..state.initial_batches));
            state.requested[f as usize] = state.initial_batches;
        }
        Self::save(&state, &mut step);
        step
    }

    fn on_task_complete(&self, ctx: &JobContext<'_>, done: &CompletedTask<'_>) -> PlanStep {
        let mut state = match Self::load(ctx) {
            Ok(s) => s,
            Err(e) => return fail(e),
        };
        let mut step = PlanStep::default();
        if let Err(e) = Self::advance(&mut state, done, &mut step) {
            return fail(e);
        }
        Self::save(&state, &mut step);
        step
    }
}

impl DynamicState {
    /// The state of a job of `frames` frames with these settings, before any task.
    fn new(settings: &PhotonSettings, frames: u32, scope: String) -> DynamicState {
        DynamicState {
            phase: Phase::Initial,
            frames,
            batch: settings.effective_batch(),
            initial_batches: settings.initial_batches() as u32,
            max_doublings: settings.max_doublings,
            d_thr: settings.d_thr(),
            max_window: settings.max_window_frames,
            scope,
            requested: vec![0; frames as usize],
            completed: vec![0; frames as usize],
            ..Default::default()
        }
    }

    /// A decision when N0 was rounded up to whole even/odd batch pairs.
    fn note_rounding(&self, settings: &PhotonSettings, step: &mut PlanStep) {
        let n0 = self.photons(self.initial_batches);
        if n0 != settings.initial_per_frame {
            step.decisions.push(decision(
                "photons",
                format!(
                    "photons.initial_per_frame {} rounded up to {n0} ({} batches of {}: the even and odd halves need equal batches)",
                    settings.initial_per_frame, self.initial_batches, self.batch
                ),
                &[("n0", n0.to_string())],
            ));
        }
    }

    /// The shared-photon phase of a static scene: one segment of all `frames` with its noise
    /// test at frame `k`; the initial batches of photon frame 0 are the first tasks. With
    /// `render_frames` the frames are rendered from the solution once it is stored;
    /// otherwise the phase ends at `Phase::Done` with [`DynamicState::solution_key`] set.
    pub(super) fn start_shared(
        settings: &PhotonSettings,
        frames: u32,
        scope: String,
        k: u32,
        render_frames: bool,
    ) -> (DynamicState, PlanStep) {
        let mut state = DynamicState::new(settings, frames, scope);
        state.shared = true;
        state.render_frames = render_frames;
        state.requested = vec![0];
        state.completed = vec![0];
        state.phase = Phase::Budget;
        state.segments.push(SegmentState {
            start: 0,
            len: frames,
            k: k.min(frames.saturating_sub(1)),
            batches: state.initial_batches,
            doublings: 0,
            status: SegStatus::Tracing,
            history: Vec::new(),
            photons_traced: 0,
            stop_reason: String::new(),
        });
        let mut step = PlanStep::default();
        state.note_rounding(settings, &mut step);
        step.new_tasks
            .push(state.batch_task(0, 0..state.initial_batches));
        state.requested[0] = state.initial_batches;
        (state, step)
    }
}

impl DynamicPlan {
    /// Apply one completed dynamic task to `state` (tally its time, then the phase's rule);
    /// new tasks and decisions go to `step`.
    pub(super) fn advance(
        state: &mut DynamicState,
        done: &CompletedTask<'_>,
        step: &mut PlanStep,
    ) -> Result<(), String> {
        let TaskParams::Dynamic(task) = &done.params else {
            return Ok(());
        };
        let tally = state
            .stage_times
            .entry(done.task.stage.clone())
            .or_default();
        tally.tasks += 1;
        tally.cpu_seconds += done.task.cpu_seconds;
        tally.wall_seconds += done.task.wall_seconds;
        match task {
            DynamicTask::PhotonBatch { frame, count, .. } => {
                Self::on_batch(state, *frame, *count, step);
                Ok(())
            }
            DynamicTask::Segment { .. } => Self::on_segments(state, done, step),
            DynamicTask::NoiseTest {
                segment, batches, ..
            } => Self::on_noise(state, *segment as usize, *batches, done, step),
            DynamicTask::Solve { .. } => {
                Self::on_solved(state, step);
                Ok(())
            }
            DynamicTask::RenderFrame { frame, .. } => {
                let key = done
                    .only_output()
                    .ok_or_else(|| format!("frame {frame}'s task names no one output"))?;
                step.frames_done.push((*frame, key.clone()));
                state.frames_rendered += 1;
                if state.frames_rendered >= state.frames {
                    state.phase = Phase::Done;
                    let total = state.photons_total();
                    let message = if state.shared {
                        format!(
                            "{} frames rendered from one mesh solution; {total} photons traced once for all frames",
                            state.frames
                        )
                    } else {
                        format!(
                            "{} frames rendered; {total} photons traced ({:.0} per frame)",
                            state.frames,
                            total as f64 / state.frames as f64
                        )
                    };
                    step.decisions.push(decision(
                        "frames",
                        message,
                        &[("photons_total", total.to_string())],
                    ));
                    step.done = Some(PlanEnd::Succeeded);
                }
                Ok(())
            }
        }
    }
}

pub(super) mod report;

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use glimpse_common::task::TaskOutcome;
    use serde_json::json;

    use super::*;
    use crate::jobspec::JobSummary;
    use crate::model::{JobRecord, TaskRecord};
    use crate::plan::test_support;

    fn job(frames: u32) -> JobRecord {
        test_support::job("dynamic", frames)
    }

    fn task_record(t: &NewTask) -> TaskRecord {
        test_support::task_record(t, 0.0)
    }

    /// What the mock workers answer.
    struct Mock {
        /// Segment lengths the segmentation task reports.
        seg_lens: Vec<u32>,
        static_scene: bool,
        /// d_AQM for (segment, photons per frame).
        aqm: fn(u32, u64) -> f64,
        batch: u64,
    }

    impl Mock {
        fn outcome(&self, p: &TaskParams) -> TaskOutcome {
            let mut measures = BTreeMap::new();
            match p {
                TaskParams::Dynamic(DynamicTask::Segment { .. }) => {
                    measures.insert(MEASURE_SEGMENTS.into(), self.seg_lens.len() as f64);
                    for (i, l) in self.seg_lens.iter().enumerate() {
                        measures.insert(format!("{MEASURE_SEG_LEN}.{i}"), *l as f64);
                    }
                    measures.insert(MEASURE_STATIC.into(), self.static_scene as u8 as f64);
                }
                TaskParams::Dynamic(DynamicTask::NoiseTest {
                    segment, batches, ..
                }) => {
                    let d = (self.aqm)(*segment, *batches as u64 * self.batch);
                    measures.insert(MEASURE_D_AQM.into(), d);
                    measures.insert(MEASURE_MEAN_WINDOW.into(), 7.0);
                }
                _ => {}
            }
            TaskOutcome {
                measures,
                ..Default::default()
            }
        }
    }

    #[derive(Debug)]
    struct Run {
        state: DynamicState,
        issued: Vec<String>,
        decisions: Vec<String>,
        frames_done: Vec<(u32, CacheKey)>,
        end: Option<PlanEnd>,
    }

    /// Drives the plan to its end, completing the queued task `pick(queue_len)` each step.
    fn run(
        photons: serde_json::Value,
        frames: u32,
        mock: &Mock,
        mut pick: impl FnMut(usize) -> usize,
    ) -> Run {
        let summary = JobSummary {
            static_scene: mock.static_scene,
            ..test_support::summary("dynamic", frames, photons)
        };
        let mut job = job(frames);
        let dir = std::path::PathBuf::from("/nonexistent");
        let plan = DynamicPlan;
        let ctx = JobContext {
            job: &job,
            summary: &summary,
            cache_dir: &dir,
            open_tasks: 0,
        };
        let mut step = plan.initial_tasks(&ctx);
        let mut queue: Vec<NewTask> = Vec::new();
        let mut out = Run {
            state: DynamicState::default(),
            issued: Vec::new(),
            decisions: Vec::new(),
            frames_done: Vec::new(),
            end: None,
        };
        for _ in 0..1_000_000 {
            for t in &step.new_tasks {
                out.issued.push(serde_json::to_string(&t.params).unwrap());
            }
            queue.append(&mut step.new_tasks);
            out.decisions
                .extend(step.decisions.drain(..).map(|d| d.message));
            out.frames_done.append(&mut step.frames_done);
            if let Some(s) = step.plan_state.take() {
                job.plan_state = s;
            }
            if let Some(end) = step.done.take() {
                out.end = Some(end);
                break;
            }
            assert!(!queue.is_empty(), "plan stalled: {:?}", job.plan_state);
            let t = queue.remove(pick(queue.len()));
            let rec = task_record(&t);
            let done = CompletedTask {
                task: &rec,
                params: t.params.clone(),
                outcome: mock.outcome(&t.params),
            };
            let ctx = JobContext {
                job: &job,
                summary: &summary,
                cache_dir: &dir,
                open_tasks: queue.len(),
            };
            step = plan.on_task_complete(&ctx, &done);
        }
        if !job.plan_state.is_empty() {
            out.state = serde_json::from_str(&job.plan_state).unwrap();
        }
        out
    }

    fn fifo(_: usize) -> usize {
        0
    }

    #[test]
    fn doubles_until_below_threshold() {
        let mock = Mock {
            seg_lens: vec![10],
            static_scene: false,
            // 12 %, 6 %, 3 % (not < 3 %: strict), 1.5 %.
            aqm: |_, n| 0.12 * 2000.0 / n as f64,
            batch: 1000,
        };
        let r = run(
            json!({ "initial_per_frame": 2000, "batch_size": 1000 }),
            10,
            &mock,
            fifo,
        );
        assert_eq!(r.end, Some(PlanEnd::Succeeded));
        let s = &r.state.segments[0];
        assert_eq!(s.status, SegStatus::Accepted);
        assert_eq!(s.doublings, 3);
        assert_eq!(s.batches, 16);
        let ns: Vec<u64> = s.history.iter().map(|p| p.photons_per_frame).collect();
        assert_eq!(ns, vec![2000, 4000, 8000, 16000]);
        assert_eq!((s.start, s.len, s.k), (0, 10, 5));
        assert_eq!(r.state.photons_total(), 10 * 16000);
        assert!(
            r.decisions
                .iter()
                .any(|d| d == "segment 1 (frames 0–9): N_frame 2000 → 4000, d_AQM 12.0 %"),
            "{:?}",
            r.decisions
        );
        assert!(
            r.decisions
                .iter()
                .any(|d| d.contains("N_frame 16000 accepted"))
        );
        // Only the missing batches were traced: 16 distinct batches per frame, no repeats,
        // one task per frame and round (initial + 3 doublings).
        let mut traced = std::collections::BTreeSet::new();
        let mut tasks = 0;
        for t in &r.issued {
            if let Ok(TaskParams::Dynamic(DynamicTask::PhotonBatch {
                frame,
                batch,
                count,
                output_keys,
                ..
            })) = serde_json::from_str(t)
            {
                tasks += 1;
                assert_eq!(output_keys.len(), count as usize);
                for b in batch..batch + count {
                    assert!(
                        traced.insert((frame, b)),
                        "batch {b} of frame {frame} twice"
                    );
                }
            }
        }
        assert_eq!(traced.len(), 10 * 16);
        assert_eq!(tasks, 10 * 4);
        assert_eq!(s.photons_traced, 16000 * 10);
        assert!(s.stop_reason.starts_with("accepted"), "{}", s.stop_reason);
        let mut frames: Vec<u32> = r.frames_done.iter().map(|f| f.0).collect();
        frames.sort();
        assert_eq!(frames, (0..10).collect::<Vec<_>>());
        assert_eq!(r.state.phase, Phase::Done);
    }

    #[test]
    fn cap_reached_is_reported_and_the_job_still_renders() {
        let mock = Mock {
            seg_lens: vec![3, 3],
            static_scene: false,
            aqm: |seg, _| if seg == 0 { 0.5 } else { 0.01 },
            batch: 500,
        };
        let r = run(
            json!({ "initial_per_frame": 1000, "batch_size": 500, "max_doublings": 2 }),
            6,
            &mock,
            fifo,
        );
        assert_eq!(r.end, Some(PlanEnd::Succeeded));
        let s0 = &r.state.segments[0];
        assert_eq!(s0.status, SegStatus::NoiseFloorNotReached);
        assert_eq!(s0.doublings, 2);
        assert_eq!(s0.history.len(), 3);
        assert_eq!(s0.batches, 8);
        assert!(
            s0.stop_reason.starts_with("cap: max_doublings 2"),
            "{}",
            s0.stop_reason
        );
        assert_eq!(s0.photons_traced, 8 * 500 * 3);
        let s1 = &r.state.segments[1];
        assert_eq!(s1.status, SegStatus::Accepted);
        assert_eq!(s1.batches, 2);
        assert!(
            r.decisions.iter().any(|d| d
                .contains("segment 1 (frames 0–2): cap reached (noise_floor_not_reached)")
                && d.contains("50.0 %")),
            "{:?}",
            r.decisions
        );
        assert_eq!(r.frames_done.len(), 6);
        // The render of frame 4 sees both segments' budgets.
        let render4 = r
            .issued
            .iter()
            .find(|t| t.contains("render_frame") && t.contains("\"frame\":4,\"budgets\""))
            .unwrap();
        let p: TaskParams = serde_json::from_str(render4).unwrap();
        let TaskParams::Dynamic(DynamicTask::RenderFrame { budgets, .. }) = p else {
            panic!()
        };
        assert_eq!(budgets.len(), 6);
        assert_eq!(budgets[0].batches, 8);
        assert_eq!(budgets[5].batches, 2);
        assert_eq!(budgets[5].fmax, 3);
    }

    #[test]
    fn plan_is_independent_of_completion_order() {
        let mock = Mock {
            seg_lens: vec![4, 6, 5],
            static_scene: false,
            aqm: |seg, n| (0.02 + 0.03 * seg as f64) * 4000.0 / n as f64,
            batch: 1000,
        };
        let settings = json!({ "initial_per_frame": 2000, "max_doublings": 3 });
        let a = run(settings.clone(), 15, &mock, fifo);
        let b = run(settings.clone(), 15, &mock, |n| n - 1);
        let mut x: u64 = 12345;
        let c = run(settings, 15, &mock, move |n| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((x >> 33) % n as u64) as usize
        });
        for r in [&a, &b, &c] {
            assert_eq!(r.end, Some(PlanEnd::Succeeded));
        }
        let norm = |r: &Run| {
            let mut issued = r.issued.clone();
            issued.sort();
            let mut frames = r.frames_done.clone();
            frames.sort();
            let mut decisions = r.decisions.clone();
            decisions.sort();
            (issued, frames, decisions)
        };
        assert_eq!(norm(&a), norm(&b));
        assert_eq!(norm(&a), norm(&c));
        let strip = |r: &Run| {
            let mut s = r.state.clone();
            s.frames_rendered = 0;
            s
        };
        assert_eq!(strip(&a), strip(&b));
        assert_eq!(strip(&a), strip(&c));
        // The mock's d halves per doubling: segment 0 passes at 4000 photons (2 %), segment 1
        // at 8000 (2.5 %), segment 2 at 16000 (2 %).
        let n: Vec<u32> = a.state.segments.iter().map(|s| s.batches).collect();
        assert_eq!(n, vec![4, 8, 16]);
        // Segment order differs between runs (FIFO vs LIFO), so some decision order did too.
        assert_ne!(a.decisions, b.decisions);
    }

    #[test]
    fn keys_are_content_keys_of_the_job() {
        let canonical = json!({ "frames": 2, "photons": {} });
        let key = |name: &str| CacheKey::derive("test", &[name.as_bytes()]);
        let keys = vec![key("a"), key("b")];
        let scope = job_scope(&canonical, &keys);
        assert!(CacheKey::parse(&scope).is_ok());
        assert_eq!(scope, job_scope(&canonical, &keys));
        assert_ne!(scope, job_scope(&canonical, &[key("a"), key("c")]));
        assert_ne!(scope, job_scope(&json!({ "frames": 2, "seed": 3 }), &keys));
        let b = |batches| FrameBudget {
            frame: 0,
            batches,
            fmax: 2,
        };
        let f = frame_key(&scope, 0, &[b(2)]);
        assert_eq!(f, frame_key(&scope, 0, &[b(2)]));
        assert_ne!(f, frame_key(&scope, 0, &[b(4)]));
        assert_ne!(f, frame_key(&scope, 1, &[b(2)]));
    }

    #[test]
    fn static_scene_traces_one_frames_batches_once_for_all_frames() {
        let mock = Mock {
            seg_lens: vec![30, 30, 40],
            static_scene: true,
            // 4 %, 2 %: one doubling.
            aqm: |_, n| 0.04 * 10_000.0 / n as f64,
            batch: 1000,
        };
        let r = run(json!({}), 100, &mock, fifo);
        assert_eq!(r.end, Some(PlanEnd::Succeeded));
        assert!(r.state.static_scene && r.state.shared);
        assert_eq!(r.state.segments.len(), 1);
        let s = &r.state.segments[0];
        assert_eq!((s.start, s.len, s.k), (0, 100, 50));
        let ns: Vec<u64> = s.history.iter().map(|p| p.photons_per_frame).collect();
        assert_eq!(ns, vec![10_000, 20_000]);
        assert!(r.decisions.iter().any(|d| d.contains("static scene")));
        // Exactly one frame's batches, each traced once, under keys naming no frame.
        let mut traced = std::collections::BTreeSet::new();
        let mut solves = Vec::new();
        let mut renders = 0;
        for t in &r.issued {
            match serde_json::from_str::<TaskParams>(t).unwrap() {
                TaskParams::Dynamic(DynamicTask::PhotonBatch {
                    frame,
                    batch,
                    count,
                    photons,
                    output_keys,
                }) => {
                    assert_eq!(frame, 0);
                    for (i, b) in (batch..batch + count).enumerate() {
                        assert!(traced.insert(b), "batch {b} twice");
                        assert_eq!(
                            output_keys[i],
                            DynamicTask::shared_batch_key(&r.state.scope, b, photons).to_string()
                        );
                    }
                }
                TaskParams::Dynamic(DynamicTask::Segment { .. }) => {
                    panic!("a static scene needs no segmentation")
                }
                TaskParams::Dynamic(DynamicTask::NoiseTest { shared, .. }) => assert!(shared),
                TaskParams::Dynamic(DynamicTask::Solve {
                    batches,
                    output_key,
                    ..
                }) => solves.push((batches, output_key)),
                TaskParams::Dynamic(DynamicTask::RenderFrame { solution_key, .. }) => {
                    renders += 1;
                    assert_eq!(solution_key.as_ref(), solves.first().map(|s| &s.1));
                }
                other => panic!("unexpected task {other:?}"),
            }
        }
        assert_eq!(traced, (0..20).collect());
        assert_eq!(solves.len(), 1);
        assert_eq!(solves[0].0, 20);
        assert_eq!(renders, 100);
        assert_eq!(r.state.photons_total(), 20_000, "photons traced in total");
        assert_eq!(s.photons_traced, 20_000);
        assert_eq!(r.frames_done.len(), 100);
        let report = report::plan_report(&r.state);
        assert_eq!(report["photons"]["total"], 20_000);
        assert_eq!(report["segments"][0]["photons"], 20_000);
    }

    #[test]
    fn one_photon_per_frame_runs_to_the_cap() {
        let mock = Mock {
            seg_lens: vec![2],
            static_scene: false,
            aqm: |_, _| 1.0,
            batch: 1,
        };
        let r = run(json!({ "initial_per_frame": 1 }), 2, &mock, fifo);
        assert_eq!(r.end, Some(PlanEnd::Succeeded));
        assert_eq!(r.state.batch, 1);
        assert_eq!(r.state.initial_batches, 2);
        assert!(
            r.decisions[0].contains("rounded up to 2"),
            "{:?}",
            r.decisions
        );
        let s = &r.state.segments[0];
        assert_eq!(s.status, SegStatus::NoiseFloorNotReached);
        assert_eq!(s.history.last().unwrap().photons_per_frame, 2 << 7);
    }

    #[test]
    fn bad_results_fail_with_a_reason() {
        let mock = Mock {
            seg_lens: vec![2],
            static_scene: false,
            aqm: |_, _| f64::NAN,
            batch: 1000,
        };
        let r = run(json!({}), 2, &mock, fifo);
        let Some(PlanEnd::Failed(msg)) = r.end else {
            panic!("{:?}", r.end)
        };
        assert!(msg.contains("d_aqm"), "{msg}");
        let bad = Mock {
            seg_lens: vec![1],
            ..mock
        };
        let r = run(json!({}), 2, &bad, fifo);
        assert!(matches!(r.end, Some(PlanEnd::Failed(m)) if m.contains("do not cover")));
    }
}
