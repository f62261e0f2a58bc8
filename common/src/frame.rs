//! One rendered frame: every per-pixel buffer the pipeline needs, plus the camera that made it.
//!
//! Radiance drives the image and the AQM; depth and camera drive 3D warping and pixel flow; the
//! object id (item buffer) and material class drive the specular mask. Buffers are row-major,
//! row 0 at the top.

use serde::{Deserialize, Serialize};

use crate::camera::Camera;

/// Object id of background pixels in the item buffer. Scene objects are numbered from 1.
pub const BACKGROUND_ID: u32 = 0;

/// What kind of surface a pixel's primary hit is: decides whether warping can be trusted there.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum MaterialClass {
    /// Background, or a Lambertian surface: view-independent, warps well.
    #[default]
    Diffuse = 0,
    /// A microfacet lobe narrow enough to move with the viewpoint.
    Glossy = 1,
    /// Perfect mirror.
    Mirror = 2,
    /// Refractive (glass).
    Transmissive = 3,
}

impl MaterialClass {
    /// The class of a surface point with these (sanitised or raw) material parameters.
    pub fn of_surface(mirror: bool, transmission: f32, metallic: f32, roughness: f32) -> Self {
        if mirror {
            MaterialClass::Mirror
        } else if transmission > 0.0 {
            MaterialClass::Transmissive
        } else if roughness < crate::scene::GLOSSY_ROUGHNESS && (metallic > 0.0 || roughness < 0.3)
        {
            MaterialClass::Glossy
        } else {
            MaterialClass::Diffuse
        }
    }

    pub fn from_u8(v: u8) -> MaterialClass {
        match v {
            1 => MaterialClass::Glossy,
            2 => MaterialClass::Mirror,
            3 => MaterialClass::Transmissive,
            _ => MaterialClass::Diffuse,
        }
    }

    /// View-dependent shading: warped predictions of these pixels may be visibly wrong.
    pub fn is_specular(self) -> bool {
        self != MaterialClass::Diffuse
    }
}

/// A rendered frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub camera: Camera,
    /// Linear RGB radiance, W·sr⁻¹·m⁻² per channel.
    pub radiance: Vec<[f32; 3]>,
    /// View depth of the pixel-centre primary hit, metres; +∞ for background.
    pub depth: Vec<f32>,
    /// Item buffer: object id of the pixel-centre primary hit, [`BACKGROUND_ID`] for background.
    pub object_id: Vec<u32>,
    /// Material class of the pixel-centre primary hit.
    pub material_class: Vec<MaterialClass>,
}

impl Frame {
    /// A black frame with background everywhere.
    pub fn new(camera: Camera) -> Frame {
        let n = camera.width as usize * camera.height as usize;
        Frame {
            camera,
            radiance: vec![[0.0; 3]; n],
            depth: vec![f32::INFINITY; n],
            object_id: vec![BACKGROUND_ID; n],
            material_class: vec![MaterialClass::Diffuse; n],
        }
    }

    pub fn width(&self) -> u32 {
        self.camera.width
    }
    pub fn height(&self) -> u32 {
        self.camera.height
    }
    pub fn pixel_count(&self) -> usize {
        self.radiance.len()
    }
    pub fn index(&self, x: u32, y: u32) -> usize {
        y as usize * self.camera.width as usize + x as usize
    }
}

/// A set of pixels of a `width × height` image, e.g. the pixels a masked ray-trace task must
/// trace. Stored as a bitmap; iterate with [`PixelMask::indices`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PixelMask {
    pub width: u32,
    pub height: u32,
    bits: Vec<u64>,
}

impl PixelMask {
    pub fn empty(width: u32, height: u32) -> PixelMask {
        let n = width as usize * height as usize;
        PixelMask {
            width,
            height,
            bits: vec![0; n.div_ceil(64)],
        }
    }

    pub fn full(width: u32, height: u32) -> PixelMask {
        let mut m = PixelMask::empty(width, height);
        for i in 0..m.len_pixels() {
            m.set(i, true);
        }
        m
    }

    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> bool) -> PixelMask {
        let mut m = PixelMask::empty(width, height);
        for y in 0..height {
            for x in 0..width {
                if f(x, y) {
                    m.set(y as usize * width as usize + x as usize, true);
                }
            }
        }
        m
    }

    pub fn len_pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn get(&self, i: usize) -> bool {
        self.bits[i / 64] >> (i % 64) & 1 == 1
    }

    pub fn set(&mut self, i: usize, on: bool) {
        if on {
            self.bits[i / 64] |= 1 << (i % 64);
        } else {
            self.bits[i / 64] &= !(1 << (i % 64));
        }
    }

    /// Number of pixels in the set.
    pub fn count(&self) -> usize {
        self.bits.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// The complement within the image.
    pub fn complement(&self) -> PixelMask {
        let mut m = PixelMask::empty(self.width, self.height);
        for i in 0..self.len_pixels() {
            m.set(i, !self.get(i));
        }
        m
    }

    /// Row-major indices of the pixels in the set, ascending.
    pub fn indices(&self) -> impl Iterator<Item = usize> + '_ {
        let n = self.len_pixels();
        self.bits.iter().enumerate().flat_map(move |(w, &word)| {
            let mut word = word;
            std::iter::from_fn(move || {
                if word == 0 {
                    return None;
                }
                let b = word.trailing_zeros() as usize;
                word &= word - 1;
                Some(w * 64 + b)
            })
            .filter(move |&i| i < n)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_indices_and_complement_partition_the_image() {
        let m = PixelMask::from_fn(13, 7, |x, y| (x * 3 + y) % 5 == 0);
        let c = m.complement();
        assert_eq!(m.count() + c.count(), 13 * 7);
        let mut all: Vec<usize> = m.indices().chain(c.indices()).collect();
        all.sort_unstable();
        assert_eq!(all, (0..13 * 7).collect::<Vec<_>>());
        assert_eq!(PixelMask::full(3, 3).count(), 9);
    }
}
