//! Filtered texture lookups (docs/render-spec.md, texture filtering): each texture's mip
//! pyramid (2×2 box filter in linear RGB), sampled trilinearly at the level of detail a
//! ray cone's footprint asks for (Akenine-Möller et al., "Texture Level of Detail Strategies
//! for Real-Time Ray Tracing", Ray Tracing Gems, 2019), so minified textures neither alias
//! nor shimmer from frame to frame.
//!
//! The cone starts at the camera with the spread of one pixel and widens with distance along
//! specular bounces (surface curvature is not modelled). A level of detail of 0 or below is
//! the bilinear lookup of the full-size texture. Coordinates outside [0, 1] follow the
//! sampler's wrap modes (repeat, clamp to edge, mirrored repeat), at every level.

use glam::{Vec2, Vec3, Vec4};
use glimpse_common::scene::{Mesh, Texture, TextureRef, TextureWrap};

/// ⌊x⌋ as an integer, saturating; without SSE4.1, `f32::floor` is a library call, and
/// this runs four times a lookup.
#[inline]
fn floor_i64(x: f32) -> i64 {
    let t = x as i64;
    if (t as f32) > x { t - 1 } else { t }
}

/// Texel index `i` of a row or column `n` long under a wrap mode.
#[inline]
fn wrap_index(i: i64, n: i64, mode: TextureWrap) -> usize {
    // Inside the texture every mode is the identity; this skips the divisions below.
    if (0..n).contains(&i) {
        return i as usize;
    }
    match mode {
        TextureWrap::Repeat => i.rem_euclid(n) as usize,
        TextureWrap::ClampToEdge => i.clamp(0, n - 1) as usize,
        TextureWrap::MirroredRepeat => {
            let period = i.rem_euclid(2 * n);
            (if period < n {
                period
            } else {
                2 * n - 1 - period
            }) as usize
        }
    }
}

/// How a level holds its texels. Most textures come from 8-bit PNG or JPEG files: their
/// decoded values are exactly the 256 values of one transfer function (sRGB for colour, linear
/// for data such as metallic-roughness and normal maps), so they are kept as bytes (4 a texel,
/// a third of f32 RGB: fewer cache misses, a third of the memory) and decoded through a table.
/// Anything else (16-bit or float sources, values above 1) keeps f32.
#[derive(Clone, Debug)]
enum Texels {
    /// RGB in one of two encodings, and alpha in 8-bit linear.
    Bytes {
        texels: Vec<[u8; 4]>,
        /// Linear value of each colour byte, strictly increasing.
        decode: &'static [f32; 256],
        /// Linear value of each alpha byte (k/255).
        alpha: &'static [f32; 256],
    },
    /// RGB and alpha.
    Float(Vec<[f32; 4]>),
}

/// One byte encoding: the linear value of each byte (strictly increasing) and, for finding
/// a value's byte quickly, the greatest byte at or below each of `INDEX_CELLS` equal cells
/// of [0, 1] (every step between decoded values is wider than a cell, so a value's byte is
/// its cell's or one of the next two).
struct ByteTable {
    decode: [f32; 256],
    index: Vec<u8>,
}

const INDEX_CELLS: usize = 4096;

impl ByteTable {
    fn new(decode: [f32; 256]) -> ByteTable {
        let index = (0..INDEX_CELLS)
            .map(|i| {
                let v = i as f32 / (INDEX_CELLS - 1) as f32;
                (decode.partition_point(|&x| x <= v).max(1) - 1) as u8
            })
            .collect();
        ByteTable { decode, index }
    }

    /// The byte whose decoded value is exactly `v`, if there is one.
    #[inline]
    fn exact(&self, v: f32) -> Option<u8> {
        if !(0.0..=1.0).contains(&v) {
            return None;
        }
        let cell = (v * (INDEX_CELLS - 1) as f32) as usize;
        let b = self.index[cell.min(INDEX_CELLS - 1)];
        // (b + 2: the cell of a value on a cell boundary may round down by one.)
        [b, b.saturating_add(1), b.saturating_add(2)]
            .into_iter()
            .find(|&b| self.decode[b as usize] == v)
    }
}

/// The two byte encodings: sRGB (the loaders' decoding, bit for bit) and linear k/255.
fn byte_tables() -> &'static [ByteTable; 2] {
    static TABLES: std::sync::OnceLock<[ByteTable; 2]> = std::sync::OnceLock::new();
    TABLES.get_or_init(|| {
        [
            ByteTable::new(std::array::from_fn(|b| {
                glimpse_common::display::srgb_eotf(b as f32 / 255.0)
            })),
            ByteTable::new(std::array::from_fn(|b| b as f32 / 255.0)),
        ]
    })
}

/// The byte whose decoded value is nearest to `v` (mip levels are quantized like a GPU's).
fn nearest_byte(decode: &[f32; 256], v: f32) -> u8 {
    let above = decode.partition_point(|&x| x < v).min(255);
    if above > 0 && v - decode[above - 1] <= decode[above] - v {
        (above - 1) as u8
    } else {
        above as u8
    }
}

impl Texels {
    /// Bytes when every colour value is exactly one of an encoding's 256 values and every
    /// alpha one of 8-bit linear's (alpha is never sRGB), else f32.
    fn of(texels: &[[f32; 4]]) -> Texels {
        let linear = &byte_tables()[1];
        for table in byte_tables() {
            let bytes: Option<Vec<[u8; 4]>> = texels
                .iter()
                .map(|t| {
                    Some([
                        table.exact(t[0])?,
                        table.exact(t[1])?,
                        table.exact(t[2])?,
                        linear.exact(t[3])?,
                    ])
                })
                .collect();
            if let Some(texels) = bytes {
                return Texels::Bytes {
                    texels,
                    decode: &table.decode,
                    alpha: &linear.decode,
                };
            }
        }
        Texels::Float(texels.to_vec())
    }

    /// `texels` in the same encoding as `self`.
    fn like(&self, texels: &[[f32; 4]]) -> Texels {
        match self {
            Texels::Bytes { decode, alpha, .. } => Texels::Bytes {
                texels: texels
                    .iter()
                    .map(|t| {
                        [
                            nearest_byte(decode, t[0]),
                            nearest_byte(decode, t[1]),
                            nearest_byte(decode, t[2]),
                            nearest_byte(alpha, t[3]),
                        ]
                    })
                    .collect(),
                decode,
                alpha,
            },
            Texels::Float(_) => Texels::Float(texels.to_vec()),
        }
    }

    #[inline]
    fn get(&self, i: usize) -> Vec3 {
        match self {
            Texels::Bytes { texels, decode, .. } => {
                let t = texels[i];
                Vec3::new(
                    decode[t[0] as usize],
                    decode[t[1] as usize],
                    decode[t[2] as usize],
                )
            }
            Texels::Float(texels) => Vec4::from(texels[i]).truncate(),
        }
    }

    #[inline]
    fn alpha(&self, i: usize) -> f32 {
        match self {
            Texels::Bytes { texels, alpha, .. } => alpha[texels[i][3] as usize],
            Texels::Float(texels) => texels[i][3],
        }
    }
}

/// What a filtered lookup blends: colour or alpha.
trait Blend: Copy {
    fn blend(self, other: Self, f: f32) -> Self;
}

impl Blend for Vec3 {
    #[inline]
    fn blend(self, other: Self, f: f32) -> Self {
        self.lerp(other, f)
    }
}

impl Blend for f32 {
    #[inline]
    fn blend(self, other: Self, f: f32) -> Self {
        self + (other - self) * f
    }
}

/// One level of a pyramid.
#[derive(Clone, Debug)]
struct Level {
    width: usize,
    height: usize,
    texels: Texels,
}

impl Level {
    /// Bilinear lookup of `fetch` (colour or alpha of texel i) at texture coordinates (u, v)
    /// (row 0 at the top) under `wrap`.
    #[inline]
    fn bilinear<T: Blend>(
        &self,
        u: f32,
        v: f32,
        wrap: [TextureWrap; 2],
        fetch: impl Fn(&Texels, usize) -> T,
    ) -> T {
        let (w, h) = (self.width as i64, self.height as i64);
        let x = u * w as f32 - 0.5;
        let y = v * h as f32 - 0.5;
        // Saturating: coordinates far outside the texture stay finite integers.
        let (xi, yi) = (floor_i64(x), floor_i64(y));
        let (fx, fy) = (x - xi as f32, y - yi as f32);
        let (x1, y1) = (
            wrap_index(xi.saturating_add(1), w, wrap[0]),
            wrap_index(yi.saturating_add(1), h, wrap[1]),
        );
        let (x0, y0) = (wrap_index(xi, w, wrap[0]), wrap_index(yi, h, wrap[1]));
        let texel = |x: usize, y: usize| fetch(&self.texels, y * self.width + x);
        let top = texel(x0, y0).blend(texel(x1, y0), fx);
        let bottom = texel(x0, y1).blend(texel(x1, y1), fx);
        top.blend(bottom, fy)
    }
}

/// The next level of a `width`×`height` level: half the size (rounded up, at least 1), each
/// texel the mean of the 2×2 block it covers (edge texels repeat where the size is odd).
fn halve(width: usize, height: usize, texels: &[[f32; 4]]) -> (usize, usize, Vec<[f32; 4]>) {
    let (w, h) = (width.div_ceil(2).max(1), height.div_ceil(2).max(1));
    let at = |x: usize, y: usize| Vec4::from(texels[y.min(height - 1) * width + x.min(width - 1)]);
    let half = (0..w * h)
        .map(|i| {
            let (x, y) = (2 * (i % w), 2 * (i / w));
            ((at(x, y) + at(x + 1, y) + at(x, y + 1) + at(x + 1, y + 1)) * 0.25).to_array()
        })
        .collect();
    (w, h, half)
}

/// Where a hit reads its textures: the interpolated coordinates of both sets, and per set the
/// level-of-detail term of the footprint that does not depend on the texture (its size and
/// transform are added per lookup, [`MipChain::lod_for`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct TexCoords {
    pub(crate) uv: [Vec2; 2],
    /// ½·log2(uv area / world area) + log2(cone width / cos θ) of each set; −∞: full size.
    pub(super) footprint: [f32; 2],
}

impl TexCoords {
    /// Coordinates `uv` (sets 0 and 1) on triangle `tri` of `mesh`, seen by a cone
    /// `cone_width` metres wide at incidence cosine `cos_incidence`.
    pub(crate) fn at(
        mesh: &Mesh,
        tri: usize,
        uv: [Vec2; 2],
        cone_width: f32,
        cos_incidence: f32,
    ) -> Self {
        let footprint = [mesh.uvs.as_ref(), mesh.uvs1.as_ref()]
            .map(|set| footprint(mesh, set, tri, cone_width, cos_incidence));
        TexCoords { uv, footprint }
    }

    /// Full-size lookups at `uv` (sets 0 and 1): no footprint.
    pub(crate) fn sharp(uv: [Vec2; 2]) -> Self {
        TexCoords {
            uv,
            footprint: [f32::NEG_INFINITY; 2],
        }
    }
}

fn footprint(
    mesh: &Mesh,
    uvs: Option<&Vec<Vec2>>,
    tri: usize,
    cone_width: f32,
    cos_incidence: f32,
) -> f32 {
    let (Some(uvs), Some(t)) = (uvs, mesh.indices.get(tri)) else {
        return f32::NEG_INFINITY;
    };
    let corner = |k: usize| -> Option<(Vec3, Vec2)> {
        let i = t[k] as usize;
        Some((*mesh.positions.get(i)?, *uvs.get(i)?))
    };
    let (Some((p0, t0)), Some((p1, t1)), Some((p2, t2))) = (corner(0), corner(1), corner(2)) else {
        return f32::NEG_INFINITY;
    };
    let world = 0.5 * (p1 - p0).cross(p2 - p0).length();
    let uv_area = 0.5 * (t1 - t0).perp_dot(t2 - t0).abs();
    if !(world > 0.0 && uv_area > 0.0 && cone_width > 0.0) {
        return f32::NEG_INFINITY;
    }
    0.5 * (uv_area / world).log2() + (cone_width / cos_incidence.abs().max(1e-3)).log2()
}

/// A texture's mip pyramid, full size first, down to 1×1.
#[derive(Clone, Debug)]
pub struct MipChain {
    levels: Vec<Level>,
}

impl MipChain {
    /// The pyramid of `tex` (colour and alpha; alpha 1 where the image has none);
    /// non-finite or negative texels are read as 0.
    pub(crate) fn build(tex: &Texture) -> MipChain {
        let (width, height) = (tex.width.max(1) as usize, tex.height.max(1) as usize);
        let clean = |c: f32| if c.is_finite() { c.max(0.0) } else { 0.0 };
        let texels: Vec<[f32; 4]> = (0..width * height)
            .map(|i| {
                let [r, g, b] = tex.texels.get(i).map_or([0.0; 3], |t| t.map(clean));
                let a = if tex.alpha.is_empty() {
                    1.0
                } else {
                    tex.alpha.get(i).map_or(0.0, |&a| clean(a).min(1.0))
                };
                [r, g, b, a]
            })
            .collect();
        // The pyramid is filtered in f32 and each level stored in level 0's encoding, so
        // quantization does not accumulate down the levels.
        let mut levels = vec![Level {
            width,
            height,
            texels: Texels::of(&texels),
        }];
        let (mut w, mut h, mut current) = (width, height, texels);
        while w > 1 || h > 1 {
            (w, h, current) = halve(w, h, &current);
            let texels = levels[0].texels.like(&current);
            levels.push(Level {
                width: w,
                height: h,
                texels,
            });
        }
        MipChain { levels }
    }

    #[cfg(test)]
    fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Memory the texels of every level take, bytes.
    pub(super) fn texel_bytes(&self) -> usize {
        self.levels
            .iter()
            .map(|l| match &l.texels {
                Texels::Bytes { texels, .. } => std::mem::size_of_val(texels.as_slice()),
                Texels::Float(texels) => std::mem::size_of_val(texels.as_slice()),
            })
            .sum()
    }

    /// The filtered value of `tref` at a hit: the coordinates of its set, through its transform,
    /// at the level of detail of the hit's footprint on this texture.
    pub(super) fn lookup(&self, tref: &TextureRef, coords: &TexCoords) -> Vec3 {
        let set = (tref.tex_coord as usize).min(1);
        self.sample(
            tref,
            coords.uv[set],
            self.lod_for(tref, coords.footprint[set]),
        )
    }

    /// The filtered alpha of `tref` at a hit (1 where the image has no alpha), as
    /// [`MipChain::lookup`] filters colour.
    pub(super) fn lookup_alpha(&self, tref: &TextureRef, coords: &TexCoords) -> f32 {
        let set = (tref.tex_coord as usize).min(1);
        let lod = self.lod_for(tref, coords.footprint[set]);
        self.filtered(tref, coords.uv[set], lod, Texels::alpha)
            .filter(|a| a.is_finite())
            .map_or(1.0, |a| a.clamp(0.0, 1.0))
    }

    /// The level of detail of a footprint term (see [`TexCoords::footprint`]) on this texture
    /// through `tref`'s transform: λ = ½·log2(texel area / world area) + log2(width / cos).
    pub(super) fn lod_for(&self, tref: &TextureRef, footprint: f32) -> f32 {
        let m = tref.uv_transform;
        let det = (m[0][0] * m[1][1] - m[0][1] * m[1][0]).abs();
        let base = &self.levels[0];
        let texels = det * (base.width * base.height) as f32;
        if texels.is_nan() || texels <= 0.0 {
            return f32::NEG_INFINITY;
        }
        footprint + 0.5 * texels.log2()
    }

    /// Trilinear lookup at level of detail `lod` (0: full size; clamped to the pyramid) of
    /// `uv` through the reference's texture transform and wrap modes. White where the
    /// coordinates are not finite (a degenerate mesh), as an untextured surface.
    pub(crate) fn sample(&self, tref: &TextureRef, uv: Vec2, lod: f32) -> Vec3 {
        match self.filtered(tref, uv, lod, Texels::get) {
            Some(c) if c.is_finite() => c.max(Vec3::ZERO),
            _ => Vec3::ONE,
        }
    }

    /// The trilinear lookup of `fetch` behind [`MipChain::sample`]; `None` where the
    /// coordinates are not finite.
    #[inline]
    fn filtered<T: Blend>(
        &self,
        tref: &TextureRef,
        uv: Vec2,
        lod: f32,
        fetch: impl Fn(&Texels, usize) -> T + Copy,
    ) -> Option<T> {
        let m = tref.uv_transform;
        let u = m[0][0] * uv.x + m[0][1] * uv.y + m[0][2];
        let v = m[1][0] * uv.x + m[1][1] * uv.y + m[1][2];
        if !(u.is_finite() && v.is_finite()) {
            return None;
        }
        let top = (self.levels.len() - 1) as f32;
        let lod = if lod.is_finite() {
            lod.clamp(0.0, top)
        } else {
            0.0
        };
        let lo = lod as usize; // lod ≥ 0: truncation is the floor
        let f = lod - lo as f32;
        let a = self.levels[lo].bilinear(u, v, tref.wrap, fetch);
        Some(if f > 0.0 && lo + 1 < self.levels.len() {
            a.blend(self.levels[lo + 1].bilinear(u, v, tref.wrap, fetch), f)
        } else {
            a
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(n: u32) -> Texture {
        Texture {
            name: "checker".into(),
            width: n,
            height: n,
            texels: (0..n * n)
                .map(|i| {
                    let v = ((i % n + i / n) % 2) as f32;
                    [v, v, v]
                })
                .collect(),
            alpha: Vec::new(),
        }
    }

    fn identity() -> TextureRef {
        TextureRef::plain(0)
    }

    #[test]
    fn the_pyramid_halves_to_one_texel_keeping_the_mean() {
        let chain = MipChain::build(&checker(16));
        assert_eq!(chain.level_count(), 5);
        let top = chain.sample(&identity(), Vec2::new(0.3, 0.7), 4.0);
        // Within half a step of the 8-bit sRGB encoding the levels are stored in (~0.003 at 0.5).
        assert!(
            (top - Vec3::splat(0.5)).abs().max_element() < 0.0035,
            "{top}"
        );
        // An odd size rounds up and still ends at 1×1.
        assert_eq!(MipChain::build(&checker(5)).level_count(), 4);
    }

    #[test]
    fn eight_bit_textures_are_stored_as_bytes_and_read_back_exactly() {
        let srgb = |b: u8| glimpse_common::display::srgb_eotf(b as f32 / 255.0);
        let texture = |texels: Vec<[f32; 3]>| Texture {
            name: "t".into(),
            width: 2,
            height: 2,
            texels,
            alpha: Vec::new(),
        };
        let centre =
            |i: usize| Vec2::new((0.5 + (i % 2) as f32) / 2.0, (0.5 + (i / 2) as f32) / 2.0);
        let cases = [
            // Colour decoded from sRGB bytes, data decoded linearly, and an HDR texture.
            (
                vec![
                    [srgb(0), srgb(17), srgb(255)],
                    [srgb(128); 3],
                    [srgb(1); 3],
                    [srgb(254); 3],
                ],
                4,
            ),
            (
                vec![
                    [0.0, 17.0 / 255.0, 1.0],
                    [128.0 / 255.0; 3],
                    [1.0 / 255.0; 3],
                    [51.0 / 255.0; 3],
                ],
                4,
            ),
            (vec![[0.0; 3], [3.7; 3], [1e-3; 3], [0.5; 3]], 16),
        ];
        for (texels, bytes_per_texel) in cases {
            let chain = MipChain::build(&texture(texels.clone()));
            // Levels 2×2 and 1×1.
            assert_eq!(chain.texel_bytes(), 5 * bytes_per_texel, "{texels:?}");
            for (i, t) in texels.iter().enumerate() {
                assert_eq!(chain.sample(&identity(), centre(i), 0.0), Vec3::from(*t));
            }
        }
        // Alpha: 8-bit linear values stay bytes, anything else makes the texture f32; both
        // read back exactly.
        for (alpha, bytes_per_texel) in [
            (vec![0.0, 77.0 / 255.0, 1.0, 128.0 / 255.0], 4),
            (vec![0.0, 0.3, 1.0, 0.5], 16),
        ] {
            let chain = MipChain::build(&Texture {
                alpha: alpha.clone(),
                ..texture(vec![[srgb(9); 3]; 4])
            });
            assert_eq!(chain.texel_bytes(), 5 * bytes_per_texel, "{alpha:?}");
            for (i, a) in alpha.iter().enumerate() {
                let read = chain.filtered(&identity(), centre(i), 0.0, Texels::alpha);
                assert_eq!(read, Some(*a));
            }
        }
        // No alpha channel reads as opaque.
        let opaque = MipChain::build(&texture(vec![[0.5; 3]; 4]));
        assert_eq!(
            opaque.filtered(&identity(), centre(1), 0.0, Texels::alpha),
            Some(1.0)
        );
    }

    #[test]
    fn level_zero_is_the_bilinear_lookup_and_levels_blend_linearly() {
        let chain = MipChain::build(&checker(8));
        let uv = Vec2::new(1.5 / 8.0, 0.5 / 8.0); // a texel centre: exactly that texel
        assert_eq!(chain.sample(&identity(), uv, 0.0), Vec3::ONE);
        assert_eq!(chain.sample(&identity(), uv, -3.0), Vec3::ONE);
        let half = chain.sample(&identity(), uv, 0.5);
        let one = chain.sample(&identity(), uv, 1.0);
        assert!((half - (Vec3::ONE + one) * 0.5).abs().max_element() < 1e-6);
    }

    #[test]
    fn the_footprint_sets_the_level() {
        // A 1 m × 1 m quad mapped once onto a 256² texture: 256 texels per metre.
        let mesh = Mesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            uvs: Some(vec![Vec2::ZERO, Vec2::X, Vec2::Y]),
            indices: vec![[0, 1, 2]],
            ..Default::default()
        };
        let chain = MipChain::build(&checker(256));
        let lod = |width: f32, cos: f32| {
            let coords = TexCoords::at(&mesh, 0, [Vec2::ZERO; 2], width, cos);
            chain.lod_for(&identity(), coords.footprint[0])
        };
        assert!(
            (lod(1.0 / 256.0, 1.0) - 0.0).abs() < 1e-4,
            "one texel per footprint"
        );
        assert!((lod(4.0 / 256.0, 1.0) - 2.0).abs() < 1e-4, "four texels");
        assert!(
            (lod(1.0 / 256.0, 0.25) - 2.0).abs() < 1e-4,
            "grazing: four times wider"
        );
        let no_uvs = Mesh {
            uvs: None,
            ..mesh.clone()
        };
        let coords = TexCoords::at(&no_uvs, 0, [Vec2::ZERO; 2], 1.0, 1.0);
        assert_eq!(
            chain.lod_for(&identity(), coords.footprint[0]),
            f32::NEG_INFINITY
        );
    }

    #[test]
    fn wrap_modes_repeat_clamp_and_mirror() {
        // A 4-texel ramp 0, 1, 2, 3 along u.
        let ramp = Texture {
            name: "ramp".into(),
            width: 4,
            height: 1,
            texels: (0..4).map(|i| [i as f32; 3]).collect(),
            alpha: Vec::new(),
        };
        let chain = MipChain::build(&ramp);
        let at = |wrap: TextureWrap, u: f32| {
            let tref = TextureRef {
                wrap: [wrap, TextureWrap::Repeat],
                ..identity()
            };
            chain.sample(&tref, Vec2::new(u, 0.5), 0.0).x
        };
        // Texel centres are at u = (i + ½)/4; u = 1.125 is texel 4½ along.
        assert_eq!(at(TextureWrap::Repeat, 1.125), 0.0);
        assert_eq!(at(TextureWrap::ClampToEdge, 1.125), 3.0);
        assert_eq!(at(TextureWrap::MirroredRepeat, 1.125), 3.0);
        assert_eq!(at(TextureWrap::MirroredRepeat, 1.375), 2.0);
        assert_eq!(at(TextureWrap::ClampToEdge, -0.875), 0.0);
        assert_eq!(at(TextureWrap::MirroredRepeat, -0.125), 0.0);
        assert_eq!(at(TextureWrap::MirroredRepeat, -0.375), 1.0);
        assert_eq!(at(TextureWrap::Repeat, -0.125), 3.0);
    }
}
