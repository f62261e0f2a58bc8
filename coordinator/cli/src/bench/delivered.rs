//! A second opinion on the frames as delivered: FLIP (NVIDIA's LDR-FLIP, Andersson et al.
//! 2020, through the `nv-flip` crate) and the mean absolute error of the 8-bit values, both
//! on the 8-bit sRGB frames the job delivers (docs/display.md). Neither shares code with the
//! AQM, so a bench that the AQM grades can be checked against a metric Glimpse did not write.

use glimpse_common::display::DisplayTransform;

/// How far a delivered frame is from its reference.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeliveredError {
    /// Mean of the FLIP error map, 0 (identical) … 1.
    pub flip_mean: f64,
    /// Mean |Δ| over every channel of every pixel, in 8-bit code values (0 … 255).
    pub mean_abs_8bit: f64,
}

/// FLIP and 8-bit error of `test` against `reference` (linear radiance, `width × height`,
/// row-major), both delivered through `display`; `ppd` is the viewer's pixels per degree.
pub fn compare(
    reference: &[[f32; 3]],
    test: &[[f32; 3]],
    width: usize,
    height: usize,
    display: &DisplayTransform,
    ppd: f64,
) -> anyhow::Result<DeliveredError> {
    anyhow::ensure!(
        reference.len() == width * height && test.len() == width * height,
        "frames of {} and {} pixels are not {width}×{height}",
        reference.len(),
        test.len()
    );
    anyhow::ensure!(width > 0 && height > 0, "an empty frame");
    let (a, b) = (display.encode_srgb8(reference), display.encode_srgb8(test));
    let abs: u64 = a
        .iter()
        .zip(&b)
        .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
        .sum();
    let (w, h) = (width as u32, height as u32);
    let map = nv_flip::flip(
        nv_flip::FlipImageRgb8::with_data(w, h, &a),
        nv_flip::FlipImageRgb8::with_data(w, h, &b),
        ppd as f32,
    );
    let flip_mean = nv_flip::FlipPool::from_image(&map).mean() as f64;
    Ok(DeliveredError {
        flip_mean,
        mean_abs_8bit: abs as f64 / a.len() as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glimpse_common::display::ToneCurve;

    const CLIP: DisplayTransform = DisplayTransform {
        exposure: 1.0,
        tone_curve: ToneCurve::Clip,
    };

    #[test]
    fn identical_frames_have_no_error_and_noise_has_some() {
        let (w, h) = (48, 32);
        let a: Vec<[f32; 3]> = (0..w * h).map(|i| [(i % w) as f32 / w as f32; 3]).collect();
        let same = compare(&a, &a, w, h, &CLIP, 40.0).unwrap();
        assert_eq!(same, DeliveredError::default());
        // Alternate pixels 0.1 brighter: visible to FLIP, 8-bit error of the sRGB steps.
        let b: Vec<[f32; 3]> = a
            .iter()
            .enumerate()
            .map(|(i, p)| if i % 2 == 0 { p.map(|v| v + 0.1) } else { *p })
            .collect();
        let noisy = compare(&a, &b, w, h, &CLIP, 40.0).unwrap();
        assert!(noisy.flip_mean > 0.01, "{noisy:?}");
        assert!(noisy.mean_abs_8bit > 5.0, "{noisy:?}");
        // The same difference, darker by 100× in exposure: smaller to the eye and to FLIP.
        let dim = DisplayTransform {
            exposure: 0.01,
            ..CLIP
        };
        let dark = compare(&a, &b, w, h, &dim, 40.0).unwrap();
        assert!(dark.flip_mean < noisy.flip_mean, "{dark:?} {noisy:?}");
        assert!(compare(&a, &b[1..], w, h, &CLIP, 40.0).is_err());
    }
}
