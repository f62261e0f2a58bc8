//! Vertex irradiance from pooled accumulators (render-spec A4.2) and its Gouraud interpolation
//! at a ray hit (A8): the renderer's indirect-diffuse hook is `VertexIrradiance::at`.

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
pub fn pooled_corner_flux(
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

    /// E_v = Σ_{(t,c)→v} Ĉ_{t,c} / A_v, summed in stored incidence order (f64).
    pub fn from_corner_flux(mesh: &LightingMesh, flux: &[[[f64; 3]; 3]]) -> Self {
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
    pub fn to_bytes(&self) -> Vec<u8> {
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
    pub fn from_bytes(bytes: &[u8], vertices: usize) -> Result<Self, String> {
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
