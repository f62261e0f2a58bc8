//! From the accumulator `Σ ln(1 − P_kl)` to the report (docs/aqm-spec.md §3.13–3.14): the P
//! and JND maps in one vectorised pass, their sums and the over-1-JND count added in chunk
//! order, and the summaries (means, d_AQM, 95th percentile JND).

use rayon::prelude::*;

use super::{CHUNK, SUM_LANES, chunk_sums};
use crate::aqm::AqmReport;
use crate::aqm::display;
use crate::aqm::fastmath;

/// §3.13–3.14 probability, JND and summaries from `acc` = Σ ln(1 − P_kl) per pixel, over
/// the `valid` pixels (`None`: all).
pub(super) fn summarize(report: &mut AqmReport, acc: &[f64], valid: Option<&[bool]>) {
    let n = acc.len();
    report.p_map = vec![0.0; n];
    report.jnd_map = vec![0.0; n];
    let (sum_p, sum_j, over) = probability_maps(acc, valid, &mut report.p_map, &mut report.jnd_map);
    let valid_pixels = report.valid_pixels;
    if valid_pixels > 0 {
        report.mean_p = sum_p / valid_pixels as f64;
        report.mean_jnd = sum_j / valid_pixels as f64;
        report.pct_over_1jnd = 100.0 * over as f64 / valid_pixels as f64;
        // JND values are finite and ≥ 0, so the order statistics see every valid one.
        report.p95_jnd = match valid {
            None => display::OrderStats::new(&report.jnd_map, &[]).quantile(0.95),
            Some(v) => {
                let mut jv: Vec<f32> = report
                    .jnd_map
                    .iter()
                    .zip(v)
                    .filter(|(_, ok)| **ok)
                    .map(|(&j, _)| j)
                    .collect();
                display::percentile(&mut jv, 0.95)
            }
        };
    }
}

/// The P and JND maps from `acc` into `p_map`, `jnd_map`, and over the `valid` pixels
/// their sums and the over-1-JND count: maps in parallel, per-chunk partial sums added in
/// chunk order (deterministic for any thread count).
fn probability_maps(
    acc: &[f64],
    valid: Option<&[bool]>,
    p_map: &mut [f32],
    jnd_map: &mut [f32],
) -> (f64, f64, usize) {
    let parts: Vec<(f64, f64, usize)> = p_map
        .par_chunks_mut(SUM_LANES * CHUNK)
        .zip(jnd_map.par_chunks_mut(SUM_LANES * CHUNK))
        .zip(acc.par_chunks(SUM_LANES * CHUNK))
        .enumerate()
        .flat_map_iter(|(gi, ((ps, js), s))| {
            probability_run(s, ps, js);
            let base = gi * SUM_LANES * CHUNK;
            let sums: Vec<(f64, f64, usize)> = match valid {
                None => chunk_sums(ps)
                    .into_iter()
                    .zip(chunk_sums(js))
                    .zip(ps.chunks(CHUNK))
                    .map(|((sp, sj), c)| (sp, sj, over_count(c)))
                    .collect(),
                Some(v) => ps
                    .chunks(CHUNK)
                    .zip(js.chunks(CHUNK))
                    .enumerate()
                    .map(|(ci, (ps, js))| {
                        let (mut sp, mut sj, mut over) = (0f64, 0f64, 0usize);
                        let v = &v[base + ci * CHUNK..];
                        for ((&p, &j), &ok) in ps.iter().zip(js).zip(v) {
                            if ok {
                                sp += p as f64;
                                sj += j as f64;
                                over += (p > 0.75) as usize;
                            }
                        }
                        (sp, sj, over)
                    })
                    .collect(),
            };
            sums
        })
        .collect();
    parts.iter().fold((0f64, 0f64, 0usize), |t, p| {
        (t.0 + p.0, t.1 + p.1, t.2 + p.2)
    })
}

kernel! {
    /// §3.13–3.14 per pixel from `s` = Σ ln(1 − P_kl) ≤ 0: P = 1 − e^s (f64, written
    /// branch-free so it vectorises; −s·(1 + s/2 + s²/6) near 0, where 1 − e^s cancels) and
    /// JND = −s / ln 4 (capped at P = 1 − 1e−12), both rounded to f32.
    fn probability_run(s: &[f64], p: &mut [f32], jnd: &mut [f32]) {
        let n = s.len();
        let (p, jnd) = (&mut p[..n], &mut jnd[..n]);
        let cap = -(1e-12f64).ln();
        let inv_ln4 = 1.0 / 4f64.ln();
        for ((p, j), &s) in p.iter_mut().zip(jnd.iter_mut()).zip(s) {
            let near = -s * (1.0 + s * (0.5 + s * (1.0 / 6.0)));
            let far = 1.0 - fastmath::exp_f64(s);
            let q = if s > -1e-5 { near } else { far };
            *p = (q.clamp(0.0, 1.0) + 0.0) as f32;
            *j = ((-s).min(cap) * inv_ln4 + 0.0) as f32;
        }
    }
}

kernel! {
    /// Pixels of `p` above 0.75 (over 1 JND).
    fn over_count_run(p: &[f32], out: &mut usize) {
        *out = p.iter().map(|&p| (p > 0.75) as usize).sum();
    }
}

fn over_count(p: &[f32]) -> usize {
    let mut n = 0;
    over_count_run(p, &mut n);
    n
}
