//! The `noop` plan (`mode = "noop"`): `frames` tasks that do nothing, for `glimpse bench
//! dispatch` and scheduler tests. Done when every task is.

use glimpse_common::task::TaskParams;

use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep};
use crate::model::TaskKind;

pub(super) struct NoopPlan;

impl Plan for NoopPlan {
    fn name(&self) -> &'static str {
        "noop"
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        PlanStep {
            new_tasks: (0..ctx.job.frames)
                .map(|_| NewTask {
                    kind: TaskKind::Noop,
                    stage: "noop".into(),
                    params: TaskParams::Noop,
                    input_keys: Vec::new(),
                    output_keys: Vec::new(),
                    priority_offset: 0,
                })
                .collect(),
            ..PlanStep::default()
        }
    }

    fn on_task_complete(&self, ctx: &JobContext<'_>, _done: &CompletedTask<'_>) -> PlanStep {
        PlanStep {
            done: (ctx.open_tasks == 0).then_some(PlanEnd::Succeeded),
            ..PlanStep::default()
        }
    }
}
