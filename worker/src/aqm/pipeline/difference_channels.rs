//! The difference channels `IFFT((F_a − F_b)·H_kl)` (every channel with `None` masking, the
//! oriented ones with `RadialOnly`), batched by velocity class so a batch's tile sets fit the
//! threads' L2 caches: the batch's column passes run in one parallel region, then one fused
//! pass over the crop rows computes each class's CSF inputs once per row and runs each band's
//! inverse row, |ΔCn|·S/Te, the psychometric step and the accumulation in band order.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::MIN_ROWS;
use super::channels::Channels;
use super::filters::{Filt, fill_block};
use super::psychometric::{Psy, acc_ratio_row, neg_ln_1mp_35};
use super::sensitivity::{
    ClassState, GroupConsts, NORM_CLASS, Powers, group_sens_rows, powers_rows, sens_row,
};
use super::workspace::{with_band_rows, with_class_rows, with_rows};
use crate::aqm::cache_size::l2_cache_bytes;
use crate::aqm::cortex::BANDS;
use crate::aqm::fft::Complex;
use glimpse_common::aqm_params::AqmParams;

kernel! {
    /// A difference channel's crop row: `x = |band|·S/Te` (Te ≡ 1 when `te` is empty) into
    /// `work`, then `acc −= x^β`.
    fn diff_row(band: &[f32], sens: &[f32], te: &[f32], work: &mut [f32], acc: &mut [f64], psy: Psy) {
        let n = acc.len();
        let (band, sens, work) = (&band[..n], &sens[..n], &mut work[..n]);
        if te.is_empty() {
            for ((x, &b), &f) in work.iter_mut().zip(band).zip(sens) {
                *x = b.abs() * f;
            }
        } else {
            let te = &te[..n];
            for (((x, &b), &f), &t) in work.iter_mut().zip(band).zip(sens).zip(te) {
                *x = b.abs() * f / t;
            }
        }
        acc_ratio_row(work, acc, psy)
    }
}

kernel! {
    /// The five bands of a difference group over one crop row (β = 3.5): `x = |band|·S/Te`
    /// (Te ≡ 1 when `te` is `None`) and `acc −= x^β` band after band per pixel — the sums
    /// of [`diff_row`] one band at a time, in the same order, so the same bits, with one
    /// pass over the accumulator. The f32 part runs first over each band (full-width
    /// vectors, in place over the CSF rows `sens`), then the f64 accumulation.
    fn group_acc_row(
        bands: [&[f32]; BANDS],
        sens: &mut [f32],
        te: Option<[&[f32]; BANDS]>,
        acc: &mut [f64],
        clamp: f32,
    ) {
        let n = acc.len();
        for (k, xs) in sens[..BANDS * n].chunks_exact_mut(n).enumerate() {
            let b = &bands[k][..n];
            match te {
                None => {
                    for (x, &v) in xs.iter_mut().zip(b) {
                        *x = neg_ln_1mp_35(v.abs() * *x, clamp);
                    }
                }
                Some(te) => {
                    let t = &te[k][..n];
                    for ((x, &v), &t) in xs.iter_mut().zip(b).zip(t) {
                        *x = neg_ln_1mp_35(v.abs() * *x / t, clamp);
                    }
                }
            }
        }
        let t: [&[f32]; BANDS] = std::array::from_fn(|k| &sens[k * n..(k + 1) * n]);
        for j in 0..n {
            let mut a = acc[j];
            for tk in &t {
                a -= tk[j] as f64;
            }
            acc[j] = a;
        }
    }
}

/// Column-pass tile sets of one batch of difference groups stay within the threads' L2
/// caches (full-size sets; only each band's support becomes resident), so the row pass
/// reads them back from L2: on 2 cores with 1 MiB each, 128² frames run the 31 difference
/// channels in two batches, 256² ones one velocity class per batch (13 % less CPU than all
/// 31 in one batch, whose 10 MB of tiles the row pass read from L3), 1080p one class per
/// batch. The batch size does not change a bit of the result.
fn tile_budget_bytes() -> usize {
    #[cfg(test)]
    if let Some(b) = super::tests::TILE_BUDGET.get() {
        return b;
    }
    static L2_BYTES: OnceLock<usize> = OnceLock::new();
    let l2 = *L2_BYTES.get_or_init(|| l2_cache_bytes().unwrap_or(1 << 20));
    l2 * rayon::current_num_threads()
}

/// One velocity class of a difference batch, as its row pass needs it.
struct ClassPass<'a> {
    class: usize,
    /// Radial bands (5 = the baseband).
    bands: std::ops::Range<usize>,
    filts: &'a [Filt<'a>],
    tiles: &'a [Vec<Complex>],
    /// The bands' CSF rows from one exp per pixel, when all five radial bands run.
    powers: Option<Powers>,
    /// The fused kernels' constants and the padded velocity (vx, vy), with a
    /// velocity-dependent CSF and β = 3.5.
    fused: Option<(GroupConsts, &'a VelocityPlanes)>,
}

/// Padded retinal velocity planes (vx, vy).
type VelocityPlanes = (Vec<f32>, Vec<f32>);

/// Each class's filters and tile sets (`sets`, band after band), and its fused-kernel
/// constants: all five radial bands of a class take their CSF rows from one exp per pixel
/// and, with a velocity-dependent CSF and β = 3.5, run in one kernel per row.
fn class_passes<'a>(
    groups: &[(usize, std::ops::Range<usize>)],
    filts: &'a [Vec<Filt<'a>>],
    sets: &'a [Vec<Complex>],
    cls: &'a ClassState,
    params: &AqmParams,
    psy: Psy,
    inv_mu: f32,
) -> Vec<ClassPass<'a>> {
    let mut first = 0;
    groups
        .iter()
        .zip(filts)
        .map(|((class, bands), f)| {
            let tiles = &sets[first..first + f.len()];
            first += f.len();
            let powers = if *bands == (0..BANDS) {
                cls.powers()
            } else {
                None
            };
            let fused = match (powers, &cls.vel) {
                (Some(p), Some(vel)) if psy.b35 => Some((
                    GroupConsts {
                        powers: p,
                        dir: ClassState::direction(*class),
                        vmin: params.drift_velocity as f32,
                        ln_c: (params.csf_c[2] / 3.0).ln() as f32,
                        inv_mu,
                        clamp: psy.clamp,
                    },
                    vel,
                )),
                _ => None,
            };
            ClassPass {
                class: *class,
                bands: bands.clone(),
                filts: &f[..],
                tiles,
                powers,
                fused,
            }
        })
        .collect()
}

impl<'p> Channels<'p> {
    /// The difference channels `IFFT((F_a − F_b)·H_kl)` of a batch of velocity classes, each
    /// `(class, bands)` (radial bands, 5 = the baseband): all the batch's column passes in
    /// one parallel region (a tile set per band), then one pass over the crop rows that, per
    /// row and class in order, computes the class's CSF inputs once, runs each band's inverse
    /// row, |ΔCn|·S/Te and the accumulation in band order — the same per-pixel sums as one
    /// channel at a time, in the same order, read from the same maps, so the batch size does
    /// not change a bit. Needs [`Self::use_difference_spectrum`] first; Te from `te[k]` when
    /// `masked`.
    fn difference_groups(&mut self, groups: &[(usize, std::ops::Range<usize>)], masked: bool) {
        let bank = self.bank.clone();
        let filts: Vec<Vec<Filt<'_>>> = groups
            .iter()
            .map(|(class, bands)| {
                let orient = if *class == NORM_CLASS { 0 } else { *class };
                bands
                    .clone()
                    .map(|k| Filt::channel(&bank, k, orient))
                    .collect()
            })
            .collect();
        let n_bands: usize = filts.iter().map(Vec::len).sum();
        let sets = self.difference_columns(&filts, n_bands);
        self.difference_rows(groups, &filts, &sets, masked);

        let mut sets = sets.into_iter();
        self.ws.tmp = sets.next().unwrap_or_default();
        if n_bands > 1 {
            self.ws.spec = sets.next().unwrap_or_default();
        }
        self.ws.tiles.extend(sets);
    }

    /// The column passes of a batch's `n_bands` difference channels (`filts`, per class) in
    /// one parallel region; returns their tile sets, band after band: tmp, spec, then pooled
    /// extras (zeroed pages stay unresident beyond each band's support).
    fn difference_columns(&mut self, filts: &[Vec<Filt<'_>>], n_bands: usize) -> Vec<Vec<Complex>> {
        let (g, plan) = (self.g, &*self.plan);
        let (inv_n, hp) = (self.inv_n, g.hp);
        let spectrum_len = self.ws.tmp.len();
        let extra = n_bands.saturating_sub(2);
        while self.ws.tiles.len() < extra {
            self.ws
                .tiles
                .push(vec![Complex::new(0.0, 0.0); spectrum_len]);
        }
        let mut sets: Vec<Vec<Complex>> = Vec::with_capacity(n_bands);
        sets.push(std::mem::take(&mut self.ws.tmp));
        if n_bands > 1 {
            sets.push(std::mem::take(&mut self.ws.spec));
        }
        sets.extend(self.ws.tiles.drain(..extra));
        let d = &self.ws.fa;
        let flat: Vec<Filt<'_>> = filts.iter().flatten().copied().collect();
        let limits: Vec<usize> = flat.iter().map(|f| f.limit).collect();
        plan.inverse_columns_many(
            |i, u0, blk| fill_block(blk, u0 * hp, d, flat[i], inv_n),
            &limits,
            sets.iter_mut().map(|t| &mut t[..]).collect(),
        );
        self.ffts += n_bands;
        sets
    }

    /// The row pass of a difference batch over the crop rows: per row and class in order,
    /// the class's CSF inputs once, then each band's inverse row, |ΔCn|·S/Te and the
    /// accumulation in band order (Te from `te[k]` when `masked`).
    fn difference_rows(
        &mut self,
        groups: &[(usize, std::ops::Range<usize>)],
        filts: &[Vec<Filt<'_>>],
        sets: &[Vec<Complex>],
        masked: bool,
    ) {
        let (g, plan, params, cls) = (self.g, &*self.plan, self.params, &self.cls);
        let inv_mu = (1.0 / self.mu) as f32;
        let (w, ox, oy, wp, psy) = (g.w, g.ox, g.oy, g.wp, self.psy);
        let te: &[Vec<f32>] = if masked { &self.ws.te } else { &[] };
        let per_class = class_passes(groups, filts, sets, cls, params, psy, inv_mu);
        self.acc
            .par_chunks_mut(w)
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(y, acc_row)| {
                let r = oy + y;
                for c in &per_class {
                    if let Some((gc, (vx, vy))) = &c.fused {
                        with_band_rows(wp, |rows| {
                            for ((f, tiles), row) in
                                c.filts.iter().zip(c.tiles).zip(rows.chunks_mut(wp))
                            {
                                plan.inverse_row(tiles, f.limit, r, row);
                            }
                            let rows = &*rows;
                            let b: [&[f32]; BANDS] =
                                std::array::from_fn(|k| &rows[k * wp + ox..k * wp + ox + w]);
                            let t = (!te.is_empty())
                                .then(|| std::array::from_fn(|k| &te[k][y * w..(y + 1) * w]));
                            let start = r * wp + ox;
                            with_class_rows(w, |_, _, sens| {
                                group_sens_rows(
                                    *gc,
                                    &vx[start..start + w],
                                    &vy[start..start + w],
                                    sens,
                                );
                                group_acc_row(b, sens, t, acc_row, gc.clamp);
                            })
                        });
                        continue;
                    }
                    with_rows(wp, |row, sc, work| {
                        with_class_rows(w, |hs, vs, rows| {
                            cls.class_row(c.class, params, r * wp + ox, hs, vs);
                            if let Some(p) = c.powers {
                                powers_rows(p, hs, vs, inv_mu, rows);
                            }
                            for ((k, f), tiles) in c.bands.clone().zip(c.filts).zip(c.tiles) {
                                plan.inverse_row(tiles, f.limit, r, row);
                                let sc: &[f32] = if c.powers.is_some() {
                                    &rows[k * w..(k + 1) * w]
                                } else {
                                    let sens = cls.sens_over(c.class, k, params, hs, vs);
                                    sens_row(sens, 0, &mut sc[..w], inv_mu);
                                    &sc[..w]
                                };
                                let te_row: &[f32] = if te.is_empty() {
                                    &[]
                                } else {
                                    &te[k][y * w..(y + 1) * w]
                                };
                                diff_row(&row[ox..ox + w], sc, te_row, work, acc_row, psy);
                            }
                        })
                    })
                }
            });
    }

    /// Run the difference channels of `groups` in batches whose tile sets fit
    /// [`tile_budget_bytes`] (at least one class per batch): small frames take several classes
    /// in one column region and one row region, large ones stream one class at a time.
    pub(super) fn difference_batches(
        &mut self,
        groups: &[(usize, std::ops::Range<usize>)],
        masked: bool,
    ) {
        let set_bytes = self.ws.tmp.len() * std::mem::size_of::<Complex>();
        let budget = tile_budget_bytes();
        let mut batch_start = 0;
        let mut bands = 0;
        for (i, (_, b)) in groups.iter().enumerate() {
            if i > batch_start && (bands + b.len()) * set_bytes > budget {
                self.difference_groups(&groups[batch_start..i], masked);
                batch_start = i;
                bands = 0;
            }
            bands += b.len();
        }
        self.difference_groups(&groups[batch_start..], masked);
    }
}
