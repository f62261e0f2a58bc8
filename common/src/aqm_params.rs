//! Parameters of the Animation Quality Metric, with the defaults of `aqm-spec.md` §3.16.
//!
//! One struct, serialisable, so a job's `[quality.aqm]` table and the AQM task message carry
//! it unchanged. The metric itself is in `glimpse_worker::aqm`.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AqmParams {
    /// Downscale the longer side to this many pixels before the metric (0: off).
    pub downscale: u32,
}

impl Default for AqmParams {
    fn default() -> Self {
        AqmParams { downscale: 0 }
    }
}
