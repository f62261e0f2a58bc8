//! The dynamic plan's section of `report.json` (docs/render-spec.md A7.8), built from its
//! [`DynamicState`] alone:
//!
//! * `segments`: one row per segment — the paper's Table 2 (`n_frame`, `fmax` = the segment's
//!   length, `mean_window_at_k` = the mean temporal window at K in frames) plus the Figure 8b
//!   curve (`d_aqm_curve`: d_AQM for every N_frame tried at K) and why the loop stopped
//!   (`stop.reason`: `threshold_met`, `cap_reached`, or `running` while the job is not there yet;
//!   `stop.message`: the plan's sentence).
//! * `photons`: traced in total and per frame. With `shared_photons` (a static scene) one
//!   photon set was traced once and serves every frame: `total` counts it once and
//!   `per_frame` lists, for each frame, the photons of that one set its light is built from.
//! * `time`: worker time per frame from the per-stage task tallies the state keeps
//!   (`DynamicState::stage_times`); `null` when the state has none (then `report.json`'s
//!   `tasks` / `totals.cpu_seconds`, written by the client, are the only timing).
//!
//! d_AQM values are percentages here (`d_aqm_pct`), as the plots and decisions print them.
//! The section is the serde type [`DynamicReport`]: this module writes it, and its readers
//! (`glimpse_cli::report::dynamic::write_plots`, which draws Figure 8b and the photons-per-frame
//! chart, and `glimpse bench dynamic`) parse it back with [`DynamicReport::from_value`]. Every
//! field defaults, so a partial or older report still parses.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::{DynamicState, Phase, SegStatus};

/// The dynamic plan's section of `report.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DynamicReport {
    /// Always `dynamic`.
    pub mode: String,
    phase: Phase,
    frames: u32,
    static_scene: bool,
    shared_photons: bool,
    pub d_thr_pct: f64,
    pub batch_size: u64,
    pub initial_per_frame: u64,
    max_doublings: u32,
    /// The largest N_frame the loop may reach: N0 · 2^max_doublings.
    n_max: u64,
    max_window_frames: u32,
    pub segments: Vec<SegmentReport>,
    pub photons: PhotonCounts,
    /// `None` when the plan state holds no per-stage tallies.
    time: Option<TimeReport>,
}

impl DynamicReport {
    /// The report parsed back from `report.json`'s `plan` value.
    pub fn from_value(plan: &Value) -> serde_json::Result<DynamicReport> {
        DynamicReport::deserialize(plan)
    }
}

/// One segment: the paper's Table 2 row and Figure 8b curve.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SegmentReport {
    /// 1-based.
    pub segment: usize,
    pub start: u32,
    /// The segment's last frame (inclusive).
    pub end: u32,
    frames: u32,
    /// The central frame the noise test looks at.
    pub k: u32,
    pub n_frame: u64,
    fmax: u32,
    mean_window_at_k: Option<f64>,
    doublings: u32,
    /// `tracing`, `testing`, `accepted` or `noise_floor_not_reached`.
    status: String,
    stop: StopReport,
    pub d_aqm_curve: Vec<CurvePoint>,
    photons: u64,
}

/// Why a segment's doubling loop ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
struct StopReport {
    /// `threshold_met`, `cap_reached` or `running`.
    reason: String,
    /// The plan's own sentence (`SegmentState::stop_reason`).
    message: String,
}

/// One noise test at K: photons per frame tried and the d_AQM it gave.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CurvePoint {
    pub n_frame: u64,
    pub d_aqm_pct: f64,
    mean_window: Option<f64>,
}

/// Photons traced, in total and per frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PhotonCounts {
    pub total: u64,
    mean_per_frame: Option<f64>,
    min_per_frame: Option<u64>,
    max_per_frame: Option<u64>,
    pub per_frame: Vec<u64>,
}

/// Worker time from the plan's per-stage tallies.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
struct TimeReport {
    /// Always `plan_state`.
    source: String,
    cpu_seconds: f64,
    task_wall_seconds: f64,
    cpu_seconds_per_frame: Option<f64>,
    indirect_cpu_seconds_per_frame: Option<f64>,
    render_cpu_seconds_per_frame: Option<f64>,
    noise_test_cpu_seconds_per_iteration: Option<f64>,
    by_stage: BTreeMap<String, super::StageTally>,
}

/// Why a segment's doubling loop ended: a reason code and the plan's own sentence
/// (`SegmentState::stop_reason`).
fn stop(s: &super::SegmentState) -> StopReport {
    let reason = match s.status {
        SegStatus::Accepted => "threshold_met",
        SegStatus::NoiseFloorNotReached => "cap_reached",
        SegStatus::Tracing | SegStatus::Testing => "running",
    };
    StopReport {
        reason: reason.into(),
        message: s.stop_reason.clone(),
    }
}

fn status_name(s: SegStatus) -> &'static str {
    match s {
        SegStatus::Tracing => "tracing",
        SegStatus::Testing => "testing",
        SegStatus::Accepted => "accepted",
        SegStatus::NoiseFloorNotReached => "noise_floor_not_reached",
    }
}

/// `x / n`, or `None` (`null`) when there is nothing to divide by.
fn per(x: f64, n: u64) -> Option<f64> {
    (n != 0 && x.is_finite()).then(|| x / n as f64)
}

/// Photons traced for frame f's own photon set (with shared photons: the one set every frame
/// uses).
fn photons_of_frame(state: &DynamicState, f: u32) -> u64 {
    state
        .completed
        .get(state.photon_frame(f))
        .copied()
        .unwrap_or(0) as u64
        * state.batch
}

fn time(state: &DynamicState) -> Option<TimeReport> {
    if state.stage_times.is_empty() {
        return None;
    }
    let frames = state.frames as u64;
    let cpu = |stage: &str| state.stage_times.get(stage).map_or(0.0, |t| t.cpu_seconds);
    let total: f64 = state.stage_times.values().map(|t| t.cpu_seconds).sum();
    let wall: f64 = state.stage_times.values().map(|t| t.wall_seconds).sum();
    // The paper's "time of the indirect lighting computation per frame": photon tracing,
    // segmentation and the noise tests, without the final renders.
    let indirect = cpu("photons") + cpu("segments") + cpu("noise_test") + cpu("solution");
    let tests: u64 = state.segments.iter().map(|s| s.history.len() as u64).sum();
    Some(TimeReport {
        source: "plan_state".into(),
        cpu_seconds: total,
        task_wall_seconds: wall,
        cpu_seconds_per_frame: per(total, frames),
        indirect_cpu_seconds_per_frame: per(indirect, frames),
        render_cpu_seconds_per_frame: per(cpu("frames"), frames),
        noise_test_cpu_seconds_per_iteration: per(cpu("noise_test"), tests),
        by_stage: state.stage_times.clone().into_iter().collect(),
    })
}

/// The dynamic plan's `report.json` section (see the module header for its fields) as JSON.
pub(super) fn plan_report(state: &DynamicState) -> Value {
    serde_json::to_value(build(state)).unwrap_or(Value::Null)
}

/// The dynamic plan's `report.json` section of `state`.
fn build(state: &DynamicState) -> DynamicReport {
    let segments: Vec<SegmentReport> = state
        .segments
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let end = s.start + s.len;
            let photons: u64 = if state.shared {
                state.photons_total()
            } else {
                (s.start..end).map(|f| photons_of_frame(state, f)).sum()
            };
            SegmentReport {
                segment: i + 1,
                start: s.start,
                end: end.saturating_sub(1),
                frames: s.len,
                k: s.k,
                n_frame: s.batches as u64 * state.batch,
                fmax: s.len,
                mean_window_at_k: s.history.last().and_then(|p| p.mean_window),
                doublings: s.doublings,
                status: status_name(s.status).into(),
                stop: stop(s),
                d_aqm_curve: s
                    .history
                    .iter()
                    .map(|p| CurvePoint {
                        n_frame: p.photons_per_frame,
                        d_aqm_pct: p.d_aqm * 100.0,
                        mean_window: p.mean_window,
                    })
                    .collect(),
                photons,
            }
        })
        .collect();
    let per_frame: Vec<u64> = (0..state.frames)
        .map(|f| photons_of_frame(state, f))
        .collect();
    let total = state.photons_total();
    let initial = state.initial_batches as u64 * state.batch;
    DynamicReport {
        mode: "dynamic".into(),
        phase: state.phase,
        frames: state.frames,
        static_scene: state.static_scene,
        shared_photons: state.shared,
        d_thr_pct: state.d_thr * 100.0,
        batch_size: state.batch,
        initial_per_frame: initial,
        max_doublings: state.max_doublings,
        n_max: 1u64
            .checked_shl(state.max_doublings)
            .and_then(|m| initial.checked_mul(m))
            .unwrap_or(u64::MAX),
        max_window_frames: state.max_window,
        segments,
        photons: PhotonCounts {
            total,
            mean_per_frame: per(total as f64, state.frames as u64),
            min_per_frame: per_frame.iter().min().copied(),
            max_per_frame: per_frame.iter().max().copied(),
            per_frame,
        },
        time: time(state),
    }
}

#[cfg(test)]
mod tests {
    use super::super::{NoisePoint, Phase, SegmentState, StageTally};
    use super::*;
    use serde_json::json;

    fn point(n: u64, d: f64, w: f64) -> NoisePoint {
        NoisePoint {
            photons_per_frame: n,
            d_aqm: d,
            mean_window: Some(w),
        }
    }

    /// Two segments as the plan leaves them: 0–5 accepted after two doublings, 6–9 capped.
    fn finished() -> DynamicState {
        let mut completed = vec![40u32; 6];
        completed.extend([80u32; 4]);
        DynamicState {
            phase: Phase::Done,
            frames: 10,
            batch: 1000,
            initial_batches: 10,
            max_doublings: 3,
            d_thr: 0.03,
            max_window: 45,
            scope: "abc".into(),
            requested: completed.clone(),
            completed,
            static_scene: false,
            shared: false,
            solution_key: None,
            render_frames: false,
            segments: vec![
                SegmentState {
                    start: 0,
                    len: 6,
                    k: 3,
                    batches: 40,
                    doublings: 2,
                    status: SegStatus::Accepted,
                    history: vec![
                        point(10_000, 0.12, 5.5),
                        point(20_000, 0.05, 5.8),
                        point(40_000, 0.021, 5.9),
                    ],
                    photons_traced: 6 * 40_000,
                    stop_reason: "accepted: d_AQM 2.10 % < d_thr 3.00 % at N_frame 40000".into(),
                },
                SegmentState {
                    start: 6,
                    len: 4,
                    k: 8,
                    batches: 80,
                    doublings: 3,
                    status: SegStatus::NoiseFloorNotReached,
                    history: vec![
                        point(10_000, 0.4, 2.0),
                        point(20_000, 0.3, 2.1),
                        point(40_000, 0.2, 2.2),
                        point(80_000, 0.1, 2.5),
                    ],
                    photons_traced: 4 * 80_000,
                    stop_reason: "cap: max_doublings 3 reached at N_frame 80000".into(),
                },
            ],
            frames_rendered: 10,
            stage_times: [
                ("photons", 480, 30.0),
                ("segments", 1, 2.0),
                ("noise_test", 7, 14.0),
                ("frames", 10, 20.0),
            ]
            .into_iter()
            .map(|(s, n, c)| {
                (
                    s.to_string(),
                    StageTally {
                        tasks: n,
                        cpu_seconds: c,
                        wall_seconds: c / 2.0,
                    },
                )
            })
            .collect(),
        }
    }

    #[test]
    fn table2_and_figure8b_rows_per_segment() {
        let r = plan_report(&finished());
        let segs = r["segments"].as_array().unwrap();
        assert_eq!(segs.len(), 2);
        let s0 = &segs[0];
        assert_eq!(
            (&s0["start"], &s0["end"], &s0["frames"], &s0["k"]),
            (&json!(0), &json!(5), &json!(6), &json!(3))
        );
        assert_eq!(s0["n_frame"], 40_000);
        assert_eq!(s0["fmax"], 6);
        assert_eq!(s0["mean_window_at_k"], 5.9);
        assert_eq!(s0["status"], "accepted");
        assert_eq!(s0["stop"]["reason"], "threshold_met");
        assert_eq!(
            s0["stop"]["message"],
            "accepted: d_AQM 2.10 % < d_thr 3.00 % at N_frame 40000"
        );
        let curve = s0["d_aqm_curve"].as_array().unwrap();
        let ns: Vec<u64> = curve
            .iter()
            .map(|p| p["n_frame"].as_u64().unwrap())
            .collect();
        assert_eq!(ns, vec![10_000, 20_000, 40_000]);
        assert!((curve[1]["d_aqm_pct"].as_f64().unwrap() - 5.0).abs() < 1e-9);
        assert_eq!(s0["photons"], 6 * 40_000);

        let s1 = &segs[1];
        assert_eq!(s1["status"], "noise_floor_not_reached");
        assert_eq!(s1["stop"]["reason"], "cap_reached");
        assert_eq!(s1["d_aqm_curve"].as_array().unwrap().len(), 4);
        assert_eq!(r["n_max"], 80_000);
        assert_eq!(r["d_thr_pct"], 3.0);
        assert_eq!(r["phase"], "done");
    }

    #[test]
    fn photons_in_total_and_per_frame() {
        let r = plan_report(&finished());
        let p = &r["photons"];
        assert_eq!(p["total"], 6 * 40_000 + 4 * 80_000);
        assert_eq!(p["per_frame"][0], 40_000);
        assert_eq!(p["per_frame"][9], 80_000);
        assert_eq!(p["per_frame"].as_array().unwrap().len(), 10);
        assert_eq!(p["min_per_frame"], 40_000);
        assert_eq!(p["max_per_frame"], 80_000);
        assert_eq!(p["mean_per_frame"], 56_000.0);
        let total: u64 = r["segments"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["photons"].as_u64().unwrap())
            .sum();
        assert_eq!(p["total"], total);
    }

    #[test]
    fn time_per_frame_from_the_stage_tallies() {
        let r = plan_report(&finished());
        let t = &r["time"];
        assert_eq!(t["source"], "plan_state");
        assert_eq!(t["cpu_seconds"], 66.0);
        assert_eq!(t["cpu_seconds_per_frame"], 6.6);
        assert_eq!(t["indirect_cpu_seconds_per_frame"], 4.6);
        assert_eq!(t["render_cpu_seconds_per_frame"], 2.0);
        assert_eq!(t["noise_test_cpu_seconds_per_iteration"], 2.0);
        assert_eq!(t["by_stage"]["photons"]["tasks"], 480);
        assert_eq!(t["task_wall_seconds"], 33.0);
    }

    #[test]
    fn a_job_under_way_and_an_empty_state_report_without_nan() {
        let mut s = finished();
        s.phase = Phase::Budget;
        s.segments[1].status = SegStatus::Testing;
        s.segments[1].stop_reason.clear();
        s.stage_times.clear();
        let r = plan_report(&s);
        assert_eq!(r["segments"][1]["stop"]["reason"], "running");
        assert_eq!(r["time"], Value::Null);

        let r = plan_report(&DynamicState::default());
        assert_eq!(r["segments"], json!([]));
        assert_eq!(r["photons"]["total"], 0);
        assert_eq!(r["photons"]["mean_per_frame"], Value::Null);
        assert_eq!(r["photons"]["min_per_frame"], Value::Null);
        // Everything serialises (no NaN or infinity anywhere).
        let text = serde_json::to_string(&r).unwrap();
        assert!(!text.contains("NaN") && !text.contains("inf"), "{text}");

        // A huge cap does not overflow.
        let mut s = finished();
        s.max_doublings = 70;
        assert_eq!(plan_report(&s)["n_max"], u64::MAX);
        s.max_doublings = 60;
        assert_eq!(plan_report(&s)["n_max"], u64::MAX);
    }
}
