//! The final in-between frame (docs/render-spec.md B7): the composite of the two warped keyframes with
//! the ray-traced pixels of its mask put in, checked complete.
//!
//! The masked ray-trace task traces exactly the pixels of [`InbetweenMasks::ray_trace`]
//! (typically starting from [`Composited::to_frame`] as its base); this takes its radiance, depth
//! and id in the mask and the composite's radiance elsewhere, with depth and id from the item
//! buffer when one is given (B7: "RGB + Z (item-buffer depth) + id"). It refuses to produce a
//! frame with an unfilled hole or a non-finite value.
//!
//! [`InbetweenMasks::ray_trace`]: super::masks::InbetweenMasks::ray_trace
//! [`Composited::to_frame`]: super::composite::Composited::to_frame

use glimpse_common::frame::{Frame, PixelMask};

use super::composite::Composited;

/// Why an in-between could not be assembled.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AssemblyError {
    #[error("in-between assembly: {what} is {got_w}×{got_h}, the composite is {want_w}×{want_h}")]
    SizeMismatch {
        what: &'static str,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error(
        "in-between assembly: {count} hole or validation pixels are not in the ray-trace mask \
         (first at pixel {first})"
    )]
    UnfilledHoles { count: usize, first: usize },
    #[error(
        "in-between assembly: {count} pixels have non-finite radiance (first at pixel {first})"
    )]
    NonFinite { count: usize, first: usize },
}

fn check_size(what: &'static str, f: &Frame, c: &Composited) -> Result<(), AssemblyError> {
    let n = c.pixel_count();
    let ok = f.width() == c.camera.width
        && f.height() == c.camera.height
        && f.radiance.len() == n
        && f.depth.len() == n
        && f.object_id.len() == n
        && f.material_class.len() == n;
    if ok {
        Ok(())
    } else {
        Err(AssemblyError::SizeMismatch {
            what,
            got_w: f.width(),
            got_h: f.height(),
            want_w: c.camera.width,
            want_h: c.camera.height,
        })
    }
}

/// Assemble in-between frame j from its composite, the frame the masked ray trace wrote
/// (`traced`, valid at least in `mask`), and optionally its item buffer.
pub fn assemble_inbetween(
    composited: &Composited,
    traced: &Frame,
    mask: &PixelMask,
    item_buffer: Option<&Frame>,
) -> Result<Frame, AssemblyError> {
    check_size("the ray-traced frame", traced, composited)?;
    if let Some(item) = item_buffer {
        check_size("the item buffer", item, composited)?;
    }
    let n = composited.pixel_count();
    if mask.len_pixels() != n || mask.width != composited.camera.width {
        return Err(AssemblyError::SizeMismatch {
            what: "the ray-trace mask",
            got_w: mask.width,
            got_h: mask.height,
            want_w: composited.camera.width,
            want_h: composited.camera.height,
        });
    }
    let unfilled: Vec<usize> = composited
        .holes
        .indices()
        .chain(composited.validation.indices())
        .filter(|&i| !mask.get(i))
        .collect();
    if let Some(&first) = unfilled.iter().min() {
        return Err(AssemblyError::UnfilledHoles {
            count: unfilled.len(),
            first,
        });
    }
    let mut frame = Frame {
        camera: composited.camera,
        radiance: composited.radiance.clone(),
        depth: composited.depth.clone(),
        object_id: composited.object_id.clone(),
        material_class: composited.material_class.clone(),
    };
    if let Some(item) = item_buffer {
        frame.depth.clone_from(&item.depth);
        frame.object_id.clone_from(&item.object_id);
        frame.material_class.clone_from(&item.material_class);
    }
    for i in mask.indices() {
        frame.radiance[i] = traced.radiance[i];
        frame.depth[i] = traced.depth[i];
        frame.object_id[i] = traced.object_id[i];
        frame.material_class[i] = traced.material_class[i];
    }
    let bad: Vec<usize> = (0..n)
        .filter(|&i| !frame.radiance[i].iter().all(|c| c.is_finite()))
        .collect();
    if let Some(&first) = bad.first() {
        return Err(AssemblyError::NonFinite {
            count: bad.len(),
            first,
        });
    }
    Ok(frame)
}
