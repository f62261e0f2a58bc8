//! Where the working image sits in the FFT grid: the §3.4 downscale factor and the §3.6
//! padding (docs/aqm-spec.md) — a 5-smooth padded size, the image centred in it, and the
//! symmetric extension that fills the border ([`PadGeometry`]).

use rayon::prelude::*;

use super::MIN_ROWS;
use glimpse_common::aqm_params::{AqmParams, Boundary};

/// Smallest side analysed: the baseband needs ≈ 1/σ ≈ 72 px (docs/aqm-spec.md §5).
const MIN_SIDE: usize = 64;

/// The §3.4 downscale factor (< 1), or `None` when the image is analysed at full size.
pub(super) fn downscale_factor(w: usize, h: usize, params: &AqmParams) -> Option<f64> {
    if params.downscale == 0 {
        return None;
    }
    let n = params.downscale as usize;
    let mut s = n.max(1) as f64 / w.max(h) as f64;
    if (w.min(h) as f64 * s) < MIN_SIDE as f64 {
        s = MIN_SIDE as f64 / w.min(h) as f64;
    }
    (s < 1.0).then_some(s)
}

/// Smallest 5-smooth number ≥ n (fast FFT sizes).
fn smooth_size(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// Symmetric extension index (period 2n, edge sample repeated).
fn reflect(i: isize, n: usize) -> usize {
    let n2 = 2 * n as isize;
    let j = i.rem_euclid(n2);
    if j >= n as isize {
        (n2 - 1 - j) as usize
    } else {
        j as usize
    }
}

/// Where the image sits in the padded FFT grid and how the border samples are filled.
pub(super) struct PadGeometry {
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) hp: usize,
    pub(super) wp: usize,
    pub(super) oy: usize,
    pub(super) ox: usize,
    /// Source row / column of every padded row / column.
    map_y: Vec<usize>,
    map_x: Vec<usize>,
}

impl PadGeometry {
    pub(super) fn new(h: usize, w: usize, params: &AqmParams) -> PadGeometry {
        let p = match params.pad_px {
            Some(p) => p as usize,
            None => 16usize.max((0.0625 * h.max(w) as f64).round() as usize),
        };
        let axis = |n: usize| -> (usize, usize, Vec<usize>) {
            let periodic = params.boundary == Boundary::Periodic;
            if periodic && n >= MIN_SIDE {
                return (n, 0, (0..n).collect());
            }
            let core = n.max(MIN_SIDE);
            let pad = if periodic { 0 } else { 2 * p };
            let len = smooth_size(core + pad);
            let off = (len - n) / 2;
            let map = (0..len)
                .map(|i| reflect(i as isize - off as isize, n))
                .collect();
            (len, off, map)
        };
        let (hp, oy, map_y) = axis(h);
        let (wp, ox, map_x) = axis(w);
        PadGeometry {
            h,
            w,
            hp,
            wp,
            oy,
            ox,
            map_y,
            map_x,
        }
    }

    /// Pad both images in one parallel pass: the crop part of every row is a copy, only the
    /// borders go through the reflection map.
    pub(super) fn pad_pair(&self, a: &[f32], b: &[f32], out_a: &mut [f32], out_b: &mut [f32]) {
        let (w, ox) = (self.w, self.ox);
        out_a
            .par_chunks_mut(self.wp)
            .zip(out_b.par_chunks_mut(self.wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, (ra, rb))| {
                let sy = self.map_y[y] * w;
                for (src, row) in [(a, ra), (b, rb)] {
                    let src = &src[sy..sy + w];
                    row[ox..ox + w].copy_from_slice(src);
                    for x in (0..ox).chain(ox + w..row.len()) {
                        row[x] = src[self.map_x[x]];
                    }
                }
            });
    }

    /// Pad a vector field into its two component planes.
    pub(super) fn pad_split(&self, src: &[[f32; 2]], xs: &mut [f32], ys: &mut [f32]) {
        xs.par_chunks_mut(self.wp)
            .zip(ys.par_chunks_mut(self.wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, (rx, ry))| {
                let (w, ox) = (self.w, self.ox);
                let src = &src[self.map_y[y] * w..][..w];
                for ((vx, vy), v) in rx[ox..ox + w].iter_mut().zip(&mut ry[ox..ox + w]).zip(src) {
                    *vx = v[0];
                    *vy = v[1];
                }
                for x in (0..ox).chain(ox + w..rx.len()) {
                    let v = src[self.map_x[x]];
                    rx[x] = v[0];
                    ry[x] = v[1];
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_geometry() {
        let p = AqmParams::default();
        let g = PadGeometry::new(256, 256, &p);
        assert_eq!((g.hp, g.wp, g.oy, g.ox), (288, 288, 16, 16));
        let g = PadGeometry::new(5, 7, &p);
        assert!(g.hp >= 64 + 32 && g.wp >= 64 + 32);
        assert!(g.map_y.iter().all(|&y| y < 5) && g.map_x.iter().all(|&x| x < 7));
        let per = AqmParams {
            boundary: Boundary::Periodic,
            ..p
        };
        let g = PadGeometry::new(252, 252, &per);
        assert_eq!((g.hp, g.wp, g.oy, g.ox), (252, 252, 0, 0));
        assert_eq!(smooth_size(1320), 1350);
        assert_eq!(reflect(-1, 4), 0);
        assert_eq!(reflect(4, 4), 3);
        assert_eq!(reflect(-3, 1), 0);
    }
}
