//! Worker-side bodies of the dynamic-mode tasks (`glimpse_common::task_dynamic::DynamicTask`),
//! built from the photon kernels ([`crate::photon`]), the renderer and the AQM, so the daemon
//! dispatches each task kind with one call:
//!
//! * `PhotonBatch` → `trace_batches_bytes` on the frame's posed scene; store the bytes.
//! * `Segment` → `segment` on every frame's initial batch records; report its measures.
//! * `NoiseTest` → `noise_test` on the segment's decoded batch records (`decode_batch`);
//!   report `d_aqm` and `mean_window`.
//! * `RenderFrame` → `render_frame` on the window's records; store the frame. A static
//!   scene's frames render from its stored solution instead (`render_with`).
//! * `Solve` → [`solve`] on a static scene's one photon set; store the vertex irradiance
//!   (`VertexIrradiance::to_bytes`).
//!
//! Windows never cross a barrier (`window_barriers`: an emitter appearing or disappearing,
//! Φ_Y = 0, a STEP jump), so a light switching on is never smeared across the switch.
//!
//! Everything is a pure function of its inputs (seeds from job seed, frame, batch), so results
//! are identical however tasks are spread over workers.

use std::sync::Arc;

use glimpse_common::aqm_params::{AqmParams, Masking};
use glimpse_common::camera::Camera;
use glimpse_common::frame::Frame;
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::scene::Scene;

use crate::aqm::{ImageRef, compare};
use crate::photon::accum::{BatchRecord, FrameAccum};
use crate::photon::reconstruct::{
    FrameData, MeshIndirect, SurfaceKernel, TemporalKernel, VertexIrradiance,
};
use crate::photon::temporal::{TemporalParams, Windows, collect_windows};
use crate::photon::{LightingMesh, PhotonScene, PhotonSettings, PhotonShared};
use crate::render::Renderer;
use crate::render::environment::SharedEnvironment;
use crate::stage::{Stage, timed};

/// The longer side of the noise test's images (docs/render-spec.md A7, paper §5.2).
const NOISE_TEST_SIDE: u32 = 256;

/// Trace batch `batch` (of `photons` photons) of frame `frame` on `posed` (the scene at the
/// frame's time) into `mesh`; the `BatchRecord` bytes to store under the task's output key.
#[cfg(test)]
fn trace_batch_bytes(
    posed: &Scene,
    shared: &PhotonShared,
    mesh: &LightingMesh,
    job_seed: u64,
    frame: u32,
    batch: u32,
    photons: u32,
) -> Vec<u8> {
    let scene = PhotonScene::build_lit(posed, shared);
    let settings = PhotonSettings {
        job_seed,
        batch_size: photons,
        ..Default::default()
    };
    crate::photon::trace_batch(&scene, mesh, &settings, frame, batch).to_bytes()
}

/// Trace batches `batches` of frame `frame` on `posed` in parallel on the current rayon pool
/// (one photon scene for all of them); the records' bytes in batch order. Each batch is the
/// same as the test helper `trace_batch_bytes` would give.
pub(crate) fn trace_batches_bytes(
    posed: &Scene,
    shared: &PhotonShared,
    mesh: &LightingMesh,
    job_seed: u64,
    frame: u32,
    batches: std::ops::Range<u32>,
    photons: u32,
) -> Vec<Vec<u8>> {
    timed(Stage::PhotonTrace, || {
        let scene = PhotonScene::build_lit(posed, shared);
        let settings = PhotonSettings {
            job_seed,
            batch_size: photons,
            ..Default::default()
        };
        crate::photon::trace_batches(&scene, mesh, &settings, frame, batches)
            .iter()
            .map(BatchRecord::to_bytes)
            .collect()
    })
}

/// The emitters present in a posed scene lit also by `environment`, and its total luminous
/// power Φ_Y (what the barriers compare between frames).
pub(crate) fn frame_emitters(
    posed: &Scene,
    environment: Option<&SharedEnvironment>,
) -> (Vec<crate::photon::emit::EmitterKey>, f64) {
    let (centre, radius) = crate::photon::emit::bounding_sphere(posed);
    let table = crate::photon::emit::EmitterTable::build(posed, environment, centre, radius);
    (table.keys(), table.phi_y)
}

/// `barrier_before[i]` for consecutive frames given by their emitters
/// ([`frame_emitters`]) and `jumps[i]` (a STEP key between frame i-1 and i).
pub(crate) fn window_barriers(
    emitters: &[(Vec<crate::photon::emit::EmitterKey>, f64)],
    jumps: &[bool],
) -> Vec<bool> {
    let keys: Vec<_> = emitters.iter().map(|e| e.0.clone()).collect();
    let phi: Vec<f64> = emitters.iter().map(|e| e.1).collect();
    let mut b = crate::photon::temporal::barriers(&keys, &phi, jumps);
    b.push(false);
    b
}

/// Decode a stored batch record.
pub(crate) fn decode_batch(bytes: &[u8], mesh: &LightingMesh) -> Result<BatchRecord, String> {
    BatchRecord::from_bytes(bytes, mesh.element_count()).map_err(|e| e.0)
}

/// Per-frame accumulators of `records` (frames in order; each frame's batches), keeping only
/// batches of `parity` (`None`: all), merged in batch order.
fn accumulate(
    mesh: &LightingMesh,
    records: &[Vec<BatchRecord>],
    parity: Option<u32>,
) -> Vec<FrameAccum> {
    records
        .iter()
        .enumerate()
        .map(|(i, recs)| {
            let mut sorted: Vec<&BatchRecord> = recs
                .iter()
                .filter(|r| parity.is_none_or(|p| r.batch % 2 == p))
                .collect();
            sorted.sort_by_key(|r| r.batch);
            let frame = recs.first().map_or(i as u32, |r| r.frame);
            FrameAccum::from_batches(frame, mesh.element_count(), &sorted)
        })
        .collect()
}

/// Windows of local frame `k` (cap `fmax`, candidates clipped to all given frames, never
/// across `barrier_before`), or `None` without temporal processing.
fn windows_at(
    data: &[FrameData],
    barrier_before: &[bool],
    k: usize,
    fmax: usize,
    temporal: bool,
) -> Option<Windows> {
    if !temporal || data.is_empty() {
        return None;
    }
    let nf = data.len();
    let mut barriers = barrier_before.to_vec();
    barriers.resize(nf + 1, false);
    let caps = vec![fmax.max(1); nf];
    let ranges = vec![(0, nf - 1); nf];
    let (w, _) = collect_windows(
        data,
        &barriers,
        &caps,
        Some(&ranges),
        k..k + 1,
        &TemporalParams::default(),
    );
    Some(w)
}

fn mean_window(w: Option<&Windows>, k: usize) -> f64 {
    match w {
        Some(w) if w.n_elems > 0 => {
            (0..w.n_elems).map(|t| w.len(k, t) as f64).sum::<f64>() / w.n_elems as f64
        }
        _ => 1.0,
    }
}

/// Which estimate of the vertex irradiance a task makes (docs/render-spec.md A4.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Estimate {
    /// The kernel density estimate: what every delivered frame is lit by.
    Delivered,
    /// Each vertex's own deposits: what the even/odd noise test judges. Its noise is at least
    /// the delivered estimate's at every spatial frequency the mesh resolves, and it has no
    /// kernel whose blur both halves would share, so halves that agree bound the delivered
    /// solution's noise from above. The density estimate's own halves agree long before its
    /// low-frequency blotches are invisible (they are smooth, and alike because their kernels
    /// are wide).
    Histogram,
}

fn reconstruct(
    mesh: &LightingMesh,
    accums: &[FrameAccum],
    barrier_before: &[bool],
    k: usize,
    fmax: usize,
    temporal: bool,
    estimate: Estimate,
) -> (VertexIrradiance, f64) {
    let data: Vec<FrameData> = accums.iter().map(FrameAccum::indirect_data).collect();
    let w = windows_at(&data, barrier_before, k, fmax, temporal);
    let e = match estimate {
        Estimate::Delivered => VertexIrradiance::density_estimate(
            mesh,
            &data,
            k,
            w.as_ref(),
            TemporalKernel::Box,
            &SurfaceKernel::default(),
        ),
        Estimate::Histogram => VertexIrradiance::reconstruct(mesh, &data, k, w.as_ref()),
    };
    (e, mean_window(w.as_ref(), k))
}

/// Ray trace a frame with `irradiance` on `mesh` as its indirect diffuse light (how every
/// photon-lit frame is rendered: dynamic frames, a static scene's frames from its stored
/// solution). Where `scene` deforms the mesh, the irradiance follows its posed areas.
pub(crate) fn render_with(
    scene: &Arc<Scene>,
    mesh: &Arc<LightingMesh>,
    irradiance: VertexIrradiance,
    camera: &Camera,
    settings: &RenderSettings,
    seed: u64,
) -> Result<Frame, String> {
    let irradiance = match mesh.posed_vertex_areas(scene) {
        Some(area) => irradiance.on_posed_areas(mesh, &area),
        None => irradiance,
    };
    timed(Stage::FrameTrace, || {
        let renderer = Renderer::new(scene.clone())
            .map_err(|e| e.to_string())?
            .with_indirect(Arc::new(MeshIndirect {
                mesh: mesh.clone(),
                irradiance,
            }));
        renderer
            .render(camera, settings, seed)
            .map_err(|e| e.to_string())
    })
}

/// The `Solve` task: a static scene's mesh solution from every batch of its one photon set
/// (no temporal collection: the set already serves every frame).
pub fn solve(mesh: &LightingMesh, records: Vec<BatchRecord>) -> VertexIrradiance {
    timed(Stage::Reconstruction, || {
        let accums = accumulate(mesh, &[records], None);
        reconstruct(mesh, &accums, &[], 0, 1, false, Estimate::Delivered).0
    })
}

/// The `Segment` task (A6): segments frames 0..F from their initial photons (`records[f]`:
/// frame f's batches), cutting at `barrier_before[f]` (from [`crate::photon::temporal::barriers`];
/// may be empty), with segments at most `max_len` frames. A `static_scene` (no animation, the
/// daemon knows from the scene) is one segment. Returns the task's `TaskOutcome::measures`:
/// `segments`, `seg_len.<i>`, `static`.
pub(crate) fn segment(
    mesh: &LightingMesh,
    records: &[Vec<BatchRecord>],
    barrier_before: &[bool],
    static_scene: bool,
    max_len: u32,
) -> std::collections::BTreeMap<String, f64> {
    use glimpse_common::task_dynamic::{MEASURE_SEG_LEN, MEASURE_SEGMENTS, MEASURE_STATIC};
    let nf = records.len();
    let lens: Vec<usize> = if static_scene || nf <= 1 {
        vec![nf.max(1)]
    } else {
        timed(Stage::Reconstruction, || {
            let accums = accumulate(mesh, records, None);
            let data: Vec<FrameData> = accums.iter().map(FrameAccum::indirect_data).collect();
            let mut barriers = barrier_before.to_vec();
            barriers.resize(nf + 1, false);
            let mut sp = crate::photon::temporal::SegmentParams::default();
            sp.max_len = (max_len as usize).max(1);
            sp.initial_len = sp.initial_len.min(sp.max_len);
            sp.min_len = sp.min_len.min(sp.initial_len);
            crate::photon::temporal::segment_frames(
                &data,
                &barriers,
                &TemporalParams::default(),
                &sp,
            )
            .iter()
            .map(|s| s.len)
            .collect()
        })
    };
    let mut m = std::collections::BTreeMap::new();
    m.insert(MEASURE_SEGMENTS.to_string(), lens.len() as f64);
    for (i, l) in lens.iter().enumerate() {
        m.insert(format!("{MEASURE_SEG_LEN}.{i}"), *l as f64);
    }
    m.insert(MEASURE_STATIC.to_string(), static_scene as u8 as f64);
    m
}

/// The result of a noise test.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct NoiseOutcome {
    /// d_AQM as a fraction (0.03 = 3 %).
    pub(crate) d_aqm: f64,
    /// Mean temporal window (frames) at K over the mesh elements, even half.
    pub(crate) mean_window: f64,
}

/// The even/odd noise test of a segment (A7): `records[i]` holds every batch of the
/// segment's i-th frame, `barrier_before` its barriers ([`window_barriers`]; may be empty),
/// `k` is the local index of the central frame, `scene_k` the scene posed at K and `camera`
/// K's full-size camera. Both halves go through the same temporal
/// collection (cap = segment length), are rendered with identical seeds at 256 px on the longer
/// side, and compared with the AQM at a proportionally reduced viewing distance and radial-only
/// masking.
#[allow(clippy::too_many_arguments)]
pub(crate) fn noise_test(
    mesh: &Arc<LightingMesh>,
    records: &[Vec<BatchRecord>],
    barrier_before: &[bool],
    k: usize,
    temporal: bool,
    scene_k: &Arc<Scene>,
    camera: &Camera,
    settings: &RenderSettings,
    seed: u64,
    aqm: &AqmParams,
) -> Result<NoiseOutcome, String> {
    if k >= records.len() {
        return Err(format!(
            "central frame {k} outside the segment's {} frames",
            records.len()
        ));
    }
    let fmax = records.len();
    let (w_full, h_full) = (camera.width.max(1), camera.height.max(1));
    let scale = (NOISE_TEST_SIDE as f64 / w_full.max(h_full) as f64).min(1.0);
    let mut small = *camera;
    small.width = ((w_full as f64 * scale).round() as u32).max(1);
    small.height = ((h_full as f64 * scale).round() as u32).max(1);
    let mut frames = Vec::with_capacity(2);
    let mut window = 1.0;
    for parity in [0, 1] {
        let (e, mw) = timed(Stage::Reconstruction, || {
            let accums = accumulate(mesh, records, Some(parity));
            reconstruct(
                mesh,
                &accums,
                barrier_before,
                k,
                fmax,
                temporal,
                Estimate::Histogram,
            )
        });
        if parity == 0 {
            window = mw;
        }
        frames.push(render_with(scene_k, mesh, e, &small, settings, seed)?);
    }
    let mut params = aqm.clone();
    params.viewing_distance_m *= small.width as f64 / w_full as f64;
    params.masking = Masking::RadialOnly;
    let (w, h) = (small.width as usize, small.height as usize);
    let report = timed(Stage::Aqm, || {
        compare(
            &ImageRef::rgb(w, h, &frames[0].radiance),
            &ImageRef::rgb(w, h, &frames[1].radiance),
            None,
            None,
            &params,
        )
    })
    .map_err(|e| e.to_string())?;
    Ok(NoiseOutcome {
        d_aqm: report.pct_over_1jnd / 100.0,
        mean_window: window,
    })
}

/// Render a final frame (A8): `records[i]` holds every batch of the i-th frame of the window
/// around the frame (local index `k`, barriers `barrier_before`, may be empty), `fmax` its
/// segment's length; direct lighting and
/// specular paths from the ray tracer, indirect diffuse from the reconstructed mesh.
#[allow(clippy::too_many_arguments)]
pub(crate) fn render_frame(
    mesh: &Arc<LightingMesh>,
    records: &[Vec<BatchRecord>],
    barrier_before: &[bool],
    k: usize,
    fmax: usize,
    temporal: bool,
    scene: &Arc<Scene>,
    camera: &Camera,
    settings: &RenderSettings,
    seed: u64,
) -> Result<Frame, String> {
    if k >= records.len() {
        return Err(format!(
            "frame {k} outside the {} frames given",
            records.len()
        ));
    }
    let (e, _) = timed(Stage::Reconstruction, || {
        let accums = accumulate(mesh, records, None);
        reconstruct(
            mesh,
            &accums,
            barrier_before,
            k,
            fmax,
            temporal,
            Estimate::Delivered,
        )
    });
    render_with(scene, mesh, e, camera, settings, seed)
}

#[cfg(test)]
mod tests {
    use glam::{DVec3, Vec3};
    use glimpse_common::scene::{Material, PunctualLight};

    use super::*;
    use crate::photon::MeshParams;
    use crate::render::scenes::{SceneBuilder, quad, sphere};

    /// A 2 m room (white walls, a red left wall), a point light under the ceiling and a
    /// ball moving along x with the frame.
    fn room(frame: u32) -> Scene {
        let mut b = SceneBuilder::new();
        let white = b.material(Material {
            base_color: [0.7, 0.7, 0.7],
            ..Default::default()
        });
        let red = b.material(Material {
            base_color: [0.8, 0.1, 0.1],
            ..Default::default()
        });
        let blue = b.material(Material {
            base_color: [0.1, 0.2, 0.8],
            ..Default::default()
        });
        b.mesh("floor", white, quad(Vec3::ZERO, Vec3::X, Vec3::NEG_Z));
        b.mesh(
            "ceiling",
            white,
            quad(Vec3::new(0.0, 2.0, 0.0), Vec3::X, Vec3::Z),
        );
        b.mesh(
            "back",
            white,
            quad(Vec3::new(0.0, 1.0, -1.0), Vec3::X, Vec3::Y),
        );
        b.mesh(
            "left",
            red,
            quad(Vec3::new(-1.0, 1.0, 0.0), Vec3::NEG_Z, Vec3::Y),
        );
        b.mesh(
            "right",
            white,
            quad(Vec3::new(1.0, 1.0, 0.0), Vec3::Y, Vec3::NEG_Z),
        );
        let x = -0.4 + 0.1 * frame as f32;
        b.mesh("ball", blue, sphere(Vec3::new(x, 0.3, -0.2), 0.3, 8, 6));
        b.light(PunctualLight::Point {
            position: Vec3::new(0.0, 1.8, 0.0),
            intensity: [4.0, 4.0, 4.0],
            range: None,
        });
        b.build()
    }

    fn camera() -> Camera {
        Camera::look_at(
            DVec3::new(0.0, 1.0, 2.9),
            DVec3::new(0.0, 0.8, 0.0),
            DVec3::Y,
            60.0,
            48,
            36,
        )
        .unwrap()
    }

    fn mesh() -> Arc<LightingMesh> {
        Arc::new(LightingMesh::build(
            &room(0),
            &MeshParams {
                target_elements: 1500,
                ..Default::default()
            },
        ))
    }

    fn records(mesh: &LightingMesh, frames: u32, batches: u32) -> Vec<Vec<BatchRecord>> {
        (0..frames)
            .map(|f| {
                let scene = room(f);
                (0..batches)
                    .map(|b| {
                        decode_batch(
                            &trace_batch_bytes(&scene, &PhotonShared::default(), mesh, 7, f, b, 10),
                            mesh,
                        )
                        .unwrap()
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn segmentation_covers_every_frame() {
        let mesh = mesh();
        let recs = records(&mesh, 12, 2);
        let m = segment(&mesh, &recs, &[], false, 45);
        let n = m["segments"] as usize;
        let total: f64 = (0..n).map(|i| m[&format!("seg_len.{i}")]).sum();
        assert_eq!(total, 12.0);
        assert_eq!(m, segment(&mesh, &recs, &[], false, 45));
        let m = segment(&mesh, &recs, &[], true, 45);
        assert_eq!(
            (m["segments"], m["seg_len.0"], m["static"]),
            (1.0, 12.0, 1.0)
        );
        // A barrier always cuts.
        let mut barriers = vec![false; 13];
        barriers[5] = true;
        let m = segment(&mesh, &recs, &barriers, false, 45);
        let mut start = 0.0;
        let mut starts = Vec::new();
        for i in 0..m["segments"] as usize {
            starts.push(start);
            start += m[&format!("seg_len.{i}")];
        }
        assert!(starts.contains(&5.0), "{starts:?}");
    }

    #[test]
    fn batches_are_deterministic_and_decode() {
        let mesh = mesh();
        let scene = room(1);
        let a = trace_batch_bytes(&scene, &PhotonShared::default(), &mesh, 7, 1, 3, 300);
        assert_eq!(
            a,
            trace_batch_bytes(&scene, &PhotonShared::default(), &mesh, 7, 1, 3, 300)
        );
        assert_ne!(
            a,
            trace_batch_bytes(&scene, &PhotonShared::default(), &mesh, 7, 1, 4, 300)
        );
        let rec = decode_batch(&a, &mesh).unwrap();
        assert_eq!((rec.frame, rec.batch, rec.photons), (1, 3, 300));
        assert!(!rec.indirect.is_empty());
    }

    #[test]
    fn noise_test_falls_as_photons_double_and_frames_render() {
        let mesh = mesh();
        let all = records(&mesh, 5, 64);
        let scene_k = Arc::new(room(2));
        let settings = RenderSettings::default();
        let aqm = AqmParams::default();
        let mut ds = Vec::new();
        for n in [2usize, 8, 64] {
            let recs: Vec<Vec<BatchRecord>> = all.iter().map(|r| r[..n].to_vec()).collect();
            let out = noise_test(
                &mesh,
                &recs,
                &[],
                2,
                true,
                &scene_k,
                &camera(),
                &settings,
                3,
                &aqm,
            )
            .unwrap();
            let again = noise_test(
                &mesh,
                &recs,
                &[],
                2,
                true,
                &scene_k,
                &camera(),
                &settings,
                3,
                &aqm,
            )
            .unwrap();
            assert_eq!(out, again, "noise test not deterministic");
            assert!(out.d_aqm.is_finite() && (0.0..=1.0).contains(&out.d_aqm));
            assert!(out.mean_window >= 1.0);
            ds.push(out.d_aqm);
        }
        assert!(
            ds[0] > 0.0,
            "no visible noise with 2 batches of 10 photons: {ds:?}"
        );
        eprintln!("d_AQM at 20, 80, 640 photons per frame: {ds:?}");
        assert!(ds[2] < ds[0], "d_AQM did not fall with 32× photons: {ds:?}");
        assert!(
            ds[2] <= ds[1] && ds[1] <= ds[0],
            "d_AQM not monotone: {ds:?}"
        );

        let frame = render_frame(
            &mesh,
            &all,
            &[],
            2,
            5,
            true,
            &scene_k,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        assert_eq!(frame.radiance.len(), 48 * 36);
        assert!(frame.radiance.iter().flatten().all(|v| v.is_finite()));
        let lit = frame
            .radiance
            .iter()
            .filter(|p| p[0] + p[1] + p[2] > 0.0)
            .count();
        assert!(lit > 48 * 36 / 2, "only {lit} lit pixels");
        let again = render_frame(
            &mesh,
            &all,
            &[],
            2,
            5,
            true,
            &scene_k,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        assert_eq!(frame.radiance, again.radiance);
        // Indirect light adds energy over a render with no photons.
        let none: Vec<Vec<BatchRecord>> = all.iter().map(|_| Vec::new()).collect();
        let dark = render_frame(
            &mesh,
            &none,
            &[],
            2,
            5,
            true,
            &scene_k,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        let sum = |f: &Frame| f.radiance.iter().flatten().map(|&v| v as f64).sum::<f64>();
        assert!(
            sum(&frame) > sum(&dark) * 1.05,
            "{} vs {}",
            sum(&frame),
            sum(&dark)
        );
    }

    fn with_light(mut scene: Scene, intensity: f32) -> Scene {
        for l in &mut scene.lights {
            if let PunctualLight::Point { intensity: i, .. } = l {
                *i = [intensity; 3];
            }
        }
        scene
    }

    fn frame_sum(f: &Frame) -> f64 {
        f.radiance.iter().flatten().map(|&v| v as f64).sum()
    }

    #[test]
    fn a_light_switching_on_is_never_smeared_into_the_rendered_frame() {
        let mesh = mesh();
        // Frames 0–2 dark, 3–5 lit; the ball does not move (frame 0's pose throughout).
        let scenes: Vec<Scene> = (0..6)
            .map(|f| with_light(room(0), if f < 3 { 0.0 } else { 4.0 }))
            .collect();
        let emitters: Vec<_> = scenes.iter().map(|s| frame_emitters(s, None)).collect();
        let barriers = window_barriers(&emitters, &[]);
        assert_eq!(barriers.len(), 7);
        assert!(barriers[3], "the switch is a barrier: {barriers:?}");
        assert!(!barriers[4] && !barriers[5], "{barriers:?}");
        let records: Vec<Vec<BatchRecord>> = scenes
            .iter()
            .enumerate()
            .map(|(f, sc)| {
                (0..8)
                    .map(|b| {
                        decode_batch(
                            &trace_batch_bytes(
                                sc,
                                &PhotonShared::default(),
                                &mesh,
                                7,
                                f as u32,
                                b,
                                200,
                            ),
                            &mesh,
                        )
                        .unwrap()
                    })
                    .collect()
            })
            .collect();
        let settings = RenderSettings::default();
        let lit = Arc::new(scenes[3].clone());
        // Frame 3 rendered from the whole window equals frame 3 rendered from the lit frames
        // alone: nothing of the dark frames got in.
        let all = render_frame(
            &mesh,
            &records,
            &barriers,
            3,
            6,
            true,
            &lit,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        let only_lit = render_frame(
            &mesh,
            &records[3..],
            &barriers[3..],
            0,
            6,
            true,
            &lit,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        assert_eq!(all.radiance, only_lit.radiance);
        // Without the barrier the dark frames would dilute frame 3's indirect light.
        let smeared = render_frame(
            &mesh,
            &records,
            &[],
            3,
            6,
            true,
            &lit,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        assert!(
            frame_sum(&smeared) < frame_sum(&all),
            "no dilution without barriers"
        );
        // A dark frame renders black.
        let dark = Arc::new(scenes[1].clone());
        let black = render_frame(
            &mesh,
            &records,
            &barriers,
            1,
            6,
            true,
            &dark,
            &camera(),
            &settings,
            3,
        )
        .unwrap();
        assert_eq!(frame_sum(&black), 0.0);
    }

    #[test]
    fn extremes_render_finite_frames_and_finite_noise_tests() {
        let mesh = mesh();
        let settings = RenderSettings::default();
        let aqm = AqmParams::default();
        let check = |scene: Scene, photons: u32, what: &str| -> (Frame, NoiseOutcome) {
            let records: Vec<Vec<BatchRecord>> = (0..3)
                .map(|f| {
                    (0..2)
                        .map(|b| {
                            decode_batch(
                                &trace_batch_bytes(
                                    &scene,
                                    &PhotonShared::default(),
                                    &mesh,
                                    9,
                                    f,
                                    b,
                                    photons,
                                ),
                                &mesh,
                            )
                            .unwrap()
                        })
                        .collect()
                })
                .collect();
            let emitters = vec![frame_emitters(&scene, None); 3];
            let barriers = window_barriers(&emitters, &[]);
            let scene = Arc::new(scene);
            let frame = render_frame(
                &mesh,
                &records,
                &barriers,
                1,
                3,
                true,
                &scene,
                &camera(),
                &settings,
                1,
            )
            .unwrap();
            assert!(
                frame
                    .radiance
                    .iter()
                    .flatten()
                    .all(|v| v.is_finite() && *v >= 0.0),
                "{what}: non-finite pixels"
            );
            let noise = noise_test(
                &mesh,
                &records,
                &barriers,
                1,
                true,
                &scene,
                &camera(),
                &settings,
                1,
                &aqm,
            )
            .unwrap();
            assert!(
                noise.d_aqm.is_finite() && (0.0..=1.0).contains(&noise.d_aqm),
                "{what}: d_AQM {}",
                noise.d_aqm
            );
            (frame, noise)
        };
        // One photon per batch.
        check(room(1), 1, "one photon");
        // A light of zero power: black frames, and no visible noise (two black halves).
        let (frame, noise) = check(with_light(room(1), 0.0), 100, "zero power");
        assert_eq!(frame_sum(&frame), 0.0);
        assert_eq!(noise.d_aqm, 0.0);
        // No diffuse surfaces: everything a mirror.
        let mut mirrors = room(1);
        for m in &mut mirrors.materials {
            *m = Material {
                mirror: true,
                mirror_color: [0.9; 3],
                ..Default::default()
            };
        }
        check(mirrors, 100, "mirrors only");
        // A huge emitter.
        let (frame, _) = check(with_light(room(1), 1e20), 100, "huge emitter");
        assert!(frame_sum(&frame) > 1e18);
    }
}
