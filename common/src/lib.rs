//! What the Glimpse coordinator and workers share.
//!
//! The pipeline: a job file ([`job`]) names a scene ([`scene`], loaded by [`gltf_loader`] or
//! [`obj_loader`]) and a camera path ([`camera_path`]) that yields one [`camera::Camera`] per
//! frame. Workers render [`frame::Frame`]s and exchange them only through the content-addressed
//! EXR [`cache`]. [`display`] is how a frame is shown (previews and the AQM alike). [`aqm_params`] carries the perceptual metric's parameters in job files and
//! task messages. [`rpc`] (channel, TLS, bearer tokens) and [`telemetry`] (logging) are the
//! plumbing every process shares.

pub mod animation;
pub mod aqm_params;
pub(crate) mod asset;
pub mod cache;
pub mod camera;
pub mod camera_path;
pub mod display;
pub mod environment;
pub(crate) mod error;
pub mod example;
pub mod frame;
pub mod frame_io;
pub mod gltf_loader;
pub mod job;
pub mod morph;
pub mod obj_loader;
pub mod photon_settings;
pub mod render_settings;
pub mod rng;
pub mod rpc;
pub mod scene;
pub mod shared_dir;
pub mod skin;
pub mod tangents;
pub mod task;
pub mod task_dynamic;
pub mod telemetry;

pub use error::{Error, Result};
