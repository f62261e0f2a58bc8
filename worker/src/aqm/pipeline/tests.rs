//! Properties of the whole pipeline that no single file owns: results bit-identical for any
//! thread count and batch size, symmetric in (a, b), and pooled workspaces carrying no state
//! from one comparison to the next.

use super::*;

use glimpse_common::aqm_params::{DisplayModel, Masking};

fn pair(w: usize, h: usize, seed: u32) -> (Vec<f32>, Vec<f32>, VelocityMap) {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        s as f32 / u32::MAX as f32 - 0.5
    };
    let a: Vec<f32> = (0..w * h)
        .map(|i| 50.0 * (1.0 + 0.3 * ((i % w) as f32 * 0.4).sin() * ((i / w) as f32 * 0.23).cos()))
        .collect();
    let b: Vec<f32> = a.iter().map(|&x| x * (1.0 + 0.15 * rnd())).collect();
    let mut v = VelocityMap::zeros(w, h);
    for (i, d) in v.data.iter_mut().enumerate() {
        *d = [3.0 + 0.05 * (i % w) as f32, -1.0 + 0.03 * (i / w) as f32];
    }
    (a, b, v)
}

fn run(a: &[f32], b: &[f32], v: &VelocityMap, masking: Masking) -> AqmReport {
    let (w, h) = (v.width, v.height);
    let p = AqmParams {
        ppd: Some(30.0),
        display: DisplayModel::Absolute,
        masking,
        ..AqmParams::default()
    };
    compare(
        &ImageRef::luminance(w, h, a),
        &ImageRef::luminance(w, h, b),
        Some(v),
        None,
        &p,
    )
    .unwrap()
}

fn same(x: &AqmReport, y: &AqmReport) -> bool {
    x.p_map
        .iter()
        .zip(&y.p_map)
        .all(|(a, b)| a.to_bits() == b.to_bits())
        && x.mean_jnd.to_bits() == y.mean_jnd.to_bits()
        && x.p95_jnd.to_bits() == y.p95_jnd.to_bits()
}

const MODES: [Masking; 3] = [Masking::PerChannel, Masking::RadialOnly, Masking::None];

#[test]
fn every_mode_is_deterministic_across_thread_counts_and_symmetric() {
    let (a, b, v) = pair(83, 70, 3);
    for m in MODES {
        let many = run(&a, &b, &v, m);
        assert!(many.mean_p > 0.01, "{m:?}: {}", many.mean_p);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| run(&a, &b, &v, m));
        assert!(same(&many, &one), "{m:?}: thread count changed the result");
        assert!(same(&many, &run(&b, &a, &v, m)), "{m:?}: not symmetric");
    }
}

thread_local! {
    /// Overrides `difference_channels::tile_budget_bytes` on this thread (the batching is
    /// decided on the calling thread).
    pub(super) static TILE_BUDGET: std::cell::Cell<Option<usize>> =
        const { std::cell::Cell::new(None) };
}

#[test]
fn batch_size_does_not_change_a_bit() {
    let (a, b, v) = pair(200, 150, 7);
    for m in MODES {
        let with_budget = |budget| {
            TILE_BUDGET.set(Some(budget));
            let r = run(&a, &b, &v, m);
            TILE_BUDGET.set(None);
            r
        };
        let one_class_per_batch = with_budget(0);
        assert!(one_class_per_batch.mean_p > 0.01, "{m:?}");
        assert!(
            same(&one_class_per_batch, &with_budget(usize::MAX)),
            "{m:?}: batching changed the result"
        );
    }
}

#[test]
fn pooled_workspaces_carry_no_state_between_comparisons() {
    let (a, b, v) = pair(90, 66, 5);
    let (c, d, _) = pair(90, 66, 11);
    let still = VelocityMap::zeros(90, 66);
    for m in MODES {
        let first = run(&a, &b, &v, m);
        // Same size, other content and a uniform velocity (no class maps), then again.
        let other = run(&c, &d, &still, m);
        assert!(!same(&first, &other));
        assert!(same(&first, &run(&a, &b, &v, m)), "{m:?}");
    }
}
