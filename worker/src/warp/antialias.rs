//! Motion-compensated spatiotemporal antialiasing (docs/render-spec.md B8, after Shinya's pixel-tracing
//! filter and paper §4.1's last step).
//!
//! The scene is static, so a world point stays put while the camera moves. For output pixel p
//! of frame k, its world point X is followed into frames k+i (|i| ≤ M): around X's projection
//! there, the 2×2 samples (3×3 when σ_s > 0.7 px) are unprojected with their own depth and
//! projected back into frame k. Each lands at a sub-pixel offset δ from p's centre and gets the
//! weight exp(−i²/2σ_t²)·exp(−|δ|²/2σ_s²) — a resampling of the sequence at offsets the single
//! frame does not have, not a blur.
//!
//! Occlusion-aware rejection: a sample counts only if it shows the same object as p and its
//! world point lies, seen from frame k, within 2 % of p's depth. A foreground object passing in
//! front, or a surface disoccluded behind p, therefore gets weight 0, so edges do not ghost.
//!
//! Frame k itself contributes only p (δ = 0, weight 1): its neighbours are not new sub-pixel
//! samples. Velocity adaptation: pixels moving less than 0.2 px/frame, and specular or
//! transparent pixels (reflections do not move with the surface), are left as they are.

use glam::DVec3;
use glimpse_common::frame::Frame;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::flow::{CameraXform, ScreenPoint, near_plane};

/// Parameters of the motion-compensated filter (B8 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AntialiasParams {
    /// Off: the filter returns its input.
    pub enabled: bool,
    /// M: frames gathered on each side.
    pub radius_frames: u32,
    /// σ_t, frames.
    pub sigma_t_frames: f64,
    /// σ_s, pixels.
    pub sigma_s_px: f64,
    /// Pixels slower than this (px/frame) are not filtered.
    pub min_speed_px: f64,
    /// Samples whose depth seen from frame k differs by more than this fraction are rejected.
    pub depth_tol_rel: f64,
}

impl Default for AntialiasParams {
    fn default() -> Self {
        AntialiasParams {
            enabled: true,
            radius_frames: 2,
            sigma_t_frames: 1.0,
            sigma_s_px: 0.5,
            min_speed_px: 0.2,
            depth_tol_rel: 0.02,
        }
    }
}

/// A pixel's world point: a position, or a direction for background.
#[derive(Clone, Copy)]
enum Point {
    At(DVec3),
    Dir(DVec3),
}

fn point_of(cam: &CameraXform, x: u32, y: u32, depth: f32) -> Option<Point> {
    let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
    if depth == f32::INFINITY {
        Some(Point::Dir(cam.ray_through(cx, cy)))
    } else if depth.is_finite() && depth > 0.0 {
        Some(Point::At(cam.unproject(cx, cy, depth as f64)))
    } else {
        None
    }
}

fn project(cam: &CameraXform, p: Point, near: f64) -> Option<ScreenPoint> {
    match p {
        Point::At(x) => cam.project(x, near),
        Point::Dir(d) => cam.project_direction(d),
    }
}

fn frame_ok(f: &Frame) -> bool {
    let n = f.width() as usize * f.height() as usize;
    f.radiance.len() == n
        && f.depth.len() == n
        && f.object_id.len() == n
        && f.material_class.len() == n
}

/// Filter frame `frames[k]` using its neighbours in `frames` (consecutive finished frames of the
/// sequence; the window is clipped to the slice). Returns the filtered radiance of frame k.
/// Out-of-range `k` gives an empty vector.
pub fn motion_compensated_filter(
    frames: &[&Frame],
    k: usize,
    params: &AntialiasParams,
) -> Vec<[f32; 3]> {
    let Some(&centre) = frames.get(k) else {
        return Vec::new();
    };
    if !params.enabled || !frame_ok(centre) {
        return centre.radiance.clone();
    }
    let m = params.radius_frames as i64;
    let lo = (k as i64 - m).max(0) as usize;
    let hi = ((k as i64 + m) as usize).min(frames.len() - 1);
    let cams: Vec<CameraXform> = frames.iter().map(|f| CameraXform::new(&f.camera)).collect();
    let usable: Vec<bool> = frames.iter().map(|f| frame_ok(f)).collect();
    let near = near_plane(&centre.depth, 1e-4);
    let cam_k = &cams[k];
    let w = centre.width() as usize;
    let sigma_t = params.sigma_t_frames.max(1e-6);
    let sigma_s = params.sigma_s_px.max(1e-6);
    let half = if sigma_s > 0.7 { 1i64 } else { 0 };
    // Neighbour used to measure the pixel's speed.
    let speed_frame = if k + 1 < frames.len() && usable[k + 1] {
        Some(k + 1)
    } else if k > 0 && usable[k - 1] {
        Some(k - 1)
    } else {
        None
    };

    // Every sample of a neighbour seen from frame k, computed once per neighbour (each is
    // read by about four output pixels): its depth there and where it projects.
    let lifted: Vec<Option<Vec<Lifted>>> = (0..frames.len())
        .map(|f| {
            (f >= lo && f <= hi && f != k && usable[f])
                .then(|| lift_into(frames[f], &cams[f], cam_k, near))
        })
        .collect();

    (0..centre.pixel_count())
        .into_par_iter()
        .map(|i| {
            let own = centre.radiance[i];
            let (px, py) = ((i % w) as u32, (i / w) as u32);
            let (cx, cy) = (px as f64 + 0.5, py as f64 + 0.5);
            let d = centre.depth[i];
            if centre.material_class[i].is_specular() || !own.iter().all(|c| c.is_finite()) {
                return own;
            }
            let Some(x) = point_of(cam_k, px, py, d) else {
                return own;
            };
            let Some(sf) = speed_frame else { return own };
            let fast = project(&cams[sf], x, near)
                .is_some_and(|q| (q.x - cx).hypot(q.y - cy) >= params.min_speed_px);
            if !fast {
                return own;
            }
            let id = centre.object_id[i];
            let mut sum = [own[0] as f64, own[1] as f64, own[2] as f64];
            let mut wsum = 1.0f64;
            for f in lo..=hi {
                let Some(lifted) = &lifted[f] else {
                    continue;
                };
                let other = frames[f];
                let Some(q) = project(&cams[f], x, near) else {
                    continue;
                };
                let di = f as f64 - k as f64;
                let wt = (-(di * di) / (2.0 * sigma_t * sigma_t)).exp();
                let (fw, fh) = (other.width() as i64, other.height() as i64);
                let (sx0, sy0) = if half == 0 {
                    ((q.x - 0.5).floor() as i64, (q.y - 0.5).floor() as i64)
                } else {
                    (q.x.floor() as i64 - 1, q.y.floor() as i64 - 1)
                };
                let span = 1 + 2 * half;
                let span = if half == 0 { 2 } else { span };
                for sy in sy0..sy0 + span {
                    for sx in sx0..sx0 + span {
                        if sx < 0 || sy < 0 || sx >= fw || sy >= fh {
                            continue;
                        }
                        let j = sy as usize * fw as usize + sx as usize;
                        if other.object_id[j] != id {
                            continue;
                        }
                        // Seen from frame k: same surface at p's depth?
                        let back = match (lifted[j], x) {
                            (Lifted::At { depth_k, back }, Point::At(_)) => {
                                // NaN-safe: only a difference known to be within tolerance passes.
                                let within =
                                    (depth_k - d as f64).abs() <= params.depth_tol_rel * d as f64;
                                if !within {
                                    continue;
                                }
                                back
                            }
                            (Lifted::Dir { back }, Point::Dir(_)) => back,
                            _ => continue,
                        };
                        let Some((bx, by)) = back else {
                            continue;
                        };
                        let (dx, dy) = (bx - cx, by - cy);
                        let ws = wt * (-(dx * dx + dy * dy) / (2.0 * sigma_s * sigma_s)).exp();
                        let c = other.radiance[j];
                        if ws.is_nan() || ws <= 0.0 || !c.iter().all(|v| v.is_finite()) {
                            continue;
                        }
                        for ch in 0..3 {
                            sum[ch] += ws * c[ch] as f64;
                        }
                        wsum += ws;
                    }
                }
            }
            [
                (sum[0] / wsum) as f32,
                (sum[1] / wsum) as f32,
                (sum[2] / wsum) as f32,
            ]
        })
        .collect()
}

/// A neighbour's sample seen from the output frame k: a surface point with its view depth in
/// k, or a background direction; with its projection into k, if any.
#[derive(Clone, Copy)]
enum Lifted {
    At {
        depth_k: f64,
        back: Option<(f64, f64)>,
    },
    Dir {
        back: Option<(f64, f64)>,
    },
    Invalid,
}

/// Every sample of `frame` (camera `cam`) lifted into frame k (`cam_k`).
fn lift_into(frame: &Frame, cam: &CameraXform, cam_k: &CameraXform, near: f64) -> Vec<Lifted> {
    let w = frame.width() as usize;
    (0..frame.pixel_count())
        .into_par_iter()
        .map(|j| {
            let Some(y) = point_of(cam, (j % w) as u32, (j / w) as u32, frame.depth[j]) else {
                return Lifted::Invalid;
            };
            let back = project(cam_k, y, near).map(|b| (b.x, b.y));
            match y {
                Point::At(yw) => Lifted::At {
                    depth_k: cam_k.view_depth(yw),
                    back,
                },
                Point::Dir(_) => Lifted::Dir { back },
            }
        })
        .collect()
}
