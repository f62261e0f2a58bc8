//! The ray tracer: renders [`Frame`]s of a [`Scene`] on an obvhs BVH, whole or only the pixels
//! of a [`PixelMask`].
//!
//! * `accel` — the BVH (CWBVH by default) with closest-hit and occlusion queries.
//! * `camera` — camera rays and the ray-distance → view-depth factor.
//! * `sampling` — per-pixel random streams, stratified pixel and light samples.
//! * `surface` — the surface interaction at a hit.
//! * [`material`] — Lambert + GGX lobes, mirror, smooth dielectric.
//! * `light` — area lights (emissive triangles) and punctual lights.
//! * `integrator` — direct lighting, specular recursion, the [`IndirectDiffuse`] hook.
//! * [`scenes`] — scenes built in code for tests and the benchmark.
//! * [`bench`](mod@bench) — throughput against bare obvhs traversal (`glimpse bench raytrace`).
//!
//! A [`Renderer`] is built once per scene (the BVH build is the expensive part) and shared by
//! all threads. Every pixel draws its random numbers from a stream seeded by (seed, pixel
//! index) only, so a frame is bit-identical whatever the thread count, and tracing a mask and
//! then its complement gives exactly the full frame. Per pixel the frame receives the
//! supersampled radiance plus the item buffer (view depth, object id, material class) of the
//! pixel-centre primary ray.
//!
//! Split radiance (walkthroughs, docs/render-spec.md B7): `Renderer::render_split` also returns
//! each pixel's view-independent part (emission and diffuse light at the first hit, which 3D
//! warping moves correctly), and `Renderer::render_masked_view_dependent` traces only the
//! rest (`Lobes::ViewDependent`: glossy lobe, mirror and glass paths, same pixel seeds, for a
//! fraction of the first hit's shadow rays). `Renderer::reflection_depth` gives the depth
//! of what glossy and mirror pixels reflect, by which in-betweens warp the view-dependent part.

pub(crate) mod accel;
pub mod bench;
pub(crate) mod camera;
pub mod environment;
pub mod exposure;
pub(crate) mod integrator;
pub(crate) mod light;
pub mod material;
pub(crate) mod sampling;
pub mod scenes;
pub mod sheen;
pub(crate) mod surface;
pub(crate) mod texture;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use glam::{Vec2, Vec3};
use glimpse_common::camera::Camera;
use glimpse_common::frame::{BACKGROUND_ID, Frame, MaterialClass, PixelMask};
use glimpse_common::render_settings::{Environment, RenderSettings};
use glimpse_common::scene::{Material, Scene};
use glimpse_common::{Error, Result};
use rayon::prelude::*;

pub(crate) use accel::Accel;
pub use accel::AccelKind;
pub use integrator::IndirectDiffuse;
pub(crate) use integrator::{Lobes, RayCounts};
pub use surface::SurfaceHit;

use accel::{Bvh2Accel, CwBvhAccel, SceneTriangles};
use camera::CameraRays;
use environment::EnvironmentLight;
use integrator::{PathContext, Tracer, sanitize_radiance};
use light::{LightSet, MAX_LIGHT_GROUPS};
use material::ShadingMaterial;
use sampling::{Sampler, pixel_offsets};

/// Largest supported samples per pixel.
const MAX_SPP: u32 = 65_536;
/// Largest supported shadow samples per area light.
const MAX_LIGHT_SAMPLES: u32 = 4_096;
/// Largest supported specular depth.
const MAX_SPECULAR_DEPTH: u32 = 64;

/// Pixels per parallel work item.
const CHUNK: usize = 64;

/// What one pixel contributes to a frame.
#[derive(Clone, Copy, Debug)]
struct PixelOutput {
    radiance: [f32; 3],
    /// The view-independent part of `radiance` (docs/render-spec.md B7 split; `Lobes::All` only).
    view_independent: [f32; 3],
    depth: f32,
    object_id: u32,
    class: MaterialClass,
}

/// Counts of one render call.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderStats {
    pub pixels: u64,
    pub rays: RayCounts,
}

/// A scene ready to ray trace.
pub struct Renderer {
    scene: Arc<Scene>,
    accel: Box<dyn Accel>,
    materials: Vec<ShadingMaterial>,
    material_of_mesh: Vec<u32>,
    lights: LightSet,
    indirect: Option<Arc<dyn IndirectDiffuse>>,
    scene_epsilon: f32,
    mips: Vec<texture::MipChain>,
    /// The scene's environment image, ready to sample ([`Scene::environment`]).
    environment: Option<environment::EnvironmentMap>,
    build_time: Duration,
    pixels: AtomicU64,
    primary: AtomicU64,
    shadow: AtomicU64,
    secondary: AtomicU64,
    /// The last few cameras' [`Renderer::reflection_depth`] (an in-between warps the layers
    /// of the same two keyframes as its segment's other in-betweens).
    reflection_depths: Mutex<Vec<(Camera, Arc<Vec<f32>>)>>,
}

/// Cameras whose reflection depths a renderer keeps.
const REFLECTION_DEPTHS_KEPT: usize = 8;

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("triangles", &self.accel.triangle_count())
            .field("area_light_groups", &self.lights.area_groups.len())
            .field("punctual_lights", &self.lights.punctual.len())
            .field("indirect", &self.indirect.is_some())
            .finish()
    }
}

impl Renderer {
    /// Build the BVH (CWBVH) and light tables. Fails on a scene without usable triangles.
    pub fn new(scene: Arc<Scene>) -> Result<Renderer> {
        Renderer::with_accel(scene, AccelKind::CwBvh)
    }

    /// As [`Renderer::new`], with a chosen BVH layout.
    pub fn with_accel(scene: Arc<Scene>, kind: AccelKind) -> Result<Renderer> {
        let triangles = SceneTriangles::collect(&scene);
        if triangles.triangles.is_empty() {
            return Err(Error::invalid(
                "scene",
                "the scene has no renderable triangles (empty, or all degenerate or non-finite)",
            ));
        }
        let start = std::time::Instant::now();
        let accel: Box<dyn Accel> = match kind {
            AccelKind::CwBvh => Box::new(CwBvhAccel::build(&triangles)),
            AccelKind::Bvh2 => Box::new(Bvh2Accel::build(&triangles)),
        };
        let build_time = start.elapsed();
        let mut materials: Vec<ShadingMaterial> = scene
            .materials
            .iter()
            .map(|m| ShadingMaterial::new(m, &scene.textures))
            .collect();
        let fallback = materials.len() as u32;
        materials.push(ShadingMaterial::new(&Material::default(), &scene.textures));
        let material_of_mesh: Vec<u32> = scene
            .meshes
            .iter()
            .map(|m| {
                if (m.material as usize) < scene.materials.len() {
                    m.material
                } else {
                    fallback
                }
            })
            .collect();
        let mips: Vec<texture::MipChain> = scene
            .textures
            .par_iter()
            .map(texture::MipChain::build)
            .collect();
        if !mips.is_empty() {
            let bytes: usize = mips.iter().map(texture::MipChain::texel_bytes).sum();
            tracing::debug!(
                textures = mips.len(),
                mib = bytes as f64 / (1 << 20) as f64,
                "texture pyramids built"
            );
        }
        let lights = LightSet::new(&scene, &materials, &material_of_mesh, &mips);
        let diagonal = scene
            .bounds()
            .map(|b| (b.max - b.min).length())
            .filter(|d| d.is_finite())
            .unwrap_or(1.0);
        let environment = scene
            .environment
            .as_ref()
            .map(environment::EnvironmentMap::new);
        Ok(Renderer {
            mips,
            environment,
            scene,
            accel,
            materials,
            material_of_mesh,
            lights,
            indirect: None,
            scene_epsilon: (1e-5 * diagonal).max(1e-7),
            build_time,
            pixels: AtomicU64::new(0),
            primary: AtomicU64::new(0),
            shadow: AtomicU64::new(0),
            secondary: AtomicU64::new(0),
            reflection_depths: Mutex::new(Vec::new()),
        })
    }

    /// Wall time of the BVH build.
    pub fn build_time(&self) -> Duration {
        self.build_time
    }

    /// Add an indirect-diffuse provider (the photon tracer's lighting mesh).
    pub fn with_indirect(mut self, indirect: Arc<dyn IndirectDiffuse>) -> Renderer {
        self.indirect = Some(indirect);
        self
    }

    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    /// The acceleration structure (for benchmarks and other kernels that trace rays).
    pub(crate) fn accel(&self) -> &dyn Accel {
        self.accel.as_ref()
    }

    pub(crate) fn triangle_count(&self) -> usize {
        self.accel.triangle_count()
    }

    /// Ray-origin offset for secondary rays leaving `p` (scene-scaled plus f32 precision).
    pub(crate) fn ray_epsilon(&self, p: Vec3) -> f32 {
        self.scene_epsilon + p.abs().max_element() * 1e-6
    }

    /// Rays and pixels traced by this renderer so far, over all calls.
    pub(crate) fn counters(&self) -> RenderStats {
        RenderStats {
            pixels: self.pixels.load(Ordering::Relaxed),
            rays: RayCounts {
                primary: self.primary.load(Ordering::Relaxed),
                shadow: self.shadow.load(Ordering::Relaxed),
                secondary: self.secondary.load(Ordering::Relaxed),
            },
        }
    }

    /// Render a whole frame.
    pub fn render(&self, camera: &Camera, settings: &RenderSettings, seed: u64) -> Result<Frame> {
        camera.validate()?;
        let mut frame = Frame::new(*camera);
        let mask = PixelMask::full(camera.width, camera.height);
        self.render_masked(camera, settings, seed, &mask, &mut frame)?;
        Ok(frame)
    }

    /// Trace only the pixels in `mask` and write them into `frame`; every other pixel of
    /// `frame` is left untouched. Cost is proportional to the number of pixels in the mask.
    pub fn render_masked(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        frame: &mut Frame,
    ) -> Result<RenderStats> {
        self.render_masked_with_progress(camera, settings, seed, mask, frame, &|_| {})
    }

    /// As [`Renderer::render_masked`], calling `progress(n)` as each batch of `n` pixels is done
    /// (from worker threads).
    pub fn render_masked_with_progress(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        frame: &mut Frame,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<RenderStats> {
        self.render_lobes(
            camera,
            settings,
            seed,
            mask,
            Lobes::All,
            frame,
            None,
            progress,
        )
    }

    /// A whole frame and its view-independent part (docs/render-spec.md B7 split radiance): the
    /// second frame has the same depth, ids and classes, and as radiance only what the first
    /// hit of each camera sample emits and reflects diffusely (direct and indirect) — the part
    /// that 3D warping moves correctly. The first frame is bit-identical to [`Renderer::render`].
    pub(crate) fn render_split(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
    ) -> Result<(Frame, Frame)> {
        camera.validate()?;
        let mut frame = Frame::new(*camera);
        let mut view_independent = Frame::new(*camera);
        let mask = PixelMask::full(camera.width, camera.height);
        self.render_lobes(
            camera,
            settings,
            seed,
            &mask,
            Lobes::All,
            &mut frame,
            Some(&mut view_independent.radiance),
            &|_| {},
        )?;
        view_independent.depth.clone_from(&frame.depth);
        view_independent.object_id.clone_from(&frame.object_id);
        view_independent
            .material_class
            .clone_from(&frame.material_class);
        Ok((frame, view_independent))
    }

    /// As [`Renderer::render_masked`], writing only the view-dependent part of each masked
    /// pixel ([`Lobes::ViewDependent`]): added to a warped view-independent part it gives the
    /// pixel, for a fraction of its shadow rays. Same pixel seeds as a full render, so the
    /// glossy, mirror and glass paths are the full render's, sample for sample.
    pub(crate) fn render_masked_view_dependent(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        frame: &mut Frame,
    ) -> Result<RenderStats> {
        self.render_lobes(
            camera,
            settings,
            seed,
            mask,
            Lobes::ViewDependent,
            frame,
            None,
            &|_| {},
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn render_lobes(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        mask: &PixelMask,
        lobes: Lobes,
        frame: &mut Frame,
        mut view_independent: Option<&mut Vec<[f32; 3]>>,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<RenderStats> {
        camera.validate()?;
        self.validate(settings)?;
        let (w, h) = (camera.width, camera.height);
        if mask.width != w || mask.height != h {
            return Err(Error::invalid(
                "mask",
                format!(
                    "mask is {}×{} but the camera is {w}×{h}",
                    mask.width, mask.height
                ),
            ));
        }
        let n = w as usize * h as usize;
        if frame.width() != w
            || frame.height() != h
            || frame.radiance.len() != n
            || frame.depth.len() != n
            || frame.object_id.len() != n
            || frame.material_class.len() != n
        {
            return Err(Error::invalid(
                "frame",
                format!(
                    "frame is {}×{} but the camera is {w}×{h}",
                    frame.width(),
                    frame.height()
                ),
            ));
        }
        let indices: Vec<usize> = mask.indices().collect();
        let rays = CameraRays::new(camera);
        let tracer = self.tracer(settings);
        let results: Vec<(Vec<PixelOutput>, RayCounts)> = indices
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut counts = RayCounts::default();
                let mut offsets = Vec::new();
                let out = chunk
                    .iter()
                    .map(|&i| {
                        self.render_pixel(
                            &tracer,
                            &rays,
                            settings,
                            seed,
                            i,
                            lobes,
                            &mut offsets,
                            &mut counts,
                        )
                    })
                    .collect();
                progress(chunk.len());
                (out, counts)
            })
            .collect();
        frame.camera = *camera;
        if let Some(vi) = view_independent.as_deref_mut() {
            vi.resize(n, [0.0; 3]);
        }
        let mut counts = RayCounts::default();
        for (chunk, (outputs, c)) in indices.chunks(CHUNK).zip(&results) {
            counts.add(c);
            for (&i, o) in chunk.iter().zip(outputs) {
                if let Some(vi) = view_independent.as_deref_mut() {
                    vi[i] = o.view_independent;
                }
                frame.radiance[i] = o.radiance;
                frame.depth[i] = o.depth;
                frame.object_id[i] = o.object_id;
                frame.material_class[i] = o.class;
            }
        }
        let stats = RenderStats {
            pixels: indices.len() as u64,
            rays: counts,
        };
        self.record(&stats);
        Ok(stats)
    }

    /// The item buffer only: one pixel-centre primary ray per pixel, no shading (radiance 0).
    pub fn item_buffer(&self, camera: &Camera) -> Result<Frame> {
        camera.validate()?;
        let settings = RenderSettings::default();
        let tracer = self.tracer(&settings);
        let rays = CameraRays::new(camera);
        let w = camera.width as usize;
        let n = w * camera.height as usize;
        let items: Vec<(f32, u32, MaterialClass)> = (0..n)
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|i| {
                let r = rays.ray((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                self.item(&tracer, r).1
            })
            .collect();
        let mut frame = Frame::new(*camera);
        for (i, (d, id, class)) in items.into_iter().enumerate() {
            frame.depth[i] = d;
            frame.object_id[i] = id;
            frame.material_class[i] = class;
        }
        self.record(&RenderStats {
            pixels: n as u64,
            rays: RayCounts {
                primary: n as u64,
                ..Default::default()
            },
        });
        Ok(frame)
    }

    /// Per pixel of `camera` whose pixel-centre ray hits a glossy or mirror surface, the view
    /// depth of the virtual image the surface reflects there: the ray's distance to the
    /// surface plus the mirror-reflected ray's distance to the next surface, in the item
    /// buffer's depth units (+∞ when the reflected ray leaves the scene). A planar reflector
    /// shows the reflected point exactly there on the pixel's ray, so warping the
    /// view-dependent part by this depth moves reflections as they move (walkthrough
    /// reflection layers). Every other pixel: NaN. Deterministic (pixel centres only), and
    /// kept for the last few cameras, so every in-between of a segment shares its keyframes'.
    pub(crate) fn reflection_depth(&self, camera: &Camera) -> Result<Arc<Vec<f32>>> {
        camera.validate()?;
        if let Some((_, depth)) = self
            .reflection_depths
            .lock()
            .expect("reflection depth lock")
            .iter()
            .find(|(c, _)| c == camera)
        {
            return Ok(depth.clone());
        }
        let settings = RenderSettings::default();
        let tracer = self.tracer(&settings);
        let rays = CameraRays::new(camera);
        let w = camera.width as usize;
        let n = w * camera.height as usize;
        let depth: Vec<f32> = (0..n)
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|i| {
                let ray = rays.ray((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                match self.item(&tracer, ray) {
                    (Some(hit), (_, _, MaterialClass::Glossy | MaterialClass::Mirror)) => {
                        let behind = tracer.mirror_distance(&hit, -ray.direction);
                        (hit.t + behind) * ray.depth_per_t
                    }
                    _ => f32::NAN,
                }
            })
            .collect();
        let depth = Arc::new(depth);
        let mut kept = self
            .reflection_depths
            .lock()
            .expect("reflection depth lock");
        if kept.len() >= REFLECTION_DEPTHS_KEPT {
            kept.remove(0);
        }
        kept.push((*camera, depth.clone()));
        Ok(depth)
    }

    fn record(&self, stats: &RenderStats) {
        self.pixels.fetch_add(stats.pixels, Ordering::Relaxed);
        self.primary
            .fetch_add(stats.rays.primary, Ordering::Relaxed);
        self.shadow.fetch_add(stats.rays.shadow, Ordering::Relaxed);
        self.secondary
            .fetch_add(stats.rays.secondary, Ordering::Relaxed);
    }

    /// [`validate_settings`], and an image environment needs the scene loaded with it.
    pub(crate) fn validate(&self, settings: &RenderSettings) -> Result<()> {
        validate_settings(settings)?;
        if let Some(Environment::Image(file)) = &settings.environment
            && self.environment.is_none()
        {
            return Err(Error::invalid(
                "environment",
                format!(
                    "the settings light the scene with `{}` but the scene was loaded without it \
                     (LoadOptions::environment)",
                    file.display()
                ),
            ));
        }
        Ok(())
    }

    /// The integrator for `settings` (checked by [`Renderer::validate`]; an image environment
    /// the scene was loaded without lights nothing).
    pub(crate) fn tracer<'a>(&'a self, settings: &'a RenderSettings) -> Tracer<'a> {
        let environment = environment::light_of(self.environment.as_ref(), settings);
        let bg = match environment {
            Some(EnvironmentLight::Uniform(l)) => l,
            _ => Vec3::from(settings.background),
        };
        Tracer {
            scene: &self.scene,
            accel: self.accel.as_ref(),
            materials: &self.materials,
            material_of_mesh: &self.material_of_mesh,
            lights: &self.lights,
            indirect: self.indirect.as_deref(),
            settings,
            background: Vec3::from(sanitize_radiance(bg)),
            environment,
            scene_epsilon: self.scene_epsilon,
            mips: &self.mips,
        }
    }

    /// Trace a camera ray; the hit and its item-buffer entry (depth, id, class).
    #[inline]
    fn item(
        &self,
        tracer: &Tracer<'_>,
        ray: camera::CameraRay,
    ) -> (Option<SurfaceHit>, (f32, u32, MaterialClass)) {
        match tracer.intersect(ray.origin, ray.direction, 0.0) {
            None => (None, (f32::INFINITY, BACKGROUND_ID, MaterialClass::Diffuse)),
            Some(hit) => {
                let depth = hit.t * ray.depth_per_t;
                let mat = &self.materials[hit.material as usize];
                let class = if mat.is_textured() {
                    mat.class_at(&texture::TexCoords::sharp([hit.uv, hit.uv1]), &self.mips)
                } else {
                    mat.class_untextured()
                };
                (Some(hit), (depth, hit.object_id, class))
            }
        }
    }

    /// Sets every pixel of `radiance` (a frame of `camera`) whose primary rays, as
    /// [`Renderer::render`] draws them for `settings` and `seed`, all miss the scene to exactly
    /// the value that render gives it: the background. Warping, splatting, hole filling and
    /// temporal filtering never leave a smear there, so a walkthrough's frames equal the full
    /// frames bit for bit wherever nothing is in view (docs/display.md). A pixel stops at its
    /// first hit: one ray for most pixels, `spp` for the background. With `only`, the other
    /// pixels are left as they are (the caller knows they already hold the render's value).
    /// Returns how many pixels are background.
    pub fn restore_background(
        &self,
        camera: &Camera,
        settings: &RenderSettings,
        seed: u64,
        radiance: &mut [[f32; 3]],
        only: Option<&PixelMask>,
    ) -> Result<u64> {
        camera.validate()?;
        self.validate(settings)?;
        let (w, h) = (camera.width as usize, camera.height as usize);
        if radiance.len() != w * h {
            return Err(Error::invalid(
                "frame",
                format!(
                    "frame has {} pixels but the camera is {w}×{h}",
                    radiance.len()
                ),
            ));
        }
        if let Some(m) = only
            && (m.width != camera.width || m.height != camera.height)
        {
            return Err(Error::invalid(
                "mask",
                format!("mask is {}×{} but the camera is {w}×{h}", m.width, m.height),
            ));
        }
        let tracer = self.tracer(settings);
        let rays = CameraRays::new(camera);
        let spp = settings.spp.max(1);
        // Most background rays pass outside the scene's box: a slab test settles them without
        // a BVH traversal (the box is padded, so no hit the BVH could report lies outside).
        let bounds = self.scene.bounds().map(|b| {
            let pad = (b.max - b.min).abs().max_element() * 1e-4 + 1e-6;
            (b.min - Vec3::splat(pad), b.max + Vec3::splat(pad))
        });
        let restored = radiance
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map_init(Vec::new, |offsets, (c, chunk)| {
                let mut n = 0u64;
                for (k, px) in chunk.iter_mut().enumerate() {
                    let i = c * CHUNK + k;
                    if only.is_some_and(|m| !m.get(i)) {
                        continue;
                    }
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    let misses = |off: Vec2| {
                        let r = rays.ray(x + off.x as f64, y + off.y as f64);
                        bounds.is_none_or(|(lo, hi)| misses_box(lo, hi, r.origin, r.direction))
                            || !tracer.hits_anything(r.origin, r.direction)
                    };
                    // Most pixels hit at their first sample: settled without drawing the rest.
                    if self
                        .first_offset(seed, i, spp)
                        .is_some_and(|off| !misses(off))
                    {
                        continue;
                    }
                    self.pixel_start(seed, i, spp, offsets);
                    let all_miss = offsets.iter().all(|&off| misses(off));
                    if all_miss {
                        *px = background_pixel(&tracer, &rays, x, y, offsets);
                        n += 1;
                    }
                }
                n
            })
            .sum();
        Ok(restored)
    }

    /// A pixel's sampler, its light-group offsets and its primary sample offsets (into
    /// `offsets`): the one place a pixel's sample sequence starts, so every pass over a pixel
    /// draws the same rays.
    fn pixel_start(
        &self,
        seed: u64,
        index: usize,
        spp: u32,
        offsets: &mut Vec<Vec2>,
    ) -> (Sampler, [f32; MAX_LIGHT_GROUPS]) {
        let mut sampler = Sampler::for_pixel(seed, index);
        let mut light_offsets = [0.0f32; MAX_LIGHT_GROUPS];
        for o in light_offsets
            .iter_mut()
            .take(self.lights.area_groups.len().min(MAX_LIGHT_GROUPS))
        {
            *o = sampler.next_1d();
        }
        pixel_offsets(spp, &mut sampler, offsets);
        (sampler, light_offsets)
    }

    /// The first primary sample offset [`Renderer::pixel_start`] gives pixel `index`, drawn
    /// alone where the pattern allows (`None` otherwise).
    fn first_offset(&self, seed: u64, index: usize, spp: u32) -> Option<Vec2> {
        let mut sampler = Sampler::for_pixel(seed, index);
        for _ in 0..self.lights.area_groups.len().min(MAX_LIGHT_GROUPS) {
            sampler.next_1d();
        }
        sampling::first_pixel_offset(spp, &mut sampler)
    }

    #[allow(clippy::too_many_arguments)]
    fn render_pixel(
        &self,
        tracer: &Tracer<'_>,
        rays: &CameraRays,
        settings: &RenderSettings,
        seed: u64,
        index: usize,
        lobes: Lobes,
        offsets: &mut Vec<Vec2>,
        counts: &mut RayCounts,
    ) -> PixelOutput {
        let w = rays.width() as usize;
        let (px, py) = ((index % w) as f64, (index / w) as f64);
        let spp = settings.spp.max(1);
        let (sampler, light_offsets) = self.pixel_start(seed, index, spp, offsets);
        let mut ctx = PathContext {
            sampler,
            counts: RayCounts::default(),
            light_offsets,
            sample_index: 0,
            spp,
            lobes,
            view_independent: Vec3::ZERO,
            cone_spread: rays.pixel_spread(),
            cone_width: 0.0,
            environment_normal: Vec3::Z,
        };

        let centre = rays.ray(px + 0.5, py + 0.5);
        let (centre_hit, (depth, object_id, class)) = self.item(tracer, centre);
        ctx.counts.primary += 1;

        let mut sum = Vec3::ZERO;
        let mut sum_view_independent = Vec3::ZERO;
        for (s, off) in offsets.iter().enumerate() {
            ctx.sample_index = s as u32;
            ctx.view_independent = Vec3::ZERO;
            ctx.cone_width = 0.0;
            let (ray, hit) = if spp == 1 {
                (centre, centre_hit)
            } else {
                let r = rays.ray(px + off.x as f64, py + off.y as f64);
                ctx.counts.primary += 1;
                (r, tracer.intersect(r.origin, r.direction, 0.0))
            };
            let l = match hit {
                // The background is the same from every viewpoint.
                None if lobes == Lobes::ViewDependent => Vec3::ZERO,
                None => {
                    let l = tracer.miss(ray.direction);
                    ctx.view_independent = l;
                    l
                }
                Some(hit) => tracer.shade(
                    &hit,
                    -ray.direction,
                    0,
                    Vec3::ONE,
                    integrator::Emission::Count,
                    &mut ctx,
                ),
            };
            // Keep one bad sample from poisoning the pixel.
            sum += Vec3::from(sanitize_radiance(l));
            sum_view_independent += Vec3::from(sanitize_radiance(ctx.view_independent));
        }
        counts.add(&ctx.counts);
        PixelOutput {
            radiance: sanitize_radiance(sum / spp as f32),
            view_independent: sanitize_radiance(sum_view_independent / spp as f32),
            depth,
            object_id,
            class,
        }
    }
}

/// What [`Renderer::render`] gives pixel `(x, y)` all of whose samples (at `offsets`) miss
/// the scene: the same rays, sum and division, so [`Renderer::restore_background`] matches it
/// bit for bit.
fn background_pixel(
    tracer: &Tracer<'_>,
    rays: &CameraRays,
    x: f64,
    y: f64,
    offsets: &[Vec2],
) -> [f32; 3] {
    let mut sum = Vec3::ZERO;
    for (s, off) in offsets.iter().enumerate() {
        let r = if offsets.len() == 1 && s == 0 {
            rays.ray(x + 0.5, y + 0.5)
        } else {
            rays.ray(x + off.x as f64, y + off.y as f64)
        };
        sum += Vec3::from(sanitize_radiance(tracer.miss(r.direction)));
    }
    sanitize_radiance(sum / offsets.len().max(1) as f32)
}

/// The seed of frame `frame` of a job with seed `job_seed`: what every renderer of that frame
/// (a keyframe task, a masked in-between task, `glimpse render --job`) passes to
/// [`Renderer::render`], so that they all agree pixel for pixel.
pub fn frame_seed(job_seed: u64, frame: u32) -> u64 {
    glimpse_common::rng::derive_seed(&[job_seed, frame as u64])
}

/// Refuse settings that would make a render unboundedly slow.
pub fn validate_settings(s: &RenderSettings) -> Result<()> {
    if s.spp == 0 || s.spp > MAX_SPP {
        return Err(Error::invalid(
            "spp",
            format!("samples per pixel must be in 1..={MAX_SPP}, got {}", s.spp),
        ));
    }
    if s.light_samples == 0 || s.light_samples > MAX_LIGHT_SAMPLES {
        return Err(Error::invalid(
            "light_samples",
            format!(
                "light samples must be in 1..={MAX_LIGHT_SAMPLES}, got {}",
                s.light_samples
            ),
        ));
    }
    if s.max_specular_depth > MAX_SPECULAR_DEPTH {
        return Err(Error::invalid(
            "max_specular_depth",
            format!(
                "specular depth must be at most {MAX_SPECULAR_DEPTH}, got {}",
                s.max_specular_depth
            ),
        ));
    }
    if !s.background.iter().all(|v| v.is_finite() && *v >= 0.0) {
        return Err(Error::invalid(
            "background",
            "background radiance must be finite and non-negative",
        ));
    }
    Ok(())
}

/// The ray from `origin` along `direction` certainly misses the box `lo..hi` (slab test; an
/// undecidable case — NaN from a zero direction component on a slab plane — counts as a hit).
fn misses_box(lo: Vec3, hi: Vec3, origin: Vec3, direction: Vec3) -> bool {
    let inv = direction.recip();
    let (t1, t2) = ((lo - origin) * inv, (hi - origin) * inv);
    if t1.is_nan() || t2.is_nan() {
        return false;
    }
    let t_near = t1.min(t2).max_element().max(0.0);
    let t_far = t1.max(t2).min_element();
    t_far < t_near
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_box_test_never_calls_a_ray_that_can_hit_a_miss() {
        let (lo, hi) = (Vec3::splat(-1.0), Vec3::splat(1.0));
        let miss =
            |o: [f32; 3], d: [f32; 3]| misses_box(lo, hi, Vec3::from(o), Vec3::from(d).normalize());
        assert!(!miss([0.0, 0.0, 5.0], [0.0, 0.0, -1.0]), "straight at it");
        assert!(!miss([0.0, 0.0, 0.0], [1.0, 2.0, 3.0]), "from inside");
        assert!(miss([0.0, 0.0, 5.0], [0.0, 0.0, 1.0]), "away from it");
        assert!(miss([0.0, 3.0, 5.0], [0.0, 0.0, -1.0]), "passing above");
        assert!(
            !miss([0.0, 1.0, 5.0], [0.0, 0.0, -1.0]),
            "grazing its top face"
        );
        assert!(
            !miss([1.0, 0.0, 5.0], [0.0, 0.0, -1.0]),
            "on a slab plane, zero x"
        );
        assert!(
            !miss([0.9, 0.9, 5.0], [0.02, 0.02, -1.0]),
            "clipping a corner"
        );
        assert!(
            miss([0.99, 0.99, 5.0], [0.1, 0.1, -1.0]),
            "missing the corner"
        );
    }

    #[test]
    fn renderer_is_shareable_across_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Renderer>();
        assert_send_sync::<Arc<Renderer>>();
    }

    #[test]
    fn frame_seeds_differ_per_frame_and_job() {
        assert_ne!(frame_seed(1, 0), frame_seed(1, 1));
        assert_ne!(frame_seed(1, 0), frame_seed(2, 0));
        assert_eq!(frame_seed(7, 3), frame_seed(7, 3));
    }
}
