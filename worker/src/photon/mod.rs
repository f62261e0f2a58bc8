//! Density-estimation photon tracing for dynamic scenes (docs/render-spec.md Part A, paper §5).
//!
//! The worker-side kernels the coordinator's photon-budget loop calls:
//! * `mesh` ([`LightingMesh`]) — the dense lighting mesh (A3): dyadic subdivision, welding,
//!   vertex areas, point location.
//! * [`emit`] — the per-frame emitter table (A2.1).
//! * `trace` ([`trace_batch`]) — the photon kernel (A2.2): one batch of one frame, seeded from
//!   (job seed, frame, batch), bucketing into [`accum`] fixed-point element accumulators (A4.1).
//! * [`temporal`] — temporal photon collection with the energy-based error metric (A5),
//!   barriers, and segmentation (A6).
//! * [`reconstruct`] — vertex irradiance from pooled accumulators (A4.2) and its interpolation at
//!   a ray hit (for the renderer's indirect-diffuse hook, A8).
//! * [`accel`] — the ray-casting trait the tracer uses, over the shared render accel.

pub mod accel;
pub mod accum;
pub mod emit;
pub(crate) mod mesh;
pub mod reconstruct;
pub mod temporal;
pub(crate) mod trace;

pub use accum::{BatchRecord, FrameAccum, Tallies};
pub use mesh::{LightingMesh, MeshParams};
pub use trace::{PhotonScene, PhotonSettings, PhotonShared, trace_batch, trace_batches};
