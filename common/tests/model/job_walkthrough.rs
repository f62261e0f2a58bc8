//! `[quality]` walkthrough fields: presets, overrides, field-naming errors.

use std::path::PathBuf;

use glimpse_common::Error;
use glimpse_common::job::{JobSpec, QualityPreset};

fn parse(extra: &str) -> glimpse_common::Result<JobSpec> {
    let text = format!("scene = \"s.gltf\"\nframes = 10\n{extra}");
    JobSpec::parse(&text, &PathBuf::from("/jobs/w.toml"))
}

fn field_of(extra: &str) -> String {
    match parse(extra) {
        Err(Error::JobField { field, message, .. }) => {
            assert!(message.contains("line"), "no line in {message}");
            field
        }
        other => panic!("expected a field error for {extra}, got {other:?}"),
    }
}

#[test]
fn balanced_is_the_default_and_the_seed_values() {
    let w = parse("").unwrap().quality.walkthrough();
    assert_eq!(w, QualityPreset::Balanced.walkthrough());
    assert_eq!(w.initial_segment, 25);
    assert_eq!(w.split_threshold_pct, 10.0);
    assert_eq!(w.slow_flow_deg_s, 0.5);
    assert_eq!(w.specular_jnd, 2.0);
    assert_eq!(w.specular_fraction, 0.25);
    assert!(w.antialias);
}

#[test]
fn presets_differ_and_order_cost() {
    let d = parse("[quality]\npreset = \"draft\"")
        .unwrap()
        .quality
        .walkthrough();
    let f = parse("[quality]\npreset = \"final\"")
        .unwrap()
        .quality
        .walkthrough();
    let b = QualityPreset::Balanced.walkthrough();
    assert!(d.split_threshold_pct > b.split_threshold_pct);
    assert!(f.split_threshold_pct < b.split_threshold_pct);
    assert!(d.initial_segment > f.initial_segment);
    assert!(!d.antialias && f.antialias);
    // Per-pixel specular tracing: draft warps more, final keeps the paper's whole objects.
    assert!(d.specular_pixel_contrast > b.specular_pixel_contrast);
    assert!(b.specular_pixel_contrast > 0.0);
    assert_eq!(f.specular_pixel_contrast, 0.0);
}

#[test]
fn fields_override_the_preset() {
    let q = parse(
        "[quality]\npreset = \"draft\"\ninitial_segment = 9\nsplit_threshold_pct = 4.5\n\
         slow_flow_deg_s = 0\nspecular_jnd = 1\nspecular_fraction = 0.5\nantialias = true\n\
         specular_pixel_contrast = 0\n",
    )
    .unwrap()
    .quality
    .walkthrough();
    assert_eq!(q.initial_segment, 9);
    assert_eq!(q.split_threshold_pct, 4.5);
    assert_eq!(q.slow_flow_deg_s, 0.0);
    assert_eq!(q.specular_jnd, 1.0);
    assert_eq!(q.specular_fraction, 0.5);
    assert_eq!(q.specular_pixel_contrast, 0.0);
    assert!(q.antialias);
}

#[test]
fn bad_values_name_their_field() {
    for (text, field) in [
        ("initial_segment = 1", "quality.initial_segment"),
        ("split_threshold_pct = 0", "quality.split_threshold_pct"),
        ("split_threshold_pct = 101", "quality.split_threshold_pct"),
        ("split_threshold_pct = nan", "quality.split_threshold_pct"),
        ("slow_flow_deg_s = -1", "quality.slow_flow_deg_s"),
        ("slow_flow_deg_s = inf", "quality.slow_flow_deg_s"),
        ("specular_jnd = 0", "quality.specular_jnd"),
        ("specular_fraction = 1.5", "quality.specular_fraction"),
        (
            "specular_pixel_contrast = -0.1",
            "quality.specular_pixel_contrast",
        ),
        (
            "specular_pixel_contrast = nan",
            "quality.specular_pixel_contrast",
        ),
        ("antialias = 3", "quality.antialias"),
        ("initial_segmnt = 5", "quality.initial_segmnt"),
    ] {
        assert_eq!(field_of(&format!("[quality]\n{text}\n")), field, "{text}");
    }
}

#[test]
fn canonical_json_round_trips_the_overrides() {
    let job = parse("[quality]\nsplit_threshold_pct = 7\n").unwrap();
    let back = JobSpec::from_canonical_json(&job.canonical_json()).unwrap();
    assert_eq!(back.quality.walkthrough().split_threshold_pct, 7.0);
    // Unset fields stay unset (the preset still applies).
    assert_eq!(back.quality.initial_segment, None);
}
