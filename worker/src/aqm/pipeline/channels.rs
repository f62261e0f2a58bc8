//! The channel loop ([`Channels`]): pads both images and runs their forward transforms, holds
//! the plan, filter bank, workspace, velocity classes and accumulator, runs the 31 channels in
//! their fixed order for the masking mode (the channels themselves are in `masked_channels`
//! and `difference_channels`), and returns the buffers to the pool.

use std::sync::Arc;

use rayon::prelude::*;

use super::CHUNK;
use super::padding::PadGeometry;
use super::psychometric::Psy;
use super::sensitivity::{ClassState, NORM_CLASS, Powers};
use super::workspace::Workspace;
use crate::aqm::cortex::{BANDS, FilterBank, ORIENTATIONS};
use crate::aqm::csf::{self, BandCsf};
use crate::aqm::fft::Fft2d;
use glimpse_common::aqm_params::{AqmParams, Masking};

/// One comparison's channel loop: its geometry, FFT plan, filters, buffers and accumulator.
pub(super) struct Channels<'p> {
    pub(super) g: &'p PadGeometry,
    pub(super) params: &'p AqmParams,
    pub(super) plan: Arc<Fft2d>,
    pub(super) bank: Arc<FilterBank>,
    pub(super) ws: Workspace,
    pub(super) cls: ClassState,
    pub(super) mu: f64,
    pub(super) inv_n: f32,
    pub(super) psy: Psy,
    pub(super) ffts: usize,
    pub(super) ffts_forward: usize,
    pub(super) acc: Vec<f64>,
}

impl<'p> Channels<'p> {
    pub(super) fn new(
        g: &'p PadGeometry,
        ra: &[f32],
        rb: &[f32],
        retinal: Option<&[[f32; 2]]>,
        mu: f64,
        ppd: f64,
        params: &'p AqmParams,
    ) -> Channels<'p> {
        let plan = Fft2d::get(g.hp, g.wp);
        let bank = FilterBank::get(g.hp, g.wp);
        let n = g.hp * g.wp;
        let mut ws = Workspace::take(g, plan.spectrum_len());
        g.pad_pair(ra, rb, &mut ws.buf_a, &mut ws.buf_b);
        plan.forward(&mut ws.buf_a, &mut ws.fa, &mut ws.tmp);
        plan.forward(&mut ws.buf_b, &mut ws.fb, &mut ws.tmp);

        let (vel, uniform_v) = match retinal {
            None => (None, [0.0, 0.0]),
            Some(r) if r.iter().all(|v| v == &r[0]) => (None, [r[0][0] as f64, r[0][1] as f64]),
            Some(r) => {
                let mut vx = std::mem::take(&mut ws.vx);
                let mut vy = std::mem::take(&mut ws.vy);
                vx.resize(n, 0.0);
                vy.resize(n, 0.0);
                g.pad_split(r, &mut vx, &mut vy);
                (Some((vx, vy)), [0.0, 0.0])
            }
        };
        let band_csf =
            std::array::from_fn(|k| BandCsf::new(params.band_rho[k] * ppd, params.csf_c));
        let mut acc = std::mem::take(&mut ws.acc);
        acc.clear();
        acc.resize(g.h * g.w, 0.0);
        // Sized on first use (the difference groups do not need stored maps).
        let (class_h, class_v) = if vel.is_some() {
            (
                std::mem::take(&mut ws.class_h),
                std::mem::take(&mut ws.class_v),
            )
        } else {
            (Vec::new(), Vec::new())
        };
        Channels {
            g,
            params,
            plan,
            bank,
            ws,
            cls: ClassState {
                vel,
                uniform_v,
                class_h,
                class_v,
                class: usize::MAX,
                band_csf,
                powers: csf::BandPowers::new(&band_csf).map(|p| Powers {
                    alpha4: p.alpha4 as f32,
                    scale: p.scale.map(|s| s as f32),
                }),
                ppd,
            },
            mu,
            inv_n: 1.0 / n as f32,
            psy: Psy::new(params),
            ffts: 2,
            ffts_forward: 2,
            acc,
        }
    }

    /// Return the buffers (and the accumulator [`Self::run`] returned) to the pool.
    pub(super) fn finish(mut self, acc: Vec<f64>) {
        self.ws.acc = acc;
        if let Some((vx, vy)) = self.cls.vel.take() {
            self.ws.vx = vx;
            self.ws.vy = vy;
            self.ws.class_h = std::mem::take(&mut self.cls.class_h);
            self.ws.class_v = std::mem::take(&mut self.cls.class_v);
        }
        self.ws.give_back();
    }

    /// Replace F_a by F_a − F_b: the difference channels are linear in it.
    fn use_difference_spectrum(&mut self) {
        self.ws
            .fa
            .par_chunks_mut(CHUNK)
            .zip(self.ws.fb.par_chunks(CHUNK))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(x, y)| *x -= y));
    }

    /// All 31 channels in a fixed order; returns Σ ln(1 − P_kl) per crop pixel.
    pub(super) fn run(&mut self) -> Vec<f64> {
        match self.params.masking {
            Masking::PerChannel => {
                for l in 0..ORIENTATIONS {
                    self.cls.set_class(l, self.params);
                    for k in 0..BANDS {
                        self.masked_channel(k, l);
                    }
                }
                self.cls.set_class(NORM_CLASS, self.params);
                self.masked_channel(BANDS, 0);
            }
            Masking::RadialOnly => {
                self.cls.set_class(NORM_CLASS, self.params);
                for k in 0..BANDS {
                    self.radial_mask(k);
                }
                self.masked_channel(BANDS, 0);
                self.use_difference_spectrum();
                let groups: Vec<_> = (0..ORIENTATIONS).map(|l| (l, 0..BANDS)).collect();
                self.difference_batches(&groups, true);
            }
            Masking::None => {
                self.use_difference_spectrum();
                let mut groups: Vec<_> = (0..ORIENTATIONS).map(|l| (l, 0..BANDS)).collect();
                groups.push((NORM_CLASS, BANDS..BANDS + 1));
                self.difference_batches(&groups, false);
            }
        }

        std::mem::take(&mut self.acc)
    }
}
