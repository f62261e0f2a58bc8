//! 3D warping of a ray-traced keyframe into another camera (render-spec B3).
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
//!   object and nearer [D]: in minified and grazing regions many points of the triangle's own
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

/// Parameters of the 3D warp (B3), with the render-spec defaults.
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
    pub camera: Camera,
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

    pub fn width(&self) -> u32 {
        self.camera.width
    }
    pub fn height(&self) -> u32 {
        self.camera.height
    }
    pub fn pixel_count(&self) -> usize {
        self.radiance.len()
    }
    pub fn is_hole(&self, i: usize) -> bool {
        self.holes.get(i)
    }
}

/// True when two cameras are the same to within 1e-9 in every entry of their camera-to-world
/// matrices and intrinsics (B3.6).
pub fn same_camera(a: &Camera, b: &Camera) -> bool {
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

/// One keyframe sample prepared for the mesh.
#[derive(Clone, Copy)]
struct Sample {
    /// World point, or for background the direction of the pixel's ray.
    world: DVec3,
    /// Expected spacing s_p of neighbouring samples on the surface, metres.
    spacing: f64,
    /// Target screen position and view depth (+∞ for background).
    tx: f64,
    ty: f64,
    inv_depth: f64,
    depth: f32,
    kind: u8,
    /// Projected in front of the target camera.
    projected: bool,
}

struct Mesh<'a> {
    samples: Vec<Sample>,
    ids: &'a [u32],
    width: usize,
    kappa: f64,
}

impl Mesh<'_> {
    fn connected(&self, p: usize, q: usize) -> bool {
        let (a, b) = (&self.samples[p], &self.samples[q]);
        match (a.kind, b.kind) {
            (FINITE, FINITE) => {
                let id = self.ids[p];
                if id == BACKGROUND_ID || id != self.ids[q] {
                    return false;
                }
                let limit = self.kappa * a.spacing.max(b.spacing);
                (a.world - b.world).length_squared() <= limit * limit
            }
            (BACKGROUND, BACKGROUND) => true,
            _ => false,
        }
    }

    /// The triangles (vertex indices) of quad `q` (top-left sample index), by half: a–d
    /// diagonal first, else b–c; a triangle only when its three edges are connected and its
    /// vertices project in front of the target.
    fn quad_triangles(&self, q: usize) -> [Option<[usize; 3]>; 2] {
        let (a, b) = (q, q + 1);
        let (c, d) = (q + self.width, q + self.width + 1);
        let mut out = [None, None];
        if self.connected(a, d) {
            if self.connected(a, b) && self.connected(b, d) {
                out[0] = Some([a, b, d]);
            }
            if self.connected(d, c) && self.connected(a, c) {
                out[1] = Some([a, d, c]);
            }
        } else if self.connected(b, c) {
            if self.connected(a, b) && self.connected(a, c) {
                out[0] = Some([a, b, c]);
            }
            if self.connected(b, d) && self.connected(d, c) {
                out[1] = Some([b, d, c]);
            }
        }
        for t in out.iter_mut() {
            if let Some(v) = t
                && !v.iter().all(|&i| self.samples[i].projected)
            {
                *t = None;
            }
        }
        out
    }
}

/// Edge function of the directed edge i→j at point (px, py), evaluated with the endpoints in
/// index order so that the two triangles sharing an edge get exactly opposite values.
#[inline]
fn edge(s: &[Sample], i: usize, j: usize, px: f64, py: f64) -> f64 {
    let raw = |i: usize, j: usize| {
        let (a, b) = (&s[i], &s[j]);
        (b.tx - a.tx) * (py - a.ty) - (b.ty - a.ty) * (px - a.tx)
    };
    if i < j { raw(i, j) } else { -raw(j, i) }
}

/// Top-left rule: a pixel centre exactly on edge i→j (of a positively oriented triangle)
/// belongs to it iff this holds; the reversed edge gets the opposite answer.
#[inline]
fn owns_edge(s: &[Sample], i: usize, j: usize) -> bool {
    let dx = s[j].tx - s[i].tx;
    let dy = s[j].ty - s[i].ty;
    dy > 0.0 || (dy == 0.0 && dx < 0.0)
}

/// A triangle ready to rasterise: positively oriented vertices.
struct Raster {
    v: [usize; 3],
    owns: [bool; 3],
    x0: usize,
    x1: usize,
    y0: usize,
    y1: usize,
    /// Twice the signed target area (> 0).
    area2: f64,
}

fn setup(s: &[Sample], v: [usize; 3], tw: usize, th: usize, max_px: f64) -> Option<Raster> {
    let [a, b, c] = v;
    let area2 = (s[b].tx - s[a].tx) * (s[c].ty - s[a].ty) - (s[b].ty - s[a].ty) * (s[c].tx - s[a].tx);
    if !(area2.is_finite() && area2 != 0.0) {
        return None;
    }
    let v = if area2 > 0.0 { [a, b, c] } else { [a, c, b] };
    let area2 = area2.abs();
    let xs = [s[v[0]].tx, s[v[1]].tx, s[v[2]].tx];
    let ys = [s[v[0]].ty, s[v[1]].ty, s[v[2]].ty];
    let (minx, maxx) = (xs[0].min(xs[1]).min(xs[2]), xs[0].max(xs[1]).max(xs[2]));
    let (miny, maxy) = (ys[0].min(ys[1]).min(ys[2]), ys[0].max(ys[1]).max(ys[2]));
    // Pixel px's centre is px + ½.
    let x0 = (minx - 0.5).ceil().max(0.0);
    let x1 = (maxx - 0.5).floor().min(tw as f64 - 1.0);
    let y0 = (miny - 0.5).ceil().max(0.0);
    let y1 = (maxy - 0.5).floor().min(th as f64 - 1.0);
    if !(x0 <= x1 && y0 <= y1) {
        return None;
    }
    if (x1 - x0 + 1.0) * (y1 - y0 + 1.0) > max_px {
        return None;
    }
    Some(Raster {
        v,
        owns: [
            owns_edge(s, v[1], v[2]),
            owns_edge(s, v[2], v[0]),
            owns_edge(s, v[0], v[1]),
        ],
        x0: x0 as usize,
        x1: x1 as usize,
        y0: y0 as usize,
        y1: y1 as usize,
        area2,
    })
}

/// Screen-space barycentrics of pixel (px, py) in `r`, or `None` if the top-left rule says the
/// centre is outside.
#[inline]
fn coverage(s: &[Sample], r: &Raster, px: usize, py: usize) -> Option<[f64; 3]> {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let [a, b, c] = r.v;
    let e = [edge(s, b, c, x, y), edge(s, c, a, x, y), edge(s, a, b, x, y)];
    for k in 0..3 {
        if e[k] < 0.0 || (e[k] == 0.0 && !r.owns[k]) {
            return None;
        }
    }
    let sum = e[0] + e[1] + e[2];
    if !(sum > 0.0) {
        return None;
    }
    Some([e[0] / sum, e[1] / sum, e[2] / sum])
}

/// Perspective-correct weights and view depth from screen barycentrics.
#[inline]
fn perspective(s: &[Sample], v: [usize; 3], l: [f64; 3]) -> ([f64; 3], f32) {
    if s[v[0]].kind == BACKGROUND {
        return (l, f32::INFINITY);
    }
    let q = [
        l[0] * s[v[0]].inv_depth,
        l[1] * s[v[1]].inv_depth,
        l[2] * s[v[2]].inv_depth,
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

    let samples: Vec<Sample> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (x, y) = ((i % sw) as f64 + 0.5, (i / sw) as f64 + 0.5);
            let d = source.depth[i];
            let mut s = Sample {
                world: DVec3::ZERO,
                spacing: 0.0,
                tx: 0.0,
                ty: 0.0,
                inv_depth: 0.0,
                depth: f32::INFINITY,
                kind: INVALID,
                projected: false,
            };
            let projected = if d == f32::INFINITY {
                s.kind = BACKGROUND;
                s.world = src.ray_through(x, y);
                dst.project_direction(s.world)
            } else if d.is_finite() && d > 0.0 {
                s.kind = FINITE;
                s.world = src.unproject(x, y, d as f64);
                s.spacing = d as f64 * spacing_per_depth;
                dst.project(s.world, near)
            } else {
                None
            };
            if let Some(p) = projected
                && p.x.is_finite()
                && p.y.is_finite()
            {
                s.tx = p.x;
                s.ty = p.y;
                s.depth = p.depth as f32;
                s.inv_depth = 1.0 / p.depth;
                s.projected = s.depth > 0.0;
            }
            s
        })
        .collect();
    let mesh = Mesh {
        samples,
        ids: &source.object_id,
        width: sw,
        kappa: params.kappa,
    };
    let s = &mesh.samples[..];
    let zbuf: Vec<AtomicU64> = (0..tn).map(|_| AtomicU64::new(u64::MAX)).collect();
    let pbuf: Vec<AtomicU64> = (0..tn).map(|_| AtomicU64::new(u64::MAX)).collect();

    // Pass 1: depth test of every primitive.
    if sw >= 2 && sh >= 2 {
        (0..sh - 1).into_par_iter().for_each(|y| {
            for x in 0..sw - 1 {
                let q = y * sw + x;
                for (half, tri) in mesh.quad_triangles(q).into_iter().enumerate() {
                    let Some(v) = tri else { continue };
                    let Some(r) = setup(s, v, tw, th, params.max_triangle_px) else {
                        continue;
                    };
                    let prim = (2 * q + half) as u32;
                    for py in r.y0..=r.y1 {
                        for px in r.x0..=r.x1 {
                            if let Some(l) = coverage(s, &r, px, py) {
                                let (_, depth) = perspective(s, r.v, l);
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
    if params.point_splats {
        (0..n).into_par_iter().for_each(|i| {
            let p = &s[i];
            if !p.projected {
                return;
            }
            let (fx, fy) = (p.tx.floor(), p.ty.floor());
            if fx >= 0.0 && fy >= 0.0 && fx < tw as f64 && fy < th as f64 {
                let t = fy as usize * tw + fx as usize;
                pbuf[t].fetch_min(key(p.depth, (2 * n + i) as u32), Ordering::Relaxed);
            }
        });
    }

    // Pass 2: re-evaluate each pixel's winner.
    #[derive(Clone, Copy)]
    struct Resolved {
        rgb: [f32; 3],
        depth: f32,
        id: u32,
        class: MaterialClass,
        stretch: f32,
        flow: [f32; 2],
        hole: bool,
    }
    let hole = Resolved {
        rgb: [0.0; 3],
        depth: f32::INFINITY,
        id: BACKGROUND_ID,
        class: MaterialClass::Diffuse,
        stretch: 0.0,
        flow: [0.0; 2],
        hole: true,
    };
    let centre = |i: usize| ((i % sw) as f64 + 0.5, (i / sw) as f64 + 0.5);
    let resolved: Vec<Resolved> = (0..tn)
        .into_par_iter()
        .map(|t| {
            let (kt, kp) = (zbuf[t].load(Ordering::Relaxed), pbuf[t].load(Ordering::Relaxed));
            let k = if kt == u64::MAX {
                kp
            } else if kp == u64::MAX {
                kt
            } else {
                let dt = f32::from_bits((kt >> 32) as u32) as f64;
                let i = (kp & 0xFFFF_FFFF) as usize - 2 * n;
                let dp = s[i].depth as f64;
                let tri_id = source.object_id[tri_vertex(&mesh, (kt & 0xFFFF_FFFF) as usize)];
                if source.object_id[i] != tri_id && dp < dt { kp } else { kt }
            };
            if k == u64::MAX {
                return hole;
            }
            let depth = f32::from_bits((k >> 32) as u32);
            let prim = (k & 0xFFFF_FFFF) as usize;
            let (tx, ty) = ((t % tw) as f64 + 0.5, (t / tw) as f64 + 0.5);
            if prim >= 2 * n {
                let i = prim - 2 * n;
                let (sx, sy) = centre(i);
                return Resolved {
                    rgb: source.radiance[i],
                    depth: s[i].depth,
                    id: source.object_id[i],
                    class: source.material_class[i],
                    stretch: 1.0,
                    flow: [(s[i].tx - sx) as f32, (s[i].ty - sy) as f32],
                    hole: false,
                };
            }
            let (q, half) = (prim / 2, prim % 2);
            // The winner was drawn in pass 1 by the same arithmetic, so these all succeed.
            let Some(v) = mesh.quad_triangles(q)[half] else { return hole };
            let Some(r) = setup(s, v, tw, th, f64::INFINITY) else { return hole };
            let Some(l) = coverage(s, &r, t % tw, t / tw) else { return hole };
            let (w, _) = perspective(s, r.v, l);
            let mut rgb = [0.0f64; 3];
            let (mut sx, mut sy) = (0.0, 0.0);
            let mut best = 0;
            for k in 0..3 {
                let c = source.radiance[r.v[k]];
                for ch in 0..3 {
                    rgb[ch] += w[k] * c[ch] as f64;
                }
                let (cx, cy) = centre(r.v[k]);
                sx += w[k] * cx;
                sy += w[k] * cy;
                if w[k] > w[best] {
                    best = k;
                }
            }
            Resolved {
                rgb: [rgb[0] as f32, rgb[1] as f32, rgb[2] as f32],
                depth,
                id: source.object_id[r.v[0]],
                class: source.material_class[r.v[best]],
                stretch: r.area2 as f32,
                flow: [(tx - sx) as f32, (ty - sy) as f32],
                hole: false,
            }
        })
        .collect();

    let mut out = WarpedFrame {
        camera: *target,
        radiance: Vec::with_capacity(tn),
        depth: Vec::with_capacity(tn),
        object_id: Vec::with_capacity(tn),
        material_class: Vec::with_capacity(tn),
        stretch: Vec::with_capacity(tn),
        flow: Vec::with_capacity(tn),
        holes: PixelMask::empty(target.width, target.height),
    };
    for (t, r) in resolved.iter().enumerate() {
        out.radiance.push(r.rgb);
        out.depth.push(r.depth);
        out.object_id.push(r.id);
        out.material_class.push(r.class);
        out.stretch.push(r.stretch);
        out.flow.push(r.flow);
        if r.hole {
            out.holes.set(t, true);
        }
    }
    out
}

/// The first vertex of triangle primitive `prim` (its object id is the triangle's).
fn tri_vertex(mesh: &Mesh, prim: usize) -> usize {
    let (q, half) = (prim / 2, prim % 2);
    match mesh.quad_triangles(q)[half] {
        Some(v) => v[0],
        None => q,
    }
}

/// B3.6: the keyframe itself. Pixels with an invalid depth (NaN, ≤ 0) are holes.
fn identity_copy(source: &Frame) -> WarpedFrame {
    let n = source.pixel_count();
    let mut holes = PixelMask::empty(source.width(), source.height());
    for (i, d) in source.depth.iter().enumerate() {
        if !(*d > 0.0) {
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
