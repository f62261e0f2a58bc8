//! Sample generation: the per-pixel random stream, stratified pixel and light samples, and the
//! warps from the unit square to triangles and microfacet normals.
//!
//! Every pixel owns one PCG32 stream seeded from (frame seed, pixel index) only, so a pixel's
//! value never depends on which thread traced it or which other pixels were traced.

use glam::{Vec2, Vec3};
use glimpse_common::rng::{Pcg32, derive_seed};

/// Tag separating the ray tracer's pixel streams from every other use of the job seed.
const TAG_PIXEL: u64 = 0x5049_5845_4c00_0001;

/// The random stream of one pixel.
pub(super) struct Sampler {
    rng: Pcg32,
}

impl Sampler {
    pub(super) fn for_pixel(seed: u64, pixel_index: usize) -> Sampler {
        Sampler {
            rng: Pcg32::new(derive_seed(&[TAG_PIXEL, seed, pixel_index as u64]), 0),
        }
    }

    /// Uniform in [0, 1).
    #[inline]
    pub(super) fn next_1d(&mut self) -> f32 {
        self.rng.next_f32()
    }

    #[inline]
    pub(super) fn next_2d(&mut self) -> Vec2 {
        let x = self.next_1d();
        Vec2::new(x, self.next_1d())
    }
}

/// Sub-pixel positions (offsets in [0, 1)²) for `spp` samples: one sample at the pixel centre
/// when `spp = 1`; a jittered √spp × √spp grid when `spp` is a square; otherwise jittered
/// N-rooks (one sample per row and per column stratum).
pub(super) fn pixel_offsets(spp: u32, sampler: &mut Sampler, out: &mut Vec<Vec2>) {
    out.clear();
    let spp = spp.max(1);
    if spp == 1 {
        out.push(Vec2::splat(0.5));
        return;
    }
    let side = (spp as f64).sqrt().round() as u32;
    if side * side == spp {
        let inv = 1.0 / side as f32;
        for j in 0..side {
            for i in 0..side {
                let xi = sampler.next_2d();
                out.push(Vec2::new(
                    ((i as f32 + xi.x) * inv).min(ONE_MINUS_EPS),
                    ((j as f32 + xi.y) * inv).min(ONE_MINUS_EPS),
                ));
            }
        }
    } else {
        let n = spp as usize;
        let mut perm: Vec<u32> = (0..spp).collect();
        for i in (1..n).rev() {
            let j = (sampler.rng.next_u32() as usize) % (i + 1);
            perm.swap(i, j);
        }
        let inv = 1.0 / spp as f32;
        for (k, &p) in perm.iter().enumerate() {
            let xi = sampler.next_2d();
            out.push(Vec2::new(
                ((k as f32 + xi.x) * inv).min(ONE_MINUS_EPS),
                ((p as f32 + xi.y) * inv).min(ONE_MINUS_EPS),
            ));
        }
    }
}

/// The first offset [`pixel_offsets`] gives for `spp` samples from the same sampler state,
/// without drawing the others; `None` when it depends on them (N-rooks, whose rows are
/// shuffled first).
pub(super) fn first_pixel_offset(spp: u32, sampler: &mut Sampler) -> Option<Vec2> {
    let spp = spp.max(1);
    if spp == 1 {
        return Some(Vec2::splat(0.5));
    }
    let side = (spp as f64).sqrt().round() as u32;
    (side * side == spp).then(|| {
        let xi = sampler.next_2d();
        let inv = 1.0 / side as f32;
        Vec2::new(
            (xi.x * inv).min(ONE_MINUS_EPS),
            (xi.y * inv).min(ONE_MINUS_EPS),
        )
    })
}

/// The largest f32 below 1.
const ONE_MINUS_EPS: f32 = 1.0 - f32::EPSILON / 2.0;

/// Stratum `k` of `n` along one dimension, jittered by `xi` and rotated by `offset`
/// (Cranley–Patterson), so strata stay disjoint while their placement varies per pixel.
#[inline]
pub(super) fn stratified_1d(k: u32, n: u32, xi: f32, offset: f32) -> f32 {
    let u = (k as f32 + xi) / n.max(1) as f32 + offset;
    let u = u - u.floor();
    u.min(ONE_MINUS_EPS)
}

/// Uniform point on a triangle as barycentric weights (b1, b2) of vertices 1 and 2.
#[inline]
pub(super) fn uniform_triangle(u: Vec2) -> Vec2 {
    let su = u.x.sqrt();
    Vec2::new(su * (1.0 - u.y), su * u.y)
}

/// An orthonormal basis (t, b) around unit `n` (Duff et al. 2017).
#[inline]
fn orthonormal_basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

/// A cosine-weighted direction about the unit normal `n` (density cos θ / π).
pub(super) fn cosine_hemisphere(n: Vec3, u: Vec2) -> Vec3 {
    let r = u.x.sqrt();
    let phi = 2.0 * std::f32::consts::PI * u.y;
    let (t, b) = orthonormal_basis(n);
    (t * (r * phi.cos()) + b * (r * phi.sin()) + n * (1.0 - u.x).max(0.0).sqrt()).normalize()
}

/// A GGX microfacet normal around `n`, distributed as D(h)·(n·h), for roughness α.
#[inline]
pub(super) fn sample_ggx_half_vector(n: Vec3, alpha: f32, u: Vec2) -> Vec3 {
    let a2 = alpha * alpha;
    let cos2 = ((1.0 - u.x) / (1.0 + (a2 - 1.0) * u.x)).clamp(0.0, 1.0);
    let cos_t = cos2.sqrt();
    let sin_t = (1.0 - cos2).max(0.0).sqrt();
    let phi = std::f32::consts::TAU * u.y;
    let (t, b) = orthonormal_basis(n);
    (t * (sin_t * phi.cos()) + b * (sin_t * phi.sin()) + n * cos_t).normalize_or(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_pixel_offset_alone_is_the_first_of_all() {
        for spp in [1, 4, 16, 64, 5, 12] {
            for pixel in [0, 7, 1000] {
                let mut all = Vec::new();
                pixel_offsets(spp, &mut Sampler::for_pixel(3, pixel), &mut all);
                let first = first_pixel_offset(spp, &mut Sampler::for_pixel(3, pixel));
                match first {
                    Some(f) => assert_eq!(f, all[0], "spp {spp}, pixel {pixel}"),
                    None => assert_ne!(spp, (spp as f64).sqrt().round().powi(2) as u32),
                }
            }
        }
    }

    #[test]
    fn pixel_offsets_are_stratified_and_in_range() {
        let mut s = Sampler::for_pixel(1, 7);
        let mut out = Vec::new();
        for spp in [1u32, 2, 3, 4, 9, 10, 16] {
            pixel_offsets(spp, &mut s, &mut out);
            assert_eq!(out.len(), spp as usize);
            for p in &out {
                assert!((0.0..1.0).contains(&p.x) && (0.0..1.0).contains(&p.y));
            }
            // Every column stratum holds exactly one sample for non-square counts.
            let n = spp as usize;
            let side = (spp as f64).sqrt().round() as usize;
            let strata = if side * side == n { side } else { n };
            let mut cols = vec![0usize; strata];
            for p in &out {
                cols[(p.x * strata as f32) as usize] += 1;
            }
            assert!(cols.iter().all(|&c| c == n / strata));
        }
        pixel_offsets(1, &mut s, &mut out);
        assert_eq!(out[0], Vec2::splat(0.5));
    }

    #[test]
    fn pixel_streams_depend_only_on_seed_and_index() {
        let a: Vec<f32> = {
            let mut s = Sampler::for_pixel(9, 1234);
            (0..5).map(|_| s.next_1d()).collect()
        };
        let b: Vec<f32> = {
            let mut s = Sampler::for_pixel(9, 1234);
            (0..5).map(|_| s.next_1d()).collect()
        };
        let c: Vec<f32> = {
            let mut s = Sampler::for_pixel(9, 1235);
            (0..5).map(|_| s.next_1d()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn basis_is_orthonormal() {
        for n in [Vec3::Z, Vec3::NEG_Z, Vec3::new(0.3, -0.5, 0.81).normalize()] {
            let (t, b) = orthonormal_basis(n);
            assert!(t.dot(n).abs() < 1e-6 && b.dot(n).abs() < 1e-6 && t.dot(b).abs() < 1e-6);
            assert!((t.length() - 1.0).abs() < 1e-6 && (b.length() - 1.0).abs() < 1e-6);
        }
    }
}
