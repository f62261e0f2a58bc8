//! Real 2D FFTs (f32) for the cortex transform, with plans cached per size.
//!
//! Layout: a real `height × width` image (row-major) transforms to its half spectrum stored
//! *transposed*: `half = width/2 + 1` rows (one per horizontal frequency `fx` index `u`) of
//! `height` complex values (vertical frequency `fy` index `w`), i.e. bin `(u, w)` is at
//! `u·height + w`. The filters in [`super::cortex`] are tabulated in the same layout.
//!
//! Each transform is a row pass (real FFTs of the rows) and a column pass (complex FFTs over
//! `fy`) done in blocks of [`BLOCK`] spectrum rows: a block is gathered (the transpose), then
//! transformed while it is in cache. The inverse takes a closure that *produces* each block
//! (e.g. spectrum × filter), and `Fft2d::filter_real` runs forward → multiply → inverse with
//! the spectrum never leaving the block, so filtering costs no extra passes over memory.
//! Inverse blocks are written tile-major (block, row, column-in-block) so every rayon task
//! owns a contiguous output; the row pass gathers rows from the tiles.
//!
//! Row transforms of even widths (every padded width the pipeline picks except odd 5-smooth
//! ones) use `EvenRows`: realfft's algorithm with its twiddle passes as AVX2 kernels, the
//! same bits as realfft; odd widths use realfft itself. The column scatter after each
//! inverse column pass writes row by row (contiguous writes, sequential reads).
//!
//! Rows and blocks run in parallel on rayon; every thread keeps its own scratch buffers
//! (thread-local), so repeated calls allocate nothing. Neither direction normalises: the
//! caller folds 1/(h·w) into its filter. Transforms are f32: the FFT round-off (~1e-7
//! relative) is far below the spec's end-to-end tolerances (1 %), and f32 halves memory
//! traffic.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;
use realfft::num_complex::Complex32;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

pub(super) type Complex = Complex32;

/// A planned 2D real FFT of one size.
pub(super) struct Fft2d {
    pub(crate) height: usize,
    pub(crate) width: usize,
    /// Half-spectrum width, `width/2 + 1`.
    pub(crate) half: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    /// Even widths: the row transforms done here (see [`EvenRows`]) instead of by `r2c`/`c2r`.
    even: Option<EvenRows>,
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
    static BLOCK_BUF: RefCell<Vec<Complex>> = const { RefCell::new(Vec::new()) };
}

fn with_buf<R>(
    key: &'static std::thread::LocalKey<RefCell<Vec<Complex>>>,
    len: usize,
    f: impl FnOnce(&mut [Complex]) -> R,
) -> R {
    key.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, Complex::new(0.0, 0.0));
        }
        f(&mut s[..len])
    })
}

fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Complex]) -> R) -> R {
    with_buf(&SCRATCH, len, f)
}

const ZERO_BLOCK: [Complex; BLOCK] = [Complex::new(0.0, 0.0); BLOCK];

/// Rows handed to one rayon task at a time in the row passes.
const ROWS_PER_TASK: usize = 8;
/// Spectrum rows (horizontal frequencies) per column-pass block.
const BLOCK: usize = 16;

impl Fft2d {
    /// The cached plan for `height × width` (planned once per size per process).
    pub(crate) fn get(height: usize, width: usize) -> Arc<Fft2d> {
        let mut p = planners().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(plan) = p.plans.get(&(height, width)) {
            return plan.clone();
        }
        let r2c = p.real.plan_fft_forward(width);
        let c2r = p.real.plan_fft_inverse(width);
        let col_fwd = p.complex.plan_fft_forward(height);
        let col_inv = p.complex.plan_fft_inverse(height);
        let even = width
            .is_multiple_of(2)
            .then(|| EvenRows::new(width, &mut p.complex));
        let scratch_len = r2c
            .get_scratch_len()
            .max(c2r.get_scratch_len())
            .max(even.as_ref().map_or(0, EvenRows::scratch_len))
            .max(col_fwd.get_inplace_scratch_len())
            .max(col_inv.get_inplace_scratch_len());
        let plan = Arc::new(Fft2d {
            height,
            width,
            half: width / 2 + 1,
            r2c,
            c2r,
            even,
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

    /// Number of half-spectrum bins.
    pub(super) fn spectrum_len(&self) -> usize {
        self.half * self.height
    }

    /// A zeroed spectrum buffer.
    pub(super) fn new_spectrum(&self) -> Vec<Complex> {
        vec![Complex::new(0.0, 0.0); self.spectrum_len()]
    }

    /// Row pass of the forward transform: real FFT of every row of `input` (destroyed) into
    /// `rows_out` (h × half, row-major).
    fn forward_rows(&self, input: &mut [f32], rows_out: &mut [Complex]) {
        let (w, half) = (self.width, self.half);
        input
            .par_chunks_mut(w * ROWS_PER_TASK)
            .zip(rows_out.par_chunks_mut(half * ROWS_PER_TASK))
            .for_each(|(rows_in, rows_out)| {
                with_scratch(self.scratch_len, |scratch| {
                    for (row_in, row_out) in rows_in.chunks_mut(w).zip(rows_out.chunks_mut(half)) {
                        self.row_forward(row_in, row_out, scratch);
                    }
                })
            });
    }

    /// Real FFT of one row (`input` destroyed) into its `half` bins.
    fn row_forward(&self, input: &mut [f32], out: &mut [Complex], scratch: &mut [Complex]) {
        match &self.even {
            Some(e) => e.forward(input, out, scratch),
            // Lengths match by construction; realfft only errs on length.
            None => {
                let _ = self.r2c.process_with_scratch(input, out, scratch);
            }
        }
    }

    /// Gather spectrum rows `u0 .. u0 + block.len()/h` from the row-major `rows` (the
    /// transpose) and run the forward column FFTs on them.
    fn gather_forward(
        &self,
        rows: &[Complex],
        u0: usize,
        block: &mut [Complex],
        scratch: &mut [Complex],
    ) {
        let (h, half) = (self.height, self.half);
        let nb = block.len() / h;
        for r in 0..h {
            let src = &rows[r * half + u0..r * half + u0 + nb];
            for (j, &v) in src.iter().enumerate() {
                block[j * h + r] = v;
            }
        }
        self.col_fwd.process_with_scratch(block, scratch);
    }

    /// Inverse column FFTs of `block` (spectrum rows from `u0`), written tile-major into
    /// `tile` (row r, column j at `r·nb + j`).
    fn inverse_scatter(
        &self,
        block: &mut [Complex],
        tile: &mut [Complex],
        scratch: &mut [Complex],
    ) {
        let h = self.height;
        let nb = block.len() / h;
        self.col_inv.process_with_scratch(block, scratch);
        // Row-major over the output: contiguous writes, `nb` sequential read streams (the
        // other order rewrites every output line `nb` times, from L2 at 1080p).
        if nb == BLOCK {
            for (r, out) in tile.chunks_exact_mut(BLOCK).enumerate() {
                for (j, o) in out.iter_mut().enumerate() {
                    *o = block[j * h + r];
                }
            }
        } else {
            for (r, out) in tile.chunks_exact_mut(nb).enumerate() {
                for (j, o) in out.iter_mut().enumerate() {
                    *o = block[j * h + r];
                }
            }
        }
    }

    /// Assemble spectrum row set `r` (all horizontal frequencies of vertical position `r`)
    /// from the tiles into `row`; bins `u ≥ limit` are zero.
    fn gather_row(&self, tiles: &[Complex], limit: usize, r: usize, row: &mut [Complex]) {
        let (h, half) = (self.height, self.half);
        let lim = limit.min(half);
        let mut u0 = 0;
        while u0 < lim {
            let nb = BLOCK.min(half - u0);
            let t = u0 * h + r * nb;
            if nb == BLOCK {
                // A fixed-size copy: inlined vector moves instead of a memmove call per 128 B.
                let src: &[Complex; BLOCK] = tiles[t..t + BLOCK].try_into().unwrap_or(&ZERO_BLOCK);
                row[u0..u0 + BLOCK].copy_from_slice(src);
            } else {
                row[u0..u0 + nb].copy_from_slice(&tiles[t..t + nb]);
            }
            u0 += BLOCK;
        }
        row[u0.min(half)..].fill(Complex::new(0.0, 0.0));
        // A C2R transform keeps the real part: the DC (and Nyquist) bins of a real signal
        // are real; drop round-off imaginaries.
        row[0].im = 0.0;
        if self.width.is_multiple_of(2) {
            row[half - 1].im = 0.0;
        }
    }

    /// Row `r` of the inverse transform whose column pass ([`Self::inverse_columns`], same
    /// `limit`) left `tiles`, into `out` (len `width`). Allocation-free (thread-local
    /// buffers); call it from any thread, e.g. inside the caller's own parallel row loop.
    pub(super) fn inverse_row(&self, tiles: &[Complex], limit: usize, r: usize, out: &mut [f32]) {
        with_buf(&BLOCK_BUF, self.half, |row| {
            self.gather_row(tiles, limit, r, row);
            with_scratch(self.scratch_len, |scratch| match &self.even {
                Some(e) => e.inverse(row, out, scratch),
                None => {
                    let _ = self.c2r.process_with_scratch(row, out, scratch);
                }
            })
        })
    }

    /// Row pass of the inverse: assemble each row from the tiles and run the real inverse.
    fn inverse_rows(&self, tiles: &[Complex], limit: usize, output: &mut [f32]) {
        let w = self.width;
        output
            .par_chunks_mut(w * ROWS_PER_TASK)
            .enumerate()
            .for_each(|(ci, rows_out)| {
                for (ri, row_out) in rows_out.chunks_mut(w).enumerate() {
                    self.inverse_row(tiles, limit, ci * ROWS_PER_TASK + ri, row_out);
                }
            });
    }

    /// Forward transform. `input` (len h·w) is destroyed; `tmp` is a spectrum-sized work
    /// buffer.
    pub(crate) fn forward(&self, input: &mut [f32], spectrum: &mut [Complex], tmp: &mut [Complex]) {
        let h = self.height;
        assert_eq!(input.len(), h * self.width);
        assert_eq!(spectrum.len(), self.spectrum_len());
        assert_eq!(tmp.len(), self.spectrum_len());
        self.forward_rows(input, tmp);
        let rows = &*tmp;
        spectrum
            .par_chunks_mut(h * BLOCK)
            .enumerate()
            .for_each(|(b, block)| {
                with_scratch(self.scratch_len, |scratch| {
                    self.gather_forward(rows, b * BLOCK, block, scratch)
                })
            });
    }

    /// Column pass of an inverse transform (unnormalised) of the spectrum whose rows
    /// `u0 ..` are produced by `fill(u0, block)` (`block.len()/h` rows), into `tiles` (a
    /// spectrum-sized buffer) for [`Self::inverse_row`]. Spectrum rows `u ≥ limit` must be
    /// zero (a band filter's support): their blocks are skipped, which is exact.
    fn inverse_columns(
        &self,
        fill: impl Fn(usize, &mut [Complex]) + Sync,
        limit: usize,
        tiles: &mut [Complex],
    ) {
        let h = self.height;
        assert_eq!(tiles.len(), self.spectrum_len());
        let blocks = limit.min(self.half).div_ceil(BLOCK);
        tiles
            .par_chunks_mut(h * BLOCK)
            .take(blocks)
            .enumerate()
            .for_each(|(b, tile)| {
                with_buf(&BLOCK_BUF, tile.len(), |block| {
                    with_scratch(self.scratch_len, |scratch| {
                        fill(b * BLOCK, block);
                        self.inverse_scatter(block, tile, scratch);
                    })
                })
            });
    }

    /// [`Self::inverse_columns`] of several spectra in one parallel region (one fork/join
    /// instead of one per spectrum): `fill(i, u0, block)` produces spectrum i's rows,
    /// `limits[i]` is its support and `tiles[i]` its output. The same per-tile work, so the
    /// same bits.
    pub(super) fn inverse_columns_many(
        &self,
        fill: impl Fn(usize, usize, &mut [Complex]) + Sync,
        limits: &[usize],
        tiles: Vec<&mut [Complex]>,
    ) {
        let h = self.height;
        assert_eq!(limits.len(), tiles.len());
        // Block-major: the spectra's tiles of one block run back to back, so a source block
        // that several spectra filter (a difference group's bands) is read from cache.
        let mut per_spectrum: Vec<_> = tiles
            .into_iter()
            .zip(limits)
            .map(|(t, &limit)| {
                assert_eq!(t.len(), self.spectrum_len());
                let blocks = limit.min(self.half).div_ceil(BLOCK);
                t.chunks_mut(h * BLOCK).take(blocks)
            })
            .collect();
        let most = limits
            .iter()
            .map(|&l| l.min(self.half).div_ceil(BLOCK))
            .max();
        let mut jobs: Vec<(usize, usize, &mut [Complex])> = Vec::new();
        for b in 0..most.unwrap_or(0) {
            for (i, it) in per_spectrum.iter_mut().enumerate() {
                if let Some(tile) = it.next() {
                    jobs.push((i, b, tile));
                }
            }
        }
        jobs.into_par_iter().for_each(|(i, b, tile)| {
            with_buf(&BLOCK_BUF, tile.len(), |block| {
                with_scratch(self.scratch_len, |scratch| {
                    fill(i, b * BLOCK, block);
                    self.inverse_scatter(block, tile, scratch);
                })
            })
        });
    }

    /// Inverse transform (unnormalised: h·w times the true inverse) of the spectrum whose
    /// rows `u0 ..` are produced by `fill(u0, block)` (`block.len()/h` rows). `tmp` is a
    /// spectrum-sized work buffer.
    fn inverse_with(
        &self,
        fill: impl Fn(usize, &mut [Complex]) + Sync,
        output: &mut [f32],
        tmp: &mut [Complex],
    ) {
        self.inverse_with_limit(fill, self.half, output, tmp)
    }

    /// [`Self::inverse_with`] for a spectrum that is zero in rows `u ≥ limit`.
    fn inverse_with_limit(
        &self,
        fill: impl Fn(usize, &mut [Complex]) + Sync,
        limit: usize,
        output: &mut [f32],
        tmp: &mut [Complex],
    ) {
        assert_eq!(output.len(), self.height * self.width);
        self.inverse_columns(fill, limit, tmp);
        self.inverse_rows(tmp, limit, output);
    }

    /// Inverse transform of a stored spectrum (not modified).
    pub(crate) fn inverse(&self, spectrum: &[Complex], output: &mut [f32], tmp: &mut [Complex]) {
        let h = self.height;
        assert_eq!(spectrum.len(), self.spectrum_len());
        self.inverse_with(
            |u0, block| block.copy_from_slice(&spectrum[u0 * h..u0 * h + block.len()]),
            output,
            tmp,
        );
    }

    /// Filter a real image in place: forward transform, `apply(u0, block)` on each block of
    /// spectrum rows, inverse transform (one forward + one inverse FFT; the spectrum stays in
    /// cache). The filter is zero in rows `u ≥ limit` (those column FFTs are skipped).
    /// `tmp_a`, `tmp_b` are spectrum-sized work buffers.
    #[cfg(test)]
    fn filter_real(
        &self,
        image: &mut [f32],
        tmp_a: &mut [Complex],
        tmp_b: &mut [Complex],
        limit: usize,
        apply: impl Fn(usize, &mut [Complex]) + Sync,
    ) {
        self.filter_columns(image, tmp_a, tmp_b, limit, apply);
        self.inverse_rows(tmp_b, limit, image);
    }

    /// The first half of `Self::filter_real`: forward rows of `image` (destroyed), then per
    /// block forward columns, `apply`, inverse columns into the tiles `tmp_b`; finish with
    /// [`Self::inverse_row`] (same `limit`) per row.
    pub(super) fn filter_columns(
        &self,
        image: &mut [f32],
        tmp_a: &mut [Complex],
        tmp_b: &mut [Complex],
        limit: usize,
        apply: impl Fn(usize, &mut [Complex]) + Sync,
    ) {
        let h = self.height;
        assert_eq!(image.len(), h * self.width);
        assert_eq!(tmp_a.len(), self.spectrum_len());
        assert_eq!(tmp_b.len(), self.spectrum_len());
        self.forward_rows(image, tmp_a);
        let rows = &*tmp_a;
        let blocks = limit.min(self.half).div_ceil(BLOCK);
        tmp_b
            .par_chunks_mut(h * BLOCK)
            .take(blocks)
            .enumerate()
            .for_each(|(b, tile)| {
                with_buf(&BLOCK_BUF, tile.len(), |block| {
                    with_scratch(self.scratch_len, |scratch| {
                        self.gather_forward(rows, b * BLOCK, block, scratch);
                        apply(b * BLOCK, block);
                        self.inverse_scatter(block, tile, scratch);
                    })
                })
            });
    }
}

/// Real row transforms of an even length `n`, the algorithm of realfft's
/// `RealToComplexEven` / `ComplexToRealEven` (a complex FFT of `n/2` points and a twiddle
/// pass), with the same operations in the same order, so the bits are realfft's. The twiddle
/// passes are element-wise [`kernel!`]s over a reversed copy of the mirrored half (realfft's
/// own loop walks both ends at once and stays scalar; it cost as much as the FFT it wraps).
struct EvenRows {
    fwd_half: Arc<dyn Fft<f32>>,
    inv_half: Arc<dyn Fft<f32>>,
    /// realfft's twiddles: `w^k / 2` (forward) and `conj(w^k)` (inverse), k = 1 … ⌈n/4⌉ − 1.
    tw_fwd: Vec<Complex>,
    tw_inv: Vec<Complex>,
}

thread_local! {
    /// Reversed copy of the upper half of a row in the twiddle passes.
    static REV_BUF: RefCell<Vec<Complex>> = const { RefCell::new(Vec::new()) };
}

/// `w^index` of an `n`-point forward transform, as realfft computes it (f64, rounded).
fn twiddle(index: usize, n: usize) -> Complex {
    let angle = -2.0 * std::f64::consts::PI / n as f64 * index as f64;
    Complex::new(angle.cos() as f32, angle.sin() as f32)
}

/// View `n` f32 as `n/2` complex values (re, im pairs).
fn as_complex(x: &mut [f32]) -> &mut [Complex] {
    let len = x.len() / 2;
    // SAFETY: `Complex<f32>` is `#[repr(C)]` { re, im } — two f32, alignment 4 — so `len`
    // complex values occupy exactly the first 2·len f32 of `x`, which the borrow covers.
    #[allow(unsafe_code)]
    unsafe {
        std::slice::from_raw_parts_mut(x.as_mut_ptr().cast::<Complex>(), len)
    }
}

/// Copy `src` reversed into `dst` (same length).
#[inline(always)]
fn reverse_into(src: &[Complex], dst: &mut [Complex]) {
    let n = dst.len();
    let src = &src[..n];
    for (d, s) in dst.iter_mut().zip(src.iter().rev()) {
        *d = *s;
    }
}

kernel! {
    /// realfft's `RealToComplexEven` post-processing of bins `lo[j]` and `hi[j]` (the
    /// mirrored bin, from the reversed copy) with twiddle `tw[j]`.
    fn r2c_twiddle_pass(lo: &mut [Complex], hi: &mut [Complex], tw: &[Complex]) {
        let n = lo.len();
        let (hi, tw) = (&mut hi[..n], &tw[..n]);
        for ((out, out_rev), t) in lo.iter_mut().zip(hi.iter_mut()).zip(tw) {
            let sum = *out + *out_rev;
            let diff = *out - *out_rev;
            let half = 0.5f32;
            let twiddled_re_sum = sum * t.re;
            let twiddled_im_sum = sum * t.im;
            let twiddled_re_diff = diff * t.re;
            let twiddled_im_diff = diff * t.im;
            let half_sum_re = half * sum.re;
            let half_diff_im = half * diff.im;
            let output_twiddled_real = twiddled_re_sum.im + twiddled_im_diff.re;
            let output_twiddled_im = twiddled_im_sum.im - twiddled_re_diff.re;
            *out = Complex::new(
                half_sum_re + output_twiddled_real,
                half_diff_im + output_twiddled_im,
            );
            *out_rev = Complex::new(
                half_sum_re - output_twiddled_real,
                output_twiddled_im - half_diff_im,
            );
        }
    }
}

kernel! {
    /// realfft's `ComplexToRealEven` pre-processing (same layout as [`r2c_twiddle_pass`]).
    fn c2r_twiddle_pass(lo: &mut [Complex], hi: &mut [Complex], tw: &[Complex]) {
        let n = lo.len();
        let (hi, tw) = (&mut hi[..n], &tw[..n]);
        for ((fft_input, fft_input_rev), t) in lo.iter_mut().zip(hi.iter_mut()).zip(tw) {
            let sum = *fft_input + *fft_input_rev;
            let diff = *fft_input - *fft_input_rev;
            let twiddled_re_sum = sum * t.re;
            let twiddled_im_sum = sum * t.im;
            let twiddled_re_diff = diff * t.re;
            let twiddled_im_diff = diff * t.im;
            let output_twiddled_real = twiddled_re_sum.im + twiddled_im_diff.re;
            let output_twiddled_im = twiddled_im_sum.im - twiddled_re_diff.re;
            *fft_input = Complex::new(sum.re - output_twiddled_real, diff.im - output_twiddled_im);
            *fft_input_rev =
                Complex::new(sum.re + output_twiddled_real, -output_twiddled_im - diff.im);
        }
    }
}

kernel! {
    /// `dst = reverse(src)`.
    fn reverse_row(src: &[Complex], dst: &mut [Complex]) {
        reverse_into(src, dst)
    }
}

impl EvenRows {
    fn new(n: usize, planner: &mut FftPlanner<f32>) -> EvenRows {
        let count = if n.is_multiple_of(4) {
            n / 4
        } else {
            n / 4 + 1
        };
        EvenRows {
            fwd_half: planner.plan_fft_forward(n / 2),
            inv_half: planner.plan_fft_inverse(n / 2),
            tw_fwd: (1..count).map(|i| twiddle(i, n) * 0.5).collect(),
            tw_inv: (1..count).map(|i| twiddle(i, n).conj()).collect(),
        }
    }

    fn scratch_len(&self) -> usize {
        self.fwd_half
            .get_outofplace_scratch_len()
            .max(self.inv_half.get_outofplace_scratch_len())
    }

    /// Run `pass` over the pairs (bin k, bin len−1−k) of `x` (len n/2 + 1, the first and
    /// last bin excluded) that realfft's loop visits.
    fn mirrored(
        x: &mut [Complex],
        tw: &[Complex],
        pass: fn(&mut [Complex], &mut [Complex], &[Complex]),
    ) {
        let len = x.len();
        let (left, right) = x.split_at_mut(len / 2);
        let left = &mut left[1..];
        let rl = right.len() - 1;
        let right = &mut right[..rl];
        let m = tw.len().min(left.len()).min(right.len());
        if m == 0 {
            return;
        }
        REV_BUF.with(|b| {
            let mut b = b.borrow_mut();
            if b.len() < m {
                b.resize(m, Complex::new(0.0, 0.0));
            }
            let rev = &mut b[..m];
            let tail = &mut right[rl - m..];
            reverse_row(tail, rev);
            pass(&mut left[..m], rev, &tw[..m]);
            reverse_row(rev, tail);
        })
    }

    /// Forward real FFT of `input` (len n, destroyed) into `out` (n/2 + 1 bins).
    fn forward(&self, input: &mut [f32], out: &mut [Complex], scratch: &mut [Complex]) {
        let h = input.len() / 2;
        self.fwd_half
            .process_outofplace_with_scratch(as_complex(input), &mut out[..h], scratch);
        let first = out[0];
        out[0] = Complex::new(first.re + first.im, 0.0);
        out[h] = Complex::new(first.re - first.im, 0.0);
        Self::mirrored(out, &self.tw_fwd, r2c_twiddle_pass);
        let len = out.len();
        if len % 2 == 1 {
            out[len / 2].im = -out[len / 2].im;
        }
    }

    /// Inverse real FFT (unnormalised) of the n/2 + 1 bins `input` (destroyed; the first
    /// and last bins' imaginary parts are taken as 0) into `out` (len n).
    fn inverse(&self, input: &mut [Complex], out: &mut [f32], scratch: &mut [Complex]) {
        let len = input.len();
        input[0].im = 0.0;
        input[len - 1].im = 0.0;
        let (first, last) = (input[0], input[len - 1]);
        let first_sum = first + last;
        let first_diff = first - last;
        input[0] = Complex::new(first_sum.re - first_sum.im, first_diff.re - first_diff.im);
        Self::mirrored(input, &self.tw_inv, c2r_twiddle_pass);
        if len % 2 == 1 {
            let c = input[len / 2];
            input[len / 2] = (c + c).conj();
        }
        let h = out.len() / 2;
        self.inv_half
            .process_outofplace_with_scratch(&mut input[..h], as_complex(out), scratch);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In-process A/B of the 2D transforms with the [`EvenRows`] row passes against
    /// realfft's (same plans otherwise), interleaved: `cargo test --release -p glimpse-worker
    /// --lib aqm::fft::tests::ab_even_rows -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn ab_even_rows() {
        for (h, w, reps) in [(288usize, 288usize, 400), (1350, 2160, 12)] {
            let new = Fft2d::get(h, w);
            let old = Fft2d {
                height: new.height,
                width: new.width,
                half: new.half,
                r2c: new.r2c.clone(),
                c2r: new.c2r.clone(),
                even: None,
                col_fwd: new.col_fwd.clone(),
                col_inv: new.col_inv.clone(),
                scratch_len: new.scratch_len,
            };
            let img: Vec<f32> = (0..h * w).map(|i| (i % 251) as f32 * 0.01).collect();
            let mut real = img.clone();
            let (mut spec, mut tmp) = (new.new_spectrum(), new.new_spectrum());
            let mut t = [Vec::new(), Vec::new()];
            let mut outs: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
            for i in 0..2 * reps {
                let plan = if i % 2 == 0 { &old } else { &*new };
                real.copy_from_slice(&img);
                let start = std::time::Instant::now();
                plan.forward(&mut real, &mut spec, &mut tmp);
                plan.inverse(&spec, &mut real, &mut tmp);
                t[i % 2].push(start.elapsed().as_secs_f64() * 1e3);
                outs[i % 2] = real.clone();
            }
            assert!(
                outs[0]
                    .iter()
                    .zip(&outs[1])
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            for v in &mut t {
                v.sort_by(f64::total_cmp);
            }
            println!(
                "{h}×{w} forward+inverse: realfft rows median {:.3} ms (min {:.3}), even rows \
                 median {:.3} ms (min {:.3})",
                t[0][reps / 2],
                t[0][0],
                t[1][reps / 2],
                t[1][0]
            );
        }
    }

    #[test]
    fn even_rows_give_realfft_bits() {
        let mut real = RealFftPlanner::<f32>::new();
        let mut complex = FftPlanner::<f32>::new();
        for n in [2usize, 4, 6, 8, 10, 30, 64, 70, 288, 2160] {
            let even = EvenRows::new(n, &mut complex);
            let (r2c, c2r) = (real.plan_fft_forward(n), real.plan_fft_inverse(n));
            let sl = even
                .scratch_len()
                .max(r2c.get_scratch_len())
                .max(c2r.get_scratch_len());
            let mut scratch = vec![Complex::new(0.0, 0.0); sl];
            let x: Vec<f32> = (0..n)
                .map(|i| ((i * 29 % 17) as f32 - 8.0) * 0.37)
                .collect();
            let (mut a, mut b) = (x.clone(), x.clone());
            let mut fa = vec![Complex::new(0.0, 0.0); n / 2 + 1];
            let mut fb = fa.clone();
            even.forward(&mut a, &mut fa, &mut scratch);
            r2c.process_with_scratch(&mut b, &mut fb, &mut scratch)
                .unwrap();
            assert!(
                fa.iter()
                    .zip(&fb)
                    .all(|(p, q)| p.re.to_bits() == q.re.to_bits()
                        && p.im.to_bits() == q.im.to_bits()),
                "forward {n}"
            );
            // A spectrum with round-off imaginaries in its first and last bins.
            let mut sa: Vec<Complex> = fb.clone();
            sa[0].im = 0.25;
            let mut sb = sa.clone();
            sb[0].im = 0.0;
            sb[n / 2].im = 0.0;
            let (mut ya, mut yb) = (vec![0f32; n], vec![0f32; n]);
            even.inverse(&mut sa, &mut ya, &mut scratch);
            c2r.process_with_scratch(&mut sb, &mut yb, &mut scratch)
                .unwrap();
            assert!(
                ya.iter().zip(&yb).all(|(p, q)| p.to_bits() == q.to_bits()),
                "inverse {n}"
            );
            assert!(
                ya.iter()
                    .zip(&x)
                    .all(|(y, x)| (y / n as f32 - x).abs() < 1e-4)
            );
        }
    }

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
            plan.inverse(&spec, &mut out, &mut tmp);
            let n = (h * w) as f32;
            for (a, b) in img.iter().zip(&out) {
                assert!((a - b / n).abs() < 1e-4, "{h}x{w}: {a} vs {}", b / n);
            }
        }
    }

    #[test]
    fn filter_real_equals_forward_multiply_inverse() {
        let (h, w) = (40, 70);
        let plan = Fft2d::get(h, w);
        let img: Vec<f32> = (0..h * w).map(|i| ((i * 13 % 7) as f32).sin()).collect();
        let gain = |i: usize| 1.0 / (1.0 + (i % 97) as f32);
        // Reference: forward, multiply, inverse.
        let mut inp = img.clone();
        let mut spec = plan.new_spectrum();
        let mut tmp = plan.new_spectrum();
        plan.forward(&mut inp, &mut spec, &mut tmp);
        spec.iter_mut().enumerate().for_each(|(i, c)| *c *= gain(i));
        let mut want = vec![0.0; h * w];
        plan.inverse(&spec, &mut want, &mut tmp);
        let mut got = img.clone();
        let mut tmp2 = plan.new_spectrum();
        plan.filter_real(&mut got, &mut tmp, &mut tmp2, plan.half, |u0, block| {
            for (j, c) in block.iter_mut().enumerate() {
                *c *= gain(u0 * h + j);
            }
        });
        for (a, b) in want.iter().zip(&got) {
            assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn pruned_transforms_equal_full_ones() {
        // A filter zero in spectrum rows u ≥ 5: the pruned inverse and filter give the same
        // bits as the full ones (skipped column FFTs would only have produced zeros).
        let (h, w) = (48, 70);
        let plan = Fft2d::get(h, w);
        let img: Vec<f32> = (0..h * w).map(|i| ((i * 7 % 13) as f32).cos()).collect();
        let gain = |i: usize| {
            if i / h < 5 {
                1.0 / (1.0 + (i % h) as f32)
            } else {
                0.0
            }
        };
        let mut inp = img.clone();
        let mut spec = plan.new_spectrum();
        let mut tmp = plan.new_spectrum();
        plan.forward(&mut inp, &mut spec, &mut tmp);
        let fill = |u0: usize, block: &mut [Complex]| {
            for (j, c) in block.iter_mut().enumerate() {
                *c = spec[u0 * h + j] * gain(u0 * h + j);
            }
        };
        let mut full = vec![0.0; h * w];
        let mut pruned = vec![0.0; h * w];
        plan.inverse_with(fill, &mut full, &mut tmp);
        plan.inverse_with_limit(fill, 5, &mut pruned, &mut tmp);
        assert!(full.iter().zip(&pruned).all(|(a, b)| a == b));
        assert!(full.iter().any(|&v| v != 0.0));
        let apply = |u0: usize, block: &mut [Complex]| {
            for (j, c) in block.iter_mut().enumerate() {
                *c *= gain(u0 * h + j);
            }
        };
        let mut tmp2 = plan.new_spectrum();
        let (mut f_full, mut f_pruned) = (img.clone(), img.clone());
        plan.filter_real(&mut f_full, &mut tmp, &mut tmp2, plan.half, apply);
        plan.filter_real(&mut f_pruned, &mut tmp, &mut tmp2, 5, apply);
        assert!(f_full.iter().zip(&f_pruned).all(|(a, b)| a == b));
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
