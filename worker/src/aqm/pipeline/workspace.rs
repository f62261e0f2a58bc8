//! Work buffers: the [`Workspace`] of one padded size (spectra, padded maps, masks, tile sets,
//! the accumulator), pooled between comparisons so repeated comparisons of one size allocate
//! only their outputs, and the per-thread scratch rows of the fused row loops.

use std::cell::RefCell;
use std::sync::{Mutex, OnceLock};

use super::padding::PadGeometry;
use crate::aqm::cortex::BANDS;
use crate::aqm::fft::Complex;

thread_local! {
    /// Per-thread rows for the fused row loops (real row, CSF row, work row).
    static ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Three zeroed-on-first-use work rows of `len` from this thread's buffer. `f` must not
/// start rayon work (a stolen task on this thread would find the buffer borrowed).
pub(super) fn with_rows<R>(
    len: usize,
    f: impl FnOnce(&mut [f32], &mut [f32], &mut [f32]) -> R,
) -> R {
    ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < 3 * len {
            b.resize(3 * len, 0.0);
        }
        let (r0, rest) = b.split_at_mut(len);
        let (r1, r2) = rest.split_at_mut(len);
        f(r0, r1, &mut r2[..len])
    })
}

thread_local! {
    /// Per-thread velocity-class rows (h, v) of the difference groups.
    static CLASS_ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Two work rows of `len` and `BANDS` CSF rows of `len` (one slice) from this thread's
/// class-row buffer (same rule as [`with_rows`]).
pub(super) fn with_class_rows<R>(
    len: usize,
    f: impl FnOnce(&mut [f32], &mut [f32], &mut [f32]) -> R,
) -> R {
    CLASS_ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < (2 + BANDS) * len {
            b.resize((2 + BANDS) * len, 0.0);
        }
        let (r0, rest) = b.split_at_mut(len);
        let (r1, r2) = rest.split_at_mut(len);
        f(r0, r1, &mut r2[..BANDS * len])
    })
}

thread_local! {
    /// Per-thread padded rows of the five bands of a difference group.
    static BAND_ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `BANDS` rows of `len` (one slice) from this thread's band-row buffer (same rule as
/// [`with_rows`]).
pub(super) fn with_band_rows<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    BAND_ROWS.with(|b| {
        let mut b = b.borrow_mut();
        if b.len() < BANDS * len {
            b.resize(BANDS * len, 0.0);
        }
        f(&mut b[..BANDS * len])
    })
}

/// Reusable buffers of one padded size, kept between comparisons (the walkthrough and the
/// dynamic planner compare many frames of one size).
pub(super) struct Workspace {
    key: (usize, usize, usize, usize),
    pub(super) fa: Vec<Complex>,
    pub(super) fb: Vec<Complex>,
    pub(super) spec: Vec<Complex>,
    pub(super) tmp: Vec<Complex>,
    pub(super) buf_a: Vec<f32>,
    pub(super) buf_b: Vec<f32>,
    pub(super) band: Vec<f32>,
    pub(super) class_h: Vec<f32>,
    pub(super) class_v: Vec<f32>,
    pub(super) vx: Vec<f32>,
    pub(super) vy: Vec<f32>,
    pub(super) te: Vec<Vec<f32>>,
    /// Column-pass tiles of the bands of a difference group beyond `tmp` and `spec`.
    pub(super) tiles: Vec<Vec<Complex>>,
    /// Σ ln(1 − P) per crop pixel.
    pub(super) acc: Vec<f64>,
}

/// Workspaces of at most this many padded pixels are pooled freely (≈ 35 MB each at the
/// limit).
const POOL_MAX_PIXELS: usize = 1 << 19;
/// Up to this many padded pixels (1080p pads to 2.9 M; ≈ 64 B each) one more workspace is
/// kept, so a run of full-HD comparisons does not page-fault ~200 MB of fresh buffers each
/// time; larger ones (4K) are freed after use.
const POOL_MAX_LARGE_PIXELS: usize = 1 << 22;
/// At most this many pooled workspaces (concurrent comparisons of small frames).
const POOL_MAX: usize = 4;

fn pool() -> &'static Mutex<Vec<Workspace>> {
    static POOL: OnceLock<Mutex<Vec<Workspace>>> = OnceLock::new();
    POOL.get_or_init(|| Mutex::new(Vec::new()))
}

impl Workspace {
    pub(super) fn take(g: &PadGeometry, spectrum_len: usize) -> Workspace {
        let key = (g.hp, g.wp, g.h, g.w);
        {
            let mut p = pool().lock().unwrap_or_else(|e| e.into_inner());
            if let Some(i) = p.iter().position(|w| w.key == key) {
                return p.swap_remove(i);
            }
        }
        let n = g.hp * g.wp;
        let zc = || vec![Complex::new(0.0, 0.0); spectrum_len];
        let zf = || vec![0f32; n];
        Workspace {
            key,
            fa: zc(),
            fb: zc(),
            spec: zc(),
            tmp: zc(),
            buf_a: zf(),
            buf_b: zf(),
            band: zf(),
            class_h: Vec::new(),
            class_v: Vec::new(),
            vx: Vec::new(),
            vy: Vec::new(),
            te: Vec::new(),
            tiles: Vec::new(),
            acc: Vec::new(),
        }
    }

    pub(super) fn give_back(self) {
        let pixels = |w: &Workspace| w.key.0 * w.key.1;
        let n = pixels(&self);
        if n > POOL_MAX_LARGE_PIXELS {
            return;
        }
        let mut p = pool().lock().unwrap_or_else(|e| e.into_inner());
        if n > POOL_MAX_PIXELS {
            // One large workspace at a time: the newest replaces any older one.
            p.retain(|w| pixels(w) <= POOL_MAX_PIXELS);
        }
        if p.len() >= POOL_MAX {
            p.remove(0);
        }
        p.push(self);
    }
}
