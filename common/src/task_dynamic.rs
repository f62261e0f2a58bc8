//! Dynamic-mode task parameters (docs/render-spec.md A9): photon batches, segmentation, the even/odd
//! AQM noise test of a segment's central frame, and final frame renders. Folded into
//! [`crate::task::TaskParams`] as `TaskParams::Dynamic(DynamicTask)`.
//!
//! Bulk data travels through the cache only; these carry indices and keys. A worker's
//! [`crate::task::TaskOutcome`] answers with the measures named by the `MEASURE_*` constants.

use serde::{Deserialize, Serialize};

/// `TaskOutcome::measures` key of a noise test's d_AQM (a fraction, 0.03 = 3 %).
pub const MEASURE_D_AQM: &str = "d_aqm";
/// `TaskOutcome::measures` key: number of segments found by a [`DynamicTask::Segment`] task.
pub const MEASURE_SEGMENTS: &str = "segments";
/// `TaskOutcome::measures` key prefix: `seg_len.<i>` is the length of segment i (segments are
/// consecutive from frame 0).
pub const MEASURE_SEG_LEN: &str = "seg_len";
/// `TaskOutcome::measures` key: 1 when the scene is static (photons valid for every frame).
pub const MEASURE_STATIC: &str = "static";
/// `TaskOutcome::measures` key of a [`DynamicTask::Segment`] task: frames whose lights emit no
/// power (their indirect and direct light is black).
pub const MEASURE_DARK_FRAMES: &str = "dark_frames";
/// `TaskOutcome::measures` key of a noise test's mean temporal window (frames) at K.
pub const MEASURE_MEAN_WINDOW: &str = "mean_window";

/// One frame's photon count and window cap, for reconstruction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameBudget {
    pub frame: u32,
    /// Batches traced for the frame (indices 0..batches).
    pub batches: u32,
    /// The frame's segment's Fmax (its length).
    pub fmax: u32,
}

/// The photon batches a task reads, as ranges: batches `0..batches[i]` of photon frame
/// `first_frame + i` (or of the one shared set). The worker derives their cache keys, so a
/// task's size grows with its frames, never with its photon budget.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BatchInputs {
    /// The key scope of the job's photons (see [`DynamicTask::batch_key`]).
    pub scope: String,
    /// Photons per batch.
    pub photons: u64,
    /// A static scene's one photon set ([`DynamicTask::shared_batch_key`]): `batches` has
    /// one entry and `first_frame` is 0.
    #[serde(default, skip_serializing_if = "is_false")]
    pub shared: bool,
    pub first_frame: u32,
    /// Batches read per photon frame, from `first_frame` on.
    pub batches: Vec<u32>,
}

impl BatchInputs {
    /// Number of batches read.
    fn count(&self) -> usize {
        self.batches.iter().map(|&b| b as usize).sum()
    }

    /// The cache keys of the batches read, frame by frame, batch by batch.
    pub fn keys(&self) -> Vec<String> {
        let mut keys = Vec::with_capacity(self.count());
        for (i, &n) in self.batches.iter().enumerate() {
            let frame = self.first_frame + i as u32;
            for b in 0..n {
                let key = if self.shared {
                    DynamicTask::shared_batch_key(&self.scope, b, self.photons)
                } else {
                    DynamicTask::batch_key(&self.scope, frame, b, self.photons)
                };
                keys.push(key.to_string());
            }
        }
        keys
    }
}

/// A dynamic-mode task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "dynamic", rename_all = "snake_case")]
pub enum DynamicTask {
    /// Trace photon batches `batch..batch+count` (of `photons` photons each) of frame
    /// `frame`, each seeded from (job seed, frame, batch) and traced in parallel; store batch
    /// `batch+i`'s `BatchRecord` bytes under `output_keys[i]`.
    PhotonBatch {
        frame: u32,
        batch: u32,
        #[serde(default = "one")]
        count: u32,
        photons: u64,
        output_keys: Vec<String>,
    },
    /// Segment frames 0..frames from the initial `batches` batches per frame (A6). Answers
    /// with `segments`, `seg_len.<i>` and `static`.
    Segment {
        frames: u32,
        batches: u32,
        max_len: u32,
        inputs: BatchInputs,
    },
    /// The even/odd noise test of segment `segment` (frames `start..start+len`) at its
    /// central frame `k` with `batches` batches per frame (A7). Answers with `d_aqm`.
    /// `shared`: a static scene whose one set of batches (photon frame 0, keys from
    /// [`DynamicTask::shared_batch_key`]) serves every frame; no temporal collection.
    NoiseTest {
        segment: u32,
        start: u32,
        len: u32,
        k: u32,
        batches: u32,
        #[serde(default, skip_serializing_if = "is_false")]
        shared: bool,
        inputs: BatchInputs,
    },
    /// Render frame `frame` from the mesh solution (A8): every frame's budget is given so the
    /// window may cross into neighbouring segments. Stores the frame under `output_key`.
    /// With `solution_key` (a static scene) the frame's indirect light is that stored
    /// solution (see [`DynamicTask::Solve`]) and `budgets` only names what it was built from.
    RenderFrame {
        frame: u32,
        budgets: Vec<FrameBudget>,
        output_key: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        solution_key: Option<String>,
        /// The batches of the window (none with `solution_key`).
        inputs: BatchInputs,
    },
    /// Reconstruct the static scene's mesh solution (vertex irradiance, A4.2) once from
    /// batches `0..batches` of its one photon frame (input keys) and store it under
    /// `output_key`; every frame of a static dynamic job and every ray trace of a walkthrough
    /// or full job with `indirect = "photons"` reads it.
    Solve {
        batches: u32,
        output_key: String,
        inputs: BatchInputs,
    },
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn one() -> u32 {
    1
}

impl DynamicTask {
    /// Cache key of a photon batch record: a content key of (`scope`, frame, batch, photons),
    /// where `scope` is a content key of everything else the photons depend on (scene and
    /// animation digest, job settings, seed; see the dynamic plan).
    pub fn batch_key(scope: &str, frame: u32, batch: u32, photons: u64) -> crate::cache::CacheKey {
        crate::cache::CacheKey::derive(
            "photon-batch",
            &[
                scope.as_bytes(),
                &frame.to_le_bytes(),
                &batch.to_le_bytes(),
                &photons.to_le_bytes(),
            ],
        )
    }

    /// Cache key of batch `batch` of a static scene's one photon set: like
    /// [`DynamicTask::batch_key`] but without a frame (the batches serve every frame).
    pub fn shared_batch_key(scope: &str, batch: u32, photons: u64) -> crate::cache::CacheKey {
        crate::cache::CacheKey::derive(
            "photon-batch-shared",
            &[
                scope.as_bytes(),
                &batch.to_le_bytes(),
                &photons.to_le_bytes(),
            ],
        )
    }

    /// Cache key of a static scene's mesh solution built from `batches` batches of `photons`.
    pub fn solution_key(scope: &str, batches: u32, photons: u64) -> crate::cache::CacheKey {
        crate::cache::CacheKey::derive(
            "photon-solution",
            &[
                scope.as_bytes(),
                &batches.to_le_bytes(),
                &photons.to_le_bytes(),
            ],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_json() {
        let t = DynamicTask::NoiseTest {
            segment: 2,
            start: 30,
            len: 32,
            k: 46,
            batches: 40,
            shared: false,
            inputs: BatchInputs {
                scope: "scope".into(),
                photons: 1000,
                shared: false,
                first_frame: 30,
                batches: vec![40; 32],
            },
        };
        let s = serde_json::to_string(&t).unwrap();
        assert!(s.contains("\"dynamic\":\"noise_test\""), "{s}");
        assert_eq!(serde_json::from_str::<DynamicTask>(&s).unwrap(), t);
    }

    #[test]
    fn batch_inputs_name_every_batch_of_their_frames_and_only_those() {
        let inputs = BatchInputs {
            scope: "s".into(),
            photons: 500,
            shared: false,
            first_frame: 7,
            batches: vec![2, 0, 3],
        };
        let keys = inputs.keys();
        assert_eq!(keys.len(), inputs.count());
        assert_eq!(
            keys,
            vec![
                DynamicTask::batch_key("s", 7, 0, 500).to_string(),
                DynamicTask::batch_key("s", 7, 1, 500).to_string(),
                DynamicTask::batch_key("s", 9, 0, 500).to_string(),
                DynamicTask::batch_key("s", 9, 1, 500).to_string(),
                DynamicTask::batch_key("s", 9, 2, 500).to_string(),
            ]
        );
        let shared = BatchInputs {
            shared: true,
            first_frame: 0,
            batches: vec![2],
            ..inputs
        };
        assert_eq!(
            shared.keys()[1],
            DynamicTask::shared_batch_key("s", 1, 500).to_string()
        );
    }

    #[test]
    fn batch_keys_are_content_keys() {
        let k = DynamicTask::batch_key("scope", 1, 2, 1000);
        assert_eq!(
            crate::cache::CacheKey::parse(k.as_str()).ok(),
            Some(k.clone())
        );
        assert_eq!(k, DynamicTask::batch_key("scope", 1, 2, 1000));
        for other in [
            DynamicTask::batch_key("scope2", 1, 2, 1000),
            DynamicTask::batch_key("scope", 2, 2, 1000),
            DynamicTask::batch_key("scope", 1, 3, 1000),
            DynamicTask::batch_key("scope", 1, 2, 999),
            DynamicTask::shared_batch_key("scope", 2, 1000),
        ] {
            assert_ne!(k, other);
        }
        let s = DynamicTask::shared_batch_key("scope", 2, 1000);
        assert_eq!(s, DynamicTask::shared_batch_key("scope", 2, 1000));
        assert_ne!(s, DynamicTask::shared_batch_key("scope", 3, 1000));
        assert_ne!(s, DynamicTask::shared_batch_key("other", 2, 1000));
        let sol = DynamicTask::solution_key("scope", 8, 1000);
        assert_ne!(sol, DynamicTask::solution_key("scope", 16, 1000));
        assert_eq!(crate::cache::CacheKey::parse(sol.as_str()).ok(), Some(sol));
    }
}

#[cfg(test)]
mod fold_tests {
    use super::*;
    use crate::task::TaskParams;

    #[test]
    fn folds_into_task_params() {
        let t = TaskParams::Dynamic(DynamicTask::PhotonBatch {
            frame: 3,
            batch: 1,
            count: 2,
            photons: 1000,
            output_keys: vec!["k".into(), "l".into()],
        });
        let s = serde_json::to_string(&t).unwrap();
        assert!(s.contains("\"kind\":\"dynamic\""), "{s}");
        assert_eq!(serde_json::from_str::<TaskParams>(&s).unwrap(), t);
    }
}
