//! The one place where the worker daemon touches the compute kernels and the shared cache:
//! job spec parsing, scene loading, the ray tracer and the EXR frame cache. Everything else
//! in the daemon deals only in these adapter types, so a kernel's API change is absorbed here.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use glimpse_common::camera::Camera;
use glimpse_common::display::{DisplayTransform, ExposureSpec};
use glimpse_common::frame::{Frame, PixelMask};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::{LoadOptions, Scene};
use glimpse_proto::pb;

/// A kernel failure, classified for the coordinator.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelError {
    pub(crate) message: String,
    /// The worker's storage is at fault (disk full, unwritable cache), not the task.
    pub(super) worker_fault: bool,
    /// Retrying cannot help (the job's input is invalid).
    pub(super) permanent: bool,
}

impl KernelError {
    pub(crate) fn task(message: impl Into<String>) -> Self {
        KernelError {
            message: message.into(),
            worker_fault: false,
            permanent: false,
        }
    }
    pub(super) fn permanent(message: impl Into<String>) -> Self {
        KernelError {
            message: message.into(),
            worker_fault: false,
            permanent: true,
        }
    }
    pub(crate) fn worker(message: impl Into<String>) -> Self {
        KernelError {
            message: message.into(),
            worker_fault: true,
            permanent: false,
        }
    }
}

impl std::fmt::Display for KernelError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

fn common_error(err: glimpse_common::Error, worker_fault_on_io: bool) -> KernelError {
    use glimpse_common::Error as E;
    match &err {
        E::Io { cause, .. }
            if worker_fault_on_io || err.is_disk_full() || super::sys::is_storage_fault(cause) =>
        {
            KernelError::worker(err.to_string())
        }
        E::Io { .. } => KernelError::task(err.to_string()),
        E::Scene { .. } | E::JobField { .. } | E::JobSyntax { .. } | E::Invalid { .. } => {
            KernelError::permanent(err.to_string())
        }
        E::Frame { .. } => KernelError::task(err.to_string()),
    }
}

/// A parsed job: what a ray-trace task needs from the job file.
pub(super) struct JobContext {
    pub(super) scene_path: PathBuf,
    pub(crate) load_options: LoadOptions,
    pub(crate) settings: RenderSettings,
    pub(crate) seed: u64,
    spec: JobSpecImpl,
    /// The job's display transform, once known (`JobContext::display`).
    display: OnceLock<DisplayTransform>,
}

impl JobContext {
    pub(crate) fn parse(job_toml: &str, base_dir: &Path) -> Result<JobContext, KernelError> {
        let spec = JobSpecImpl::parse(job_toml, base_dir).map_err(|e| common_error(e, false))?;
        Ok(JobContext {
            scene_path: spec.scene_path(),
            load_options: spec.load_options(),
            settings: spec.render_settings(),
            seed: spec.seed(),
            spec,
            display: OnceLock::new(),
        })
    }

    /// The context of a leased task: its job, with the display exposure the coordinator
    /// resolved at submission and journalled (when the task carries it, as every task of a
    /// job submitted since does).
    pub(super) fn for_task(task: &pb::Task) -> Result<JobContext, KernelError> {
        let ctx = Self::parse(&task.job_toml, Path::new(&task.base_dir))?;
        if let Some(exposure) = task.display_exposure.filter(|e| e.is_finite() && *e > 0.0) {
            let _ = ctx.display.set(ctx.spec().display.transform(exposure));
        }
        Ok(ctx)
    }

    /// The job's one display transform (docs/display.md): `[display]`'s fixed exposure, or
    /// the `auto` exposure of the probe render of frame 0 through `first_frame()` (the
    /// tracer of the scene as it is at frame 0; only called when the exposure is `auto` and
    /// not yet known: a task journalled before the coordinator resolved it). The probe is
    /// deterministic, by the same rule as the coordinator's.
    pub(crate) fn display(
        &self,
        first_frame: impl FnOnce() -> Result<Arc<Tracer>, KernelError>,
    ) -> Result<DisplayTransform, KernelError> {
        if let Some(d) = self.display.get() {
            return Ok(*d);
        }
        let spec = self.spec();
        let exposure = match spec.display.fixed_exposure() {
            Some(e) => e,
            None => {
                debug_assert_eq!(spec.display.exposure, ExposureSpec::Auto);
                let tracer = first_frame()?;
                let camera = self.camera_at_frame(0, &tracer.scene)?;
                let auto = crate::render::exposure::probe_exposure(
                    tracer.renderer(),
                    &camera,
                    &self.settings,
                )
                .map_err(|e| common_error(e, false))?;
                if let Some(warning) = &auto.warning {
                    tracing::warn!(exposure = auto.exposure, %warning, "auto exposure fell back");
                }
                auto.exposure
            }
        };
        let display = spec.display.transform(exposure);
        Ok(*self.display.get_or_init(|| display))
    }

    /// The seed of one frame's samples: a function of the job seed and the frame only, so a
    /// frame is the same whichever worker traces it.
    pub(crate) fn frame_seed(&self, frame: u32) -> u64 {
        glimpse_common::rng::derive_seed(&[self.seed, frame as u64])
    }

    /// The whole parsed job (quality, display, frame rate) for tasks beyond ray tracing.
    pub(crate) fn spec(&self) -> &glimpse_common::job::JobSpec {
        &self.spec.0
    }

    pub(crate) fn camera_at_frame(&self, frame: u32, scene: &Scene) -> Result<Camera, KernelError> {
        self.spec
            .camera_at_frame(frame, scene)
            .map_err(|e| common_error(e, false))
    }
}

pub(super) fn load_scene(path: &Path, options: &LoadOptions) -> Result<Scene, KernelError> {
    glimpse_common::scene::load(path, options).map_err(|e| common_error(e, false))
}

/// The job's scene with its animation and `[[motion]]` keys (dynamic mode;
/// `JobSpec::load_animated_scene`).
pub(crate) fn load_animated_scene(
    spec: &glimpse_common::job::JobSpec,
) -> Result<(Scene, glimpse_common::animation::SceneAnimation), KernelError> {
    spec.load_animated_scene()
        .map_err(|e| common_error(e, false))
}

/// A scene with its acceleration structure built, ready to trace.
pub(crate) struct Tracer {
    pub(crate) scene: Arc<Scene>,
    renderer: RendererImpl,
}

impl Tracer {
    /// The ray tracer itself, for kernels that combine it with others (walkthrough tasks).
    pub(crate) fn renderer(&self) -> &crate::render::Renderer {
        &self.renderer.0
    }

    /// Builds the BVH; runs on the calling rayon pool.
    pub(crate) fn new(scene: Arc<Scene>) -> Result<Tracer, KernelError> {
        Ok(Tracer {
            renderer: RendererImpl::new(scene.clone()).map_err(|e| common_error(e, false))?,
            scene,
        })
    }

    /// The same tracer with an indirect-diffuse provider installed (a photon mesh solution).
    pub(crate) fn with_indirect(self, indirect: Arc<dyn crate::render::IndirectDiffuse>) -> Tracer {
        Tracer {
            renderer: RendererImpl(self.renderer.0.with_indirect(indirect)),
            scene: self.scene,
        }
    }

    /// Trace the pixels of `mask` into `frame`, leaving the others untouched; returns the
    /// rays cast. Each pixel depends only on (seed, pixel), so tracing a frame in parts gives
    /// exactly the frame traced at once.
    pub(crate) fn render_masked(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        frame: &mut Frame,
    ) -> Result<u64, KernelError> {
        self.renderer
            .render_masked(camera, settings, seed, mask, frame)
            .map_err(|e| common_error(e, false))
    }
}

/// The shared EXR frame cache as the worker uses it.
pub struct Cache {
    inner: CacheImpl,
    /// Frames recently read, decoded, newest last. Most reads repeat: every in-between of a
    /// segment reads its two keyframes, every antialiased frame its four neighbours. Keys are
    /// content addresses, so an entry never goes stale; only frames as read from the files are
    /// kept (never the in-memory frame a task wrote), so a hit is exactly what a read gives.
    recent: Mutex<VecDeque<(String, Arc<Frame>)>>,
}

/// Decoded frames kept by [`Cache`], and the bytes they may hold (a 640×360 frame: ~5 MB).
const RECENT_FRAMES: usize = 16;
const RECENT_FRAME_BYTES: usize = 256 << 20;

fn frame_bytes(frame: &Frame) -> usize {
    frame.pixel_count() * (std::mem::size_of::<[f32; 3]>() + 4 + 4 + 1)
}

impl Cache {
    pub fn open(dir: &Path) -> Result<Cache, KernelError> {
        Ok(Cache {
            inner: CacheImpl::open(dir).map_err(|e| common_error(e, true))?,
            recent: Mutex::new(VecDeque::new()),
        })
    }

    pub(crate) fn contains(&self, key: &str) -> bool {
        self.inner.contains(key)
    }

    /// Write atomically; storage failures are the worker's fault.
    pub(super) fn put_frame(&self, key: &str, frame: &Frame) -> Result<(), KernelError> {
        self.inner
            .put_frame(key, frame)
            .map_err(|e| common_error(e, true))
    }

    pub fn get_frame(&self, key: &str) -> Result<Frame, KernelError> {
        {
            let mut recent = self.recent.lock().expect("recent frames lock");
            if let Some(pos) = recent.iter().position(|(k, _)| k == key) {
                let hit = recent.remove(pos).expect("position is in range");
                let frame = Frame::clone(&hit.1);
                recent.push_back(hit);
                return Ok(frame);
            }
        }
        let frame = self
            .inner
            .get_frame(key)
            .map_err(|e| common_error(e, false))?;
        let mut recent = self.recent.lock().expect("recent frames lock");
        if !recent.iter().any(|(k, _)| k == key) {
            recent.push_back((key.to_string(), Arc::new(frame.clone())));
        }
        let mut bytes: usize = recent.iter().map(|(_, f)| frame_bytes(f)).sum();
        while recent.len() > RECENT_FRAMES || (bytes > RECENT_FRAME_BYTES && recent.len() > 1) {
            if let Some((_, old)) = recent.pop_front() {
                bytes -= frame_bytes(&old);
            }
        }
        Ok(frame)
    }

    pub(super) fn get_mask(&self, key: &str) -> Result<PixelMask, KernelError> {
        self.inner.get_mask(key).map_err(|e| common_error(e, false))
    }

    /// Is there a blob (photon records, …) under `key`?
    pub(super) fn contains_blob(&self, key: &str) -> bool {
        cache_key(key).is_ok_and(|k| self.inner.0.contains_blob(&k))
    }

    /// Write a blob atomically; storage failures are the worker's fault.
    pub(super) fn put_blob(&self, key: &str, data: &[u8]) -> Result<(), KernelError> {
        cache_key(key)
            .and_then(|k| self.inner.0.put_blob(&k, data))
            .map_err(|e| common_error(e, true))
    }

    /// The blob under `key`; a missing one fails the task (retryable: its producer may be
    /// rerun).
    pub(super) fn get_blob(&self, key: &str) -> Result<Vec<u8>, KernelError> {
        let k = cache_key(key).map_err(|e| common_error(e, false))?;
        self.inner
            .0
            .get_blob(&k)
            .map_err(|e| common_error(e, false))?
            .ok_or_else(|| KernelError::task(format!("no blob under key {key} in the cache")))
    }

    pub(super) fn free_bytes(&self) -> Result<u64, KernelError> {
        self.inner.0.free_bytes().map_err(|e| common_error(e, true))
    }
}

// ---------------------------------------------------------------------------------------------
// Bindings to the kernels.
// ---------------------------------------------------------------------------------------------

type JobSpecImpl = JobSpecBinding;

/// `glimpse_common::job::JobSpec`, with a job path made from the task's base directory.
struct JobSpecBinding(glimpse_common::job::JobSpec);

impl JobSpecBinding {
    fn parse(job_toml: &str, base_dir: &Path) -> glimpse_common::Result<JobSpecBinding> {
        // The spec resolves a relative scene against its file's directory.
        let job_path = base_dir.join("job.toml");
        glimpse_common::job::JobSpec::parse(job_toml, &job_path).map(JobSpecBinding)
    }
    fn scene_path(&self) -> PathBuf {
        self.0.scene.clone()
    }
    fn load_options(&self) -> LoadOptions {
        self.0.load_options()
    }
    fn render_settings(&self) -> RenderSettings {
        self.0.render.clone()
    }
    fn seed(&self) -> u64 {
        self.0.seed
    }
    fn camera_at_frame(&self, frame: u32, scene: &Scene) -> glimpse_common::Result<Camera> {
        self.0.camera_at_frame(scene, frame)
    }
}

/// `glimpse_worker::render::Renderer`.
struct RendererImpl(crate::render::Renderer);

impl RendererImpl {
    fn new(scene: Arc<Scene>) -> glimpse_common::Result<RendererImpl> {
        crate::render::Renderer::new(scene).map(RendererImpl)
    }
    fn render_masked(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        frame: &mut Frame,
    ) -> glimpse_common::Result<u64> {
        self.0
            .render_masked(camera, settings, seed, mask, frame)
            .map(|stats| stats.rays.total())
    }
}

/// `glimpse_common::cache::FrameCache` with keys as the task messages carry them.
struct CacheImpl(glimpse_common::cache::FrameCache);

fn cache_key(key: &str) -> glimpse_common::Result<glimpse_common::cache::CacheKey> {
    glimpse_common::cache::CacheKey::parse(key)
}

impl CacheImpl {
    fn open(dir: &Path) -> glimpse_common::Result<CacheImpl> {
        let cache = glimpse_common::cache::FrameCache::open(dir)?;
        // Fail now, not at the first task, when the directory is not writable.
        let probe = dir.join(format!(".glimpse-worker-probe-{}", std::process::id()));
        std::fs::write(&probe, b"").map_err(|e| glimpse_common::Error::io(&probe, e))?;
        let _ = std::fs::remove_file(&probe);
        Ok(CacheImpl(cache))
    }
    fn contains(&self, key: &str) -> bool {
        cache_key(key).is_ok_and(|k| self.0.contains(&k))
    }
    fn put_frame(&self, key: &str, frame: &Frame) -> glimpse_common::Result<()> {
        self.0.put_frame(&cache_key(key)?, frame)
    }
    fn get_frame(&self, key: &str) -> glimpse_common::Result<Frame> {
        self.0.get_frame(&cache_key(key)?)?.ok_or_else(|| {
            glimpse_common::Error::invalid("cache", format!("no frame under key {key}"))
        })
    }
    fn get_mask(&self, key: &str) -> glimpse_common::Result<PixelMask> {
        self.0.get_json(&cache_key(key)?)?.ok_or_else(|| {
            glimpse_common::Error::invalid("cache", format!("no pixel mask under key {key}"))
        })
    }
}

/// Write a frame as an EXR file (for `glimpse run`'s exported frames).
pub fn write_exr(path: &Path, frame: &Frame) -> Result<(), KernelError> {
    glimpse_common::frame_io::write_exr(path, frame).map_err(|e| common_error(e, true))
}

#[cfg(test)]
mod tests {
    use glam::DVec3;
    use glimpse_common::cache::{CacheKey, FrameCache};

    use super::*;

    fn frame(shade: f32) -> Frame {
        let camera = Camera::look_at(DVec3::Z, DVec3::ZERO, DVec3::Y, 40.0, 8, 4).unwrap();
        let mut f = Frame::new(camera);
        for (i, px) in f.radiance.iter_mut().enumerate() {
            *px = [shade, i as f32, 0.5];
        }
        f
    }

    #[test]
    fn a_task_carrying_the_journalled_exposure_is_shown_with_it_without_a_probe() {
        let task = pb::Task {
            job_toml: "scene = \"/nowhere/scene.gltf\"\nmode = \"full\"\nframes = 1\n".into(),
            base_dir: "/nowhere".into(),
            display_exposure: Some(7.25),
            ..Default::default()
        };
        let ctx = JobContext::for_task(&task).unwrap();
        let shown = ctx
            .display(|| Err(KernelError::task("the probe must not run")))
            .unwrap();
        assert_eq!(shown.exposure, 7.25);
        // Without it (a job journalled before the field existed) the worker probes.
        let old = pb::Task {
            display_exposure: None,
            ..task
        };
        let err = JobContext::for_task(&old)
            .unwrap()
            .display(|| Err(KernelError::task("the probe ran")))
            .unwrap_err();
        assert_eq!(err.message, "the probe ran");
    }

    #[test]
    fn repeated_reads_are_served_from_memory_until_evicted() {
        let dir = tempfile::tempdir().unwrap();
        let cache = Cache::open(dir.path()).unwrap();
        let key = |i: u32| CacheKey::derive("frame", &[&i.to_le_bytes()]).to_string();
        let file = |k: &str| {
            FrameCache::open(dir.path())
                .unwrap()
                .path_of(&cache_key(k).unwrap())
        };
        let first = frame(1.0);
        cache.put_frame(&key(0), &first).unwrap();
        let read = cache.get_frame(&key(0)).unwrap();
        assert_eq!(read.radiance, first.radiance);
        // The file is gone, the decoded frame is still there, and equal to what was read.
        std::fs::remove_file(file(&key(0))).unwrap();
        assert_eq!(cache.get_frame(&key(0)).unwrap(), read);
        // Enough other frames read push it out: the next read goes to the (now empty) file.
        for i in 1..=RECENT_FRAMES as u32 {
            cache.put_frame(&key(i), &frame(i as f32)).unwrap();
            assert_eq!(cache.get_frame(&key(i)).unwrap().radiance[0][0], i as f32);
        }
        assert!(cache.get_frame(&key(0)).is_err());
        // A frame only written, never read, is not kept: what a task wrote is read back.
        let written = key(100);
        cache.put_frame(&written, &frame(7.0)).unwrap();
        std::fs::remove_file(file(&written)).unwrap();
        assert!(cache.get_frame(&written).is_err());
    }
}
