//! 3D warping, compositing, masks and motion-compensated antialiasing for walkthroughs
//! (paper §4, docs/render-spec.md Part B).
//!
//! How an in-between frame j of a segment (k0 … kN) is made, and which module does each step:
//!
//! 1. `reproject` — [`warp_frame`] reprojects the ray-traced keyframes k0 and kN into frame j's
//!    camera (B3): a reconstruction mesh over the keyframe samples, rasterised with the top-left
//!    rule and perspective-correct interpolation, plus point splats, resolved by a deterministic
//!    atomic z-buffer. Output: [`WarpedFrame`] (radiance, depth, ids, stretch, holes, pixel flow).
//! 2. [`composite`](mod@composite) — merges the two warps k′ and k″ with time and stretch
//!    weights and occlusion handling (B4), validates against frame j's item buffer (B3.5), and
//!    fills holes identically in both warps for the AQM (B6).
//! 3. [`masks`] — the pixels warping cannot do well, in the paper's order: (a) slow pixel flow,
//!    (b) specular objects whose differences are visible (decided once per segment), (c) holes
//!    and validation failures; per-reason counts for the report; the global measure and split
//!    rule (B6).
//! 4. `assemble` — the final in-between ([`assemble_inbetween`]): composite plus the ray-traced
//!    masked pixels (B7), checked complete (no hole, no NaN).
//! 5. `antialias` — motion-compensated spatiotemporal filtering along pixel trajectories with
//!    occlusion-aware rejection (B8, [`motion_compensated_filter`]).
//!
//! `predict` chains them for the plan's tasks ([`predict_inbetween`]: an in-between from its
//! keyframes; [`aqm_inputs`]: the AQM inputs of a segment's middle frame). [`synthetic`] ray
//! casts analytic scenes for tests and [`bench`](mod@bench); `flow` holds the pixel-flow
//! geometry warping needs (B2). Every kernel is a pure function of its inputs, runs on rayon
//! and gives bit-identical output whatever the thread count.

// The kernels walk several per-pixel buffers in step; index loops say that most plainly.
#![allow(clippy::needless_range_loop)]

pub(crate) mod antialias;
pub(crate) mod assemble;
pub mod bench;
pub mod composite;
pub(crate) mod flow;
pub mod masks;
mod predict;
pub(crate) mod reproject;
pub mod synthetic;

pub use antialias::{AntialiasParams, motion_compensated_filter};
pub use assemble::{AssemblyError, assemble_inbetween};
pub use composite::{CompositeParams, Composited, composite, time_weight_b};
pub use masks::ReasonCounts;
pub(crate) use predict::warp_both;
pub use predict::{aqm_inputs, predict_inbetween};
pub use reproject::{WarpParams, WarpedFrame, warp_frame};
