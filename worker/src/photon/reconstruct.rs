//! Vertex irradiance from pooled accumulators (docs/render-spec.md A4.2) and its Gouraud interpolation
//! at a ray hit (A8): the renderer's indirect-diffuse hook is `VertexIrradiance::at`.
//!
//! Two estimates: [`VertexIrradiance::reconstruct`], each vertex's own deposits over its area
//! (the element-resolution histogram, exact in total flux; diagnostics and tests), and
//! `VertexIrradiance::density_estimate`, the kernel density estimate every delivered frame
//! uses — an adaptive kernel over the surface whose bandwidth shrinks as photons grow
//! (docs/render-spec.md A4.3).

use super::accum::{ElemAccum, FIXED_ONE};
use super::mesh::LightingMesh;
use super::temporal::Windows;

/// First bytes of a stored mesh solution ([`VertexIrradiance::to_bytes`]).
const SOLUTION_MAGIC: &[u8; 8] = b"GLMSOL01";

/// One frame's accumulators as reconstruction and temporal collection read them.
#[derive(Clone, Copy, Debug)]
pub struct FrameData<'a> {
    /// Dense, one per element (indirect or direct, as the caller chooses).
    pub accum: &'a [ElemAccum],
    /// N_f: photons traced for the frame (in this half, for even/odd).
    pub photons: u64,
    /// Φ_Y(f), W.
    pub phi_y: f64,
}

/// How frames inside a temporal window are weighted (A5.3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TemporalKernel {
    /// Every photon in the window counts equally (least variance; the default).
    #[default]
    Box,
    /// Frame weight 1 - |f-k|/(r+1), r the window's larger half-width.
    Tent,
}

/// Pooled corner flux Ĉ_{t,c}(W) in W (RGB) for element `t` over frames `lo..=hi` around `k`
/// (A4.2): Σ Φ_Y(f)·C̃(f) / Σ N_f, frames ascending, with the kernel's frame weights applied
/// to both sums.
fn pooled_corner_flux(
    frames: &[FrameData],
    t: usize,
    k: usize,
    lo: usize,
    hi: usize,
    kernel: TemporalKernel,
) -> [[f64; 3]; 3] {
    let mut sum = [[0.0f64; 3]; 3];
    let mut n = 0.0f64;
    let r = (k - lo).max(hi - k) as f64;
    for (f, fd) in frames.iter().enumerate().take(hi + 1).skip(lo) {
        let w = match kernel {
            TemporalKernel::Box => 1.0,
            TemporalKernel::Tent => 1.0 - (f as f64 - k as f64).abs() / (r + 1.0),
        };
        n += w * fd.photons as f64;
        let a = &fd.accum[t];
        let scale = w * fd.phi_y / FIXED_ONE;
        for (s, corner) in sum.iter_mut().zip(&a.corner) {
            for (x, &v) in s.iter_mut().zip(corner) {
                *x += scale * v as f64;
            }
        }
    }
    if n <= 0.0 {
        return [[0.0; 3]; 3];
    }
    let inv = 1.0 / n;
    sum.map(|c| c.map(|x| x * inv))
}

/// Photon deposits pooled over element `t`'s temporal window (the same frame weights as
/// [`pooled_corner_flux`]).
fn pooled_deposits(
    frames: &[FrameData],
    t: usize,
    k: usize,
    lo: usize,
    hi: usize,
    kernel: TemporalKernel,
) -> f64 {
    let r = (k - lo).max(hi - k) as f64;
    frames
        .iter()
        .enumerate()
        .take(hi + 1)
        .skip(lo)
        .map(|(f, fd)| {
            let w = match kernel {
                TemporalKernel::Box => 1.0,
                TemporalKernel::Tent => 1.0 - (f as f64 - k as f64).abs() / (r + 1.0),
            };
            w * fd.accum[t].n as f64
        })
        .sum()
}

/// The spatial kernel of [`VertexIrradiance::density_estimate`] (docs/render-spec.md A4.3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct SurfaceKernel {
    /// K = `scale`·N^(2/3): deposits a kernel should hold, N the deposits of the whole
    /// solution. The exponent is the mean-square-optimal rate of a 2-D density estimate
    /// (bandwidth ∝ N^(-1/6)), so noise and blur both vanish as N grows.
    pub(crate) scale: f64,
    /// Fewest deposits a kernel holds, whatever N.
    min_deposits: f64,
    /// Widest kernel radius, in element edges: bounds the blur of a dim region (and the
    /// neighbour lists); a larger one smooths low photon counts into blotches the AQM cannot
    /// see at low pixels-per-degree.
    max_radius_elements: f64,
}

impl Default for SurfaceKernel {
    fn default() -> Self {
        SurfaceKernel {
            scale: 0.25,
            min_deposits: 32.0,
            max_radius_elements: 3.0,
        }
    }
}

impl SurfaceKernel {
    /// Deposits each kernel holds for a solution of `total` deposits.
    fn deposits_per_kernel(&self, total: f64) -> f64 {
        (self.scale * total.max(0.0).powf(2.0 / 3.0)).max(self.min_deposits)
    }
}

/// Per-vertex irradiance E_v, W/m² (RGB).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VertexIrradiance {
    pub e: Vec<[f64; 3]>,
}

impl VertexIrradiance {
    /// Reconstruct frame `k`. `windows`: the temporal windows of frame `k` (per element
    /// offsets); `None` uses frame `k` alone.
    pub fn reconstruct(
        mesh: &LightingMesh,
        frames: &[FrameData],
        k: usize,
        windows: Option<&Windows>,
    ) -> Self {
        Self::reconstruct_with(mesh, frames, k, windows, TemporalKernel::Box)
    }

    /// [`Self::reconstruct`] with a choice of temporal kernel.
    pub fn reconstruct_with(
        mesh: &LightingMesh,
        frames: &[FrameData],
        k: usize,
        windows: Option<&Windows>,
        kernel: TemporalKernel,
    ) -> Self {
        let ne = mesh.element_count();
        let flux: Vec<[[f64; 3]; 3]> = (0..ne)
            .map(|t| {
                let (lo, hi) = match windows {
                    Some(w) => w.range(k, t),
                    None => (k, k),
                };
                pooled_corner_flux(frames, t, k, lo, hi, kernel)
            })
            .collect();
        Self::from_corner_flux(mesh, &flux)
    }

    /// The kernel density estimate of frame `k` (windows as in [`Self::reconstruct`]):
    /// at each vertex v, E_v = Σ_u w_u·F_u / Σ_u w_u·A_u over the vertices u of v's surface
    /// within the bandwidth h_v (F_u the pooled flux at u, A_u its area), with Epanechnikov
    /// weights w_u = 1 − d²/h_v². h_v is the radius holding [`SurfaceKernel::deposits_per_kernel`]
    /// deposits (at least one element edge, at most `max_radius_elements`). The neighbourhood
    /// is gathered over the welded mesh, so the kernel never crosses a crease or jumps to
    /// another object; the ratio form keeps a constant irradiance exact up to a boundary.
    pub(crate) fn density_estimate(
        mesh: &LightingMesh,
        frames: &[FrameData],
        k: usize,
        windows: Option<&Windows>,
        temporal: TemporalKernel,
        kernel: &SurfaceKernel,
    ) -> Self {
        use rayon::prelude::*;
        let range = |t: usize| match windows {
            Some(w) => w.range(k, t),
            None => (k, k),
        };
        let (flux, deposits): (Vec<[[f64; 3]; 3]>, Vec<f64>) = (0..mesh.element_count())
            .into_par_iter()
            .map(|t| {
                let (lo, hi) = range(t);
                (
                    pooled_corner_flux(frames, t, k, lo, hi, temporal),
                    pooled_deposits(frames, t, k, lo, hi, temporal),
                )
            })
            .unzip();
        let nv = mesh.vertex_count();
        let mut vert_flux = vec![[0.0f64; 3]; nv];
        let mut vert_deposits = vec![0.0f64; nv];
        for (v, (f, n)) in vert_flux.iter_mut().zip(&mut vert_deposits).enumerate() {
            for &(t, c) in mesh.incidence(v) {
                let ft = flux[t as usize][c as usize];
                for ch in 0..3 {
                    f[ch] += ft[ch];
                }
                *n += deposits[t as usize] / 3.0;
            }
        }
        let want = kernel.deposits_per_kernel(vert_deposits.iter().sum());
        let h_min = mesh.element_size.max(f64::MIN_POSITIVE);
        let h_max = h_min * kernel.max_radius_elements.max(1.0);
        let near = Neighbours::of(mesh, h_max);
        let e = (0..nv)
            .into_par_iter()
            .map(|v| {
                if mesh.vert_area[v] <= 0.0 {
                    return [0.0; 3];
                }
                let found = near.of_vertex(v);
                let mut held = 0.0;
                let mut h2 = h_max * h_max;
                for &(d2, u) in found {
                    held += vert_deposits[u as usize];
                    if held >= want {
                        h2 = d2 as f64;
                        break;
                    }
                }
                // Epanechnikov weights vanish at h: extend it a little past the last vertex
                // counted so that vertex still weighs in.
                let h2 = (h2 * 1.21).max(h_min * h_min);
                let (mut f, mut a) = ([0.0f64; 3], 0.0f64);
                for &(d2, u) in found {
                    let d2 = d2 as f64;
                    if d2 >= h2 {
                        break;
                    }
                    let w = 1.0 - d2 / h2;
                    let fu = vert_flux[u as usize];
                    for ch in 0..3 {
                        f[ch] += w * fu[ch];
                    }
                    a += w * mesh.vert_area[u as usize];
                }
                if a > 0.0 { f.map(|x| x / a) } else { [0.0; 3] }
            })
            .collect();
        VertexIrradiance { e }
    }

    /// E_v = Σ_{(t,c)→v} Ĉ_{t,c} / A_v, summed in stored incidence order (f64).
    fn from_corner_flux(mesh: &LightingMesh, flux: &[[[f64; 3]; 3]]) -> Self {
        let e = (0..mesh.vertex_count())
            .map(|v| {
                let a = mesh.vert_area[v];
                if a <= 0.0 {
                    return [0.0; 3];
                }
                let mut s = [0.0; 3];
                for &(t, c) in mesh.incidence(v) {
                    let f = flux[t as usize][c as usize];
                    for ch in 0..3 {
                        s[ch] += f[ch];
                    }
                }
                s.map(|x| x / a)
            })
            .collect();
        VertexIrradiance { e }
    }

    /// Stored form (a mesh solution in the cache): magic, vertex count, then E_v as
    /// little-endian f64 RGB triples, vertices in order (exact round trip).
    pub(crate) fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + self.e.len() * 24);
        out.extend_from_slice(SOLUTION_MAGIC);
        out.extend_from_slice(&(self.e.len() as u64).to_le_bytes());
        for v in &self.e {
            for x in v {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    /// Read [`Self::to_bytes`]; `vertices` is the mesh's vertex count it must match.
    pub(crate) fn from_bytes(bytes: &[u8], vertices: usize) -> Result<Self, String> {
        let body = bytes
            .strip_prefix(SOLUTION_MAGIC)
            .ok_or("not a mesh solution (bad magic)")?;
        if body.len() < 8 {
            return Err("mesh solution truncated".into());
        }
        let n = u64::from_le_bytes(body[..8].try_into().expect("8 bytes")) as usize;
        if n != vertices {
            return Err(format!(
                "mesh solution has {n} vertices, the lighting mesh {vertices}"
            ));
        }
        let data = &body[8..];
        if data.len() != n * 24 {
            return Err(format!(
                "mesh solution holds {} bytes for {n} vertices",
                data.len()
            ));
        }
        let f = |i: usize| f64::from_le_bytes(data[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
        let e = (0..n)
            .map(|v| [f(3 * v), f(3 * v + 1), f(3 * v + 2)])
            .collect();
        Ok(VertexIrradiance { e })
    }

    /// The irradiance on the mesh deformed to vertex areas `posed_area`
    /// ([`LightingMesh::posed_vertex_areas`]): the flux a vertex gathered spreads over its posed
    /// area, E_v·A_v/A'_v. (The density estimate's kernel keeps its rest-pose neighbourhood:
    /// exact where the area ratio is constant over a kernel, as under a uniform stretch.)
    pub fn on_posed_areas(mut self, mesh: &LightingMesh, posed_area: &[f64]) -> Self {
        for ((e, &rest), &posed) in self.e.iter_mut().zip(&mesh.vert_area).zip(posed_area) {
            let k = if posed > 0.0 { rest / posed } else { 0.0 };
            *e = e.map(|x| x * k);
        }
        self
    }

    /// Σ_v E_v·A_v: the flux the reconstruction holds, W (RGB).
    pub fn total_flux(&self, mesh: &LightingMesh) -> [f64; 3] {
        let mut s = [0.0; 3];
        for (e, a) in self.e.iter().zip(&mesh.vert_area) {
            for ch in 0..3 {
                s[ch] += e[ch] * a;
            }
        }
        s
    }

    /// Irradiance at a hit: global source triangle `src_tri`, barycentrics `(b1, b2)` of its
    /// second and third vertex (what the BVH returns). Gouraud interpolation in the element the
    /// point falls in.
    pub fn at(&self, mesh: &LightingMesh, src_tri: u32, b1: f32, b2: f32) -> [f32; 3] {
        if src_tri as usize >= mesh.src_tri.len() {
            return [0.0; 3];
        }
        let (elem, w) = mesh.locate(src_tri, b1, b2);
        let vs = mesh.elems[elem as usize];
        let mut out = [0.0f64; 3];
        for c in 0..3 {
            let e = self.e[vs[c] as usize];
            for ch in 0..3 {
                out[ch] += w[c] * e[ch];
            }
        }
        out.map(|x| x as f32)
    }

    /// The same for triangle `tri` of scene mesh `mesh_index`.
    pub fn at_mesh_tri(
        &self,
        mesh: &LightingMesh,
        mesh_index: usize,
        tri: usize,
        b1: f32,
        b2: f32,
    ) -> [f32; 3] {
        self.at(mesh, mesh.global_tri(mesh_index, tri), b1, b2)
    }
}

/// Every vertex's neighbours within a radius: the vertices reached breadth-first over the
/// welded elements through vertices within it, sorted by (squared distance, id). Built once
/// per mesh and radius (the mesh keeps the last one built), since a job reconstructs the same
/// mesh for every frame and noise test.
#[derive(Debug)]
pub(crate) struct Neighbours {
    radius: f64,
    start: Vec<u32>,
    /// (squared distance in m², vertex).
    list: Vec<(f32, u32)>,
}

/// Most neighbour entries a mesh keeps between calls (8 bytes each: 256 MiB).
const MAX_CACHED_NEIGHBOURS: usize = 32 << 20;

/// The last [`Neighbours`] built for a mesh (a clone of the mesh starts empty).
#[derive(Debug, Default)]
pub(crate) struct NeighbourCache(std::sync::Mutex<Option<std::sync::Arc<Neighbours>>>);

impl Clone for NeighbourCache {
    fn clone(&self) -> Self {
        NeighbourCache::default()
    }
}

impl Neighbours {
    /// The neighbours of `mesh`'s vertices within `radius` metres.
    pub(crate) fn of(mesh: &LightingMesh, radius: f64) -> std::sync::Arc<Neighbours> {
        let lock = || mesh.neighbours.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = lock().as_ref().filter(|n| n.radius == radius) {
            return n.clone();
        }
        // Built without the lock held: the build runs on the rayon pool, whose threads may
        // pick up another task that wants the lock. Two racing builds give equal lists.
        let built = std::sync::Arc::new(Self::build(mesh, radius));
        // Kept for the next call unless it is huge (a mesh near `max_elements`).
        if built.list.len() <= MAX_CACHED_NEIGHBOURS {
            *lock() = Some(built.clone());
        }
        built
    }

    fn of_vertex(&self, v: usize) -> &[(f32, u32)] {
        &self.list[self.start[v] as usize..self.start[v + 1] as usize]
    }

    fn build(mesh: &LightingMesh, radius: f64) -> Neighbours {
        use rayon::prelude::*;
        let nv = mesh.vertex_count();
        // Chunks of vertices, each with its own visit stamps (one allocation per chunk).
        const CHUNK: usize = 1024;
        let per_vertex: Vec<Vec<(f32, u32)>> = (0..nv.div_ceil(CHUNK))
            .into_par_iter()
            .flat_map_iter(|c| {
                let mut stamp = vec![0u32; nv];
                let mut queue = Vec::new();
                (c * CHUNK..((c + 1) * CHUNK).min(nv))
                    .enumerate()
                    .map(|(k, v)| gather(mesh, v, radius, &mut stamp, k as u32 + 1, &mut queue))
                    .collect::<Vec<_>>()
            })
            .collect();
        let mut start = Vec::with_capacity(nv + 1);
        let mut list = Vec::with_capacity(per_vertex.iter().map(Vec::len).sum());
        start.push(0);
        for found in per_vertex {
            list.extend(found);
            start.push(list.len() as u32);
        }
        Neighbours {
            radius,
            start,
            list,
        }
    }
}

/// The vertices within `radius` of `v` reachable through vertices within it, sorted by
/// (squared distance, id); `stamp[u] == generation` marks what this gathering has seen.
fn gather(
    mesh: &LightingMesh,
    v: usize,
    radius: f64,
    stamp: &mut [u32],
    generation: u32,
    queue: &mut Vec<u32>,
) -> Vec<(f32, u32)> {
    let r2 = radius * radius;
    let at = |u: usize| {
        let p = mesh.verts[u];
        glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    };
    let centre = at(v);
    queue.clear();
    stamp[v] = generation;
    queue.push(v as u32);
    let mut found = vec![(0.0f32, v as u32)];
    let mut head = 0;
    while head < queue.len() {
        let a = queue[head] as usize;
        head += 1;
        for &(t, _) in mesh.incidence(a) {
            for &u in &mesh.elems[t as usize] {
                let ui = u as usize;
                if stamp[ui] == generation {
                    continue;
                }
                stamp[ui] = generation;
                let d2 = (at(ui) - centre).length_squared();
                if d2 < r2 {
                    queue.push(u);
                    found.push((d2 as f32, u));
                }
            }
        }
    }
    found.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    found
}

impl super::accum::FrameAccum {
    /// The indirect accumulators as reconstruction/temporal input.
    pub fn indirect_data(&self) -> FrameData<'_> {
        FrameData {
            accum: &self.indirect,
            photons: self.photons,
            phi_y: self.phi_y,
        }
    }

    /// The direct-diagnostic accumulators (filled only with `deposit_direct`).
    pub fn direct_data(&self) -> FrameData<'_> {
        FrameData {
            accum: &self.direct,
            photons: self.photons,
            phi_y: self.phi_y,
        }
    }
}

/// The renderer's indirect-diffuse hook backed by a reconstructed lighting mesh (A8): Gouraud
/// interpolation of vertex irradiance at the hit. `Renderer::with_indirect(Arc::new(..))`.
pub struct MeshIndirect {
    pub mesh: std::sync::Arc<LightingMesh>,
    pub irradiance: VertexIrradiance,
}

impl crate::render::IndirectDiffuse for MeshIndirect {
    fn irradiance(&self, hit: &crate::render::SurfaceHit) -> [f32; 3] {
        if hit.mesh as usize >= self.mesh.mesh_first_tri.len() {
            return [0.0; 3];
        }
        self.irradiance.at_mesh_tri(
            &self.mesh,
            hit.mesh as usize,
            hit.triangle as usize,
            hit.barycentric.x,
            hit.barycentric.y,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stored_solution_round_trips_exactly_and_bad_bytes_are_errors() {
        let e = VertexIrradiance {
            e: vec![[0.0, 1.5, f64::MIN_POSITIVE], [1e300, 0.1 + 0.2, 7.0]],
        };
        let bytes = e.to_bytes();
        assert_eq!(VertexIrradiance::from_bytes(&bytes, 2).unwrap(), e);
        assert!(
            VertexIrradiance::from_bytes(&bytes, 3)
                .unwrap_err()
                .contains("3")
        );
        assert!(VertexIrradiance::from_bytes(&bytes[..bytes.len() - 1], 2).is_err());
        assert!(VertexIrradiance::from_bytes(b"nonsense", 2).is_err());
        assert!(VertexIrradiance::from_bytes(&[], 0).is_err());
    }
}
