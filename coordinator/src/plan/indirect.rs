//! Global illumination for walkthrough and full jobs (`indirect = "photons"`):
//! the static scene's photon mesh solution is computed once, before the mode's own plan runs,
//! and every ray trace of the job reads it.
//!
//! [`WithIndirect`] wraps the mode's plan. A job without the setting (no
//! `JobSummary::indirect_scope`) goes straight to the wrapped plan, state and tasks untouched:
//! no photon task runs. With it:
//!
//! 1. **Photon phase**: the dynamic plan's shared-photon phase ([`DynamicState::start_shared`],
//!    driven by [`DynamicPlan::advance`]; no second photon loop): batches of photon frame 0
//!    traced once, the even/odd noise test at the central frame K (its camera), N doubled
//!    while d_AQM ≥ d_thr up to `photons.max_doublings`, then one `Solve` task stores the
//!    vertex irradiance under a content key of the job's indirect scope and N.
//! 2. **The mode's plan**: started then, with the frame keys kept from submission (they cover
//!    the indirect scope, so GI frames never alias direct-only ones). Its ray-tracing tasks
//!    (`RayTrace`, `TraceKeyframe`, `EvaluateSegment`, `AssembleInbetween`) go out wrapped in
//!    [`TaskParams::WithIndirect`] naming the solution, and come back unwrapped; the plan's
//!    warps, AQM and assembly are unchanged. A walkthrough keyframe and a full render of the
//!    same job (the scope ignores `mode`) use the same solution, so ray-traced in-between
//!    pixels still equal the full render's bit for bit.
//!
//! The state is `{"indirect_phase": DynamicState, "frame_keys": …, "inner": …}` in
//! `plan_state`; the wrapped plan's own state is the `inner` string. The report adds an
//! `indirect` section (N_frame, photons, d_AQM per N, CPU seconds) to the wrapped plan's.

use std::sync::Arc;

use glimpse_common::cache::CacheKey;
use glimpse_common::task::TaskParams;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::dynamic::{DynamicPlan, DynamicState, Phase};
use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep};
use crate::jobspec::JobSummary;
use crate::model::{Decision, JobRecord};

/// First bytes of a wrapped plan state (serde writes fields in declaration order).
const MARKER: &str = "{\"indirect_phase\":";

/// A mode's plan with an optional photon phase in front (see the module header).
pub(super) struct WithIndirect {
    inner: Arc<dyn Plan>,
}

impl WithIndirect {
    pub(super) fn new(inner: Arc<dyn Plan>) -> WithIndirect {
        WithIndirect { inner }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct IndirectState {
    indirect_phase: DynamicState,
    /// The job's frame keys from submission (a restarted coordinator's summary has none).
    frame_keys: Vec<CacheKey>,
    /// The wrapped plan has started.
    inner_started: bool,
    /// The wrapped plan's `plan_state`.
    inner: String,
}

fn fail(msg: String) -> PlanStep {
    PlanStep {
        done: Some(PlanEnd::Failed(msg)),
        ..Default::default()
    }
}

/// Wrap the ray-tracing tasks of the wrapped plan so workers render with the solution.
fn wrap(tasks: &mut [NewTask], solution: &CacheKey) {
    for t in tasks {
        if matches!(
            t.params,
            TaskParams::RayTrace { .. }
                | TaskParams::TraceKeyframe { .. }
                | TaskParams::EvaluateSegment { .. }
                | TaskParams::AssembleInbetween { .. }
        ) {
            let task = Box::new(std::mem::replace(&mut t.params, TaskParams::Noop));
            t.params = TaskParams::WithIndirect {
                indirect_key: solution.to_string(),
                task,
            };
            t.input_keys.push(solution.clone());
        }
    }
}

impl IndirectState {
    fn load(plan_state: &str) -> Option<Result<IndirectState, String>> {
        plan_state.starts_with(MARKER).then(|| {
            serde_json::from_str(plan_state)
                .map_err(|e| format!("indirect plan state unreadable: {e}"))
        })
    }

    fn save(&self, step: &mut PlanStep) {
        step.plan_state = Some(serde_json::to_string(self).expect("plan state serialises"));
    }

    /// The wrapped plan's view of the job: its own state and the kept frame keys.
    fn inner_view(&self, ctx: &JobContext<'_>) -> (JobRecord, JobSummary) {
        let mut job = ctx.job.clone();
        job.plan_state = self.inner.clone();
        let mut summary = ctx.summary.clone();
        summary.frame_keys = self.frame_keys.clone();
        (job, summary)
    }

    /// Merge a step of the wrapped plan into `step`, wrapping its tasks.
    fn absorb(&mut self, mut inner: PlanStep, step: &mut PlanStep) {
        if let Some(solution) = &self.indirect_phase.solution_key {
            wrap(&mut inner.new_tasks, solution);
        }
        step.new_tasks.append(&mut inner.new_tasks);
        step.decisions.append(&mut inner.decisions);
        step.frames_done.append(&mut inner.frames_done);
        if let Some(s) = inner.plan_state {
            self.inner = s;
        }
        if inner.done.is_some() {
            step.done = inner.done;
        }
    }
}

impl Plan for WithIndirect {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        let Some(scope) = ctx.summary.indirect_scope.clone() else {
            return self.inner.initial_tasks(ctx);
        };
        let settings = ctx.summary.spec.photon_settings();
        let frames = ctx.job.frames;
        let k = frames / 2;
        let (phase, mut step) = DynamicState::start_shared(&settings, frames, scope, k, false);
        step.decisions.push(Decision {
            stage: "indirect".into(),
            message: format!(
                "indirect = \"photons\": one photon mesh solution for all {frames} frame(s) first (noise test at frame {k}, N from {} photons, d_thr {} %)",
                phase.initial_batches as u64 * phase.batch,
                settings.d_thr_pct
            ),
            detail: [("k".to_string(), k.to_string())].into_iter().collect(),
        });
        let state = IndirectState {
            indirect_phase: phase,
            frame_keys: ctx.summary.frame_keys.clone(),
            inner_started: false,
            inner: String::new(),
        };
        state.save(&mut step);
        step
    }

    fn on_task_complete(&self, ctx: &JobContext<'_>, done: &CompletedTask<'_>) -> PlanStep {
        let mut state = match IndirectState::load(&ctx.job.plan_state) {
            None => return self.inner.on_task_complete(ctx, done),
            Some(Err(e)) => return fail(e),
            Some(Ok(s)) => s,
        };
        let mut step = PlanStep::default();
        let (job, summary) = state.inner_view(ctx);
        let inner_ctx = inner_context(ctx, &job, &summary);
        if !state.inner_started {
            if let Err(e) = DynamicPlan::advance(&mut state.indirect_phase, done, &mut step) {
                return fail(format!("indirect photon phase: {e}"));
            }
            if state.indirect_phase.phase == Phase::Done {
                let seg = &state.indirect_phase.segments[0];
                step.decisions.push(Decision {
                    stage: "indirect".into(),
                    message: format!(
                        "mesh solution stored: {} photons ({}); the {} plan starts",
                        state.indirect_phase.photons_total(),
                        seg.stop_reason,
                        self.inner.name()
                    ),
                    detail: [(
                        "photons".to_string(),
                        state.indirect_phase.photons_total().to_string(),
                    )]
                    .into_iter()
                    .collect(),
                });
                state.inner_started = true;
                let inner = self.inner.initial_tasks(&inner_ctx);
                state.absorb(inner, &mut step);
            }
        } else {
            let params = done.params.base().clone();
            let inner_done = CompletedTask {
                task: done.task,
                params,
                outcome: done.outcome.clone(),
            };
            let inner = self.inner.on_task_complete(&inner_ctx, &inner_done);
            state.absorb(inner, &mut step);
        }
        state.save(&mut step);
        step
    }

    fn report(&self, ctx: &JobContext<'_>) -> Value {
        let state = match IndirectState::load(&ctx.job.plan_state) {
            None => return self.inner.report(ctx),
            Some(Err(_)) => return Value::Null,
            Some(Ok(s)) => s,
        };
        let (job, summary) = state.inner_view(ctx);
        let inner_ctx = inner_context(ctx, &job, &summary);
        let mut report = if state.inner_started {
            self.inner.report(&inner_ctx)
        } else {
            Value::Null
        };
        if !report.is_object() {
            report = json!({});
        }
        report["indirect"] = indirect_section(&state.indirect_phase);
        report
    }
}

/// `ctx` as the wrapped plan sees it (its job record and summary from [`IndirectState::inner_view`]).
fn inner_context<'a>(
    ctx: &JobContext<'a>,
    job: &'a JobRecord,
    summary: &'a JobSummary,
) -> JobContext<'a> {
    JobContext {
        job,
        summary,
        cache_dir: ctx.cache_dir,
        open_tasks: ctx.open_tasks,
    }
}

/// The photon phase in `report.json`'s plan section.
fn indirect_section(s: &DynamicState) -> Value {
    let seg = s.segments.first();
    let cpu: f64 = s.stage_times.values().map(|t| t.cpu_seconds).sum();
    let wall: f64 = s.stage_times.values().map(|t| t.wall_seconds).sum();
    json!({
        "source": "photons",
        "phase": s.phase,
        "k": seg.map(|g| g.k),
        "n_frame": seg.map(|g| g.batches as u64 * s.batch),
        "photons": s.photons_total(),
        "doublings": seg.map(|g| g.doublings),
        "d_thr_pct": s.d_thr * 100.0,
        "d_aqm_curve": seg.map(|g| g.history.iter().map(|p| json!({
            "n_frame": p.photons_per_frame,
            "d_aqm_pct": p.d_aqm * 100.0,
        })).collect::<Vec<_>>()),
        "stop": seg.map(|g| g.stop_reason.clone()),
        "solution_key": s.solution_key,
        "cpu_seconds": cpu,
        "task_wall_seconds": wall,
        "by_stage": s.stage_times.iter().map(|(k, t)| (k.clone(), json!({
            "tasks": t.tasks,
            "cpu_seconds": t.cpu_seconds,
        }))).collect::<serde_json::Map<_, _>>(),
    })
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use glimpse_common::task::TaskOutcome;
    use glimpse_common::task_dynamic::{DynamicTask, MEASURE_D_AQM};
    use serde_json::json;

    use super::*;
    use crate::model::TaskKind;
    use crate::plan::FullPlan;
    use crate::plan::test_support::{self, job, task_record};

    /// Drive a full job of `frames` frames to its end (FIFO); every task issued, in order.
    fn drive(scope: Option<&str>, frames: u32) -> (Vec<NewTask>, Option<PlanEnd>, JobRecord) {
        let keys: Vec<CacheKey> = (0..frames)
            .map(|f| CacheKey::derive("t", &[&f.to_le_bytes()]))
            .collect();
        let summary = JobSummary {
            frame_keys: keys,
            indirect_scope: scope.map(str::to_string),
            ..test_support::summary(
                "full",
                frames,
                json!({ "initial_per_frame": 2000, "batch_size": 500 }),
            )
        };
        let plan = WithIndirect::new(Arc::new(FullPlan));
        let dir = std::path::PathBuf::from("/nonexistent");
        let mut job = job("full", frames);
        let ctx = JobContext {
            job: &job,
            summary: &summary,
            cache_dir: &dir,
            open_tasks: 0,
        };
        let mut step = plan.initial_tasks(&ctx);
        let mut queue = Vec::new();
        let mut issued = Vec::new();
        for _ in 0..10_000 {
            issued.extend(step.new_tasks.iter().cloned());
            queue.append(&mut step.new_tasks);
            if let Some(s) = step.plan_state.take() {
                job.plan_state = s;
            }
            if let Some(end) = step.done.take() {
                return (issued, Some(end), job);
            }
            assert!(!queue.is_empty(), "stalled: {}", job.plan_state);
            let t: NewTask = queue.remove(0);
            let mut measures = BTreeMap::new();
            if let TaskParams::Dynamic(DynamicTask::NoiseTest { batches, .. }) = &t.params {
                // 4 %, then 2 %: one doubling.
                measures.insert(MEASURE_D_AQM.to_string(), 0.04 * 4.0 / *batches as f64);
            }
            let rec = task_record(&t, 0.5);
            let done = CompletedTask {
                task: &rec,
                params: serde_json::from_str(&rec.params_json).unwrap(),
                outcome: TaskOutcome {
                    measures,
                    ..Default::default()
                },
            };
            let ctx = JobContext {
                job: &job,
                summary: &summary,
                cache_dir: &dir,
                open_tasks: queue.len(),
            };
            step = plan.on_task_complete(&ctx, &done);
        }
        panic!("no end")
    }

    #[test]
    fn without_the_setting_no_photon_task_runs() {
        let (issued, end, job) = drive(None, 3);
        assert_eq!(end, Some(PlanEnd::Succeeded));
        assert_eq!(issued.len(), 3);
        assert!(issued.iter().all(
            |t| t.kind == TaskKind::RayTrace && matches!(t.params, TaskParams::RayTrace { .. })
        ));
        assert!(!job.plan_state.starts_with(MARKER));
    }

    #[test]
    fn with_photons_the_solution_comes_first_and_every_ray_trace_reads_it() {
        let (issued, end, job) = drive(Some("scope"), 3);
        assert_eq!(end, Some(PlanEnd::Succeeded));
        let first_trace = issued
            .iter()
            .position(|t| t.kind == TaskKind::RayTrace)
            .unwrap();
        // Photon phase: 4 then 8 batches of photon frame 0, two noise tests, one solve.
        let batches: Vec<u32> = issued[..first_trace]
            .iter()
            .filter_map(|t| match &t.params {
                TaskParams::Dynamic(DynamicTask::PhotonBatch {
                    frame,
                    batch,
                    count,
                    ..
                }) => {
                    assert_eq!(*frame, 0);
                    Some(batch + count)
                }
                _ => None,
            })
            .collect();
        assert_eq!(batches, vec![4, 8]);
        let solution = DynamicTask::solution_key("scope", 8, 500);
        assert!(matches!(
            &issued[first_trace - 1].params,
            TaskParams::Dynamic(DynamicTask::Solve { batches: 8, output_key, .. }) if *output_key == solution.to_string()
        ));
        let traces = &issued[first_trace..];
        assert_eq!(traces.len(), 3);
        for t in traces {
            let TaskParams::WithIndirect { indirect_key, task } = &t.params else {
                panic!("{:?}", t.params)
            };
            assert_eq!(indirect_key, &solution.to_string());
            assert!(matches!(**task, TaskParams::RayTrace { .. }));
            assert!(t.input_keys.contains(&solution));
        }
        let plan = WithIndirect::new(Arc::new(FullPlan));
        let summary = test_support::summary("full", 3, json!({}));
        let dir = std::path::PathBuf::from("/nonexistent");
        let report = plan.report(&JobContext {
            job: &job,
            summary: &summary,
            cache_dir: &dir,
            open_tasks: 0,
        });
        let r = &report["indirect"];
        assert_eq!(r["n_frame"], 4000);
        assert_eq!(r["photons"], 4000);
        assert_eq!(r["k"], 1);
        assert_eq!(r["d_aqm_curve"].as_array().unwrap().len(), 2);
        // 2 batch tasks + 2 noise tests + 1 solve, 0.5 s each.
        assert_eq!(r["cpu_seconds"], 2.5);
    }
}
