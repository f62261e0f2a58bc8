//! Dynamic-mode tasks in the daemon (`TaskParams::Dynamic`, docs/render-spec.md A9): the job's scene is
//! loaded once with its animation and its lighting mesh built once (both kept per job, like the
//! executor's tracers), each task's batch records are read from the shared cache, and the pure
//! task bodies of [`crate::dynamic`] run on the executor's rayon pool. Outputs (photon records,
//! frames) are written atomically under their content keys; an output already in the cache is
//! the same content and is not recomputed.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use glimpse_common::animation::SceneAnimation;
use glimpse_common::camera::Camera;
use glimpse_common::frame::Frame;
use glimpse_common::photon_settings::PhotonSettings;
use glimpse_common::scene::Scene;
use glimpse_common::task::TaskOutcome;
use glimpse_common::task_dynamic::{
    BatchInputs, DynamicTask, FrameBudget, MEASURE_D_AQM, MEASURE_DARK_FRAMES, MEASURE_MEAN_WINDOW,
};
use glimpse_proto::pb;
use rayon::prelude::*;

use super::kernels::{Cache, JobContext, KernelError, Tracer, load_animated_scene};
use crate::dynamic as kernel;
use crate::photon::reconstruct::{MeshIndirect, VertexIrradiance};
use crate::photon::{BatchRecord, LightingMesh, MeshParams, PhotonShared};

/// Dynamic jobs kept in memory; older ones are dropped.
const JOBS_KEPT: usize = 2;

/// A dynamic job as its tasks need it.
struct DynamicJob {
    job_id: String,
    ctx: JobContext,
    /// The scene at rest.
    scene: Arc<Scene>,
    animation: SceneAnimation,
    mesh: Arc<LightingMesh>,
    photons: PhotonSettings,
    /// What the job's photon scenes share: the environment as an emitter and the texture
    /// pyramids (built once per job).
    photon_shared: PhotonShared,
}

impl DynamicJob {
    fn load(task: &pb::Task) -> Result<DynamicJob, KernelError> {
        let ctx = JobContext::for_task(task)?;
        let (scene, animation) = load_animated_scene(ctx.spec())?;
        let photons = ctx.spec().photon_settings();
        let mesh = LightingMesh::build(
            &scene,
            &MeshParams {
                element_size: photons.element_size,
                ..Default::default()
            },
        );
        tracing::info!(
            job = %task.job_id,
            elements = mesh.element_count(),
            element_size_m = mesh.element_size,
            animated = !animation.is_static(),
            "dynamic job ready"
        );
        let photon_shared = PhotonShared::new(&scene, &ctx.settings);
        Ok(DynamicJob {
            job_id: task.job_id.clone(),
            photon_shared,
            ctx,
            scene: Arc::new(scene),
            animation,
            mesh: Arc::new(mesh),
            photons,
        })
    }

    fn time(&self, frame: u32) -> f32 {
        self.ctx.spec().frame_time(frame) as f32
    }

    /// The scene posed at frame `frame`'s time.
    fn posed(&self, frame: u32) -> Arc<Scene> {
        if self.animation.is_static() {
            self.scene.clone()
        } else {
            Arc::new(self.animation.pose_scene(&self.scene, self.time(frame)))
        }
    }

    /// Barriers between the frames `first..first+n` (local indices, A5.4).
    fn barriers(&self, first: u32, n: u32) -> Vec<bool> {
        let emitters: Vec<_> = (first..first + n)
            .into_par_iter()
            .map(|f| {
                kernel::frame_emitters(&self.posed(f), self.photon_shared.environment.as_ref())
            })
            .collect();
        let jumps: Vec<bool> = (first..first + n)
            .map(|f| {
                f > first
                    && self
                        .animation
                        .has_step_in(self.time(f.saturating_sub(1)), self.time(f))
            })
            .collect();
        kernel::window_barriers(&emitters, &jumps)
    }
}

/// The per-job cache of dynamic jobs.
#[derive(Default)]
pub(super) struct DynamicJobs {
    /// Most recently used last.
    jobs: Mutex<Vec<Arc<DynamicJob>>>,
}

impl DynamicJobs {
    fn get(
        &self,
        pool: &rayon::ThreadPool,
        task: &pb::Task,
    ) -> Result<Arc<DynamicJob>, KernelError> {
        {
            let mut jobs = self.jobs.lock().expect("dynamic job cache lock");
            if let Some(pos) = jobs.iter().position(|j| j.job_id == task.job_id) {
                let job = jobs.remove(pos);
                jobs.push(job.clone());
                return Ok(job);
            }
        }
        let job = Arc::new(pool.install(|| DynamicJob::load(task))?);
        let mut jobs = self.jobs.lock().expect("dynamic job cache lock");
        jobs.push(job.clone());
        while jobs.len() > JOBS_KEPT {
            jobs.remove(0);
        }
        Ok(job)
    }

    /// Run one dynamic task. `Ok(None)`: cancelled, nothing written.
    pub(crate) fn run(
        &self,
        pool: &rayon::ThreadPool,
        cache: &Cache,
        task: &pb::Task,
        params: &DynamicTask,
        cancel: &AtomicBool,
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let run = DynamicRun {
            jobs: self,
            pool,
            cache,
            task,
            cancel,
        };
        match params {
            DynamicTask::PhotonBatch {
                frame,
                batch,
                count,
                photons,
                output_keys,
            } => run.photon_batch(*frame, *batch, *count, *photons, output_keys),
            DynamicTask::Segment {
                frames,
                batches,
                max_len,
                inputs,
            } => run.segment(*frames, *batches, *max_len, inputs),
            DynamicTask::NoiseTest {
                start,
                len,
                k,
                batches,
                shared,
                inputs,
                ..
            } => run.noise_test(
                NoiseTestFrames {
                    start: *start,
                    len: *len,
                    k: *k,
                    shared: *shared,
                },
                *batches,
                inputs,
            ),
            DynamicTask::Solve {
                batches,
                output_key,
                inputs,
            } => run.solve(*batches, output_key, inputs),
            DynamicTask::RenderFrame {
                frame,
                budgets,
                output_key,
                solution_key,
                inputs,
            } => run.render_frame(*frame, budgets, output_key, solution_key.as_deref(), inputs),
        }
    }
}

/// What every kind of dynamic task needs while it runs: the job cache, the pool, the shared
/// cache and the task with its cancellation flag. One method per task kind.
struct DynamicRun<'a> {
    jobs: &'a DynamicJobs,
    pool: &'a rayon::ThreadPool,
    cache: &'a Cache,
    task: &'a pb::Task,
    cancel: &'a AtomicBool,
}

/// The frames of a `NoiseTest` task: the segment `start..start+len`, its central frame `k`,
/// and whether the segment shares one set of photons (a static scene).
struct NoiseTestFrames {
    start: u32,
    len: u32,
    k: u32,
    shared: bool,
}

impl DynamicRun<'_> {
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// A kernel's error message as this task's (retryable) failure.
    fn failed(&self, e: String) -> KernelError {
        KernelError::task(format!("task {}: {e}", self.task.task_id))
    }

    fn job(&self) -> Result<Arc<DynamicJob>, KernelError> {
        self.jobs.get(self.pool, self.task)
    }

    fn read_records(
        &self,
        job: &DynamicJob,
        inputs: &BatchInputs,
    ) -> Result<Vec<BatchRecord>, KernelError> {
        read_records(self.pool, self.cache, &job.mesh, &inputs.keys())
    }

    /// `PhotonBatch`: trace batches `batch..batch+count` of frame `frame` and store each
    /// batch's record under its output key.
    fn photon_batch(
        &self,
        frame: u32,
        batch: u32,
        count: u32,
        photons: u64,
        output_keys: &[String],
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let (task, cache, pool) = (self.task, self.cache, self.pool);
        if output_keys.len() != count as usize {
            return Err(KernelError::permanent(format!(
                "task {}: {} output keys for {count} batches",
                task.task_id,
                output_keys.len()
            )));
        }
        let photons = u32::try_from(photons).map_err(|_| {
            KernelError::permanent(format!(
                "task {}: {photons} photons per batch is more than 2^32-1",
                task.task_id
            ))
        })?;
        let mut measures = BTreeMap::new();
        if output_keys.iter().all(|k| cache.contains_blob(k)) {
            measures.insert("reused_cached_output".into(), 1.0);
            return Ok(Some(TaskOutcome {
                outputs: output_keys.to_vec(),
                pixels_traced: 0,
                measures,
                ..Default::default()
            }));
        }
        let job = self.job()?;
        if self.cancelled() {
            return Ok(None);
        }
        let posed = job.posed(frame);
        let seed = job.ctx.seed;
        let bytes = pool.install(|| {
            kernel::trace_batches_bytes(
                &posed,
                &job.photon_shared,
                &job.mesh,
                seed,
                frame,
                batch..batch + count,
                photons,
            )
        });
        if self.cancelled() {
            return Ok(None);
        }
        for (key, data) in output_keys.iter().zip(&bytes) {
            if !cache.contains_blob(key) {
                cache.put_blob(key, data)?;
            }
        }
        measures.insert("photons".into(), photons as f64 * count as f64);
        Ok(Some(TaskOutcome {
            outputs: output_keys.to_vec(),
            pixels_traced: 0,
            measures,
            ..Default::default()
        }))
    }

    /// `Segment`: cut frames `0..frames` into segments from their first `batches` batches;
    /// also counts the frames without any light.
    fn segment(
        &self,
        frames: u32,
        batches: u32,
        max_len: u32,
        inputs: &BatchInputs,
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let job = self.job()?;
        let records = self.read_records(&job, inputs)?;
        let per_frame = by_frame(records, 0, frames, |_| batches);
        if self.cancelled() {
            return Ok(None);
        }
        let (measures, dark) = self.pool.install(|| {
            let barriers = job.barriers(0, frames);
            let dark = (0..frames)
                .filter(|&f| {
                    kernel::frame_emitters(&job.posed(f), job.photon_shared.environment.as_ref()).1
                        <= 0.0
                })
                .count();
            let m = kernel::segment(
                &job.mesh,
                &per_frame,
                &barriers,
                job.animation.is_static(),
                max_len,
            );
            (m, dark)
        });
        let mut measures = measures;
        measures.insert(MEASURE_DARK_FRAMES.into(), dark as f64);
        Ok(Some(TaskOutcome {
            outputs: Vec::new(),
            pixels_traced: 0,
            measures,
            ..Default::default()
        }))
    }

    /// `NoiseTest`: the even/odd noise test of one segment at its central frame.
    fn noise_test(
        &self,
        frames: NoiseTestFrames,
        batches: u32,
        inputs: &BatchInputs,
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let NoiseTestFrames {
            start,
            len,
            k,
            shared,
        } = frames;
        let pool = self.pool;
        if !(start..start + len).contains(&k) {
            return Err(KernelError::permanent(format!(
                "task {}: central frame {k} outside frames {start}..{}",
                self.task.task_id,
                start + len
            )));
        }
        let job = self.job()?;
        let records = self.read_records(&job, inputs)?;
        // Shared photons: the one set (photon frame 0) is the segment's only frame.
        let (first, n) = if shared { (0, 1) } else { (start, len) };
        let per_frame = by_frame(records, first, n, |_| batches);
        if self.cancelled() {
            return Ok(None);
        }
        let scene_k = job.posed(k);
        let camera = job.ctx.camera_at_frame(k, &scene_k)?;
        let spec = job.ctx.spec();
        let display = job
            .ctx
            .display(|| pool.install(|| Tracer::new(job.posed(0))).map(Arc::new))?;
        let out = pool
            .install(|| {
                let barriers = job.barriers(first, n);
                kernel::noise_test(
                    &job.mesh,
                    &per_frame,
                    &barriers,
                    if shared { 0 } else { (k - start) as usize },
                    job.photons.temporal,
                    &scene_k,
                    &camera,
                    &job.ctx.settings,
                    job.ctx.frame_seed(k),
                    &spec.aqm_params(&display),
                )
            })
            .map_err(|e| self.failed(e))?;
        let measures = [
            (MEASURE_D_AQM.to_string(), out.d_aqm),
            (MEASURE_MEAN_WINDOW.to_string(), out.mean_window),
        ]
        .into_iter()
        .collect();
        Ok(Some(TaskOutcome {
            outputs: Vec::new(),
            pixels_traced: 0,
            measures,
            ..Default::default()
        }))
    }

    /// `Solve`: reconstruct a static scene's mesh solution from its one photon frame and
    /// store it under `output_key`.
    fn solve(
        &self,
        batches: u32,
        output_key: &str,
        inputs: &BatchInputs,
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let cache = self.cache;
        let outputs = vec![output_key.to_string()];
        if cache.contains_blob(output_key) {
            return Ok(Some(reused(outputs)));
        }
        let job = self.job()?;
        let records = self.read_records(&job, inputs)?;
        let mut one = by_frame(records, 0, 1, |_| batches);
        if one[0].len() != batches as usize {
            return Err(KernelError::permanent(format!(
                "task {}: {} of {batches} photon batches given",
                self.task.task_id,
                one[0].len()
            )));
        }
        if self.cancelled() {
            return Ok(None);
        }
        let solution = self
            .pool
            .install(|| kernel::solve(&job.mesh, one.remove(0)));
        if !cache.contains_blob(output_key) {
            cache.put_blob(output_key, &solution.to_bytes())?;
        }
        Ok(Some(TaskOutcome {
            outputs,
            pixels_traced: 0,
            measures: BTreeMap::new(),
            ..Default::default()
        }))
    }

    /// `RenderFrame`: render frame `frame` with its indirect light from the stored solution
    /// `solution_key` (a static scene) or from the photons of its window (`budgets`), and
    /// store it under `output_key`.
    fn render_frame(
        &self,
        frame: u32,
        budgets: &[FrameBudget],
        output_key: &str,
        solution_key: Option<&str>,
        inputs: &BatchInputs,
    ) -> Result<Option<TaskOutcome>, KernelError> {
        let cache = self.cache;
        let outputs = vec![output_key.to_string()];
        if cache.contains(output_key) {
            return Ok(Some(reused(outputs)));
        }
        let job = self.job()?;
        let scene = job.posed(frame);
        let camera = job.ctx.camera_at_frame(frame, &scene)?;
        let seed = job.ctx.frame_seed(frame);
        let shot = FrameShot {
            frame,
            scene: &scene,
            camera: &camera,
            seed,
        };
        let out = match solution_key {
            Some(solution_key) => self.render_from_solution(&job, &shot, solution_key)?,
            None => match self.render_from_window(&job, &shot, budgets, inputs)? {
                Some(out) => out,
                None => return Ok(None),
            },
        };
        if self.cancelled() {
            return Ok(None);
        }
        if !cache.contains(output_key) {
            cache.put_frame(output_key, &out)?;
        }
        Ok(Some(TaskOutcome {
            outputs,
            pixels_traced: camera.width as u64 * camera.height as u64,
            measures: BTreeMap::new(),
            ..Default::default()
        }))
    }

    /// A static scene's frame: its indirect light is the one stored solution `solution_key`.
    fn render_from_solution(
        &self,
        job: &DynamicJob,
        shot: &FrameShot<'_>,
        solution_key: &str,
    ) -> Result<Frame, KernelError> {
        let solution = self.jobs.solution(self.cache, job, solution_key)?;
        self.pool
            .install(|| {
                kernel::render_with(
                    shot.scene,
                    &job.mesh,
                    solution,
                    shot.camera,
                    &job.ctx.settings,
                    shot.seed,
                )
            })
            .map_err(|e| self.failed(e))
    }

    /// An animated scene's frame, with its indirect light collected from the photons of the
    /// frames around it (`budgets`: every frame of the window, consecutive). `Ok(None)`:
    /// cancelled after the records were read.
    fn render_from_window(
        &self,
        job: &DynamicJob,
        shot: &FrameShot<'_>,
        budgets: &[FrameBudget],
        inputs: &BatchInputs,
    ) -> Result<Option<Frame>, KernelError> {
        let frame = shot.frame;
        let first = budgets.first().map_or(frame, |b| b.frame);
        let n = budgets.len() as u32;
        let own = budgets
            .iter()
            .position(|b| b.frame == frame)
            .filter(|_| {
                budgets
                    .iter()
                    .enumerate()
                    .all(|(i, b)| b.frame == first + i as u32)
            })
            .ok_or_else(|| {
                KernelError::permanent(format!(
                    "task {}: the budgets do not list consecutive frames around frame {frame}",
                    self.task.task_id
                ))
            })?;
        let records = self.read_records(job, inputs)?;
        let per_frame = by_frame(records, first, n, |f| budgets[(f - first) as usize].batches);
        if self.cancelled() {
            return Ok(None);
        }
        let out = self.pool.install(|| {
            let barriers = job.barriers(first, n);
            kernel::render_frame(
                &job.mesh,
                &per_frame,
                &barriers,
                own,
                budgets[own].fmax as usize,
                job.photons.temporal,
                shot.scene,
                shot.camera,
                &job.ctx.settings,
                shot.seed,
            )
        });
        out.map(Some).map_err(|e| self.failed(e))
    }
}

/// The frame a `RenderFrame` task renders: its index, posed scene, camera and seed.
struct FrameShot<'a> {
    frame: u32,
    scene: &'a Arc<Scene>,
    camera: &'a Camera,
    seed: u64,
}

impl DynamicJobs {
    /// The scene and the indirect light of a walkthrough or full job's stored mesh solution
    /// `key` (the renderer must trace this scene: the mesh indexes its triangles).
    pub(super) fn indirect_light(
        &self,
        pool: &rayon::ThreadPool,
        cache: &Cache,
        task: &pb::Task,
        key: &str,
    ) -> Result<(Arc<Scene>, Arc<dyn crate::render::IndirectDiffuse>), KernelError> {
        let job = self.get(pool, task)?;
        let irradiance = self.solution(cache, &job, key)?;
        Ok((
            job.scene.clone(),
            Arc::new(MeshIndirect {
                mesh: job.mesh.clone(),
                irradiance,
            }),
        ))
    }

    /// A stored mesh solution of `job`'s lighting mesh.
    fn solution(
        &self,
        cache: &Cache,
        job: &DynamicJob,
        key: &str,
    ) -> Result<VertexIrradiance, KernelError> {
        let bytes = cache.get_blob(key)?;
        VertexIrradiance::from_bytes(&bytes, job.mesh.vertex_count())
            .map_err(|e| KernelError::task(format!("mesh solution {key} unreadable: {e}")))
    }
}

/// The outcome of a task whose outputs were already in the cache (the same content).
fn reused(outputs: Vec<String>) -> TaskOutcome {
    TaskOutcome {
        outputs,
        pixels_traced: 0,
        measures: [("reused_cached_output".to_string(), 1.0)]
            .into_iter()
            .collect(),
        ..Default::default()
    }
}

/// Read and decode every record of `keys` (in parallel).
fn read_records(
    pool: &rayon::ThreadPool,
    cache: &Cache,
    mesh: &LightingMesh,
    keys: &[String],
) -> Result<Vec<BatchRecord>, KernelError> {
    pool.install(|| {
        keys.par_iter()
            .map(|key| {
                let bytes = cache.get_blob(key)?;
                kernel::decode_batch(&bytes, mesh)
                    .map_err(|e| KernelError::task(format!("photon record {key} unreadable: {e}")))
            })
            .collect()
    })
}

/// Records of frames `first..first+n`, per frame, keeping batches below `batches(frame)`.
fn by_frame(
    records: Vec<BatchRecord>,
    first: u32,
    n: u32,
    batches: impl Fn(u32) -> u32,
) -> Vec<Vec<BatchRecord>> {
    let mut out: Vec<Vec<BatchRecord>> = (0..n).map(|_| Vec::new()).collect();
    for r in records {
        if (first..first + n).contains(&r.frame) && r.batch < batches(r.frame) {
            out[(r.frame - first) as usize].push(r);
        }
    }
    out
}
