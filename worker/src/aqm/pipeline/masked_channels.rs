//! Channels with masking maps (docs/aqm-spec.md §3.11): the threshold elevation Te of both
//! images through a channel's filter (`PerChannel`) or a radial band's (`RadialOnly`),
//! phase-uncertainty low-passed when on, mutual masking `max(1, min(Te_a, Te_b))`, and the
//! masked channels' crop rows into the accumulator.

use rayon::prelude::*;

use super::MIN_ROWS;
use super::channels::Channels;
use super::filters::{Filt, fill_block, scale_block};
use super::psychometric::{Psy, acc_ratio_row};
use super::sensitivity::sens_row;
use super::workspace::with_rows;
use crate::aqm::cortex::BANDS;
use crate::aqm::fft::Complex;
use crate::aqm::masking;

kernel! {
    /// A masked channel's crop row: `x = d / max(1, min(Te_a, Te_b))` into `work`, then
    /// `acc −= x^β`.
    fn masked_row(d: &[f32], ta: &[f32], tb: &[f32], work: &mut [f32], acc: &mut [f64], psy: Psy) {
        let n = acc.len();
        let (d, ta, tb, work) = (&d[..n], &ta[..n], &tb[..n], &mut work[..n]);
        for (((x, &dd), &a), &b) in work.iter_mut().zip(d).zip(ta).zip(tb) {
            *x = dd / a.min(b).max(1.0);
        }
        acc_ratio_row(work, acc, psy)
    }
}

kernel! {
    /// `out = Te((band − sub)·S)` (masking slope `s`; `unit`: s = 1).
    fn te_row(band: &[f32], sens: &[f32], sub: f32, s: f32, unit: bool, out: &mut [f32]) {
        let n = out.len();
        let (band, sens) = (&band[..n], &sens[..n]);
        if unit {
            for ((o, &b), &f) in out.iter_mut().zip(band).zip(sens) {
                *o = masking::threshold_elevation_f32((b - sub) * f, 1.0, true);
            }
        } else {
            for ((o, &b), &f) in out.iter_mut().zip(band).zip(sens) {
                *o = masking::threshold_elevation_f32((b - sub) * f, s, false);
            }
        }
    }
}

kernel! {
    /// `a_then_d = |(a − sub)·S − (b − sub)·S|` = |Cn_a − Cn_b|, in place over a's band.
    fn cn_diff_row(a_then_d: &mut [f32], b: &[f32], sens: &[f32], sub: f32) {
        let n = a_then_d.len();
        let (b, sens) = (&b[..n], &sens[..n]);
        for ((x, &bb), &f) in a_then_d.iter_mut().zip(b).zip(sens) {
            *x = ((*x - sub) * f - (bb - sub) * f).abs();
        }
    }
}

kernel! {
    /// `out = max(1, min(a, b))`: mutual masking.
    fn mutual_row(a: &[f32], b: &[f32], out: &mut [f32]) {
        let n = out.len();
        let (a, b) = (&a[..n], &b[..n]);
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o = x.min(y).max(1.0);
        }
    }
}

impl<'p> Channels<'p> {
    /// Te maps of both images through filter `f` (band k) over the whole padded grid, into
    /// buf_a / buf_b: both column passes, then one row pass computing each CSF row once for
    /// both images, fused with the bands' inverse rows. With `diff`, `band` gets
    /// |Cn_a − Cn_b| on the crop rows.
    fn te_maps(&mut self, k: usize, f: Filt<'_>, diff: bool) {
        let (g, plan, params) = (self.g, &*self.plan, self.params);
        let (wp, hp, inv_n) = (g.wp, g.hp, self.inv_n);
        let srcs = [&self.ws.fa, &self.ws.fb];
        plan.inverse_columns_many(
            |i, u0, blk| fill_block(blk, u0 * hp, srcs[i], f, inv_n),
            &[f.limit; 2],
            vec![&mut self.ws.tmp[..], &mut self.ws.spec[..]],
        );
        self.ffts += 2;

        let sens = self.cls.sens(k, params);
        let inv_mu = (1.0 / self.mu) as f32;
        let sub = if k == BANDS { self.mu as f32 } else { 0.0 };
        let s = params.masking_slope[k] as f32;
        let unit = s == 1.0;
        let (tiles_a, tiles_b) = (&self.ws.tmp, &self.ws.spec);
        let crop = g.oy..g.oy + g.h;
        let c = g.ox..g.ox + g.w;
        self.ws
            .buf_a
            .par_chunks_mut(wp)
            .zip(self.ws.buf_b.par_chunks_mut(wp))
            .zip(self.ws.band.par_chunks_mut(wp))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(r, ((te_a, te_b), raw))| {
                with_rows(wp, |row, sc, _| {
                    sens_row(sens, r * wp, sc, inv_mu);
                    if diff && crop.contains(&r) {
                        plan.inverse_row(tiles_a, f.limit, r, raw);
                        te_row(raw, sc, sub, s, unit, te_a);
                        plan.inverse_row(tiles_b, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_b);
                        cn_diff_row(&mut raw[c.clone()], &row[c.clone()], &sc[c.clone()], sub);
                    } else {
                        plan.inverse_row(tiles_a, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_a);
                        plan.inverse_row(tiles_b, f.limit, r, row);
                        te_row(row, sc, sub, s, unit, te_b);
                    }
                })
            });
    }

    /// The last step of a masked band: Te_a and Te_b (phase-uncertainty low-passed when on:
    /// both forward transforms and column passes, then one pass over the crop rows), handed
    /// row by row over the crop with `band` and a work row to
    /// `op(te_a, te_b, band, work, out_row)` for output rows of `w` values.
    fn finish_masks<T: Send>(
        &mut self,
        k: usize,
        out: &mut [T],
        op: impl Fn(&[f32], &[f32], &[f32], &mut [f32], &mut [T]) + Sync,
    ) {
        let pu = self.params.phase_uncertainty;
        let (g, plan) = (self.g, &*self.plan);
        let (wp, w, ox, oy, hp, inv_n) = (g.wp, g.w, g.ox, g.oy, g.hp, self.inv_n);
        let bank = self.bank.clone();
        let f = Filt::lowpass(&bank, k);
        if self.ws.tiles.is_empty() {
            self.ws
                .tiles
                .push(vec![Complex::new(0.0, 0.0); self.ws.tmp.len()]);
        }
        if pu {
            for (te, tiles) in [
                (&mut self.ws.buf_a, &mut self.ws.tmp),
                (&mut self.ws.buf_b, &mut self.ws.tiles[0]),
            ] {
                plan.filter_columns(te, &mut self.ws.spec, tiles, f.limit, |u0, blk| {
                    scale_block(blk, u0 * hp, f, inv_n)
                });
            }
            self.ffts += 4;
            self.ffts_forward += 2;
        }

        let (tiles_a, tiles_b) = (&self.ws.tmp, &self.ws.tiles[0]);
        let (ta, tb, band) = (&self.ws.buf_a, &self.ws.buf_b, &self.ws.band);
        out.par_chunks_mut(w)
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, o)| {
                let r = oy + y;
                let c = r * wp + ox..r * wp + ox + w;
                with_rows(wp, |row_a, row_b, work| {
                    let (a, b) = if pu {
                        plan.inverse_row(tiles_a, f.limit, r, row_a);
                        plan.inverse_row(tiles_b, f.limit, r, row_b);
                        (&row_a[ox..ox + w], &row_b[ox..ox + w])
                    } else {
                        (&ta[c.clone()], &tb[c.clone()])
                    };
                    op(a, b, &band[c], work, o)
                })
            });
    }

    /// A full channel with per-channel masking: Te of a and b (phase-uncertainty filtered),
    /// mutual masking, psychometric function, accumulated.
    pub(super) fn masked_channel(&mut self, k: usize, l: usize) {
        let bank = self.bank.clone();
        let f = Filt::channel(&bank, k, l);
        self.te_maps(k, f, true);
        let psy = self.psy;
        let mut acc = std::mem::take(&mut self.acc);
        self.finish_masks(k, &mut acc, |ta, tb, d, work, acc_row| {
            masked_row(d, ta, tb, work, acc_row, psy)
        });
        self.acc = acc;
    }

    /// Threshold elevation of radial band k from the un-oriented band (RadialOnly), cropped,
    /// into `te[k]`.
    pub(super) fn radial_mask(&mut self, k: usize) {
        let bank = self.bank.clone();
        let f = Filt::radial(&bank, k);
        self.te_maps(k, f, false);
        let mut te = std::mem::take(&mut self.ws.te);
        te.resize_with(BANDS, Vec::new);
        te[k].resize(self.g.h * self.g.w, 0.0);
        self.finish_masks(k, &mut te[k], |ta, tb, _, _, o| mutual_row(ta, tb, o));
        self.ws.te = te;
    }
}
