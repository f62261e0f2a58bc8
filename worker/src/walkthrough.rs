//! Worker-side bodies of the walkthrough tasks (paper §4.1, docs/render-spec.md B1–B8), built from the
//! kernels in [`crate::warp`], [`crate::aqm`] and [`crate::render`]; the daemon dispatches
//! `TaskParams::{EvaluateSegment, AssembleInbetween, Antialias}` to them after loading the
//! frames from the cache.
//!
//! * [`evaluate_segment`] — both ray-traced keyframes warped to the middle frame, holes filled
//!   identically, the AQM on the two predictions with the middle frame's pixel flow, masks in
//!   the paper's order (a) slow flow → (b) specular objects (decided here, once per segment) →
//!   (c) holes, and the global measure that decides a split.
//! * [`trace_keyframe`] — a keyframe and its view-independent part (split radiance).
//! * [`assemble_inbetween_frame`] — the final in-between: both keyframes warped and composited,
//!   exactly the union of the masks ray traced with `render_masked`, composited in; selected
//!   specular pixels get the warped view-independent part plus their traced view-dependent
//!   part. With `specular_pixel_contrast` > 0, mask (b) is refined per frame
//!   ([`masks::specular_pixels_to_trace`]): each keyframe's view-dependent part on the
//!   selected objects is warped by the depth of the virtual image it reflects (its reflection
//!   layer, [`Renderer::reflection_depth`]), so reflections move as they do in the frame, not
//!   with the surface; only the pixels where the two warped layers disagree, or that only one
//!   keyframe's layer reaches from too far off the frame's view, are traced; the rest get the
//!   warped view-independent part under the blend of the two layers.
//! * [`antialias_frame`] — motion-compensated filtering of a finished frame with its neighbours.

use std::collections::BTreeMap;

use glimpse_common::aqm_params::AqmParams;
use glimpse_common::camera::Camera;
use glimpse_common::frame::{Frame, MaterialClass, PixelMask};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::task::walk_measures as m;

use crate::aqm::{self, ImageRef, VelocityMap};
use crate::render::Renderer;
use crate::stage::{Stage, timed};
use crate::warp::antialias::{AntialiasParams, motion_compensated_filter};
use crate::warp::composite::{CompositeParams, composite, median3x3, time_weight_b};
use crate::warp::masks::{
    self, InbetweenMasks, MaskParams, ReasonCounts, SpecularSelection, global_measure,
    has_specular_pixels, select_specular_objects, slow_mask_from_velocity,
};
use crate::warp::reproject::{WarpParams, WarpedFrame, same_camera};
use crate::warp::{aqm_inputs, warp_both};

/// Everything the walkthrough tasks take from the job.
#[derive(Clone, Debug)]
pub(crate) struct WalkParams {
    pub(crate) masks: MaskParams,
    pub(crate) warp: WarpParams,
    pub(crate) composite: CompositeParams,
    pub(crate) aqm: AqmParams,
    /// Frame rate of the job.
    pub(crate) fps: f64,
    /// Pixels per degree of the viewing conditions (`DisplaySpec::pixels_per_degree`).
    pub(crate) ppd: f64,
    /// 3×3-median both predictions before the AQM compares them ([`median3x3`]): the two
    /// keyframes carry independent Monte-Carlo noise, and isolated outliers in it would
    /// otherwise read as visible differences (and select glossy objects by rule (i)).
    pub(crate) aqm_median: bool,
}

/// The cameras around a target frame (pixel flow needs j−1 and j+1; `None` at sequence ends).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Neighbours<'a> {
    pub(crate) camera: &'a Camera,
    pub(crate) prev: Option<&'a Camera>,
    pub(crate) next: Option<&'a Camera>,
}

/// The result of evaluating a segment at its middle frame.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct SegmentEvaluation {
    /// AQM global measure, % (B6).
    pub(crate) d_global: f64,
    /// Masked pixels at the middle frame per reason (disjoint, priority a → b → c).
    pub(crate) counts: ReasonCounts,
    /// Whether the specular test ran (the middle frame shows a specular material).
    pub(crate) specular_tested: bool,
    pub(crate) specular: SpecularSelection,
    /// The warps and the AQM were skipped: all three cameras are equal.
    pub(crate) static_camera: bool,
}

impl SegmentEvaluation {
    /// The `TaskOutcome::measures` the plan reads (`glimpse_common::task::walk_measures`).
    pub(crate) fn measures(&self) -> BTreeMap<String, f64> {
        let mut out = BTreeMap::new();
        out.insert(m::D_GLOBAL.into(), self.d_global);
        out.insert(m::SLOW_PX.into(), self.counts.slow as f64);
        out.insert(m::SPECULAR_PX.into(), self.counts.specular as f64);
        out.insert(m::HOLES_PX.into(), self.counts.holes as f64);
        out.insert(m::VALIDATION_PX.into(), self.counts.validation as f64);
        out.insert(m::IBR_PX.into(), self.counts.ibr as f64);
        out.insert(m::TOTAL_PX.into(), self.counts.total() as f64);
        out.insert(
            m::SPECULAR_TESTED.into(),
            f64::from(u8::from(self.specular_tested)),
        );
        for d in &self.specular.decisions {
            if let Some(reason) = d.reason {
                let code = match reason {
                    masks::SpecularReason::GroupOverJnd => 1.0,
                    masks::SpecularReason::FractionOver1Jnd => 2.0,
                };
                out.insert(
                    format!("{}{}", m::SPECULAR_OBJECT_PREFIX, d.object_id),
                    code,
                );
            }
        }
        out
    }
}

/// What one assembled in-between traced.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct FrameStats {
    /// Per-reason pixel counts (Table 1).
    pub(crate) counts: ReasonCounts,
    /// Of `counts.specular`, the pixels traced for their view-dependent part only.
    pub(crate) view_dependent: u64,
    /// Pixels of the selected specular objects kept from the warps because the two
    /// predictions agree there (per-pixel mask b; counted in `counts.ibr`).
    pub(crate) specular_warped: u64,
}

impl FrameStats {
    /// Pixels ray traced (in full or their view-dependent part).
    pub(crate) fn ray_traced(&self) -> u64 {
        self.counts.ray_traced()
    }
}

/// Ray trace keyframe `camera` whole: the frame (bit-identical to [`Renderer::render`], so it
/// is the `full` plan's frame) and its view-independent part ([`Renderer::render_split`]).
pub(crate) fn trace_keyframe(
    renderer: &Renderer,
    camera: &Camera,
    settings: &RenderSettings,
    seed: u64,
) -> Result<(Frame, Frame), String> {
    renderer
        .render_split(camera, settings, seed)
        .map_err(|e| format!("keyframe ray trace: {e}"))
}

/// The frame's pixel flow, deg/s (B2), from its item-buffer depth.
fn velocity(item: &Frame, cams: &Neighbours<'_>, p: &WalkParams) -> VelocityMap {
    aqm::pixel_flow(
        &item.depth,
        cams.camera,
        cams.prev,
        cams.next,
        None,
        p.fps,
        p.ppd,
    )
}

/// Nearest-neighbour resampling of a map from the AQM's working size to the frame's.
fn to_frame_size(map: &[f32], mw: usize, mh: usize, w: usize, h: usize) -> Vec<f32> {
    if mw == w && mh == h {
        return map.to_vec();
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        let sy = (y * mh / h).min(mh.saturating_sub(1));
        for x in 0..w {
            let sx = (x * mw / w).min(mw.saturating_sub(1));
            out[y * w + x] = map.get(sy * mw + sx).copied().unwrap_or(0.0);
        }
    }
    out
}

/// The images the specular test compares (B5 b) when the keyframes' view-independent parts
/// are known: both predictions get the same view-independent part (the mean of the two warped
/// ones) under their own view-dependent part. Warping moves view-independent shading
/// correctly, so what differs between its two warps is the keyframes' independent sampling
/// noise, not a specular failure; the test then judges only the view-dependent shading —
/// what warping gets wrong — in the context (masking) of the whole image.
fn view_dependent_predictions(
    full: (&[[f32; 3]], &[[f32; 3]]),
    view_independent: (&[[f32; 3]], &[[f32; 3]]),
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let n = full.0.len();
    let mut a = vec![[0.0f32; 3]; n];
    let mut b = vec![[0.0f32; 3]; n];
    for i in 0..n {
        let (fa, fb) = (full.0[i], full.1[i]);
        let (va, vb) = (view_independent.0[i], view_independent.1[i]);
        for c in 0..3 {
            let common = 0.5 * (va[c] + vb[c]);
            a[i][c] = (common + (fa[c] - va[c]).max(0.0)).max(0.0);
            b[i][c] = (common + (fb[c] - vb[c]).max(0.0)).max(0.0);
        }
    }
    (a, b)
}

/// Evaluate segment (k0 … k1) at its middle frame `mid` (B1, B5, B6). With the keyframes'
/// `view_independent` parts, the specular test compares only their view-dependent parts
/// ([`view_dependent_predictions`]); the global measure always compares the full predictions.
pub(crate) fn evaluate_segment(
    renderer: &Renderer,
    k0: &Frame,
    k1: &Frame,
    view_independent: Option<(&Frame, &Frame)>,
    mid: Neighbours<'_>,
    params: &WalkParams,
) -> Result<SegmentEvaluation, String> {
    let (w, h) = (mid.camera.width, mid.camera.height);
    let n = w as usize * h as usize;
    if same_camera(&k0.camera, mid.camera) && same_camera(&k1.camera, mid.camera) {
        return Ok(SegmentEvaluation {
            d_global: 0.0,
            counts: ReasonCounts {
                ibr: n as u64,
                ..ReasonCounts::default()
            },
            specular_tested: false,
            specular: SpecularSelection::default(),
            static_camera: true,
        });
    }
    let item = timed(Stage::ItemBuffer, || renderer.item_buffer(mid.camera))
        .map_err(|e| format!("item buffer of the middle frame: {e}"))?;
    let inputs = timed(Stage::Warp, || aqm_inputs(k0, k1, mid.camera, &params.warp));
    // The middle frame's pixel flow: mask (a) and the AQM's velocity input.
    let (velocity, slow) = timed(Stage::Masks, || {
        let velocity = velocity(&item, &mid, params);
        let slow = slow_mask_from_velocity(&velocity, w, h, params.masks.slow_flow_deg_s);
        (velocity, slow)
    });
    // P map of the AQM on two predictions (3×3-medianed first with `aqm_median`), at the
    // frame's size.
    let p_map = |a: &[[f32; 3]], b: &[[f32; 3]]| {
        timed(Stage::Aqm, || -> Result<Vec<f32>, String> {
            let (a, b) = if params.aqm_median {
                rayon::join(
                    || median3x3(a, w as usize, h as usize),
                    || median3x3(b, w as usize, h as usize),
                )
            } else {
                (a.to_vec(), b.to_vec())
            };
            let report = aqm::compare(
                &ImageRef::rgb(w as usize, h as usize, &a),
                &ImageRef::rgb(w as usize, h as usize, &b),
                Some(&velocity),
                None,
                &params.aqm,
            )
            .map_err(|e| format!("AQM of the middle frame: {e}"))?;
            Ok(to_frame_size(
                &report.p_map,
                report.width,
                report.height,
                w as usize,
                h as usize,
            ))
        })
    };
    let pmap = p_map(&inputs.from_start, &inputs.from_end)?;
    let specular_tested = has_specular_pixels(&item);
    let specular = if specular_tested {
        let spec_pmap = match view_independent {
            Some((v0, v1)) => {
                let vi = timed(Stage::Warp, || aqm_inputs(v0, v1, mid.camera, &params.warp));
                let (a, b) = view_dependent_predictions(
                    (&inputs.from_start, &inputs.from_end),
                    (&vi.from_start, &vi.from_end),
                );
                p_map(&a, &b)?
            }
            None => pmap.clone(),
        };
        timed(Stage::Masks, || {
            select_specular_objects(&spec_pmap, &item, &slow, &params.masks)
        })
    } else {
        SpecularSelection::default()
    };
    let built = timed(Stage::Masks, || {
        let spec_mask = specular.mask(&item);
        InbetweenMasks::build(&slow, &spec_mask, &inputs.holes, &PixelMask::empty(w, h))
    });
    let d_global = global_measure(&pmap, &built.ray_trace, params.masks.split_denominator);
    Ok(SegmentEvaluation {
        d_global,
        counts: built.counts,
        specular_tested,
        specular,
        static_camera: false,
    })
}

/// Pixels of the objects `ids` in an item buffer.
fn object_mask(item: &Frame, ids: &[u32]) -> PixelMask {
    let mut mask = PixelMask::empty(item.width(), item.height());
    if ids.is_empty() {
        return mask;
    }
    for (i, id) in item.object_id.iter().enumerate() {
        if ids.binary_search(id).is_ok() {
            mask.set(i, true);
        }
    }
    mask
}

/// In-between `j` (0 < j < n) of segment (k0 … k0+n) with camera `cams.camera` (B1, B4, B5,
/// B7): both ray-traced keyframes warped and composited, validated against the frame's item
/// buffer, the union of masks (a) slow flow, (b) the segment's `specular_objects`, (c) holes
/// and validation failures ray traced with `render_masked` (`settings`, `seed` = the frame's
/// seed, as for a full render, so traced pixels match it bit for bit) and composited in.
///
/// With the keyframes' `view_independent` parts ([`trace_keyframe`]), the pixels of mask (b)
/// that both warps cover and the item buffer confirms are split: their view-independent part
/// (emission, diffuse light — what warping moves correctly) is warped and composited like the
/// frame, and only the view-dependent part (glossy lobe, mirror, glass) is ray traced on top
/// ([`Renderer::render_masked_view_dependent`], same pixel seeds, a fraction of the shadow
/// rays). Without them, mask (b) is traced in full.
#[allow(clippy::too_many_arguments)]
pub(crate) fn assemble_inbetween_frame(
    renderer: &Renderer,
    settings: &RenderSettings,
    seed: u64,
    k0: &Frame,
    k1: &Frame,
    view_independent: Option<(&Frame, &Frame)>,
    j: u32,
    n: u32,
    cams: Neighbours<'_>,
    specular_objects: &[u32],
    params: &WalkParams,
) -> Result<(Frame, FrameStats), String> {
    let camera = cams.camera;
    let (w, h) = (camera.width, camera.height);
    if same_camera(&k0.camera, camera) && same_camera(&k1.camera, camera) {
        // Static camera: the frame is the keyframe (B3.6 identity shortcut).
        let counts = ReasonCounts {
            ibr: k0.pixel_count() as u64,
            ..ReasonCounts::default()
        };
        return Ok((
            k0.clone(),
            FrameStats {
                counts,
                ..FrameStats::default()
            },
        ));
    }
    let item = timed(Stage::ItemBuffer, || renderer.item_buffer(camera))
        .map_err(|e| format!("item buffer of frame: {e}"))?;
    let t_b = time_weight_b(j, n);
    let warps = timed(Stage::Warp, || warp_both(k0, k1, camera, &params.warp));
    let comp = timed(Stage::Composite, || {
        composite(&warps.0, &warps.1, t_b, Some(&item), &params.composite)
    });
    let mut assembly = Assembly {
        renderer,
        settings,
        seed,
        camera,
        params,
        item,
        t_b,
        warps,
        comp,
    };
    let mut ids = specular_objects.to_vec();
    ids.sort_unstable();
    let (slow, objects) = timed(Stage::Masks, || {
        let velocity = velocity(&assembly.item, &cams, params);
        let slow = slow_mask_from_velocity(&velocity, w, h, params.masks.slow_flow_deg_s);
        (slow, object_mask(&assembly.item, &ids))
    });
    // The view-independent warps (same geometry as the frame's, so the same surfaces).
    let vi_warps = view_independent
        .map(|(v0, v1)| timed(Stage::Warp, || warp_both(v0, v1, camera, &params.warp)));
    let (spec, reflections) =
        assembly.specular_to_trace((k0, k1), view_independent, &ids, &objects)?;
    let (built, specular_warped) = timed(Stage::Masks, || {
        let built = InbetweenMasks::build(
            &slow,
            &spec,
            &assembly.comp.holes,
            &assembly.comp.validation,
        );
        let specular_warped = objects
            .indices()
            .filter(|&i| !built.ray_trace.get(i))
            .count() as u64;
        (built, specular_warped)
    });
    let split = vi_warps.map(|warps| assembly.view_independent_split(warps, &built));
    if let (Some(split), Some(layer)) = (&split, &reflections) {
        assembly.keep_warped_reflections(&split.composite, layer, &objects, &built);
    }
    let traced = assembly.trace(&built, split.as_ref())?;
    let view_dependent = traced.view_dependent;
    let frame = assembly.finish(traced, &built)?;
    Ok((
        frame,
        FrameStats {
            counts: built.counts,
            view_dependent,
            specular_warped,
        },
    ))
}

/// An in-between being assembled: what its steps share — the renderer and the frame's
/// settings, seed and camera, its item buffer, the keyframes' warps and their composite.
struct Assembly<'a> {
    renderer: &'a Renderer,
    settings: &'a RenderSettings,
    seed: u64,
    camera: &'a Camera,
    params: &'a WalkParams,
    item: Frame,
    /// The composite's weight of the warp from the segment's end.
    t_b: f64,
    /// The warps from the segment's start and end keyframes.
    warps: (WarpedFrame, WarpedFrame),
    comp: crate::warp::Composited,
}

/// The view-independent composite of an in-between (same weights as the frame's) and the
/// specular pixels it covers, which get only their view-dependent part traced.
struct ViewIndependentSplit {
    composite: crate::warp::Composited,
    view_dependent: PixelMask,
}

/// The ray-traced pixels of an in-between: the frame with them (`traced`) and the pixels
/// traced in full (`in_full`); `view_dependent` of them got only their view-dependent part.
struct TracedPixels {
    traced: Frame,
    in_full: PixelMask,
    view_dependent: u64,
}

impl Assembly<'_> {
    /// Mask (b) per pixel: the selected objects where the two predictions' view-dependent
    /// parts disagree (all of them with `specular_pixel_contrast` = 0). With the keyframes'
    /// view-independent parts, the predictions are their reflection layers warped by the
    /// depth of what they reflect, and where kept, that blend (also returned) is the frame's
    /// view-dependent part.
    fn specular_to_trace(
        &self,
        keyframes: (&Frame, &Frame),
        view_independent: Option<(&Frame, &Frame)>,
        ids: &[u32],
        objects: &PixelMask,
    ) -> Result<(PixelMask, Option<crate::warp::Composited>), String> {
        if ids.is_empty() || self.params.masks.specular_pixel_contrast <= 0.0 {
            Ok((objects.clone(), None))
        } else if let Some(view_independent) = view_independent {
            self.specular_from_reflection_layers(keyframes, view_independent, ids, objects)
                .map(|(spec, reflections)| (spec, Some(reflections)))
        } else {
            Ok((self.specular_from_surfaces(keyframes, objects), None))
        }
    }

    /// Mask (b) from the keyframes' reflection layers warped to the frame, with the
    /// composite of the two warped layers.
    fn specular_from_reflection_layers(
        &self,
        (k0, k1): (&Frame, &Frame),
        (v0, v1): (&Frame, &Frame),
        ids: &[u32],
        objects: &PixelMask,
    ) -> Result<(PixelMask, crate::warp::Composited), String> {
        let (renderer, params) = (self.renderer, self.params);
        let (w, h) = (self.camera.width, self.camera.height);
        let (l0, l1) = timed(Stage::ItemBuffer, || {
            rayon::join(
                || reflection_layer(renderer, k0, v0, ids),
                || reflection_layer(renderer, k1, v1, ids),
            )
        });
        let (l0, l1) = (l0?, l1?);
        let (ra, rb) = timed(Stage::Warp, || {
            warp_both(&l0, &l1, self.camera, &params.warp)
        });
        let spec = timed(Stage::Masks, || {
            let both = PixelMask::from_fn(w, h, |x, y| {
                let i = y as usize * w as usize + x as usize;
                !ra.holes.get(i) && !rb.holes.get(i)
            });
            let near = near_one_sided(
                (&ra.holes, &rb.holes),
                &self.item,
                (&k0.camera, &k1.camera),
                params.masks.specular_one_sided_max_deg,
            );
            masks::specular_pixels_to_trace(
                objects,
                &ra.radiance,
                &rb.radiance,
                &both,
                &near,
                &self.comp.radiance,
                &params.masks,
            )
        });
        let reflections = timed(Stage::Composite, || {
            composite(&ra, &rb, self.t_b, None, &params.composite)
        });
        Ok((spec, reflections))
    }

    /// Mask (b) from the frame's own two warps where they show the same surface.
    fn specular_from_surfaces(&self, (k0, k1): (&Frame, &Frame), objects: &PixelMask) -> PixelMask {
        let (a, b) = (&self.warps.0, &self.warps.1);
        let params = self.params;
        timed(Stage::Masks, || {
            let agree = surfaces_agree(a, b, &params.composite);
            let near = near_one_sided(
                (&a.holes, &b.holes),
                &self.item,
                (&k0.camera, &k1.camera),
                params.masks.specular_one_sided_max_deg,
            );
            masks::specular_pixels_to_trace(
                objects,
                &a.radiance,
                &b.radiance,
                &agree,
                &near,
                &self.comp.radiance,
                &params.masks,
            )
        })
    }

    /// The view-independent composite and the specular pixels it and the frame's composite
    /// both cover.
    fn view_independent_split(
        &self,
        (va, vb): (WarpedFrame, WarpedFrame),
        built: &InbetweenMasks,
    ) -> ViewIndependentSplit {
        let (w, h) = (self.camera.width, self.camera.height);
        let vi = timed(Stage::Composite, || {
            composite(&va, &vb, self.t_b, Some(&self.item), &self.params.composite)
        });
        let mut view_dependent = PixelMask::empty(w, h);
        for i in built.specular.indices() {
            let covered = |c: &crate::warp::Composited| !c.holes.get(i) && !c.validation.get(i);
            if covered(&self.comp) && covered(&vi) {
                view_dependent.set(i, true);
            }
        }
        ViewIndependentSplit {
            composite: vi,
            view_dependent,
        }
    }

    /// Kept pixels of the selected objects: the warped view-independent part under the
    /// blend of the warped reflection layers.
    fn keep_warped_reflections(
        &mut self,
        vi: &crate::warp::Composited,
        layer: &crate::warp::Composited,
        objects: &PixelMask,
        built: &InbetweenMasks,
    ) {
        for i in objects.indices() {
            let covered = !vi.holes.get(i) && !vi.validation.get(i) && !layer.holes.get(i);
            if covered && !built.ray_trace.get(i) {
                let (v, r) = (vi.radiance[i], layer.radiance[i]);
                self.comp.radiance[i] = [v[0] + r[0], v[1] + r[1], v[2] + r[2]];
            }
        }
    }

    /// Ray trace the mask's pixels: in full, except the split's view-dependent pixels, which
    /// get their traced view-dependent part over the warped view-independent one.
    fn trace(
        &self,
        built: &InbetweenMasks,
        split: Option<&ViewIndependentSplit>,
    ) -> Result<TracedPixels, String> {
        let (renderer, camera, settings, seed) =
            (self.renderer, self.camera, self.settings, self.seed);
        let mut in_full = built.ray_trace.clone();
        if let Some(split) = split {
            for i in split.view_dependent.indices() {
                in_full.set(i, false);
            }
        }
        let mut traced = self.comp.to_frame();
        timed(Stage::MaskedTrace, || {
            renderer.render_masked(camera, settings, seed, &in_full, &mut traced)
        })
        .map_err(|e| format!("masked ray trace: {e}"))?;
        let mut view_dependent = 0;
        if let Some(ViewIndependentSplit {
            composite: vi,
            view_dependent: vd,
        }) = split
        {
            let mut part = self.comp.to_frame();
            timed(Stage::MaskedTrace, || {
                renderer.render_masked_view_dependent(camera, settings, seed, vd, &mut part)
            })
            .map_err(|e| format!("view-dependent ray trace: {e}"))?;
            for i in vd.indices() {
                let (a, b) = (vi.radiance[i], part.radiance[i]);
                traced.radiance[i] = [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
                traced.depth[i] = part.depth[i];
                traced.object_id[i] = part.object_id[i];
                traced.material_class[i] = part.material_class[i];
            }
            view_dependent = vd.count() as u64;
        }
        Ok(TracedPixels {
            traced,
            in_full,
            view_dependent,
        })
    }

    /// The traced pixels composited into the warped frame; the warped pixels get the
    /// background back exactly.
    fn finish(self, traced: TracedPixels, built: &InbetweenMasks) -> Result<Frame, String> {
        timed(Stage::Composite, || -> Result<Frame, String> {
            let mut frame = crate::warp::assemble_inbetween(
                &self.comp,
                &traced.traced,
                &built.ray_trace,
                Some(&self.item),
            )
            .map_err(|e| e.to_string())?;
            // The pixels traced in full already hold the full render's value, background or
            // not.
            let warped = traced.in_full.complement();
            self.renderer
                .restore_background(
                    self.camera,
                    self.settings,
                    self.seed,
                    &mut frame.radiance,
                    Some(&warped),
                )
                .map_err(|e| format!("background: {e}"))?;
            Ok(frame)
        })
    }
}

/// The pixels only one of two warps covers (`holes.0` of the warp from `keys.0`, `holes.1`
/// from `keys.1`) whose surface point (the frame's `item` buffer) that keyframe saw under at
/// most `max_deg` from the frame's view direction: its view-dependent shading there has
/// barely changed.
fn near_one_sided(
    holes: (&PixelMask, &PixelMask),
    item: &Frame,
    keys: (&Camera, &Camera),
    max_deg: f64,
) -> PixelMask {
    let camera = &item.camera;
    let (w, h) = (camera.width, camera.height);
    let mut m = PixelMask::empty(w, h);
    if max_deg.is_nan() || max_deg <= 0.0 {
        return m;
    }
    let cos_max = max_deg.to_radians().cos();
    let n = item
        .depth
        .len()
        .min(holes.0.len_pixels())
        .min(holes.1.len_pixels());
    for i in 0..n {
        let source = match (holes.0.get(i), holes.1.get(i)) {
            (false, true) => keys.0,
            (true, false) => keys.1,
            _ => continue,
        };
        let depth = item.depth[i];
        if !depth.is_finite() {
            continue;
        }
        let (x, y) = ((i % w as usize) as f64 + 0.5, (i / w as usize) as f64 + 0.5);
        let point = camera.unproject(x, y, f64::from(depth));
        let (to_source, to_frame) = (source.position - point, camera.position - point);
        let cos = to_source
            .normalize_or_zero()
            .dot(to_frame.normalize_or_zero());
        if cos >= cos_max {
            m.set(i, true);
        }
    }
    m
}

/// The object id of every pixel of a reflection layer: one surface for the warp's
/// connectivity test (a reflection runs across floor tiles of different objects), never
/// background.
const REFLECTION_LAYER_ID: u32 = u32::MAX;

/// A keyframe's reflection layer for the objects `ids`: on their pixels, its view-dependent
/// part (`full` − `view_independent`) at the view depth of the virtual image they reflect
/// ([`Renderer::reflection_depth`]; their own depth for glass, whose view-dependent part is
/// mostly what lies behind it); NaN depth, which the warp skips, everywhere else.
fn reflection_layer(
    renderer: &Renderer,
    full: &Frame,
    view_independent: &Frame,
    ids: &[u32],
) -> Result<Frame, String> {
    let n = full.pixel_count();
    if view_independent.radiance.len() != n || full.object_id.len() != n {
        return Err("reflection layer: the keyframe's parts differ in size".into());
    }
    let selected = |i: usize| ids.binary_search(&full.object_id[i]).is_ok();
    let reflected = renderer
        .reflection_depth(&full.camera)
        .map_err(|e| format!("reflection depth of a keyframe: {e}"))?;
    if reflected.len() != n {
        return Err("reflection layer: reflection depths differ in size".into());
    }
    let mut layer = Frame::new(full.camera);
    for (i, &reflected) in reflected.iter().enumerate() {
        if !selected(i) {
            layer.depth[i] = f32::NAN;
            continue;
        }
        let (f, v) = (full.radiance[i], view_independent.radiance[i]);
        layer.radiance[i] = [f[0] - v[0], f[1] - v[1], f[2] - v[2]];
        // The keyframe's own class decides (its item buffer is the same pixel-centre ray's).
        let reflective = matches!(
            full.material_class[i],
            MaterialClass::Glossy | MaterialClass::Mirror
        );
        layer.depth[i] = if !reflective || reflected.is_nan() {
            full.depth[i]
        } else {
            reflected
        };
        layer.object_id[i] = REFLECTION_LAYER_ID;
        layer.material_class[i] = full.material_class[i];
    }
    Ok(layer)
}

/// The pixels where both warps show the same surface (same object, depths within the
/// composite's agreement tolerance), so their predictions can be compared.
fn surfaces_agree(a: &WarpedFrame, b: &WarpedFrame, params: &CompositeParams) -> PixelMask {
    let (w, h) = (a.camera.width, a.camera.height);
    let mut m = PixelMask::empty(w, h);
    for i in 0..a.depth.len().min(b.depth.len()) {
        let (da, db) = (a.depth[i], b.depth[i]);
        if !a.holes.get(i)
            && !b.holes.get(i)
            && a.object_id[i] == b.object_id[i]
            && da.is_finite()
            && db.is_finite()
            && f64::from((da - db).abs()) <= params.depth_agree * f64::from(da.min(db))
        {
            m.set(i, true);
        }
    }
    m
}

/// The `TaskOutcome::measures` of an assembled in-between.
pub(crate) fn frame_measures(stats: &FrameStats) -> BTreeMap<String, f64> {
    let c = &stats.counts;
    [
        (m::SLOW_PX, c.slow),
        (m::SPECULAR_PX, c.specular),
        (m::VIEW_DEPENDENT_PX, stats.view_dependent),
        (m::SPECULAR_WARPED_PX, stats.specular_warped),
        (m::HOLES_PX, c.holes),
        (m::VALIDATION_PX, c.validation),
        (m::IBR_PX, c.ibr),
        (m::TOTAL_PX, c.total()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v as f64))
    .collect()
}

/// Antialias `frames[k]` with its neighbours in `frames` (consecutive finished frames; B8).
/// Pixels that see only the background keep it exactly ([`Renderer::restore_background`]
/// with the frame's `settings` and `seed`): the filter must not blur geometry into them.
/// `Ok(None)` when `k` is not among `frames`.
pub(crate) fn antialias_frame(
    renderer: &Renderer,
    settings: &RenderSettings,
    seed: u64,
    frames: &[&Frame],
    k: usize,
    params: &AntialiasParams,
) -> Result<Option<Frame>, String> {
    let Some(centre) = frames.get(k).copied() else {
        return Ok(None);
    };
    let radiance = motion_compensated_filter(frames, k, params);
    let mut out = centre.clone();
    if radiance.len() == out.radiance.len() {
        out.radiance = radiance;
    }
    // Only the pixels the filter changed: the others are the centre frame's, whose background
    // its own task restored (a keyframe is traced in full).
    let changed = PixelMask::from_fn(out.width(), out.height(), |x, y| {
        let i = out.index(x, y);
        out.radiance[i].map(f32::to_bits) != centre.radiance[i].map(f32::to_bits)
    });
    renderer
        .restore_background(
            &out.camera,
            settings,
            seed,
            &mut out.radiance,
            Some(&changed),
        )
        .map_err(|e| format!("background: {e}"))?;
    Ok(Some(out))
}

#[cfg(test)]
mod tests;
