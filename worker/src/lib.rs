//! Glimpse workers and the compute kernels they run.
//!
//! * [`render`] — the ray tracer on an obvhs BVH: full frames or only a pixel mask.
//! * [`aqm`] — the Animation Quality Metric (Daly's VDP with a spatiovelocity CSF).
//! * [`warp`] — 3D warping of keyframes, compositing, masks, antialiasing (walkthroughs).
//! * [`photon`] — density-estimation photon tracing with temporal collection (dynamic scenes).
//! * [`stage`] — worker CPU by pipeline stage, for the job report.
//! * [`daemon`] — the stateless worker process: register, lease, run a kernel, write the cache,
//!   report.
//!
//! CPU work runs on rayon, never on the async runtime.

pub mod aqm;
pub mod daemon;
pub mod dynamic;
pub mod photon;
pub mod render;
pub mod stage;
pub(crate) mod walkthrough;
pub mod warp;
