//! Worker CPU split by pipeline stage (keyframe trace, warp, AQM, photon trace, …), so a job's
//! report shows where its time went (`docs/report.md`).
//!
//! A task runs inside `record`; the kernels mark their stages with `timed`. Time is
//! *exclusive*: a stage nested in another is charged to the inner one only, and CPU the task
//! spent outside every marked stage (cache reads and writes, scene set-up) is charged to
//! [`Stage::Other`], so the stages of a task sum to its CPU. CPU is that of every thread of the
//! current rayon pool (a worker runs one task at a time on its pool), read with one broadcast
//! per stage boundary. Outside `record` (unit tests, benches calling kernels directly)
//! `timed` only runs its closure.

use std::cell::RefCell;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::daemon::sys::thread_cpu_seconds;

/// A stage of the pipelines (`docs/report.md` says which task kinds run which).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Ray tracing a walkthrough keyframe in full.
    KeyframeTrace,
    /// Ray tracing a whole frame that is not a keyframe (`full` mode, photon-lit frames).
    FrameTrace,
    /// Ray tracing the masked pixels of an in-between.
    MaskedTrace,
    /// Primary rays for object ids, depth and normals (warp validation, pixel flow).
    ItemBuffer,
    /// 3D warping of keyframes (and their view-independent and reflection layers).
    Warp,
    /// The ray-trace masks: slow flow, specular selection, holes.
    Masks,
    /// Blending warped frames and the traced pixels into one frame.
    Composite,
    /// Temporal antialiasing of a finished frame.
    Antialias,
    /// The Animation Quality Metric.
    Aqm,
    /// Shooting photons.
    PhotonTrace,
    /// From photon hits to irradiance on the mesh (collection across frames, segmenting).
    Reconstruction,
    /// What no stage marks: cache I/O, scene loading.
    Other,
}

impl Stage {
    pub const ALL: [Stage; 12] = [
        Stage::KeyframeTrace,
        Stage::FrameTrace,
        Stage::MaskedTrace,
        Stage::ItemBuffer,
        Stage::Warp,
        Stage::Masks,
        Stage::Composite,
        Stage::Antialias,
        Stage::Aqm,
        Stage::PhotonTrace,
        Stage::Reconstruction,
        Stage::Other,
    ];

    /// The name in `report.json` and task outcomes.
    pub fn name(self) -> &'static str {
        match self {
            Stage::KeyframeTrace => "keyframe_trace",
            Stage::FrameTrace => "frame_trace",
            Stage::MaskedTrace => "masked_trace",
            Stage::ItemBuffer => "item_buffer",
            Stage::Warp => "warp",
            Stage::Masks => "masks",
            Stage::Composite => "composite",
            Stage::Antialias => "antialias",
            Stage::Aqm => "aqm",
            Stage::PhotonTrace => "photon_trace",
            Stage::Reconstruction => "reconstruction",
            Stage::Other => "other",
        }
    }
}

/// CPU seconds by stage name (the form tasks report; only stages that ran).
type StageSeconds = BTreeMap<String, f64>;

struct Open {
    stage: Stage,
    started: f64,
    /// CPU of stages nested in this one (charged to them, not to it).
    nested: f64,
}

#[derive(Default)]
struct Recorder {
    open: Vec<Open>,
    seconds: BTreeMap<Stage, f64>,
}

thread_local! {
    static RECORDER: RefCell<Option<Recorder>> = const { RefCell::new(None) };
}

/// CPU seconds used so far by the threads doing this thread's parallel work: the current rayon
/// pool's, plus this thread's own when it is not one of them.
fn pool_cpu_seconds() -> f64 {
    let pool: f64 = rayon::broadcast(|_| thread_cpu_seconds()).into_iter().sum();
    if rayon::current_thread_index().is_some() {
        pool
    } else {
        pool + thread_cpu_seconds()
    }
}

/// Run `task`, recording the CPU of the stages it marks; what no stage marks is
/// [`Stage::Other`]. Nested `record` calls do not record again (the outer one keeps counting).
pub(crate) fn record<R>(task: impl FnOnce() -> R) -> (R, StageSeconds) {
    let nested = RECORDER.with(|r| r.borrow().is_some());
    if nested {
        return (task(), StageSeconds::new());
    }
    RECORDER.with(|r| *r.borrow_mut() = Some(Recorder::default()));
    let out = timed(Stage::Other, task);
    let recorder = RECORDER.with(|r| r.borrow_mut().take()).unwrap_or_default();
    let seconds = recorder
        .seconds
        .into_iter()
        .filter(|&(_, s)| s > 0.0)
        .map(|(stage, s)| (stage.name().to_string(), s))
        .collect();
    (out, seconds)
}

/// Run `work` as `stage` (a no-op wrapper outside [`record`], or on another thread than the
/// one recording: the pool's CPU is counted as a whole by the recording thread).
pub(crate) fn timed<R>(stage: Stage, work: impl FnOnce() -> R) -> R {
    let recording = RECORDER.with(|r| r.borrow().is_some());
    if !recording {
        return work();
    }
    let started = pool_cpu_seconds();
    RECORDER.with(|r| {
        if let Some(rec) = r.borrow_mut().as_mut() {
            rec.open.push(Open {
                stage,
                started,
                nested: 0.0,
            });
        }
    });
    // Close the stage even when `work` unwinds, so a caught panic leaves no open stage.
    struct Close;
    impl Drop for Close {
        fn drop(&mut self) {
            let now = pool_cpu_seconds();
            RECORDER.with(|r| {
                let mut r = r.borrow_mut();
                let Some(rec) = r.as_mut() else { return };
                let Some(open) = rec.open.pop() else { return };
                let spent = (now - open.started).max(0.0);
                *rec.seconds.entry(open.stage).or_default() += (spent - open.nested).max(0.0);
                if let Some(parent) = rec.open.last_mut() {
                    parent.nested += spent;
                }
            });
        }
    }
    let _close = Close;
    work()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// Burn CPU on the current pool, in parallel, until it has spent `ms` milliseconds.
    fn burn(ms: f64) -> u64 {
        let until = pool_cpu_seconds() + ms * 1e-3;
        let mut acc = 0u64;
        while pool_cpu_seconds() < until {
            acc ^= (0..64u64)
                .into_par_iter()
                .map(|i| {
                    let mut x = std::hint::black_box(i);
                    for _ in 0..20_000 {
                        x = x
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                    }
                    x
                })
                .reduce(|| 0, |a, b| a ^ b);
        }
        acc
    }

    #[test]
    fn stages_are_exclusive_and_sum_to_the_task() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let (sum, seconds) = pool.install(|| {
            record(|| {
                let a = timed(Stage::Warp, || burn(40.0));
                let b = timed(Stage::Aqm, || {
                    let inner = timed(Stage::Masks, || burn(40.0));
                    inner ^ burn(80.0)
                });
                a ^ b ^ burn(20.0)
            })
        });
        std::hint::black_box(sum);
        let get = |s: Stage| seconds.get(s.name()).copied().unwrap_or(0.0);
        let (warp, aqm, masks, other) = (
            get(Stage::Warp),
            get(Stage::Aqm),
            get(Stage::Masks),
            get(Stage::Other),
        );
        assert!(
            warp >= 0.04 && masks >= 0.04 && other >= 0.02,
            "{seconds:?}"
        );
        // Aqm spent twice Masks' CPU outside it: exclusive time (inclusive would be 3×).
        let ratio = aqm / masks;
        assert!(
            (1.5..2.6).contains(&ratio),
            "aqm/masks = {ratio}: {seconds:?}"
        );
        assert!(
            seconds
                .keys()
                .all(|k| Stage::ALL.iter().any(|s| s.name() == k))
        );
    }

    #[test]
    fn outside_a_recording_timed_only_runs_the_work() {
        assert_eq!(timed(Stage::Warp, || 7), 7);
        let (v, seconds) = record(|| timed(Stage::Aqm, || record(|| 3).0));
        assert_eq!(v, 3);
        assert!(
            seconds.keys().all(|k| k == "aqm" || k == "other"),
            "{seconds:?}"
        );
    }

    #[test]
    fn a_panicking_stage_is_closed() {
        let (caught, seconds) = record(|| {
            std::panic::catch_unwind(|| timed(Stage::Warp, || panic!("kernel bug"))).is_err()
        });
        assert!(caught);
        assert!(
            seconds.keys().all(|k| k == "warp" || k == "other"),
            "{seconds:?}"
        );
        // The recorder is gone: a later stage outside a recording records nothing.
        assert_eq!(timed(Stage::Aqm, || 1), 1);
        assert!(RECORDER.with(|r| r.borrow().is_none()));
    }
}
