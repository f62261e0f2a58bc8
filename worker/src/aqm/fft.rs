//! Real 2D FFTs (f32) for the cortex transform, with plans cached per size.
//!
//! Layout: a real `height × width` image (row-major) transforms to its half spectrum stored
//! *transposed*: `half = width/2 + 1` rows (one per horizontal frequency `fx` index `u`) of
//! `height` complex values (vertical frequency `fy` index `w`), i.e. bin `(u, w)` is at
//! `u·height + w`. The filters in [`super::cortex`] are tabulated in the same layout, so a
//! forward transform never needs its final transpose back.
//!
//! Rows and columns are transformed in parallel on rayon; every thread keeps its own scratch
//! buffer (thread-local), so repeated calls allocate nothing but their outputs. Neither
//! direction normalises: the caller folds 1/(h·w) into the filter it multiplies with.
//! Transforms are f32: the FFT round-off (~1e-7 relative) is far below the spec's end-to-end
//! tolerances (1 %), and f32 halves memory traffic.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;
use realfft::num_complex::Complex32;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

pub type Complex = Complex32;

/// A planned 2D real FFT of one size.
pub struct Fft2d {
    pub height: usize,
    pub width: usize,
    /// Half-spectrum width, `width/2 + 1`.
    pub half: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    col_fwd: Arc<dyn Fft<f32>>,
    col_inv: Arc<dyn Fft<f32>>,
    scratch_len: usize,
}

struct Planners {
    real: RealFftPlanner<f32>,
    complex: FftPlanner<f32>,
    plans: HashMap<(usize, usize), Arc<Fft2d>>,
}

fn planners() -> &'static Mutex<Planners> {
    static P: OnceLock<Mutex<Planners>> = OnceLock::new();
    P.get_or_init(|| {
        Mutex::new(Planners {
            real: RealFftPlanner::new(),
            complex: FftPlanner::new(),
            plans: HashMap::new(),
        })
    })
}

thread_local! {
    static SCRATCH: RefCell<Vec<Complex>> = const { RefCell::new(Vec::new()) };
}

fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Complex]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, Complex::new(0.0, 0.0));
        }
        f(&mut s[..len])
    })
}

/// Rows handed to one rayon task at a time (keeps task overhead small at 256²).
const ROWS_PER_TASK: usize = 8;

impl Fft2d {
    /// The cached plan for `height × width` (planned once per size per process).
    pub fn get(height: usize, width: usize) -> Arc<Fft2d> {
        let mut p = planners().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(plan) = p.plans.get(&(height, width)) {
            return plan.clone();
        }
        let r2c = p.real.plan_fft_forward(width);
        let c2r = p.real.plan_fft_inverse(width);
        let col_fwd = p.complex.plan_fft_forward(height);
        let col_inv = p.complex.plan_fft_inverse(height);
        let scratch_len = r2c
            .get_scratch_len()
            .max(c2r.get_scratch_len())
            .max(col_fwd.get_inplace_scratch_len())
            .max(col_inv.get_inplace_scratch_len());
        let plan = Arc::new(Fft2d {
            height,
            width,
            half: width / 2 + 1,
            r2c,
            c2r,
            col_fwd,
            col_inv,
            scratch_len,
        });
        // A long-running worker sees few distinct sizes; bound the cache anyway.
        if p.plans.len() >= 16 {
            p.plans.clear();
        }
        p.plans.insert((height, width), plan.clone());
        plan
    }

    /// Number of real samples.
    pub fn len(&self) -> usize {
        self.height * self.width
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Number of half-spectrum bins.
    pub fn spectrum_len(&self) -> usize {
        self.half * self.height
    }

    /// A zeroed spectrum buffer.
    pub fn new_spectrum(&self) -> Vec<Complex> {
        vec![Complex::new(0.0, 0.0); self.spectrum_len()]
    }

    /// Forward transform. `input` (len h·w) is destroyed; `tmp` is a spectrum-sized work
    /// buffer.
    pub fn forward(&self, input: &mut [f32], spectrum: &mut [Complex], tmp: &mut [Complex]) {
        let (h, w, half) = (self.height, self.width, self.half);
        assert_eq!(input.len(), h * w);
        assert_eq!(spectrum.len(), half * h);
        assert_eq!(tmp.len(), half * h);
        input
            .par_chunks_mut(w * ROWS_PER_TASK)
            .zip(tmp.par_chunks_mut(half * ROWS_PER_TASK))
            .for_each(|(rows_in, rows_out)| {
                with_scratch(self.scratch_len, |scratch| {
                    for (row_in, row_out) in rows_in.chunks_mut(w).zip(rows_out.chunks_mut(half)) {
                        // Lengths match by construction; realfft only errs on length.
                        let _ = self.r2c.process_with_scratch(row_in, row_out, scratch);
                    }
                })
            });
        transpose(tmp, h, half, spectrum);
        spectrum.par_chunks_mut(h * ROWS_PER_TASK).for_each(|cols| {
            with_scratch(self.scratch_len, |scratch| {
                self.col_fwd.process_with_scratch(cols, scratch)
            })
        });
    }

    /// Inverse transform (unnormalised: the result is h·w times the true inverse).
    /// `spectrum` is destroyed; `tmp` is a spectrum-sized work buffer.
    pub fn inverse(&self, spectrum: &mut [Complex], output: &mut [f32], tmp: &mut [Complex]) {
        let (h, w, half) = (self.height, self.width, self.half);
        assert_eq!(output.len(), h * w);
        assert_eq!(spectrum.len(), half * h);
        assert_eq!(tmp.len(), half * h);
        spectrum.par_chunks_mut(h * ROWS_PER_TASK).for_each(|cols| {
            with_scratch(self.scratch_len, |scratch| {
                self.col_inv.process_with_scratch(cols, scratch)
            })
        });
        transpose(spectrum, half, h, tmp);
        let even = w % 2 == 0;
        tmp.par_chunks_mut(half * ROWS_PER_TASK)
            .zip(output.par_chunks_mut(w * ROWS_PER_TASK))
            .for_each(|(rows_in, rows_out)| {
                with_scratch(self.scratch_len, |scratch| {
                    for (row_in, row_out) in rows_in.chunks_mut(half).zip(rows_out.chunks_mut(w)) {
                        // A C2R transform keeps the real part: the DC (and Nyquist) bins of
                        // a real signal are real, so drop their round-off imaginary parts.
                        row_in[0].im = 0.0;
                        if even {
                            row_in[half - 1].im = 0.0;
                        }
                        let _ = self.c2r.process_with_scratch(row_in, row_out, scratch);
                    }
                })
            });
    }
}

/// `dst[c·rows + r] = src[r·cols + c]` for a `rows × cols` matrix, in parallel blocks.
fn transpose(src: &[Complex], rows: usize, cols: usize, dst: &mut [Complex]) {
    const B: usize = 16;
    dst.par_chunks_mut(rows * B)
        .enumerate()
        .for_each(|(blk, out)| {
            let c0 = blk * B;
            let nc = out.len() / rows;
            for r0 in (0..rows).step_by(B) {
                let r1 = (r0 + B).min(rows);
                for dc in 0..nc {
                    let o = &mut out[dc * rows..(dc + 1) * rows];
                    for r in r0..r1 {
                        o[r] = src[r * cols + c0 + dc];
                    }
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_dc_bin() {
        for &(h, w) in &[(8, 8), (7, 5), (1, 1), (12, 30), (33, 17)] {
            let plan = Fft2d::get(h, w);
            let img: Vec<f32> = (0..h * w).map(|i| ((i * 37 % 11) as f32) * 0.25).collect();
            let mut inp = img.clone();
            let mut spec = plan.new_spectrum();
            let mut tmp = plan.new_spectrum();
            plan.forward(&mut inp, &mut spec, &mut tmp);
            let sum: f32 = img.iter().sum();
            assert!((spec[0].re - sum).abs() < 1e-3 * sum.max(1.0));
            let mut out = vec![0.0; h * w];
            plan.inverse(&mut spec, &mut out, &mut tmp);
            let n = (h * w) as f32;
            for (a, b) in img.iter().zip(&out) {
                assert!((a - b / n).abs() < 1e-4, "{h}x{w}: {a} vs {}", b / n);
            }
        }
    }

    #[test]
    fn bin_layout_is_transposed_half_spectrum() {
        // cos(2π·3x/16) puts its energy at u = 3, w = 0.
        let (h, w) = (8, 16);
        let plan = Fft2d::get(h, w);
        let mut img: Vec<f32> = (0..h * w)
            .map(|i| (2.0 * std::f32::consts::PI * 3.0 * (i % w) as f32 / w as f32).cos())
            .collect();
        let mut spec = plan.new_spectrum();
        let mut tmp = plan.new_spectrum();
        plan.forward(&mut img, &mut spec, &mut tmp);
        let peak = spec
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.norm().total_cmp(&b.1.norm()))
            .unwrap()
            .0;
        assert_eq!(peak, 3 * h);
    }
}
