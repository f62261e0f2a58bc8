//! The `full` plan: one ray-trace task per frame, each writing its frame under a content key;
//! frames already in the cache are not recomputed; the job is done when every frame is. This
//! is the reference the walkthrough and dynamic modes are measured against.

use std::path::Path;

use glimpse_common::task::TaskParams;

use super::{CompletedTask, JobContext, NewTask, Plan, PlanEnd, PlanStep};
use crate::model::{Decision, TaskKind};

pub struct FullPlan;

/// Job fields that do not change a fully ray-traced frame's pixels (so the same frame keys
/// serve `full`, walkthrough keyframes and re-submissions that only change these).
const NON_PIXEL_FIELDS: [&str; 4] = ["mode", "quality", "display", "photons"];

/// The cache key of frame `frame` of a job: a hash of every job field that determines its
/// pixels, of the directory relative scene paths resolve against and of the code version.
pub fn frame_key(canonical: &serde_json::Value, base_dir: &str, frame: u32) -> String {
    let mut pixel_fields = canonical.clone();
    if let Some(map) = pixel_fields.as_object_mut() {
        for f in NON_PIXEL_FIELDS {
            map.remove(f);
        }
    }
    let mut h = blake3::Hasher::new();
    h.update(b"glimpse-frame/v1\0");
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    h.update(b"\0");
    h.update(base_dir.as_bytes());
    h.update(b"\0");
    h.update(pixel_fields.to_string().as_bytes());
    h.update(&frame.to_le_bytes());
    format!("frame-{}", &h.finalize().to_hex()[..32])
}

/// Whether the frame cache already holds `key`.
// TODO(cache): switch to `glimpse_common::cache::FrameCache::contains` when it lands; until
// then the two layouts it may use are checked here.
pub fn frame_in_cache(cache_dir: &Path, key: &str) -> bool {
    let flat = cache_dir.join(format!("{key}.exr"));
    let sharded = cache_dir
        .join(key.get(6..8).unwrap_or("00"))
        .join(format!("{key}.exr"));
    flat.is_file() || sharded.is_file()
}

impl Plan for FullPlan {
    fn name(&self) -> &'static str {
        "full"
    }

    fn initial_tasks(&self, ctx: &JobContext<'_>) -> PlanStep {
        let mut step = PlanStep::default();
        for frame in 0..ctx.job.frames {
            let key = frame_key(&ctx.summary.canonical, &ctx.job.base_dir, frame);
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
                    output_key: key.clone(),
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
        if let TaskParams::RayTrace {
            frame, output_key, ..
        } = &done.params
        {
            step.frames_done.push((*frame, output_key.clone()));
        }
        if ctx.open_tasks == 0 {
            step.done = Some(PlanEnd::Succeeded);
        }
        step
    }
}
