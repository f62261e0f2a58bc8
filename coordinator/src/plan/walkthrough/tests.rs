//! The split tree against a mock AQM: fabricated outcomes, any completion order.

use std::collections::BTreeMap;

use super::*;

fn config(frames: u32, initial_segment: u32, antialias: bool) -> WalkConfig {
    WalkConfig {
        frames,
        initial_segment,
        split_threshold_pct: 10.0,
        antialias,
        aa_radius: AA_RADIUS,
        ..WalkConfig::default()
    }
}

fn keys(frames: u32) -> Vec<CacheKey> {
    (0..frames)
        .map(|f| CacheKey::derive("frame", &[&f.to_le_bytes()]))
        .collect()
}

fn moving(frames: u32) -> Vec<u32> {
    (0..frames).collect()
}

#[derive(Clone, Copy)]
enum Order {
    Fifo,
    Lifo,
    Shuffled(u64),
}

struct Run {
    state: WalkState,
    traces: BTreeMap<u32, usize>,
    evaluations: Vec<(u32, u32)>,
    assemblies: usize,
    antialiased: usize,
    frames_done: BTreeMap<u32, CacheKey>,
    decisions: Vec<String>,
    succeeded: bool,
}

/// Drive the plan to the end: `d(k0, k1)` is the mock AQM's global measure.
fn run(cfg: WalkConfig, class: Vec<u32>, d: impl Fn(u32, u32) -> f64, order: Order) -> Run {
    let no_cache = |_: &CacheKey| false;
    let (state, step) = WalkState::start(cfg.clone(), keys(cfg.frames), class, &no_cache);
    let mut run = Run {
        state,
        traces: BTreeMap::new(),
        evaluations: Vec::new(),
        assemblies: 0,
        antialiased: 0,
        frames_done: BTreeMap::new(),
        decisions: Vec::new(),
        succeeded: false,
    };
    let mut pending: Vec<NewTask> = Vec::new();
    let absorb = |run: &mut Run, pending: &mut Vec<NewTask>, step: PlanStep| {
        for (f, k) in step.frames_done {
            assert!(
                run.frames_done.insert(f, k).is_none(),
                "frame {f} done twice"
            );
        }
        run.decisions
            .extend(step.decisions.into_iter().map(|d| d.message));
        pending.extend(step.new_tasks);
        match step.done {
            Some(PlanEnd::Succeeded) => run.succeeded = true,
            Some(PlanEnd::Failed(e)) => panic!("plan failed: {e}"),
            None => {}
        }
    };
    absorb(&mut run, &mut pending, step);
    let mut rng = match order {
        Order::Shuffled(s) => s | 1,
        _ => 1,
    };
    let mut guard = 0;
    while !pending.is_empty() {
        guard += 1;
        assert!(guard < 100_000, "plan does not terminate");
        assert!(!run.succeeded, "tasks left after the job ended");
        let i = match order {
            Order::Fifo => 0,
            Order::Lifo => pending.len() - 1,
            Order::Shuffled(_) => {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                (rng % pending.len() as u64) as usize
            }
        };
        let task = pending.remove(i);
        let mut outcome = TaskOutcome {
            outputs: task.output_keys.iter().map(CacheKey::to_string).collect(),
            ..TaskOutcome::default()
        };
        match &task.params {
            TaskParams::TraceKeyframe {
                frame,
                output_key,
                view_independent_key: vi,
            } => {
                assert_eq!(vi, view_independent_key(output_key).as_str());
                let written: Vec<String> =
                    task.output_keys.iter().map(CacheKey::to_string).collect();
                assert_eq!(written, vec![output_key.clone(), vi.clone()]);
                *run.traces.entry(*frame).or_default() += 1
            }
            TaskParams::AssembleInbetween {
                key_k0,
                key_k1,
                specular_objects,
                ..
            } => {
                assert_eq!(specular_objects, &vec![7]);
                // In-betweens read both keyframes and their view-independent parts.
                for k in [key_k0, key_k1] {
                    assert!(task.input_keys.contains(&view_independent_key(k)));
                }
                run.assemblies += 1;
                outcome.measures.insert(walk_measures::SLOW_PX.into(), 3.0);
            }
            TaskParams::RayTrace { .. } => panic!("walkthrough keyframes are TraceKeyframe tasks"),
            TaskParams::EvaluateSegment { k0, k1, mid, .. } => {
                assert_eq!(*mid, k0 + (k1 - k0) / 2);
                run.evaluations.push((*k0, *k1));
                outcome
                    .measures
                    .insert(walk_measures::D_GLOBAL.into(), d(*k0, *k1));
                outcome.measures.insert("specular_object.7".into(), 1.0);
            }
            TaskParams::Antialias { .. } => run.antialiased += 1,
            TaskParams::Noop | TaskParams::Dynamic(_) | TaskParams::WithIndirect { .. } => {
                unreachable!()
            }
        }
        // The state goes through JSON between steps, as it does in the journal.
        let json = serde_json::to_string(&run.state).unwrap();
        let mut state: WalkState = serde_json::from_str(&json).unwrap();
        let step = state.on_complete(&task.params, &task.output_keys, &outcome, &no_cache);
        run.state = state;
        absorb(&mut run, &mut pending, step);
    }
    assert!(run.succeeded, "the job never ended");
    assert_eq!(
        run.frames_done.len(),
        cfg.frames as usize,
        "every frame final"
    );
    run
}

#[test]
fn keyframe_set_follows_the_aqm_and_shared_keyframes_are_traced_once() {
    // (0,24) differs visibly, its halves do not; (24,48) does not.
    let d = |k0, k1| match (k0, k1) {
        (0, 24) => 14.2,
        (24, 48) => 5.0,
        _ => 3.0,
    };
    let r = run(config(49, 25, false), moving(49), d, Order::Fifo);
    assert_eq!(r.state.keyframes(), vec![0, 12, 24, 48]);
    assert!(r.traces.values().all(|&n| n == 1), "{:?}", r.traces);
    assert_eq!(
        r.traces.keys().copied().collect::<Vec<_>>(),
        vec![0, 12, 24, 48]
    );
    assert_eq!(r.evaluations.len(), 4);
    assert_eq!(r.assemblies, 49 - 4);
    assert!(
        r.decisions
            .iter()
            .any(|m| m.contains("0–24") && m.contains("split"))
    );
    // Figure 6a data: the split segment and its children with their measures.
    let seg = |a, b| r.state.segments[r.state.segment_index(a, b).unwrap()].clone();
    assert_eq!(seg(0, 24).state, SegmentState::Split);
    assert_eq!(seg(0, 24).d_global, Some(14.2));
    assert_eq!(seg(0, 12).depth, 1);
    assert_eq!(seg(12, 24).d_global, Some(3.0));
    assert_eq!(seg(24, 48).state, SegmentState::Assembling);
    assert!(r.state.bottomed_out.is_empty());
    // In-betweens come from assembly tasks, keyframes are the ray-traced frames.
    let keys = keys(49);
    assert_eq!(r.frames_done[&12], keys[12]);
    assert_ne!(r.frames_done[&13], keys[13]);
    assert_eq!(r.state.frames[13].counts[walk_measures::SLOW_PX], 3.0);
}

#[test]
fn initial_segments_share_the_frames_evenly_and_a_threshold_at_equality() {
    // 30 frames in segments of up to 25: (0,15), (15,29), not (0,24), (24,29). d == threshold
    // does not split.
    let r = run(config(30, 25, false), moving(30), |_, _| 10.0, Order::Lifo);
    assert_eq!(r.state.keyframes(), vec![0, 15, 29]);
    // 101 frames in segments of up to 25: five of 21.
    let r = run(config(101, 25, false), moving(101), |_, _| 1.0, Order::Fifo);
    assert_eq!(r.state.keyframes(), vec![0, 20, 40, 60, 80, 100]);
    // A multiple of the segment length is cut as before.
    let r = run(config(49, 25, false), moving(49), |_, _| 1.0, Order::Fifo);
    assert_eq!(r.state.keyframes(), vec![0, 24, 48]);
}

#[test]
fn a_teleporting_camera_bottoms_out_at_two_frame_segments() {
    let r = run(config(20, 9, true), moving(20), |_, _| 100.0, Order::Fifo);
    assert_eq!(r.state.keyframes(), (0..20).collect::<Vec<_>>());
    assert!(r.traces.values().all(|&n| n == 1));
    assert_eq!(r.assemblies, 0);
    assert!(!r.state.bottomed_out.is_empty());
    assert!(r.state.bottomed_out.iter().all(|&(a, b)| b - a == 1));
    assert!(r.decisions.iter().any(|m| m.contains("bottomed out")));
    // Every 2-frame segment the recursion reached is recorded.
    let leaves: Vec<(u32, u32)> = r
        .state
        .segments
        .iter()
        .filter(|s| s.state == SegmentState::Leaf)
        .map(|s| (s.k0, s.k1))
        .collect();
    assert_eq!(leaves, r.state.bottomed_out);
    assert_eq!(r.antialiased, 20);
}

#[test]
fn a_static_camera_needs_one_keyframe_no_warps_no_aqm() {
    let r = run(
        config(60, 25, true),
        vec![0; 60],
        |_, _| panic!("no AQM"),
        Order::Fifo,
    );
    assert_eq!(r.traces.keys().copied().collect::<Vec<_>>(), vec![0]);
    assert!(r.evaluations.is_empty());
    assert_eq!(r.assemblies, 0);
    assert_eq!(
        r.antialiased, 0,
        "the filter is the identity on a static camera"
    );
    let k0 = &keys(60)[0];
    assert!(r.frames_done.values().all(|k| k == k0));
    assert!(r.decisions.iter().any(|m| m.contains("static camera")));
}

#[test]
fn a_camera_that_pauses_warps_only_where_it_moves() {
    // Frames 0..=9 move, 10..=39 are still, 40..=49 move again.
    let class: Vec<u32> = (0..50)
        .map(|f| if (10..=39).contains(&f) { 10 } else { f })
        .collect();
    let r = run(config(50, 11, false), class, |_, _| 1.0, Order::Fifo);
    assert!(r.evaluations.iter().all(|&(a, b)| !(a >= 10 && b <= 39)));
    assert!(r.frames_done[&25] == keys(50)[10]);
}

#[test]
fn one_frame_jobs_and_two_frame_jobs_finish() {
    let r = run(config(1, 25, true), moving(1), |_, _| 0.0, Order::Fifo);
    assert_eq!(r.state.keyframes(), vec![0]);
    let r = run(config(2, 25, true), moving(2), |_, _| 0.0, Order::Fifo);
    assert_eq!(r.state.keyframes(), vec![0, 1]);
    assert!(r.evaluations.is_empty());
}

#[test]
fn the_tree_is_the_same_in_any_completion_order() {
    // A measure that depends on the segment only.
    let d = |k0: u32, k1: u32| ((k0 * 7 + k1 * 13) % 23) as f64;
    let reference = run(config(101, 25, true), moving(101), d, Order::Fifo);
    assert!(
        reference.state.segments.len() > 5,
        "the mock must split some"
    );
    for order in [
        Order::Lifo,
        Order::Shuffled(3),
        Order::Shuffled(99),
        Order::Shuffled(12345),
    ] {
        let r = run(config(101, 25, true), moving(101), d, order);
        assert_eq!(r.state.segments, reference.state.segments);
        assert_eq!(r.state.keyframes(), reference.state.keyframes());
        assert_eq!(r.frames_done, reference.frames_done);
        assert_eq!(r.state.bottomed_out, reference.state.bottomed_out);
    }
}

#[test]
fn a_missing_measure_fails_the_job_with_a_message() {
    let no_cache = |_: &CacheKey| false;
    let (mut state, _) = WalkState::start(config(25, 25, false), keys(25), moving(25), &no_cache);
    for f in [0, 24] {
        let p = TaskParams::RayTrace {
            frame: f,
            mask_key: None,
            base_key: None,
            output_key: keys(25)[f as usize].to_string(),
        };
        state.on_complete(
            &p,
            &keys(25)[f as usize..=f as usize],
            &TaskOutcome::default(),
            &no_cache,
        );
    }
    let p = TaskParams::EvaluateSegment {
        k0: 0,
        k1: 24,
        mid: 12,
        key_k0: String::new(),
        key_k1: String::new(),
        output_key: String::new(),
    };
    let step = state.on_complete(&p, &[], &TaskOutcome::default(), &no_cache);
    assert!(matches!(step.done, Some(PlanEnd::Failed(m)) if m.contains("d_global")));
}

#[test]
fn cached_keyframes_are_not_traced_again() {
    let k = keys(25);
    let traced_with = |cached: &dyn Fn(&CacheKey) -> bool| -> Vec<u32> {
        let (_, step) = WalkState::start(config(25, 25, false), k.clone(), moving(25), cached);
        step.new_tasks
            .iter()
            .filter_map(|t| match t.params {
                TaskParams::TraceKeyframe { frame, .. } => Some(frame),
                _ => None,
            })
            .collect()
    };
    let vi0 = view_independent_key(k[0].as_str());
    assert_eq!(traced_with(&|key| *key == k[0] || *key == vi0), vec![24]);
    // A frame a `full` run left in the cache has no view-independent part: traced again.
    assert_eq!(traced_with(&|key| *key == k[0]), vec![0, 24]);
}

#[test]
fn in_between_keys_change_with_the_thresholds_their_assembly_reads() {
    let d = |_, _| 3.0;
    let with = |slow: f64, contrast: f64| {
        let cfg = WalkConfig {
            slow_flow_deg_s: slow,
            specular_pixel_contrast: contrast,
            ..config(13, 13, false)
        };
        run(cfg, moving(13), d, Order::Fifo).frames_done
    };
    let base = with(0.5, 0.2);
    assert_eq!(base, with(0.5, 0.2), "same thresholds, same keys");
    for other in [with(0.5, 0.0), with(0.8, 0.2)] {
        for f in 0..13u32 {
            let key = f == 0 || f == 12;
            assert_eq!(base[&f] == other[&f], key, "frame {f}");
        }
    }
}
