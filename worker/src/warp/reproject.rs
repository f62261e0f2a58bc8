//! 3D warping of a ray-traced keyframe into another camera (docs/render-spec.md B3).
//!
//! * **Reconstruction mesh** (B3.1): each 2×2 block of keyframe samples is a quad split into two
//!   triangles along a connected diagonal; a triangle is drawn only if its three edges connect
//!   (same non-background object, world distance ≤ κ·max(s_p, s_q) with
//!   s_p = d_p·α_px / max(|n·v|, 0.1)). Frames carry no normals, so |n·v| is the B3 fallback
//!   [`WarpParams::normal_dot_view`] = 0.25 (no normals are estimated from depth).
//!   Background samples (depth +∞) are directions: adjacent background samples are connected,
//!   so the sky stretches under rotation like any surface (exact for content at infinity) and
//!   still never bridges a foreground object.
//! * **Rasterisation** (B3.2) at target pixel centres with edge functions and a top-left fill
//!   rule, evaluated canonically per edge so shared edges are watertight with no double
//!   coverage; 1/d′ linear in screen space, attributes by perspective-correct barycentrics.
//!   Every valid sample is also splatted as a point into the pixel containing its projection.
//!   Where a triangle covers the pixel centre, a point replaces it only if it is of another
//!   object and nearer \[D\]: in minified and grazing regions many points of the triangle's own
//!   surface fall into one pixel, and the nearest of them is an off-centre sample (at 80°
//!   obliquity the depth changes by >10 % across a pixel), while the triangle is interpolated
//!   exactly at the centre.
//! * **Z-buffer** (B3.3): per target pixel an `AtomicU64` holding
//!   (f32 bits of d′) << 32 | primitive id, reduced with `fetch_min`: the nearest primitive wins
//!   and ties go to the smaller id, whatever the thread order. Triangles and points have one
//!   buffer each (the rule above picks between their winners). A second pass re-evaluates the
//!   winner. Hence bit-identical output for any number of threads.
//! * **Holes** (B3.4): target pixels no primitive reached.
//! * **Identity shortcut** (B3.6): the keyframe's own camera gives a bitwise copy.
//!
//! Triangles whose screen bounding box exceeds [`WarpParams::max_triangle_px`] are dropped
//! (they become holes, which the ray tracer fills): it bounds the work when a camera teleports
//! or passes through geometry.

use std::sync::atomic::{AtomicU64, Ordering};

use glam::DVec3;
use glimpse_common::camera::Camera;
use glimpse_common::frame::{BACKGROUND_ID, Frame, MaterialClass, PixelMask};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::flow::{CameraXform, near_plane};

/// Parameters of the 3D warp (B3), with the docs/render-spec.md defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WarpParams {
    /// Connectivity factor κ of the reconstruction mesh.
    pub kappa: f64,
    /// |n·v| assumed for every sample (frames carry no normals); floored at 0.1.
    pub normal_dot_view: f64,
    /// Near plane as a fraction of the keyframe's largest finite depth.
    pub near_rel: f64,
    /// Copy the keyframe bit for bit when the target camera equals its camera.
    pub identity_shortcut: bool,
    /// Splat every sample as a point as well as rasterising the mesh.
    pub point_splats: bool,
    /// Triangles whose screen bounding box covers more pixels than this are left as holes.
    pub max_triangle_px: f64,
}

impl Default for WarpParams {
    fn default() -> Self {
        WarpParams {
            kappa: 2.0,
            normal_dot_view: 0.25,
            near_rel: 1e-4,
            identity_shortcut: true,
            point_splats: true,
            max_triangle_px: 4096.0,
        }
    }
}

/// A keyframe warped into a target camera: one entry per target pixel, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct WarpedFrame {
    /// The target camera.
    pub(crate) camera: Camera,
    /// Linear RGB radiance (0 in holes).
    pub radiance: Vec<[f32; 3]>,
    /// View depth in the target camera, metres; +∞ for background and holes.
    pub depth: Vec<f32>,
    /// Object id ([`BACKGROUND_ID`] for background and holes).
    pub object_id: Vec<u32>,
    pub material_class: Vec<MaterialClass>,
    /// Target area of the winning triangle over 0.5 px² (1 for points and copies, 0 in holes):
    /// how much the keyframe was magnified here.
    pub stretch: Vec<f32>,
    /// Pixel flow source → target in pixels (x right, y down): the target pixel centre minus
    /// the keyframe position of the surface point seen there; 0 in holes.
    pub flow: Vec<[f32; 2]>,
    /// Pixels no primitive reached.
    pub holes: PixelMask,
}

impl WarpedFrame {
    /// A frame that is all holes.
    pub fn all_holes(camera: &Camera) -> WarpedFrame {
        let n = camera.width as usize * camera.height as usize;
        WarpedFrame {
            camera: *camera,
            radiance: vec![[0.0; 3]; n],
            depth: vec![f32::INFINITY; n],
            object_id: vec![BACKGROUND_ID; n],
            material_class: vec![MaterialClass::Diffuse; n],
            stretch: vec![0.0; n],
            flow: vec![[0.0; 2]; n],
            holes: PixelMask::full(camera.width, camera.height),
        }
    }

    pub(crate) fn width(&self) -> u32 {
        self.camera.width
    }
    pub(crate) fn height(&self) -> u32 {
        self.camera.height
    }
    pub fn pixel_count(&self) -> usize {
        self.radiance.len()
    }
}

/// True when two cameras are the same to within 1e-9 in every entry of their camera-to-world
/// matrices and intrinsics (B3.6).
pub(crate) fn same_camera(a: &Camera, b: &Camera) -> bool {
    if a.width != b.width || a.height != b.height || (a.yfov_deg - b.yfov_deg).abs() >= 1e-9 {
        return false;
    }
    let ma = glam::DMat3::from_quat(a.rotation);
    let mb = glam::DMat3::from_quat(b.rotation);
    let rot = (ma - mb).to_cols_array().iter().all(|v| v.abs() < 1e-9);
    rot && (a.position - b.position).abs().max_element() < 1e-9
}

const INVALID: u8 = 0;
const FINITE: u8 = 1;
const BACKGROUND: u8 = 2;

/// Connectivity bits of a sample p (row width w): to p+1, p+w, p+w+1, and p+1 to p+w.
const RIGHT: u8 = 1;
const DOWN: u8 = 2;
const DIAG: u8 = 4;
const ANTI: u8 = 8;

/// A keyframe sample in world space (first pass, for connectivity).
#[derive(Clone, Copy)]
struct Surfel {
    /// World point, or for background the direction of the pixel's ray.
    world: DVec3,
    /// Expected spacing s_p of neighbouring samples on the surface, metres.
    spacing: f64,
    kind: u8,
}

/// A keyframe sample projected into the target, 16 bytes: the warp is memory-bound, and f32
/// positions keep 1e-4 px at 2K (the edge functions are evaluated in f64 from them; a
/// keyframe warped to its own camera lands exactly on the f32 pixel centres).
#[derive(Clone, Copy)]
struct Sample {
    /// Target screen position.
    tx: f32,
    ty: f32,
    /// Target view depth (+∞ for background).
    depth: f32,
    kind: u8,
    /// Projected in front of the target camera.
    projected: bool,
    /// [`RIGHT`] | [`DOWN`] | [`DIAG`] | [`ANTI`] mesh connectivity.
    conn: u8,
}

fn connected(a: &Surfel, b: &Surfel, id_a: u32, id_b: u32, kappa: f64) -> bool {
    match (a.kind, b.kind) {
        (FINITE, FINITE) => {
            if id_a == BACKGROUND_ID || id_a != id_b {
                return false;
            }
            let limit = kappa * a.spacing.max(b.spacing);
            (a.world - b.world).length_squared() <= limit * limit
        }
        (BACKGROUND, BACKGROUND) => true,
        _ => false,
    }
}

struct Mesh {
    samples: Vec<Sample>,
    width: usize,
}

impl Mesh {
    /// The triangles (vertex indices) of quad `q` (top-left sample index), by half: a–d
    /// diagonal first, else b–c; a triangle only when its three edges are connected and its
    /// vertices project in front of the target.
    #[inline]
    fn quad_triangles(&self, q: usize) -> [Option<[usize; 3]>; 2] {
        let s = &self.samples;
        let (a, b) = (q, q + 1);
        let (c, d) = (q + self.width, q + self.width + 1);
        let (ca, cb, cc) = (s[a].conn, s[b].conn, s[c].conn);
        let ab = ca & RIGHT != 0;
        let ac = ca & DOWN != 0;
        let bd = cb & DOWN != 0;
        let cd = cc & RIGHT != 0;
        let mut out = [None, None];
        if ca & DIAG != 0 {
            if ab && bd {
                out[0] = Some([a, b, d]);
            }
            if cd && ac {
                out[1] = Some([a, d, c]);
            }
        } else if ca & ANTI != 0 {
            if ab && ac {
                out[0] = Some([a, b, c]);
            }
            if bd && cd {
                out[1] = Some([b, d, c]);
            }
        }
        for t in out.iter_mut() {
            if let Some(v) = t
                && !v.iter().all(|&i| s[i].projected)
            {
                *t = None;
            }
        }
        out
    }
}

/// ⌊v⌋ and ⌈v⌉ as integers without a libm call (saturating for huge v; v is finite).
#[inline]
fn floor_i(v: f64) -> i64 {
    let i = v as i64;
    if (i as f64) > v { i - 1 } else { i }
}
#[inline]
fn ceil_i(v: f64) -> i64 {
    let i = v as i64;
    if (i as f64) < v { i + 1 } else { i }
}

/// Edge function of the directed edge i→j at point (px, py), evaluated with the endpoints in
/// index order so that the two triangles sharing an edge get exactly opposite values.
#[inline]
fn edge(s: &[Sample], i: usize, j: usize, px: f64, py: f64) -> f64 {
    let raw = |i: usize, j: usize| {
        let (ax, ay) = (s[i].tx as f64, s[i].ty as f64);
        let (bx, by) = (s[j].tx as f64, s[j].ty as f64);
        (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    };
    if i < j { raw(i, j) } else { -raw(j, i) }
}

/// Top-left rule: a pixel centre exactly on edge i→j (of a positively oriented triangle)
/// belongs to it iff this holds; the reversed edge gets the opposite answer.
#[inline]
fn owns_edge(s: &[Sample], i: usize, j: usize) -> bool {
    let dx = s[j].tx as f64 - s[i].tx as f64;
    let dy = s[j].ty as f64 - s[i].ty as f64;
    dy > 0.0 || (dy == 0.0 && dx < 0.0)
}

/// A triangle ready to rasterise: positively oriented vertices.
struct Oriented {
    v: [usize; 3],
    owns: [bool; 3],
    /// Twice the target area (> 0).
    area2: f64,
}

#[inline]
fn orient(s: &[Sample], v: [usize; 3]) -> Option<Oriented> {
    let [a, b, c] = v;
    let (ax, ay) = (s[a].tx as f64, s[a].ty as f64);
    let (bx, by) = (s[b].tx as f64 - ax, s[b].ty as f64 - ay);
    let (cx, cy) = (s[c].tx as f64 - ax, s[c].ty as f64 - ay);
    let area2 = bx * cy - by * cx;
    if !(area2.is_finite() && area2 != 0.0) {
        return None;
    }
    let v = if area2 > 0.0 { [a, b, c] } else { [a, c, b] };
    Some(Oriented {
        v,
        owns: [
            owns_edge(s, v[1], v[2]),
            owns_edge(s, v[2], v[0]),
            owns_edge(s, v[0], v[1]),
        ],
        area2: area2.abs(),
    })
}

/// The target pixels whose centres the triangle's bounding box contains (inclusive ranges),
/// or `None` if empty or larger than `max_px`.
#[inline]
fn pixel_box(s: &[Sample], v: [usize; 3], tw: usize, th: usize, max_px: f64) -> Option<[usize; 4]> {
    let xs = [s[v[0]].tx as f64, s[v[1]].tx as f64, s[v[2]].tx as f64];
    let ys = [s[v[0]].ty as f64, s[v[1]].ty as f64, s[v[2]].ty as f64];
    let (minx, maxx) = (xs[0].min(xs[1]).min(xs[2]), xs[0].max(xs[1]).max(xs[2]));
    let (miny, maxy) = (ys[0].min(ys[1]).min(ys[2]), ys[0].max(ys[1]).max(ys[2]));
    // Pixel px's centre is px + ½.
    let x0 = ceil_i(minx - 0.5).max(0);
    let x1 = floor_i(maxx - 0.5).min(tw as i64 - 1);
    let y0 = ceil_i(miny - 0.5).max(0);
    let y1 = floor_i(maxy - 0.5).min(th as i64 - 1);
    if x0 > x1 || y0 > y1 {
        return None;
    }
    if ((x1 - x0 + 1) as f64) * ((y1 - y0 + 1) as f64) > max_px {
        return None;
    }
    Some([x0 as usize, x1 as usize, y0 as usize, y1 as usize])
}

/// Screen-space barycentrics of pixel (px, py) in `r`, or `None` if the top-left rule says the
/// centre is outside.
#[inline]
fn coverage(s: &[Sample], r: &Oriented, px: usize, py: usize) -> Option<[f64; 3]> {
    let (e, sum) = edge_values(s, r, px, py)?;
    Some([e[0] / sum, e[1] / sum, e[2] / sum])
}

/// The three edge functions at pixel (px, py) and their sum (twice the area), if the centre is
/// inside under the top-left rule.
#[inline]
fn edge_values(s: &[Sample], r: &Oriented, px: usize, py: usize) -> Option<([f64; 3], f64)> {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let [a, b, c] = r.v;
    let e = [
        edge(s, b, c, x, y),
        edge(s, c, a, x, y),
        edge(s, a, b, x, y),
    ];
    for k in 0..3 {
        if e[k] < 0.0 || (e[k] == 0.0 && !r.owns[k]) {
            return None;
        }
    }
    let sum = e[0] + e[1] + e[2];
    if sum.is_nan() || sum <= 0.0 {
        return None;
    }
    Some((e, sum))
}

/// Perspective-correct weights and view depth from screen barycentrics.
#[inline]
fn perspective(s: &[Sample], v: [usize; 3], l: [f64; 3]) -> ([f64; 3], f32) {
    if s[v[0]].kind == BACKGROUND {
        return (l, f32::INFINITY);
    }
    let q = [
        l[0] / s[v[0]].depth as f64,
        l[1] / s[v[1]].depth as f64,
        l[2] / s[v[2]].depth as f64,
    ];
    let inv = q[0] + q[1] + q[2];
    ([q[0] / inv, q[1] / inv, q[2] / inv], (1.0 / inv) as f32)
}

#[inline]
fn key(depth: f32, prim: u32) -> u64 {
    ((depth.to_bits() as u64) << 32) | prim as u64
}

/// Warp `source` into `target` (B3). Never panics: buffers that do not match the source
/// camera, or a target that sees nothing of the keyframe, give an all-hole frame.
pub fn warp_frame(source: &Frame, target: &Camera, params: &WarpParams) -> WarpedFrame {
    let (sw, sh) = (source.width() as usize, source.height() as usize);
    let n = sw * sh;
    if source.radiance.len() != n
        || source.depth.len() != n
        || source.object_id.len() != n
        || source.material_class.len() != n
    {
        tracing::warn!("warp: source buffers do not match its {sw}×{sh} camera; all holes");
        return WarpedFrame::all_holes(target);
    }
    if params.identity_shortcut && same_camera(&source.camera, target) {
        return identity_copy(source);
    }
    let (tw, th) = (target.width as usize, target.height as usize);
    let tn = tw * th;
    let src = CameraXform::new(&source.camera);
    let dst = CameraXform::new(target);
    let near = near_plane(&source.depth, params.near_rel);
    let alpha_px = 1.0 / src.focal_px();
    let spacing_per_depth = alpha_px / params.normal_dot_view.abs().max(0.1);
    let surfels = Surfels {
        source,
        src: &src,
        spacing_per_depth,
    };

    // Pass 0: per row, world points of this row and the next (for connectivity), then the
    // projections and mesh connectivity of this row.
    let samples = project_samples(&surfels, &dst, near, params.kappa);
    let mesh = Mesh { samples, width: sw };
    let empty = || -> Vec<AtomicU64> {
        (0..tn)
            .into_par_iter()
            .map(|_| AtomicU64::new(u64::MAX))
            .collect()
    };
    let (zbuf, pbuf) = (empty(), empty());

    // Pass 1: depth test of every primitive.
    if sw >= 2 && sh >= 2 {
        depth_test_triangles(&mesh, sh, (tw, th), params.max_triangle_px, &zbuf);
    }
    if params.point_splats {
        depth_test_points(&mesh.samples, (tw, th), &pbuf);
    }

    // Pass 2: re-evaluate each pixel's winner, straight into the output buffers.
    resolve_winners(
        &Winners {
            source,
            mesh: &mesh,
            zbuf: &zbuf,
            pbuf: &pbuf,
        },
        target,
    )
}

/// The keyframe's samples in world space: [`Surfels::surfel`] of each pixel.
struct Surfels<'a> {
    source: &'a Frame,
    src: &'a CameraXform,
    /// s_p / d_p: the expected sample spacing on a surface per metre of depth.
    spacing_per_depth: f64,
}

impl Surfels<'_> {
    #[inline]
    fn surfel(&self, i: usize) -> Surfel {
        let sw = self.source.width() as usize;
        let (x, y) = ((i % sw) as f64 + 0.5, (i / sw) as f64 + 0.5);
        let d = self.source.depth[i];
        if d == f32::INFINITY {
            Surfel {
                world: self.src.ray_through(x, y),
                spacing: 0.0,
                kind: BACKGROUND,
            }
        } else if d.is_finite() && d > 0.0 {
            Surfel {
                world: self.src.unproject(x, y, d as f64),
                spacing: d as f64 * self.spacing_per_depth,
                kind: FINITE,
            }
        } else {
            Surfel {
                world: DVec3::ZERO,
                spacing: 0.0,
                kind: INVALID,
            }
        }
    }
}

/// Pass 0: every keyframe sample's mesh connectivity and its projection into `dst`, a row
/// at a time in parallel.
fn project_samples(surfels: &Surfels<'_>, dst: &CameraXform, near: f64, kappa: f64) -> Vec<Sample> {
    let source = surfels.source;
    let (sw, sh) = (source.width() as usize, source.height() as usize);
    let ids = &source.object_id;
    let blank = Sample {
        tx: 0.0,
        ty: 0.0,
        depth: f32::INFINITY,
        kind: INVALID,
        projected: false,
        conn: 0,
    };
    let mut samples = vec![blank; sw * sh];
    samples
        .par_chunks_mut(sw.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            let here: Vec<Surfel> = (0..sw).map(|x| surfels.surfel(y * sw + x)).collect();
            let below: Vec<Surfel> = if y + 1 < sh {
                (0..sw).map(|x| surfels.surfel((y + 1) * sw + x)).collect()
            } else {
                Vec::new()
            };
            for (x, out) in row.iter_mut().enumerate() {
                let i = y * sw + x;
                let p = &here[x];
                let mut conn = 0;
                if x + 1 < sw && connected(p, &here[x + 1], ids[i], ids[i + 1], kappa) {
                    conn |= RIGHT;
                }
                if y + 1 < sh {
                    let j = i + sw;
                    if connected(p, &below[x], ids[i], ids[j], kappa) {
                        conn |= DOWN;
                    }
                    if x + 1 < sw {
                        if connected(p, &below[x + 1], ids[i], ids[j + 1], kappa) {
                            conn |= DIAG;
                        }
                        if connected(&here[x + 1], &below[x], ids[i + 1], ids[j], kappa) {
                            conn |= ANTI;
                        }
                    }
                }
                let projected = match p.kind {
                    BACKGROUND => dst.project_direction(p.world),
                    FINITE => dst.project(p.world, near),
                    _ => None,
                };
                *out = Sample {
                    kind: p.kind,
                    conn,
                    ..blank
                };
                if let Some(q) = projected {
                    let (tx, ty, depth) = (q.x as f32, q.y as f32, q.depth as f32);
                    if tx.is_finite() && ty.is_finite() && depth > 0.0 {
                        out.tx = tx;
                        out.ty = ty;
                        out.depth = depth;
                        out.projected = true;
                    }
                }
            }
        });
    samples
}

/// Pass 1, triangles: every mesh triangle's depth at the target pixel centres it covers,
/// `fetch_min`ed into `zbuf` (so the result is independent of the thread order). `sh`: the
/// keyframe's rows (at least 2).
fn depth_test_triangles(
    mesh: &Mesh,
    sh: usize,
    (tw, th): (usize, usize),
    max_triangle_px: f64,
    zbuf: &[AtomicU64],
) {
    let (s, sw) = (&mesh.samples[..], mesh.width);
    (0..sh - 1).into_par_iter().for_each(|y| {
        for x in 0..sw - 1 {
            let q = y * sw + x;
            for (half, tri) in mesh.quad_triangles(q).into_iter().enumerate() {
                let Some(v) = tri else { continue };
                let Some([x0, x1, y0, y1]) = pixel_box(s, v, tw, th, max_triangle_px) else {
                    continue;
                };
                let Some(r) = orient(s, v) else { continue };
                let prim = (2 * q + half) as u32;
                // 1/d′ is linear in screen space: d′ = Σe / Σ(e_k / d_k).
                let background = s[r.v[0]].kind == BACKGROUND;
                let inv = r.v.map(|k| 1.0 / s[k].depth as f64);
                for py in y0..=y1 {
                    for px in x0..=x1 {
                        if let Some((e, sum)) = edge_values(s, &r, px, py) {
                            let depth = if background {
                                f32::INFINITY
                            } else {
                                (sum / (e[0] * inv[0] + e[1] * inv[1] + e[2] * inv[2])) as f32
                            };
                            if depth > 0.0 {
                                zbuf[py * tw + px].fetch_min(key(depth, prim), Ordering::Relaxed);
                            }
                        }
                    }
                }
            }
        }
    });
}

/// Pass 1, points: every projected sample splatted into the target pixel containing it,
/// `fetch_min`ed into `pbuf` (primitive ids after the triangles').
fn depth_test_points(s: &[Sample], (tw, th): (usize, usize), pbuf: &[AtomicU64]) {
    let n = s.len();
    (0..n).into_par_iter().for_each(|i| {
        let p = &s[i];
        if !p.projected {
            return;
        }
        let (fx, fy) = (floor_i(p.tx as f64), floor_i(p.ty as f64));
        if fx >= 0 && fy >= 0 && fx < tw as i64 && fy < th as i64 {
            let t = fy as usize * tw + fx as usize;
            pbuf[t].fetch_min(key(p.depth, (2 * n + i) as u32), Ordering::Relaxed);
        }
    });
}

/// What pass 2 reads: the keyframe, its projected mesh and the two depth buffers of pass 1.
struct Winners<'a> {
    source: &'a Frame,
    mesh: &'a Mesh,
    zbuf: &'a [AtomicU64],
    pbuf: &'a [AtomicU64],
}

/// One target pixel of the output, as pass 2 writes it.
struct PixelOut<'a> {
    rgb: &'a mut [f32; 3],
    depth: &'a mut f32,
    id: &'a mut u32,
    class: &'a mut MaterialClass,
    stretch: &'a mut f32,
    flow: &'a mut [f32; 2],
    is_hole: &'a mut bool,
}

/// Pass 2: each target pixel's winning primitive re-evaluated into the output frame.
fn resolve_winners(winners: &Winners<'_>, target: &Camera) -> WarpedFrame {
    let tn = target.width as usize * target.height as usize;
    let mut out = WarpedFrame::all_holes(target);
    let mut hole = vec![true; tn];
    (
        out.radiance.par_iter_mut(),
        out.depth.par_iter_mut(),
        out.object_id.par_iter_mut(),
        out.material_class.par_iter_mut(),
        out.stretch.par_iter_mut(),
        out.flow.par_iter_mut(),
        hole.par_iter_mut(),
    )
        .into_par_iter()
        .enumerate()
        .for_each(|(t, (rgb, depth, id, class, stretch, flow, is_hole))| {
            let pixel = PixelOut {
                rgb,
                depth,
                id,
                class,
                stretch,
                flow,
                is_hole,
            };
            winners.resolve_pixel(t, target.width as usize, pixel);
        });
    let mut holes = PixelMask::empty(target.width, target.height);
    for (t, &h) in hole.iter().enumerate() {
        if !h {
            continue;
        }
        holes.set(t, true);
    }
    out.holes = holes;
    out
}

impl Winners<'_> {
    /// Target pixel `t` (of a row `tw` wide): the point's sample or the triangle's
    /// interpolation, whichever won; untouched (a hole) when nothing reached it.
    #[inline]
    fn resolve_pixel(&self, t: usize, tw: usize, out: PixelOut<'_>) {
        let (source, mesh) = (self.source, self.mesh);
        let s = &mesh.samples[..];
        let ids = &source.object_id;
        let (sw, n) = (mesh.width, s.len());
        let centre = |i: usize| ((i % sw) as f64 + 0.5, (i / sw) as f64 + 0.5);
        let (kt, kp) = (
            self.zbuf[t].load(Ordering::Relaxed),
            self.pbuf[t].load(Ordering::Relaxed),
        );
        let (tx, ty) = ((t % tw) as f64 + 0.5, (t / tw) as f64 + 0.5);
        // The triangle's winner, re-evaluated (it was drawn in pass 1 by the same
        // arithmetic, so this succeeds).
        let tri = (kt != u64::MAX)
            .then(|| {
                let prim = (kt & 0xFFFF_FFFF) as usize;
                let v = mesh.quad_triangles(prim / 2)[prim % 2]?;
                let r = orient(s, v)?;
                let l = coverage(s, &r, t % tw, t / tw)?;
                Some((r, l))
            })
            .flatten();
        // A point wins only where no triangle covers the centre, or if it is of another
        // object and nearer.
        if kp != u64::MAX {
            let i = (kp & 0xFFFF_FFFF) as usize - 2 * n;
            let point_wins = match &tri {
                None => true,
                Some((r, _)) => {
                    let dt = f32::from_bits((kt >> 32) as u32);
                    ids[i] != ids[r.v[0]] && s[i].depth < dt
                }
            };
            if point_wins {
                let (sx, sy) = centre(i);
                *out.rgb = source.radiance[i];
                *out.depth = s[i].depth;
                *out.id = ids[i];
                *out.class = source.material_class[i];
                *out.stretch = 1.0;
                *out.flow = [(s[i].tx as f64 - sx) as f32, (s[i].ty as f64 - sy) as f32];
                *out.is_hole = false;
                return;
            }
        }
        let Some((r, l)) = tri else { return };
        let (w, _) = perspective(s, r.v, l);
        let mut acc = [0.0f64; 3];
        let (mut sx, mut sy) = (0.0, 0.0);
        let mut best = 0;
        for k in 0..3 {
            let c = source.radiance[r.v[k]];
            for ch in 0..3 {
                acc[ch] += w[k] * c[ch] as f64;
            }
            let (cx, cy) = centre(r.v[k]);
            sx += w[k] * cx;
            sy += w[k] * cy;
            if w[k] > w[best] {
                best = k;
            }
        }
        *out.rgb = [acc[0] as f32, acc[1] as f32, acc[2] as f32];
        *out.depth = f32::from_bits((kt >> 32) as u32);
        *out.id = ids[r.v[0]];
        *out.class = source.material_class[r.v[best]];
        *out.stretch = r.area2 as f32;
        *out.flow = [(tx - sx) as f32, (ty - sy) as f32];
        *out.is_hole = false;
    }
}

/// B3.6: the keyframe itself. Pixels with an invalid depth (NaN, ≤ 0) are holes.
fn identity_copy(source: &Frame) -> WarpedFrame {
    let n = source.pixel_count();
    let mut holes = PixelMask::empty(source.width(), source.height());
    for (i, d) in source.depth.iter().enumerate() {
        if d.is_nan() || *d <= 0.0 {
            holes.set(i, true);
        }
    }
    WarpedFrame {
        camera: source.camera,
        radiance: source.radiance.clone(),
        depth: source.depth.clone(),
        object_id: source.object_id.clone(),
        material_class: source.material_class.clone(),
        stretch: vec![1.0; n],
        flow: vec![[0.0; 2]; n],
        holes,
    }
}
