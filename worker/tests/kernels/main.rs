//! The worker's kernel tests — AQM, photons, rendering, warping — as one test binary (one
//! link of the worker crate instead of one per file). Each module is one feature area; run
//! one with `cargo test -p glimpse-worker --test kernels MODULE`.

mod photon_scenes;

mod aqm_display;
mod aqm_extremes;
mod aqm_flow;
mod aqm_properties;
mod aqm_vectors;
mod photon_bench;
mod photon_determinism;
mod photon_energy;
mod photon_mesh;
mod photon_reference;
mod photon_specular;
mod photon_temporal;
mod render_analytic;
mod render_determinism;
mod render_environment;
mod render_materials;
mod render_shared_scenes;
mod render_textures;
mod warp_antialias;
mod warp_bench;
mod warp_composite;
mod warp_masks;
mod warp_reproject;
