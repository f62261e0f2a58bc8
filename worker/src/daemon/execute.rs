//! Running one leased task: decode its parameters, get the job's scene and BVH (from the
//! per-job in-memory cache, or load and build them), trace on the worker's dedicated rayon
//! pool in row bands so a cancellation stops the work within one band, and write the output
//! atomically to the shared cache under the task's content key.
//!
//! Everything here is blocking and CPU-bound; the daemon calls [`Executor::run`] from a
//! blocking thread, never from the async runtime.

use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use glimpse_common::camera::Camera;
use glimpse_common::display::DisplayTransform;
use glimpse_common::frame::{Frame, PixelMask};
use glimpse_common::job::JobSpec;
use glimpse_common::task::{TaskOutcome, TaskParams, view_independent_key};
use glimpse_common::task_dynamic::DynamicTask;
use glimpse_proto::pb;

use super::kernels::{Cache, JobContext, KernelError, Tracer, load_scene};
use super::sys;
use crate::stage::{self, Stage};
use crate::walkthrough::{self as walk, Neighbours, WalkParams};

/// Rows traced between two looks at the cancellation flag.
const BAND_ROWS: u32 = 8;
/// Jobs (parsed spec + scene + BVH) kept in memory; older ones are dropped.
const JOBS_KEPT: usize = 2;

/// How a task run ended.
#[derive(Debug)]
pub(super) enum Outcome {
    Done {
        output_keys: Vec<String>,
        result_json: String,
        metrics: pb::TaskMetrics,
    },
    Failed {
        error: KernelError,
        metrics: pb::TaskMetrics,
    },
    /// The cancellation flag was raised; nothing was written.
    Cancelled,
}

struct LoadedJob {
    job_id: String,
    /// The mesh solution installed as the renderer's indirect light (`TaskParams::WithIndirect`).
    indirect: Option<String>,
    ctx: JobContext,
    tracer: Arc<Tracer>,
}

/// Runs tasks on a dedicated rayon pool; keeps the loaded scenes of recent jobs.
pub(super) struct Executor {
    pool: rayon::ThreadPool,
    cache_dir: std::path::PathBuf,
    cache: Result<Cache, KernelError>,
    /// Fault injection for the chaos tests: sleep this long before each band.
    band_delay: std::time::Duration,
    /// Most recently used last. Keyed by job id; tracers are shared between jobs with the same
    /// scene digest.
    jobs: Mutex<Vec<Arc<LoadedJob>>>,
    /// Loaded dynamic-mode jobs (scene with animation, lighting mesh).
    dynamic: super::dynamic::DynamicJobs,
}

impl Executor {
    /// `threads` rayon threads. A cache that cannot be opened is not fatal: every task then
    /// fails as a worker fault, so the coordinator sees it and stops sending work here.
    pub(crate) fn new(
        threads: usize,
        cache_dir: &Path,
        band_delay: std::time::Duration,
    ) -> anyhow::Result<Executor> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("glimpse-trace-{i}"))
            .build()?;
        let cache = Cache::open(cache_dir).map_err(|e| {
            KernelError::worker(format!("cache {} is not usable: {e}", cache_dir.display()))
        });
        if let Err(err) = &cache {
            tracing::error!(error = %err, "cache unusable; every task will fail as a worker fault");
        }
        Ok(Executor {
            pool,
            cache_dir: cache_dir.to_path_buf(),
            cache,
            band_delay,
            jobs: Mutex::new(Vec::new()),
            dynamic: Default::default(),
        })
    }

    pub(crate) fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Free bytes on the cache's file system (0 when it cannot be asked). Measured on the
    /// configured path even when the cache is unusable (not a directory, not writable), so
    /// such a worker still leases, fails as a worker fault and is blocklisted.
    pub(super) fn cache_free_bytes(&self) -> u64 {
        match &self.cache {
            Ok(cache) => cache.free_bytes().unwrap_or(0),
            Err(_) => glimpse_common::cache::free_bytes(&self.cache_dir).unwrap_or(0),
        }
    }

    /// CPU seconds consumed so far by the pool's threads.
    fn pool_cpu_seconds(&self) -> f64 {
        self.pool
            .broadcast(|_| sys::thread_cpu_seconds())
            .into_iter()
            .sum()
    }

    /// Run one task to its end. Blocking.
    pub(crate) fn run(&self, task: &pb::Task, cancel: &AtomicBool) -> Outcome {
        let wall = Instant::now();
        let cpu_before = self.pool_cpu_seconds() + sys::thread_cpu_seconds();
        // On a thread of the pool, so the stage recorder counts the pool's CPU by stage.
        let (result, stage_cpu_seconds) = self.pool.install(|| {
            stage::record(|| catch_unwind(AssertUnwindSafe(|| self.run_inner(task, cancel))))
        });
        let result = result.unwrap_or_else(|panic| {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(RunError::Kernel(KernelError::task(format!(
                "kernel panicked: {what}"
            ))))
        });
        let cpu_seconds =
            (self.pool_cpu_seconds() + sys::thread_cpu_seconds() - cpu_before).max(0.0);
        let mut metrics = pb::TaskMetrics {
            cpu_seconds,
            wall_seconds: wall.elapsed().as_secs_f64(),
            ..Default::default()
        };
        match result {
            Ok(mut outcome) => {
                outcome.stage_cpu_seconds = stage_cpu_seconds;
                metrics.pixels_traced = outcome.pixels_traced;
                metrics.rays = outcome.measures.get("rays").copied().unwrap_or(0.0) as u64;
                Outcome::Done {
                    output_keys: outcome.outputs.clone(),
                    result_json: serde_json::to_string(&outcome)
                        .expect("a TaskOutcome always serialises"),
                    metrics,
                }
            }
            Err(RunError::Cancelled) => Outcome::Cancelled,
            Err(RunError::Kernel(error)) => Outcome::Failed { error, metrics },
        }
    }

    fn run_inner(&self, task: &pb::Task, cancel: &AtomicBool) -> Result<TaskOutcome, RunError> {
        let params: TaskParams = serde_json::from_str(&task.params_json).map_err(|e| {
            KernelError::permanent(format!("task {}: bad params_json: {e}", task.task_id))
        })?;
        self.run_params(task, params, None, cancel)
    }

    /// Run `params`; `indirect`: the key of the mesh solution the renderer takes its indirect
    /// diffuse light from. One function per task kind.
    fn run_params(
        &self,
        task: &pb::Task,
        params: TaskParams,
        indirect: Option<&str>,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        match params {
            TaskParams::WithIndirect {
                indirect_key,
                task: inner,
            } if indirect.is_none() => self.run_params(task, *inner, Some(&indirect_key), cancel),
            TaskParams::WithIndirect { .. } => Err(KernelError::permanent(format!(
                "task {}: nested indirect-light wrappers",
                task.task_id
            ))
            .into()),
            TaskParams::Noop => Ok(TaskOutcome::default()),
            TaskParams::Dynamic(dynamic) => self.dynamic_task(task, &dynamic, cancel),
            TaskParams::RayTrace {
                frame,
                mask_key,
                base_key,
                output_key,
            } => self.ray_trace(
                task,
                &RayTrace {
                    frame,
                    mask_key: mask_key.as_deref(),
                    base_key: base_key.as_deref(),
                    output_key: &output_key,
                },
                indirect,
                cancel,
            ),
            walk @ (TaskParams::EvaluateSegment { .. }
            | TaskParams::TraceKeyframe { .. }
            | TaskParams::AssembleInbetween { .. }
            | TaskParams::Antialias { .. }) => self.walkthrough_task(task, walk, indirect, cancel),
        }
    }

    /// A dynamic-mode task (`TaskParams::Dynamic`), run by [`super::dynamic::DynamicJobs`].
    fn dynamic_task(
        &self,
        task: &pb::Task,
        dynamic: &DynamicTask,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
        // Fault injection (chaos tests): a dynamic task has no row bands, so it sleeps
        // once before it starts.
        if !self.band_delay.is_zero() {
            std::thread::sleep(self.band_delay);
        }
        if cancel.load(Ordering::Relaxed) {
            return Err(RunError::Cancelled);
        }
        self.dynamic
            .run(&self.pool, cache, task, dynamic, cancel)?
            .ok_or(RunError::Cancelled)
    }

    /// The walkthrough task kinds (`crate::walkthrough`): trace a keyframe, evaluate a segment
    /// at its middle frame, assemble an in-between, antialias a finished frame. The job and
    /// its walkthrough parameters are made ready first, whichever the kind.
    fn walkthrough_task(
        &self,
        task: &pb::Task,
        params: TaskParams,
        indirect: Option<&str>,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        let walk = self.walk_task(task, indirect, cancel)?;
        if walk.cancelled() {
            return Err(RunError::Cancelled);
        }
        match params {
            TaskParams::TraceKeyframe {
                frame,
                output_key,
                view_independent_key,
            } => walk.trace_keyframe(frame, output_key, view_independent_key),
            TaskParams::EvaluateSegment {
                mid,
                key_k0,
                key_k1,
                output_key,
                ..
            } => walk.evaluate_segment(mid, &key_k0, &key_k1, output_key),
            TaskParams::AssembleInbetween {
                frame,
                k0,
                k1,
                key_k0,
                key_k1,
                specular_objects,
                output_key,
            } => walk.assemble_inbetween(
                &Inbetween {
                    frame,
                    k0,
                    k1,
                    key_k0: &key_k0,
                    key_k1: &key_k1,
                    specular_objects: &specular_objects,
                },
                output_key,
            ),
            TaskParams::Antialias {
                frame,
                first_frame,
                neighbour_keys,
                output_key,
                ..
            } => walk.antialias(frame, first_frame, &neighbour_keys, output_key),
            _ => unreachable!("only walkthrough tasks reach walkthrough_task"),
        }
    }

    /// What every walkthrough task needs: the cache, the loaded job (its display transform
    /// computed) and the walkthrough parameters from the job's quality settings.
    fn walk_task<'a>(
        &'a self,
        task: &'a pb::Task,
        indirect: Option<&str>,
        cancel: &'a AtomicBool,
    ) -> Result<WalkTask<'a>, RunError> {
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
        let job = self.loaded_job(task, indirect)?;
        let display = self
            .pool
            .install(|| job.ctx.display(|| Ok(job.tracer.clone())))?;
        let params = walk_params(job.ctx.spec(), &display);
        Ok(WalkTask {
            pool: &self.pool,
            cache,
            task,
            cancel,
            job,
            params,
        })
    }

    /// A `RayTrace` task: the frame (or the pixels of its mask, over its base frame) traced in
    /// row bands, looking at the cancellation flag between two bands.
    fn ray_trace(
        &self,
        task: &pb::Task,
        trace: &RayTrace<'_>,
        indirect: Option<&str>,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
        let output_key = trace.output_key;
        let mut measures = BTreeMap::new();
        let mut outputs = vec![output_key.to_string()];
        for key in &task.output_keys {
            if !outputs.contains(key) {
                outputs.push(key.clone());
            }
        }
        // Content-addressed: an existing entry is exactly what we would write.
        if cache.contains(output_key) {
            measures.insert("reused_cached_output".into(), 1.0);
            return Ok(TaskOutcome {
                outputs,
                pixels_traced: 0,
                measures,
                ..Default::default()
            });
        }
        let load_start = Instant::now();
        let job = self.loaded_job(task, indirect)?;
        measures.insert(
            "scene_ready_seconds".into(),
            load_start.elapsed().as_secs_f64(),
        );
        let camera = job.ctx.camera_at_frame(trace.frame, &job.tracer.scene)?;
        let mut frame = match trace.base_key {
            Some(key) => base_frame(cache, key, camera)?,
            None => Frame::new(camera),
        };
        let mask = match trace.mask_key {
            Some(key) => Some(trace_mask(cache, key, &camera)?),
            None => None,
        };
        let (pixels_traced, rays) =
            self.trace_in_bands(&job, trace.frame, mask.as_ref(), &mut frame, cancel)?;
        measures.insert("rays".into(), rays as f64);
        if cancel.load(Ordering::Relaxed) {
            return Err(RunError::Cancelled);
        }
        // Another attempt may have committed meanwhile (this one was paused past its lease):
        // the entry there is the same content and stays untouched.
        if cache.contains(output_key) {
            measures.insert("reused_cached_output".into(), 1.0);
        } else {
            cache.put_frame(output_key, &frame)?;
        }
        Ok(TaskOutcome {
            outputs,
            pixels_traced,
            measures,
            ..Default::default()
        })
    }

    /// Trace the pixels of `mask` (all without one) of frame `frame_index` into `frame`,
    /// [`BAND_ROWS`] rows at a time so a cancellation stops the work within one band.
    /// Returns the pixels traced and the rays cast.
    fn trace_in_bands(
        &self,
        job: &LoadedJob,
        frame_index: u32,
        mask: Option<&PixelMask>,
        frame: &mut Frame,
        cancel: &AtomicBool,
    ) -> Result<(u64, u64), RunError> {
        // The camera of the frame traced (a base frame was given it).
        let camera = frame.camera;
        let seed = job.ctx.frame_seed(frame_index);
        let trace_stage = if mask.is_some() {
            Stage::MaskedTrace
        } else {
            Stage::FrameTrace
        };
        let mut pixels_traced = 0u64;
        let mut rays = 0u64;
        for band in row_bands(camera.height, BAND_ROWS) {
            if !self.band_delay.is_zero() {
                std::thread::sleep(self.band_delay);
            }
            if cancel.load(Ordering::Relaxed) {
                return Err(RunError::Cancelled);
            }
            let band_mask = band_mask(camera.width, camera.height, band, mask);
            pixels_traced += band_mask.count() as u64;
            rays += self.pool.install(|| {
                stage::timed(trace_stage, || {
                    job.tracer
                        .render_masked(&camera, &job.ctx.settings, seed, &band_mask, frame)
                })
            })?;
        }
        Ok((pixels_traced, rays))
    }

    /// The job's parsed spec and traced scene: from memory, or parsed, loaded and built now
    /// (on the pool, where the BVH build parallelises). With `indirect`, the job's own tracer
    /// with that mesh solution installed (never shared with other jobs).
    fn loaded_job(
        &self,
        task: &pb::Task,
        indirect: Option<&str>,
    ) -> Result<Arc<LoadedJob>, KernelError> {
        {
            let mut jobs = self.jobs.lock().expect("job cache lock");
            if let Some(pos) = jobs
                .iter()
                .position(|j| j.job_id == task.job_id && j.indirect.as_deref() == indirect)
            {
                let job = jobs.remove(pos);
                jobs.push(job.clone());
                return Ok(job);
            }
        }
        let ctx = JobContext::for_task(task)?;
        let tracer = match indirect {
            Some(key) => self.tracer_with_indirect(task, key)?,
            None => self.shared_tracer(task, &ctx)?,
        };
        let job = Arc::new(LoadedJob {
            job_id: task.job_id.clone(),
            indirect: indirect.map(str::to_string),
            ctx,
            tracer,
        });
        let mut jobs = self.jobs.lock().expect("job cache lock");
        jobs.push(job.clone());
        while jobs.len() > JOBS_KEPT {
            jobs.remove(0);
        }
        Ok(job)
    }

    /// The job's own tracer with its stored mesh solution `key` as the indirect light.
    fn tracer_with_indirect(&self, task: &pb::Task, key: &str) -> Result<Arc<Tracer>, KernelError> {
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
        let (scene, light) = self.dynamic.indirect_light(&self.pool, cache, task, key)?;
        let tracer = Arc::new(
            self.pool
                .install(|| Tracer::new(scene))?
                .with_indirect(light),
        );
        tracing::info!(job = %task.job_id, solution = %key, "scene ready with photon indirect light");
        Ok(tracer)
    }

    /// The job's scene loaded, and the tracer of a kept job with the same scene digest (built
    /// now when there is none).
    fn shared_tracer(&self, task: &pb::Task, ctx: &JobContext) -> Result<Arc<Tracer>, KernelError> {
        let scene = load_scene(&ctx.scene_path, &ctx.load_options)?;
        let shared = {
            let jobs = self.jobs.lock().expect("job cache lock");
            jobs.iter()
                .find(|j| {
                    j.indirect.is_none()
                        && j.tracer.scene.digest == scene.digest
                        && !scene.digest.is_empty()
                })
                .map(|j| j.tracer.clone())
        };
        let tracer = match shared {
            Some(tracer) => tracer,
            None => {
                let scene = Arc::new(scene);
                Arc::new(self.pool.install(|| Tracer::new(scene))?)
            }
        };
        tracing::info!(
            job = %task.job_id,
            scene = %ctx.scene_path.display(),
            digest = %tracer.scene.digest,
            triangles = tracer.scene.triangle_count(),
            "scene ready"
        );
        Ok(tracer)
    }
}

/// The parameters of a `RayTrace` task.
struct RayTrace<'a> {
    frame: u32,
    mask_key: Option<&'a str>,
    base_key: Option<&'a str>,
    output_key: &'a str,
}

/// The base frame `key` a masked trace draws over, with the camera of the frame traced.
fn base_frame(cache: &Cache, key: &str, camera: Camera) -> Result<Frame, RunError> {
    let mut base = cache.get_frame(key)?;
    if base.width() != camera.width || base.height() != camera.height {
        return Err(KernelError::permanent(format!(
            "base frame {key} is {}×{}, the camera is {}×{}",
            base.width(),
            base.height(),
            camera.width,
            camera.height
        ))
        .into());
    }
    base.camera = camera;
    Ok(base)
}

/// The mask `key` of the pixels to trace; it must be the camera's size.
fn trace_mask(cache: &Cache, key: &str, camera: &Camera) -> Result<PixelMask, RunError> {
    let mask = cache.get_mask(key)?;
    if mask.width != camera.width || mask.height != camera.height {
        return Err(KernelError::permanent(format!(
            "mask {key} is {}×{}, the camera is {}×{}",
            mask.width, mask.height, camera.width, camera.height
        ))
        .into());
    }
    Ok(mask)
}

/// The walkthrough parameters of a job: its quality settings' masks, its display's AQM.
fn walk_params(spec: &JobSpec, display: &DisplayTransform) -> WalkParams {
    let quality = spec.quality.walkthrough();
    WalkParams {
        masks: crate::warp::masks::MaskParams {
            slow_flow_deg_s: quality.slow_flow_deg_s,
            specular_jnd: quality.specular_jnd,
            specular_fraction: quality.specular_fraction,
            specular_min_group_px: quality.specular_min_group_px.max(1),
            specular_pixel_contrast: quality.specular_pixel_contrast,
            split_threshold_pct: quality.split_threshold_pct,
            ..Default::default()
        },
        warp: Default::default(),
        composite: Default::default(),
        aqm: spec.aqm_params(display),
        fps: spec.fps,
        ppd: spec.display.pixels_per_degree(spec.size[0]),
        aqm_median: true,
    }
}

/// An `AssembleInbetween` task's frame `frame` of segment `k0..k1` and the segment's
/// keyframes and specular objects.
struct Inbetween<'a> {
    frame: u32,
    k0: u32,
    k1: u32,
    key_k0: &'a str,
    key_k1: &'a str,
    specular_objects: &'a [u32],
}

/// Two keyframes from the cache with their view-independent parts.
struct Keyframes {
    k0: Frame,
    k1: Frame,
    view_independent: (Frame, Frame),
}

impl Keyframes {
    fn view_independent(&self) -> Option<(&Frame, &Frame)> {
        Some((&self.view_independent.0, &self.view_independent.1))
    }
}

/// A frame's camera and those of the frames before and after it (none at the job's ends).
struct CameraWithNeighbours {
    camera: Camera,
    prev: Option<Camera>,
    next: Option<Camera>,
}

impl CameraWithNeighbours {
    fn neighbours(&self) -> Neighbours<'_> {
        Neighbours {
            camera: &self.camera,
            prev: self.prev.as_ref(),
            next: self.next.as_ref(),
        }
    }
}

/// One walkthrough task with what it runs on: the executor's pool and cache, its job, and
/// the job's walkthrough parameters. One method per task kind.
struct WalkTask<'a> {
    pool: &'a rayon::ThreadPool,
    cache: &'a Cache,
    task: &'a pb::Task,
    cancel: &'a AtomicBool,
    job: Arc<LoadedJob>,
    params: WalkParams,
}

impl WalkTask<'_> {
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// A kernel's error message as this task's (retryable) failure.
    fn kernel(&self, e: String) -> RunError {
        RunError::Kernel(KernelError::task(format!(
            "task {}: {e}",
            self.task.task_id
        )))
    }

    fn camera(&self, frame: u32) -> Result<Camera, KernelError> {
        self.job.ctx.camera_at_frame(frame, &self.job.tracer.scene)
    }

    /// The camera of frame `frame`; none outside the job's frames.
    fn neighbour(&self, frame: i64) -> Result<Option<Camera>, KernelError> {
        if frame < 0 || frame >= self.job.ctx.spec().frames as i64 {
            Ok(None)
        } else {
            self.camera(frame as u32).map(Some)
        }
    }

    fn cameras_around(&self, frame: u32) -> Result<CameraWithNeighbours, KernelError> {
        Ok(CameraWithNeighbours {
            camera: self.camera(frame)?,
            prev: self.neighbour(frame as i64 - 1)?,
            next: self.neighbour(frame as i64 + 1)?,
        })
    }

    fn keyframes(&self, key_k0: &str, key_k1: &str) -> Result<Keyframes, KernelError> {
        let (k0, k1) = (self.cache.get_frame(key_k0)?, self.cache.get_frame(key_k1)?);
        let view_independent = (
            self.cache
                .get_frame(view_independent_key(key_k0).as_str())?,
            self.cache
                .get_frame(view_independent_key(key_k1).as_str())?,
        );
        Ok(Keyframes {
            k0,
            k1,
            view_independent,
        })
    }

    /// `TraceKeyframe`: the keyframe traced in full, stored with its view-independent part.
    fn trace_keyframe(
        &self,
        frame: u32,
        output_key: String,
        view_independent_key: String,
    ) -> Result<TaskOutcome, RunError> {
        let (cache, job) = (self.cache, &self.job);
        let outputs = vec![output_key.clone(), view_independent_key.clone()];
        if cache.contains(&output_key) && cache.contains(&view_independent_key) {
            return Ok(reused(outputs));
        }
        let cam = self.camera(frame)?;
        let (full, view_independent) = self
            .pool
            .install(|| {
                stage::timed(Stage::KeyframeTrace, || {
                    walk::trace_keyframe(
                        job.tracer.renderer(),
                        &cam,
                        &job.ctx.settings,
                        job.ctx.frame_seed(frame),
                    )
                })
            })
            .map_err(|e| self.kernel(e))?;
        if self.cancelled() {
            return Err(RunError::Cancelled);
        }
        // The part first: a keyframe visible in the cache always has it.
        for (key, f) in [
            (&view_independent_key, &view_independent),
            (&output_key, &full),
        ] {
            if !cache.contains(key) {
                cache.put_frame(key, f)?;
            }
        }
        Ok(TaskOutcome {
            outputs,
            pixels_traced: full.pixel_count() as u64,
            ..Default::default()
        })
    }

    /// `EvaluateSegment`: the segment's measures at its middle frame `mid`, stored as the
    /// task's output.
    fn evaluate_segment(
        &self,
        mid: u32,
        key_k0: &str,
        key_k1: &str,
        output_key: String,
    ) -> Result<TaskOutcome, RunError> {
        let cache = self.cache;
        let keys = self.keyframes(key_k0, key_k1)?;
        let cams = self.cameras_around(mid)?;
        let eval = self
            .pool
            .install(|| {
                walk::evaluate_segment(
                    self.job.tracer.renderer(),
                    &keys.k0,
                    &keys.k1,
                    keys.view_independent(),
                    cams.neighbours(),
                    &self.params,
                )
            })
            .map_err(|e| self.kernel(e))?;
        let measures = eval.measures();
        // The measures are the task's output: stored, so that every reported output
        // is a cache entry the coordinator can verify.
        if !cache.contains_blob(&output_key) {
            let json = serde_json::to_vec(&measures)
                .map_err(|e| KernelError::task(format!("encoding the segment's measures: {e}")))?;
            cache.put_blob(&output_key, &json)?;
        }
        Ok(TaskOutcome {
            outputs: vec![output_key],
            pixels_traced: 0,
            measures,
            ..Default::default()
        })
    }

    /// `AssembleInbetween`: the in-between frame from the segment's two keyframes.
    fn assemble_inbetween(
        &self,
        inbetween: &Inbetween<'_>,
        output_key: String,
    ) -> Result<TaskOutcome, RunError> {
        let (cache, job) = (self.cache, &self.job);
        if cache.contains(&output_key) {
            return Ok(reused(vec![output_key]));
        }
        let Inbetween { frame, k0, k1, .. } = *inbetween;
        let keys = self.keyframes(inbetween.key_k0, inbetween.key_k1)?;
        let cams = self.cameras_around(frame)?;
        let (out, stats) = self
            .pool
            .install(|| {
                walk::assemble_inbetween_frame(
                    job.tracer.renderer(),
                    &job.ctx.settings,
                    job.ctx.frame_seed(frame),
                    &keys.k0,
                    &keys.k1,
                    keys.view_independent(),
                    frame - k0,
                    k1 - k0,
                    cams.neighbours(),
                    inbetween.specular_objects,
                    &self.params,
                )
            })
            .map_err(|e| self.kernel(e))?;
        if self.cancelled() {
            return Err(RunError::Cancelled);
        }
        if !cache.contains(&output_key) {
            cache.put_frame(&output_key, &out)?;
        }
        Ok(TaskOutcome {
            outputs: vec![output_key],
            pixels_traced: stats.ray_traced(),
            measures: walk::frame_measures(&stats),
            ..Default::default()
        })
    }

    /// `Antialias`: frame `frame` filtered with its neighbours (`neighbour_keys`, from frame
    /// `first_frame` on).
    fn antialias(
        &self,
        frame: u32,
        first_frame: u32,
        neighbour_keys: &[String],
        output_key: String,
    ) -> Result<TaskOutcome, RunError> {
        let (cache, job) = (self.cache, &self.job);
        if cache.contains(&output_key) {
            return Ok(TaskOutcome {
                outputs: vec![output_key],
                ..Default::default()
            });
        }
        let frames = neighbour_keys
            .iter()
            .map(|k| cache.get_frame(k))
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<&Frame> = frames.iter().collect();
        let k = frame
            .checked_sub(first_frame)
            .map(|k| k as usize)
            .filter(|&k| k < refs.len())
            .ok_or_else(|| {
                RunError::Kernel(KernelError::permanent(format!(
                    "task {}: frame {frame} is not among its {} neighbours from {first_frame}",
                    self.task.task_id,
                    refs.len()
                )))
            })?;
        let out = self
            .pool
            .install(|| {
                stage::timed(Stage::Antialias, || {
                    walk::antialias_frame(
                        job.tracer.renderer(),
                        &job.ctx.settings,
                        job.ctx.frame_seed(frame),
                        &refs,
                        k,
                        &Default::default(),
                    )
                })
            })
            .map_err(|e| self.kernel(e))?
            .ok_or_else(|| self.kernel("antialiasing produced no frame".into()))?;
        if !cache.contains(&output_key) {
            cache.put_frame(&output_key, &out)?;
        }
        Ok(TaskOutcome {
            outputs: vec![output_key],
            ..Default::default()
        })
    }
}

/// The outcome of a task whose outputs were already in the cache (the same content).
fn reused(outputs: Vec<String>) -> TaskOutcome {
    TaskOutcome {
        outputs,
        measures: [("reused_cached_output".to_string(), 1.0)]
            .into_iter()
            .collect(),
        ..Default::default()
    }
}

enum RunError {
    Cancelled,
    Kernel(KernelError),
}

impl From<KernelError> for RunError {
    fn from(e: KernelError) -> Self {
        RunError::Kernel(e)
    }
}

/// Row ranges `[start, end)` of at most `rows` rows covering `0..height`.
fn row_bands(height: u32, rows: u32) -> impl Iterator<Item = (u32, u32)> {
    (0..height.div_ceil(rows)).map(move |b| (b * rows, ((b + 1) * rows).min(height)))
}

/// The pixels of rows `band` that are also in `mask` (all of them without a mask).
fn band_mask(width: u32, height: u32, band: (u32, u32), mask: Option<&PixelMask>) -> PixelMask {
    let mut out = PixelMask::empty(width, height);
    let start = band.0 as usize * width as usize;
    let end = band.1 as usize * width as usize;
    for i in start..end {
        if mask.is_none_or(|m| m.get(i)) {
            out.set(i, true);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_partition_the_rows_and_respect_the_mask() {
        let bands: Vec<_> = row_bands(21, 8).collect();
        assert_eq!(bands, vec![(0, 8), (8, 16), (16, 21)]);
        let mask = PixelMask::from_fn(5, 21, |x, y| (x + y) % 3 == 0);
        let total: usize = bands
            .iter()
            .map(|&b| band_mask(5, 21, b, Some(&mask)).count())
            .sum();
        assert_eq!(total, mask.count());
        let full: usize = bands
            .iter()
            .map(|&b| band_mask(5, 21, b, None).count())
            .sum();
        assert_eq!(full, 5 * 21);
        assert!(row_bands(0, 8).next().is_none());
    }

    fn task(params: &TaskParams) -> pb::Task {
        pb::Task {
            task_id: "t1".into(),
            job_id: "j1".into(),
            kind: pb::TaskKind::Noop as i32,
            attempt: 1,
            lease_id: "l1".into(),
            params_json: serde_json::to_string(params).unwrap(),
            ..Default::default()
        }
    }

    #[test]
    fn noop_completes_and_bad_params_fail_permanently() {
        let dir = tempfile::tempdir().unwrap();
        let exec = Executor::new(1, dir.path(), Default::default()).unwrap();
        let cancel = AtomicBool::new(false);
        match exec.run(&task(&TaskParams::Noop), &cancel) {
            Outcome::Done { output_keys, .. } => assert!(output_keys.is_empty()),
            other => panic!("{other:?}"),
        }
        let mut bad = task(&TaskParams::Noop);
        bad.params_json = "{\"kind\":\"nope\"}".into();
        match exec.run(&bad, &cancel) {
            Outcome::Failed { error, .. } => {
                assert!(error.permanent && !error.worker_fault, "{error:?}");
                assert!(error.message.contains("params_json"));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_unusable_cache_fails_ray_trace_as_a_worker_fault() {
        let dir = tempfile::tempdir().unwrap();
        let not_a_dir = dir.path().join("file");
        std::fs::write(&not_a_dir, b"x").unwrap();
        let exec = Executor::new(1, &not_a_dir, Default::default()).unwrap();
        let params = TaskParams::RayTrace {
            frame: 0,
            mask_key: None,
            base_key: None,
            output_key: "k".into(),
        };
        match exec.run(&task(&params), &AtomicBool::new(false)) {
            Outcome::Failed { error, .. } => {
                assert!(error.worker_fault && !error.permanent, "{error:?}")
            }
            other => panic!("{other:?}"),
        }
        assert!(exec.cache_free_bytes() > 0, "free space is still measured");
    }
}
