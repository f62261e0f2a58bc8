//! The scene and job model's tests — animation, cache, the generated examples, job files and
//! the loaders — as one test binary. Run one area with `cargo test -p glimpse-common --test
//! model MODULE`.

mod animation;
mod cache;
mod example;
mod job;
mod job_walkthrough;
mod loaders;
