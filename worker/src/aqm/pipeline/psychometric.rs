//! The psychometric step (docs/aqm-spec.md §3.12–3.13) shared by the masked and the
//! difference channels: `ln(1 − P_kl) = −(|ΔCn|/Te)^β`, clamped, added straight into the f64
//! accumulator of `Σ ln(1 − P_kl)` (no exp/log1p per channel).

use crate::aqm::masking::{self, MAX_NEG_LN_1MP};
use glimpse_common::aqm_params::AqmParams;

/// The psychometric step's constants: `ln(1 − P_kl) = −min(x^β, clamp)`.
#[derive(Clone, Copy)]
pub(super) struct Psy {
    beta: f32,
    pub(super) b35: bool,
    pub(super) clamp: f32,
}

impl Psy {
    pub(super) fn new(params: &AqmParams) -> Psy {
        Psy {
            beta: params.beta as f32,
            b35: params.beta == 3.5,
            clamp: MAX_NEG_LN_1MP as f32,
        }
    }
}

/// `−ln(1 − P)` of x = |ΔCn|/Te with β = 3.5: x³·√x, clamped; x below 1e-8 contributes
/// < 1e-28 and is flushed so x^β never goes subnormal.
#[inline(always)]
pub(super) fn neg_ln_1mp_35(x: f32, clamp: f32) -> f32 {
    let c = x.max(1e-8);
    let t = (c * c * c * c.sqrt()).min(clamp);
    if x < 1e-8 { 0.0 } else { t }
}

/// `−ln(1 − P)` for any β.
#[inline(always)]
fn neg_ln_1mp(x: f32, beta: f32, clamp: f32) -> f32 {
    let t = masking::pow_beta(x.max(1e-8), beta, false).min(clamp);
    if x < 1e-8 { 0.0 } else { t }
}

kernel! {
    /// `acc −= x^β` with `x = ratio[j]` (already |ΔCn|/Te); `ratio` is overwritten by
    /// `x^β` (computed in f32 at full vector width, then summed in f64).
    pub(super) fn acc_ratio_row(ratio: &mut [f32], acc: &mut [f64], psy: Psy) {
        let ratio = &mut ratio[..acc.len()];
        if psy.b35 {
            for x in ratio.iter_mut() {
                *x = neg_ln_1mp_35(*x, psy.clamp);
            }
        } else {
            for x in ratio.iter_mut() {
                *x = neg_ln_1mp(*x, psy.beta, psy.clamp);
            }
        }
        for (a, &t) in acc.iter_mut().zip(&*ratio) {
            *a -= t as f64;
        }
    }
}
