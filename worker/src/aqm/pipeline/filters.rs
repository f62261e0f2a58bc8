//! The channels' spectral filters ([`Filt`]: a cortex band with its orientation fan, an
//! un-oriented radial band, or a band's phase-uncertainty low-pass, each with the spectrum
//! rows it zeroes) and the kernels that multiply a block of a spectrum by one before a
//! column pass.

use crate::aqm::cortex::{BANDS, FilterBank};
use crate::aqm::fft::Complex;

/// A spectral filter: the product of one or two tabulated profiles, zero in spectrum rows
/// `u ≥ limit`.
#[derive(Clone, Copy)]
pub(super) struct Filt<'a> {
    t1: &'a [f32],
    t2: Option<&'a [f32]>,
    pub(super) limit: usize,
}

impl<'a> Filt<'a> {
    /// Channel (k, l): k = 0…4 oriented, k = 5 the baseband (no orientation).
    pub(super) fn channel(bank: &'a FilterBank, k: usize, l: usize) -> Filt<'a> {
        if k < BANDS {
            Filt {
                t1: &bank.radial[k],
                t2: Some(&bank.fans[l][..]),
                limit: bank.channel_limit[k][l],
            }
        } else {
            Filt::radial(bank, k)
        }
    }
    /// Un-oriented radial band k (0…4 DOM, 5 base).
    pub(super) fn radial(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        Filt {
            t1: &bank.radial[k],
            t2: None,
            limit: bank.radial_limit[k],
        }
    }
    /// Phase-uncertainty low-pass of band k (its upper mesa; the baseband itself for k = 5).
    pub(super) fn lowpass(bank: &'a FilterBank, k: usize) -> Filt<'a> {
        if k < BANDS {
            Filt {
                t1: &bank.lowpass[k],
                t2: None,
                limit: bank.lowpass_limit[k],
            }
        } else {
            Filt::radial(bank, BANDS)
        }
    }
}

kernel! {
    /// `block = src · filter / n` for the spectrum bins `base .. base + block.len()`.
    pub(super) fn fill_block(
        block: &mut [Complex],
        base: usize,
        src: &[Complex],
        f: Filt<'_>,
        inv_n: f32,
    ) {
        let r = base..base + block.len();
        let s = &src[r.clone()];
        let a = &f.t1[r.clone()];
        match f.t2 {
            None => {
                for ((o, x), &g) in block.iter_mut().zip(s).zip(a) {
                    *o = x * (g * inv_n);
                }
            }
            Some(t2) => {
                let b = &t2[r];
                for (((o, x), &g), &h) in block.iter_mut().zip(s).zip(a).zip(b) {
                    *o = x * (g * h * inv_n);
                }
            }
        }
    }
}

kernel! {
    /// `block *= filter / n` for the bins `base ..`.
    pub(super) fn scale_block(block: &mut [Complex], base: usize, f: Filt<'_>, inv_n: f32) {
        let a = &f.t1[base..base + block.len()];
        for (o, &g) in block.iter_mut().zip(a) {
            *o *= g * inv_n;
        }
    }
}
