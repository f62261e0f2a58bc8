//! Task parameters and results as the coordinator's plans and the workers exchange them in the
//! `params_json` / `result_json` fields of the worker API. Bulk data is never here: only cache
//! keys.

use serde::{Deserialize, Serialize};

/// What a task must do; serialised into `Task.params_json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TaskParams {
    /// Ray trace frame `frame` of the job's camera path (the whole frame, or only the pixels
    /// of the mask stored in the cache under `mask_key`) and store it under `output_key`.
    RayTrace {
        frame: u32,
        /// Cache key of a `PixelMask` blob; `None`: trace every pixel.
        mask_key: Option<String>,
        /// Cache key of a frame to start from when tracing a mask (pixels outside the mask
        /// are copied from it).
        base_key: Option<String>,
        output_key: String,
    },
    /// Does nothing (dispatch benchmark).
    Noop,

    // ---- Walkthrough mode (paper §4, docs/render-spec.md B1–B8) ----------------------------------
    /// Evaluate walkthrough segment (k0 … k1) at its middle frame `mid`: warp both ray-traced
    /// keyframes (cache keys `key_k0`, `key_k1`) to `mid`, mask (a) slow flow, (b) specular
    /// objects (decided here, once per segment), (c) holes, run the AQM on the two predictions
    /// and report the global measure. Measures: see [`walk_measures`]; the worker stores them
    /// (JSON) as a blob under `output_key`, the task's one output.
    EvaluateSegment {
        k0: u32,
        k1: u32,
        mid: u32,
        key_k0: String,
        key_k1: String,
        output_key: String,
    },
    /// Assemble in-between `frame` of segment (k0 … k1) from the two ray-traced keyframes:
    /// warp, composite, ray trace exactly the masked pixels (slow flow, the segment's selected
    /// `specular_objects`, holes), composite them in; store the frame under `output_key`.
    /// Measures: [`walk_measures`] pixel counts per reason.
    AssembleInbetween {
        frame: u32,
        k0: u32,
        k1: u32,
        key_k0: String,
        key_k1: String,
        specular_objects: Vec<u32>,
        output_key: String,
    },
    /// Ray trace walkthrough keyframe `frame` whole: the frame under `output_key` (the same
    /// content as a `RayTrace` of it) and its view-independent part (emission + diffuse
    /// light at the first hit, same depth and ids) under `view_independent_key`
    /// ([`view_independent_key`]), which in-betweens warp under the view-dependent part they
    /// trace on selected specular objects.
    TraceKeyframe {
        frame: u32,
        output_key: String,
        view_independent_key: String,
    },
    /// Motion-compensated spatiotemporal antialiasing (B8) of `frame` (cache key `key`) with
    /// its finished neighbours `neighbour_keys` = frames `first_frame ..` in order (the frame
    /// itself included); the filtered frame goes to `output_key`.
    Antialias {
        frame: u32,
        key: String,
        first_frame: u32,
        neighbour_keys: Vec<String>,
        output_key: String,
    },
    /// A dynamic-mode task (photon batch, segmentation, noise test, frame render).
    Dynamic(crate::task_dynamic::DynamicTask),
    /// A ray-tracing task (`RayTrace`, `EvaluateSegment`, `AssembleInbetween`) of a
    /// walkthrough or full job with `indirect = "photons"`: run `task` with the stored mesh
    /// solution `indirect_key` (`DynamicTask::Solve`) as the renderer's indirect diffuse light.
    WithIndirect {
        indirect_key: String,
        task: Box<TaskParams>,
    },
}

impl TaskParams {
    /// The task itself, without a [`TaskParams::WithIndirect`] wrapper.
    pub fn base(&self) -> &TaskParams {
        match self {
            TaskParams::WithIndirect { task, .. } => task.base(),
            other => other,
        }
    }
}

/// The cache key of the view-independent part of the walkthrough keyframe stored under
/// `keyframe_key` (written by [`TaskParams::TraceKeyframe`], read by in-between assembly).
pub fn view_independent_key(keyframe_key: &str) -> crate::cache::CacheKey {
    crate::cache::CacheKey::derive("walk-view-independent", &[keyframe_key.as_bytes()])
}

/// Names of the [`TaskOutcome::measures`] the walkthrough tasks report.
pub mod walk_measures {
    /// AQM global measure at the middle frame, % of pixels (B6).
    pub const D_GLOBAL: &str = "d_global";
    /// Pixels of the frame ray traced (or, for an evaluation, masked) for slow flow (a).
    pub const SLOW_PX: &str = "slow_px";
    /// … for a selected specular object (b).
    pub const SPECULAR_PX: &str = "specular_px";
    /// … for holes (c).
    pub const HOLES_PX: &str = "holes_px";
    /// … for item-buffer validation failures (reported with holes as IBR occlusions).
    pub const VALIDATION_PX: &str = "validation_px";
    /// Pixels taken from the warps.
    pub const IBR_PX: &str = "ibr_px";
    /// Of the specular pixels, those traced for their view-dependent part only (on top of the
    /// warped view-independent part).
    pub const VIEW_DEPENDENT_PX: &str = "view_dependent_px";
    /// Pixels of the selected specular objects kept from the warps because the frame's two
    /// predictions agree there (`quality.specular_pixel_contrast` > 0; counted in `ibr_px`).
    pub const SPECULAR_WARPED_PX: &str = "specular_warped_px";
    /// Pixels of the frame.
    pub const TOTAL_PX: &str = "total_px";
    /// 1 if the specular test ran (the middle frame shows a specular material), else 0.
    pub const SPECULAR_TESTED: &str = "specular_tested";
    /// Prefix of one measure per selected specular object: `specular_object.<id>` = 1 for
    /// rule (i) (a group over 2 JND), 2 for rule (ii) (share over 1 JND).
    pub const SPECULAR_OBJECT_PREFIX: &str = "specular_object.";

    /// The selected specular object ids of an evaluation outcome, ascending.
    pub fn specular_objects(measures: &std::collections::BTreeMap<String, f64>) -> Vec<u32> {
        let mut ids: Vec<u32> = measures
            .keys()
            .filter_map(|k| k.strip_prefix(SPECULAR_OBJECT_PREFIX)?.parse().ok())
            .collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }
}

/// What a finished task reports; serialised into `CompleteTaskRequest.result_json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskOutcome {
    /// Cache keys written.
    pub outputs: Vec<String>,
    /// Pixels ray traced.
    pub pixels_traced: u64,
    /// Kind-specific measures (an AQM d_AQM, …) by name.
    pub measures: std::collections::BTreeMap<String, f64>,
    /// Worker CPU seconds by pipeline stage name (`docs/report.md`); empty from workers that
    /// do not split it.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub stage_cpu_seconds: std::collections::BTreeMap<String, f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_with_indirect_light_round_trips_and_unwraps() {
        let inner = TaskParams::RayTrace {
            frame: 3,
            mask_key: None,
            base_key: None,
            output_key: "k".into(),
        };
        let t = TaskParams::WithIndirect {
            indirect_key: "sol".into(),
            task: Box::new(inner.clone()),
        };
        let s = serde_json::to_string(&t).unwrap();
        assert!(s.contains("\"kind\":\"with_indirect\""), "{s}");
        let back: TaskParams = serde_json::from_str(&s).unwrap();
        assert_eq!(back, t);
        assert_eq!(back.base(), &inner);
        assert_eq!(inner.base(), &inner);
    }
}
