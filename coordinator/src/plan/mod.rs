//! Job plans: how a job becomes tasks. A plan produces the initial tasks from the job spec
//! and turns every task result into new tasks, decisions and, eventually, the job's end. The
//! scheduler journals a result and the step the plan derived from it in one transaction, so
//! plans whose tasks depend on earlier results (walkthrough: an AQM result decides a split;
//! dynamic: another decides photon doubling) survive coordinator restarts.
//!
//! Plans are pure: they read the job and the completed task and return a `PlanStep`; state
//! they need across steps lives in `JobRecord::plan_state` (JSON), which the step replaces.

mod dynamic;
mod full;
mod indirect;
mod noop;
#[cfg(test)]
mod test_support;
mod walkthrough;

/// The plans' typed `report.json` sections: the plans write them, `glimpse` reads them back.
pub use dynamic::report::{DynamicReport, SegmentReport as DynamicSegmentReport};
pub use walkthrough::report::{RayTracedPct, WalkthroughReport};

use std::path::Path;
use std::sync::Arc;

use glimpse_common::cache::CacheKey;
use glimpse_common::job::Mode;
use glimpse_common::task::{TaskOutcome, TaskParams};

use dynamic::DynamicPlan;
use full::FullPlan;
pub use full::frame_in_cache;
use indirect::WithIndirect;
use noop::NoopPlan;
use walkthrough::WalkthroughPlan;

use crate::jobspec::JobSummary;
use crate::model::{Decision, JobRecord, TaskKind, TaskRecord};

/// What a plan sees of its job.
pub(crate) struct JobContext<'a> {
    pub(crate) job: &'a JobRecord,
    pub(crate) summary: &'a JobSummary,
    /// The shared frame cache as the coordinator sees it (to skip frames already there).
    pub(crate) cache_dir: &'a Path,
    /// Tasks of the job not yet terminal, not counting the one just completed.
    pub(crate) open_tasks: usize,
}

/// A task a plan asks for.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct NewTask {
    pub(crate) kind: TaskKind,
    /// Progress stage ("frames", "keyframes", "aqm", …).
    pub(crate) stage: String,
    pub(crate) params: TaskParams,
    pub(crate) input_keys: Vec<CacheKey>,
    pub(crate) output_keys: Vec<CacheKey>,
    /// Added to the job's priority (a plan runs critical-path tasks first).
    pub(crate) priority_offset: i32,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum PlanEnd {
    Succeeded,
    Failed(String),
}

/// What a plan decided from the spec or from one result.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct PlanStep {
    pub(crate) new_tasks: Vec<NewTask>,
    pub(crate) decisions: Vec<Decision>,
    /// Frames finished by this step: (frame index, cache key).
    pub(crate) frames_done: Vec<(u32, CacheKey)>,
    /// Replaces `JobRecord::plan_state` when set.
    pub(crate) plan_state: Option<String>,
    /// The job ends after this step.
    pub(crate) done: Option<PlanEnd>,
}

/// A completed task as the plan receives it.
pub(crate) struct CompletedTask<'a> {
    pub(crate) task: &'a TaskRecord,
    pub(crate) params: TaskParams,
    pub(crate) outcome: TaskOutcome,
}

impl CompletedTask<'_> {
    /// The cache key of the task's one output (a frame task's frame), as its record holds it.
    fn only_output(&self) -> Option<&CacheKey> {
        match self.task.output_keys.as_slice() {
            [key] => Some(key),
            _ => None,
        }
    }
}

pub(crate) trait Plan: Send + Sync {
    fn name(&self) -> &'static str;
    /// The first tasks of a job (and frames found already done).
    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep;
    /// What follows from one accepted task result.
    fn on_task_complete(&self, ctx: &JobContext<'_>, done: &CompletedTask<'_>) -> PlanStep;
    /// The mode's section of `report.json`, built from `ctx.job.plan_state` (Null when the mode
    /// has none). Served by `GetJobReport`.
    fn report(&self, _ctx: &JobContext<'_>) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// The plan for a job's mode. Walkthrough and full plans run behind [`WithIndirect`], which
/// adds the photon phase of jobs with `indirect = "photons"`.
pub(crate) fn for_mode(mode: Mode) -> Arc<dyn Plan> {
    match mode {
        Mode::Noop => Arc::new(NoopPlan),
        Mode::Walkthrough => Arc::new(WithIndirect::new(Arc::new(WalkthroughPlan))),
        Mode::Dynamic => Arc::new(DynamicPlan),
        Mode::Full => Arc::new(WithIndirect::new(Arc::new(FullPlan))),
    }
}
