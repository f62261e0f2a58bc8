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

use glimpse_common::frame::{Frame, PixelMask};
use glimpse_common::task::{TaskOutcome, TaskParams, view_independent_key};
use glimpse_proto::pb;

use super::kernels::{Cache, JobContext, KernelError, Tracer, load_scene};
use super::sys;
use crate::stage::{self, Stage};

/// Rows traced between two looks at the cancellation flag.
const BAND_ROWS: u32 = 8;
/// Jobs (parsed spec + scene + BVH) kept in memory; older ones are dropped.
const JOBS_KEPT: usize = 2;

/// How a task run ended.
#[derive(Debug)]
pub enum Outcome {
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
pub struct Executor {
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
    pub fn new(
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

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Free bytes on the cache's file system (0 when it cannot be asked). Measured on the
    /// configured path even when the cache is unusable (not a directory, not writable), so
    /// such a worker still leases, fails as a worker fault and is blocklisted.
    pub fn cache_free_bytes(&self) -> u64 {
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
    pub fn run(&self, task: &pb::Task, cancel: &AtomicBool) -> Outcome {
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
    /// diffuse light from.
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
            TaskParams::Dynamic(dynamic) => {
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
                    .run(&self.pool, cache, task, &dynamic, cancel)?
                    .ok_or(RunError::Cancelled)
            }
            TaskParams::RayTrace {
                frame,
                mask_key,
                base_key,
                output_key,
            } => self.ray_trace(
                task,
                frame,
                mask_key.as_deref(),
                base_key.as_deref(),
                &output_key,
                indirect,
                cancel,
            ),
            walk @ (TaskParams::EvaluateSegment { .. }
            | TaskParams::TraceKeyframe { .. }
            | TaskParams::AssembleInbetween { .. }
            | TaskParams::Antialias { .. }) => self.walkthrough_task(task, walk, indirect, cancel),
        }
    }

    /// The walkthrough task kinds (`crate::walkthrough`): evaluate a segment at its middle
    /// frame, assemble an in-between, antialias a finished frame.
    fn walkthrough_task(
        &self,
        task: &pb::Task,
        params: TaskParams,
        indirect: Option<&str>,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        use crate::walkthrough::{self as walk, Neighbours, WalkParams};
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
        let job = self.loaded_job(task, indirect)?;
        let spec = job.ctx.spec();
        let scene = &job.tracer.scene;
        let quality = spec.quality.walkthrough();
        let display = self
            .pool
            .install(|| job.ctx.display(|| Ok(job.tracer.clone())))?;
        let walk_params = WalkParams {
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
            aqm: spec.aqm_params(&display),
            fps: spec.fps,
            ppd: spec.display.pixels_per_degree(spec.size[0]),
            aqm_median: true,
        };
        let camera = |frame: u32| job.ctx.camera_at_frame(frame, scene);
        let neighbour =
            |frame: i64| -> Result<Option<glimpse_common::camera::Camera>, KernelError> {
                if frame < 0 || frame >= spec.frames as i64 {
                    Ok(None)
                } else {
                    camera(frame as u32).map(Some)
                }
            };
        let kernel =
            |e: String| RunError::Kernel(KernelError::task(format!("task {}: {e}", task.task_id)));
        if cancel.load(Ordering::Relaxed) {
            return Err(RunError::Cancelled);
        }
        match params {
            TaskParams::TraceKeyframe {
                frame,
                output_key,
                view_independent_key,
            } => {
                let outputs = vec![output_key.clone(), view_independent_key.clone()];
                if cache.contains(&output_key) && cache.contains(&view_independent_key) {
                    return Ok(TaskOutcome {
                        outputs,
                        measures: [("reused_cached_output".to_string(), 1.0)]
                            .into_iter()
                            .collect(),
                        ..Default::default()
                    });
                }
                let cam = camera(frame)?;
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
                    .map_err(kernel)?;
                if cancel.load(Ordering::Relaxed) {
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
            TaskParams::EvaluateSegment {
                mid,
                key_k0,
                key_k1,
                output_key,
                ..
            } => {
                let (k0, k1) = (cache.get_frame(&key_k0)?, cache.get_frame(&key_k1)?);
                let vi = (
                    cache.get_frame(&view_independent_key(&key_k0))?,
                    cache.get_frame(&view_independent_key(&key_k1))?,
                );
                let (cam, prev, next) = (
                    camera(mid)?,
                    neighbour(mid as i64 - 1)?,
                    neighbour(mid as i64 + 1)?,
                );
                let cams = Neighbours {
                    camera: &cam,
                    prev: prev.as_ref(),
                    next: next.as_ref(),
                };
                let eval = self
                    .pool
                    .install(|| {
                        walk::evaluate_segment(
                            job.tracer.renderer(),
                            &k0,
                            &k1,
                            Some((&vi.0, &vi.1)),
                            cams,
                            &walk_params,
                        )
                    })
                    .map_err(kernel)?;
                let measures = eval.measures();
                // The measures are the task's output: stored, so that every reported output
                // is a cache entry the coordinator can verify.
                if !cache.contains_blob(&output_key) {
                    let json = serde_json::to_vec(&measures).map_err(|e| {
                        KernelError::task(format!("encoding the segment's measures: {e}"))
                    })?;
                    cache.put_blob(&output_key, &json)?;
                }
                Ok(TaskOutcome {
                    outputs: vec![output_key],
                    pixels_traced: 0,
                    measures,
                    ..Default::default()
                })
            }
            TaskParams::AssembleInbetween {
                frame,
                k0,
                k1,
                key_k0,
                key_k1,
                specular_objects,
                output_key,
            } => {
                if cache.contains(&output_key) {
                    return Ok(TaskOutcome {
                        outputs: vec![output_key],
                        measures: [("reused_cached_output".to_string(), 1.0)]
                            .into_iter()
                            .collect(),
                        ..Default::default()
                    });
                }
                let (f0, f1) = (cache.get_frame(&key_k0)?, cache.get_frame(&key_k1)?);
                let vi = (
                    cache.get_frame(&view_independent_key(&key_k0))?,
                    cache.get_frame(&view_independent_key(&key_k1))?,
                );
                let (cam, prev, next) = (
                    camera(frame)?,
                    neighbour(frame as i64 - 1)?,
                    neighbour(frame as i64 + 1)?,
                );
                let cams = Neighbours {
                    camera: &cam,
                    prev: prev.as_ref(),
                    next: next.as_ref(),
                };
                let (out, stats) = self
                    .pool
                    .install(|| {
                        walk::assemble_inbetween_frame(
                            job.tracer.renderer(),
                            &job.ctx.settings,
                            job.ctx.frame_seed(frame),
                            &f0,
                            &f1,
                            Some((&vi.0, &vi.1)),
                            frame - k0,
                            k1 - k0,
                            cams,
                            &specular_objects,
                            &walk_params,
                        )
                    })
                    .map_err(kernel)?;
                if cancel.load(Ordering::Relaxed) {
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
            TaskParams::Antialias {
                frame,
                first_frame,
                neighbour_keys,
                output_key,
                ..
            } => {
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
                let k = frame.checked_sub(first_frame).map(|k| k as usize).filter(|&k| k < refs.len()).ok_or_else(|| {
                    RunError::Kernel(KernelError::permanent(format!(
                        "task {}: frame {frame} is not among its {} neighbours from {first_frame}",
                        task.task_id,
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
                    .map_err(kernel)?
                    .ok_or_else(|| kernel("antialiasing produced no frame".into()))?;
                if !cache.contains(&output_key) {
                    cache.put_frame(&output_key, &out)?;
                }
                Ok(TaskOutcome {
                    outputs: vec![output_key],
                    ..Default::default()
                })
            }
            _ => unreachable!("only walkthrough tasks reach walkthrough_task"),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn ray_trace(
        &self,
        task: &pb::Task,
        frame_index: u32,
        mask_key: Option<&str>,
        base_key: Option<&str>,
        output_key: &str,
        indirect: Option<&str>,
        cancel: &AtomicBool,
    ) -> Result<TaskOutcome, RunError> {
        let cache = self.cache.as_ref().map_err(|e| e.clone())?;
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
        let camera = job.ctx.camera_at_frame(frame_index, &job.tracer.scene)?;
        let mut frame = match base_key {
            Some(key) => {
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
                base
            }
            None => Frame::new(camera),
        };
        let mask = match mask_key {
            Some(key) => {
                let mask = cache.get_mask(key)?;
                if mask.width != camera.width || mask.height != camera.height {
                    return Err(KernelError::permanent(format!(
                        "mask {key} is {}×{}, the camera is {}×{}",
                        mask.width, mask.height, camera.width, camera.height
                    ))
                    .into());
                }
                Some(mask)
            }
            None => None,
        };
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
            let band_mask = band_mask(camera.width, camera.height, band, mask.as_ref());
            pixels_traced += band_mask.count() as u64;
            rays += self.pool.install(|| {
                stage::timed(trace_stage, || {
                    job.tracer.render_masked(
                        &camera,
                        &job.ctx.settings,
                        seed,
                        &band_mask,
                        &mut frame,
                    )
                })
            })?;
        }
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
        if let Some(key) = indirect {
            let cache = self.cache.as_ref().map_err(|e| e.clone())?;
            let (scene, light) = self.dynamic.indirect_light(&self.pool, cache, task, key)?;
            let tracer = Arc::new(
                self.pool
                    .install(|| Tracer::new(scene))?
                    .with_indirect(light),
            );
            tracing::info!(job = %task.job_id, solution = %key, "scene ready with photon indirect light");
            let job = Arc::new(LoadedJob {
                job_id: task.job_id.clone(),
                indirect: Some(key.to_string()),
                ctx,
                tracer,
            });
            let mut jobs = self.jobs.lock().expect("job cache lock");
            jobs.push(job.clone());
            while jobs.len() > JOBS_KEPT {
                jobs.remove(0);
            }
            return Ok(job);
        }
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
        let job = Arc::new(LoadedJob {
            job_id: task.job_id.clone(),
            indirect: None,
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
