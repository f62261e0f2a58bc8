//! The sheen lobe of `KHR_materials_sheen` (docs/render-spec.md "Sheen"): Estevez and Kulla's
//! "Charlie" microfacet distribution with their fitted visibility term, as the extension and
//! the Khronos sample viewer define them, and its directional albedo E(cos θ_o, α), tabulated
//! once by quadrature, for the albedo scaling of the layers below.

use std::f64::consts::PI;
use std::sync::OnceLock;

/// The sheen BRDF of a white sheen (multiply by the sheen colour), sr⁻¹, for cosines with the
/// normal of the light (`cos_i`), the view (`cos_o`) and their half vector (`cos_h`), and
/// α = sheenRoughness².
#[inline]
pub(super) fn brdf(cos_i: f32, cos_o: f32, cos_h: f32, alpha: f32) -> f32 {
    if cos_i <= 0.0 || cos_o <= 0.0 {
        return 0.0;
    }
    brdf_f64(cos_i as f64, cos_o as f64, cos_h as f64, alpha as f64) as f32
}

fn brdf_f64(cos_i: f64, cos_o: f64, cos_h: f64, alpha: f64) -> f64 {
    let alpha = alpha.clamp(MIN_ALPHA, 1.0);
    let inv = 1.0 / alpha;
    let sin2_h = (1.0 - cos_h * cos_h).max(0.0);
    let d = (2.0 + inv) * sin2_h.powf(0.5 * inv) / (2.0 * PI);
    let v = 1.0 / ((1.0 + lambda(cos_o, alpha) + lambda(cos_i, alpha)) * 4.0 * cos_o * cos_i);
    (d * v).clamp(0.0, 1e6)
}

/// Smallest α (sheenRoughness²) used: sharper sheens are numerically a spike.
const MIN_ALPHA: f64 = 1e-4;

/// Estevez–Kulla's fitted Λ of the Charlie distribution, interpolated in (1 − α)².
fn lambda(cos: f64, alpha: f64) -> f64 {
    let l = |x: f64| {
        let t = (1.0 - alpha) * (1.0 - alpha);
        let mix = |at_one: f64, at_zero: f64| at_one + (at_zero - at_one) * t;
        let (a, b, c, d, e) = (
            mix(21.5473, 25.3245),
            mix(3.82987, 3.32435),
            mix(0.19823, 0.16801),
            mix(-1.97760, -1.27393),
            mix(-4.32054, -4.85967),
        );
        a / (1.0 + b * x.powf(c)) + d * x + e
    };
    if cos < 0.5 {
        l(cos).exp()
    } else {
        (2.0 * l(0.5) - l(1.0 - cos)).exp()
    }
}

const TABLE_COS: usize = 32;
const TABLE_ALPHA: usize = 16;

/// The directional albedo ∫ f cos θ_i dω_i of a white sheen seen at `cos_o` with α `alpha`,
/// bilinear in the table.
pub fn albedo(cos_o: f32, alpha: f32) -> f32 {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = Vec::with_capacity(TABLE_COS * TABLE_ALPHA);
        for a in 0..TABLE_ALPHA {
            let alpha = (a as f64 / (TABLE_ALPHA - 1) as f64).max(MIN_ALPHA);
            for c in 0..TABLE_COS {
                let cos_o = (c as f64 / (TABLE_COS - 1) as f64).max(1e-3);
                t.push(quadrature_albedo(cos_o, alpha) as f32);
            }
        }
        t
    });
    let x = (cos_o.clamp(0.0, 1.0) * (TABLE_COS - 1) as f32).min((TABLE_COS - 1) as f32);
    let y = (alpha.clamp(0.0, 1.0) * (TABLE_ALPHA - 1) as f32).min((TABLE_ALPHA - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(TABLE_COS - 1), (y0 + 1).min(TABLE_ALPHA - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |xi: usize, yi: usize| table[yi * TABLE_COS + xi];
    let top = at(x0, y0) + (at(x1, y0) - at(x0, y0)) * fx;
    let bottom = at(x0, y1) + (at(x1, y1) - at(x0, y1)) * fx;
    top + (bottom - top) * fy
}

/// E(cos_o, α) by a midpoint rule over the hemisphere of incident directions.
fn quadrature_albedo(cos_o: f64, alpha: f64) -> f64 {
    let (nt, np) = (96usize, 96usize);
    let sin_o = (1.0 - cos_o * cos_o).max(0.0).sqrt();
    let wo = [sin_o, 0.0, cos_o];
    let mut sum = 0.0;
    for i in 0..nt {
        // Uniform in cos θ_i: dω = d(cos θ) dφ.
        let cos_i = (i as f64 + 0.5) / nt as f64;
        let sin_i = (1.0 - cos_i * cos_i).max(0.0).sqrt();
        for j in 0..np {
            let phi = 2.0 * PI * (j as f64 + 0.5) / np as f64;
            let wi = [sin_i * phi.cos(), sin_i * phi.sin(), cos_i];
            let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
            let len = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
            if len <= 0.0 {
                continue;
            }
            sum += brdf_f64(cos_i, cos_o, h[2] / len, alpha) * cos_i;
        }
    }
    sum * (2.0 * PI) / (nt * np) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_albedo_is_below_one_and_rises_towards_grazing_views() {
        for alpha in [0.09f32, 0.3, 0.64, 1.0] {
            let (head_on, grazing) = (albedo(1.0, alpha), albedo(0.1, alpha));
            assert!(head_on > 0.0 && head_on < 1.0 && grazing < 1.0, "{alpha}");
            assert!(grazing > head_on, "α {alpha}: {grazing} ≤ {head_on}");
        }
    }

    #[test]
    fn the_table_matches_a_finer_quadrature_between_its_nodes() {
        for (cos_o, alpha) in [(0.37f32, 0.41f32), (0.83, 0.77), (0.12, 0.2)] {
            let fine = quadrature_albedo(cos_o as f64, alpha as f64) as f32;
            let table = albedo(cos_o, alpha);
            assert!(
                (table - fine).abs() < 0.01,
                "{cos_o}, {alpha}: {table} vs {fine}"
            );
        }
    }
}
