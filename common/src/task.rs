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
    /// A dynamic-mode task (photon batch, segmentation, noise test, frame render).
    Dynamic(crate::task_dynamic::DynamicTask),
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
}
