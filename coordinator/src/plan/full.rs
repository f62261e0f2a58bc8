//! The `full` plan: one ray-trace task per frame, each writing its frame under a content key;
//! frames already in the cache are not recomputed; the job is done when every frame is. This
//! is the reference the walkthrough and dynamic modes are measured against.

use std::path::Path;

use glimpse_common::cache::{CacheKey, FrameCache};
use glimpse_common::task::TaskParams;

use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep};
use crate::model::{Decision, TaskKind};

pub(super) struct FullPlan;

/// Whether the frame cache already holds `key`.
pub fn frame_in_cache(cache_dir: &Path, key: &CacheKey) -> bool {
    FrameCache::open(cache_dir).is_ok_and(|cache| cache.contains(key))
}

impl Plan for FullPlan {
    fn name(&self) -> &'static str {
        "full"
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        let mut step = PlanStep::default();
        for frame in 0..ctx.job.frames {
            let Some(key) = ctx.summary.frame_keys.get(frame as usize).cloned() else {
                step.done = Some(PlanEnd::Failed(format!("no cache key for frame {frame}")));
                return step;
            };
            if frame_in_cache(ctx.cache_dir, &key) {
                step.frames_done.push((frame, key));
                continue;
            }
            step.new_tasks.push(NewTask {
                kind: TaskKind::RayTrace,
                stage: "frames".into(),
                params: TaskParams::RayTrace {
                    frame,
                    mask_key: None,
                    base_key: None,
                    output_key: key.to_string(),
                },
                input_keys: Vec::new(),
                output_keys: vec![key],
                priority_offset: 0,
            });
        }
        if !step.frames_done.is_empty() {
            step.decisions.push(Decision {
                stage: "frames".into(),
                message: format!(
                    "{} of {} frames found in the cache; not recomputed",
                    step.frames_done.len(),
                    ctx.job.frames
                ),
                detail: [("cached".to_string(), step.frames_done.len().to_string())]
                    .into_iter()
                    .collect(),
            });
        }
        if step.new_tasks.is_empty() {
            step.done = Some(PlanEnd::Succeeded);
        }
        step
    }

    fn on_task_complete(&self, ctx: &JobContext<'_>, done: &CompletedTask<'_>) -> PlanStep {
        let mut step = PlanStep::default();
        if let (TaskParams::RayTrace { frame, .. }, Some(key)) = (&done.params, done.only_output())
        {
            step.frames_done.push((*frame, key.clone()));
        }
        if ctx.open_tasks == 0 {
            step.done = Some(PlanEnd::Succeeded);
        }
        step
    }
}
