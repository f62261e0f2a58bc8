//! The EXR frame format and the content-addressed frame cache: exact round trips, integrity
//! checks (truncated, corrupt and foreign files are misses), atomic and concurrent writes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::{DQuat, DVec3};
use glimpse_common::cache::{CODE_VERSION, CacheKey, FrameCache, FrameKeyInputs};
use glimpse_common::camera::Camera;
use glimpse_common::display::{self, DisplayTransform, ToneCurve};
use glimpse_common::frame::{Frame, MaterialClass};
use glimpse_common::frame_io::{self, TEMP_PREFIX};
use glimpse_common::render_settings::RenderSettings;
use glimpse_common::rng::Pcg32;

/// A frame whose every channel holds awkward values: NaN with a payload, ±∞, −0, subnormals,
/// huge and tiny values, every material class, ids up to u32::MAX; and a camera whose f64s have
/// no short decimal form.
fn awkward_frame(width: u32, height: u32, seed: u64) -> Frame {
    let camera = Camera {
        position: DVec3::new(0.1 + 0.2, -1e-300, 12345.678901234567),
        rotation: DQuat::from_xyzw(0.1, -0.7, 0.3, 0.2).normalize(),
        yfov_deg: 1.0 / 3.0 * 100.0,
        width,
        height,
    };
    let mut f = Frame::new(camera);
    let mut rng = Pcg32::new(seed, 3);
    let specials = [
        f32::from_bits(0x7fc0_1234), // NaN with payload
        f32::INFINITY,
        f32::NEG_INFINITY,
        -0.0,
        f32::from_bits(1), // smallest subnormal
        f32::MAX,
        1e-30,
    ];
    for i in 0..f.pixel_count() {
        let mut v = || {
            if rng.next_u32().is_multiple_of(17) {
                specials[rng.next_u32() as usize % specials.len()]
            } else {
                f32::from_bits(rng.next_u32() & 0x7f7f_ffff) // any finite positive
            }
        };
        f.radiance[i] = [v(), v(), v()];
        f.depth[i] = if i % 5 == 0 { f32::INFINITY } else { v() };
        f.object_id[i] = match i % 4 {
            0 => 0,
            1 => u32::MAX,
            _ => rng.next_u32(),
        };
        f.material_class[i] = MaterialClass::from_u8((rng.next_u32() % 4) as u8);
    }
    f
}

fn assert_bit_identical(a: &Frame, b: &Frame) {
    let c = (&a.camera, &b.camera);
    assert_eq!(
        c.0.position.to_array().map(f64::to_bits),
        c.1.position.to_array().map(f64::to_bits)
    );
    assert_eq!(
        c.0.rotation.to_array().map(f64::to_bits),
        c.1.rotation.to_array().map(f64::to_bits)
    );
    assert_eq!(c.0.yfov_deg.to_bits(), c.1.yfov_deg.to_bits());
    assert_eq!((c.0.width, c.0.height), (c.1.width, c.1.height));
    let bits =
        |f: &Frame| -> Vec<[u32; 3]> { f.radiance.iter().map(|p| p.map(f32::to_bits)).collect() };
    assert_eq!(bits(a), bits(b), "radiance differs");
    let zbits = |f: &Frame| -> Vec<u32> { f.depth.iter().map(|z| z.to_bits()).collect() };
    assert_eq!(zbits(a), zbits(b), "depth differs");
    assert_eq!(a.object_id, b.object_id, "ids differ");
    assert_eq!(a.material_class, b.material_class, "classes differ");
}

/// Every regular file under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out
}

fn temp_files_under(dir: &Path) -> Vec<PathBuf> {
    files_under(dir)
        .into_iter()
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(TEMP_PREFIX)
        })
        .collect()
}

fn key(n: u32) -> CacheKey {
    CacheKey::derive("test-frame", &[&n.to_le_bytes()])
}

#[test]
fn exr_round_trip_is_bit_exact_for_every_channel_and_the_camera() {
    let dir = tempfile::tempdir().unwrap();
    for (w, h) in [(1, 1), (37, 19), (64, 40)] {
        let frame = awkward_frame(w, h, w as u64);
        let path = dir.path().join(format!("f{w}x{h}.exr"));
        frame_io::write_exr(&path, &frame).unwrap();
        let back = frame_io::read_exr(&path).unwrap();
        assert_bit_identical(&frame, &back);
    }
}

#[test]
fn exr_bytes_are_deterministic() {
    let frame = awkward_frame(97, 53, 9);
    let a = frame_io::encode_exr(&frame).unwrap();
    let b = frame_io::encode_exr(&frame).unwrap();
    assert_eq!(a, b);
    // The checksum is over content: a one-bit change changes it.
    let mut other = frame.clone();
    other.depth[7] = f32::from_bits(other.depth[7].to_bits() ^ 1);
    assert_ne!(
        frame_io::frame_checksum(&frame),
        frame_io::frame_checksum(&other)
    );
}

#[test]
fn exr_rgb_reader_reads_our_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut frame =
        Frame::new(Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 40.0, 5, 3).unwrap());
    for (i, p) in frame.radiance.iter_mut().enumerate() {
        *p = [i as f32, 0.5 * i as f32, 1.0];
    }
    let path = dir.path().join("rgb.exr");
    frame_io::write_exr(&path, &frame).unwrap();
    let rgb = frame_io::read_exr_rgb(&path).unwrap();
    assert_eq!((rgb.width, rgb.height), (5, 3));
    assert_eq!(rgb.pixels, frame.radiance);
}

#[test]
fn frames_with_inconsistent_buffers_are_refused_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut frame = awkward_frame(8, 8, 1);
    frame.depth.pop();
    let path = dir.path().join("bad.exr");
    let err = frame_io::write_exr(&path, &frame).unwrap_err();
    assert!(err.to_string().contains("lengths"), "{err}");
    assert!(files_under(dir.path()).is_empty());
}

#[test]
fn cache_put_get_contains_and_sharding() {
    let dir = tempfile::tempdir().unwrap();
    let cache = FrameCache::open(dir.path().join("new/cache")).unwrap();
    let frame = awkward_frame(16, 9, 2);
    let k = key(1);
    assert!(!cache.contains(&k));
    assert_eq!(cache.get_frame(&k).unwrap(), None);
    cache.put_frame(&k, &frame).unwrap();
    assert!(cache.contains(&k));
    let path = cache.path_of(&k);
    assert_eq!(
        path.parent()
            .unwrap()
            .file_name()
            .unwrap()
            .to_str()
            .unwrap(),
        &k.as_str()[..2],
        "sharded by key prefix"
    );
    assert_bit_identical(&cache.get_frame(&k).unwrap().unwrap(), &frame);
    assert!(temp_files_under(cache.dir()).is_empty());
    assert!(cache.free_bytes().unwrap() > 0);
}

/// Writes a valid entry, damages it with `damage`, and checks the lookup is a miss that moves
/// the file away from its key (so the next writer starts clean), and that a rewrite works.
fn check_damaged_frame_is_a_miss(damage: impl Fn(&Path)) {
    let dir = tempfile::tempdir().unwrap();
    let cache = FrameCache::open(dir.path()).unwrap();
    let frame = awkward_frame(40, 30, 4);
    let k = key(7);
    cache.put_frame(&k, &frame).unwrap();
    damage(&cache.path_of(&k));
    assert_eq!(cache.get_frame(&k).unwrap(), None);
    assert!(!cache.path_of(&k).exists(), "bad entry must leave its key");
    let quarantined = files_under(&dir.path().join("quarantine"));
    assert_eq!(quarantined.len(), 1, "bad entry kept aside for inspection");
    cache.put_frame(&k, &frame).unwrap();
    assert_bit_identical(&cache.get_frame(&k).unwrap().unwrap(), &frame);
}

#[test]
fn truncated_frames_are_misses() {
    let full_len = {
        let frame = awkward_frame(40, 30, 4);
        frame_io::encode_exr(&frame).unwrap().len()
    };
    for cut in [0, 3, 100, full_len / 2, full_len - 1] {
        check_damaged_frame_is_a_miss(|p| {
            let bytes = std::fs::read(p).unwrap();
            assert_eq!(bytes.len(), full_len);
            std::fs::write(p, &bytes[..cut]).unwrap();
        });
    }
}

#[test]
fn corrupted_frames_are_misses() {
    // Flip bits in the header, in compressed pixel data, and at the very end.
    for at in [0.02, 0.5, 0.9, 0.9999] {
        check_damaged_frame_is_a_miss(|p| {
            let mut bytes = std::fs::read(p).unwrap();
            let i = ((bytes.len() as f64 * at) as usize).min(bytes.len() - 1);
            bytes[i] ^= 0x5a;
            std::fs::write(p, &bytes).unwrap();
        });
    }
}

#[test]
fn foreign_files_are_misses() {
    // Not an EXR at all.
    check_damaged_frame_is_a_miss(|p| std::fs::write(p, b"hello, I am not an EXR file\n").unwrap());
    // A valid EXR that is not a Glimpse frame (no camera, no checksum).
    check_damaged_frame_is_a_miss(|p| {
        use exr::prelude::*;
        let channels = SpecificChannels::rgb(|_pos: Vec2<usize>| (0.5_f32, 0.25_f32, 1.0_f32));
        Image::from_channels((4, 4), channels)
            .write()
            .to_file(p)
            .unwrap();
    });
}

#[test]
fn concurrent_writers_of_one_key_threads() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Arc::new(FrameCache::open(dir.path()).unwrap());
    let frame = Arc::new(awkward_frame(64, 48, 5));
    let k = key(42);
    let mut handles = Vec::new();
    for t in 0..6 {
        let (cache, frame, k) = (cache.clone(), frame.clone(), k.clone());
        handles.push(std::thread::spawn(move || {
            for _ in 0..15 {
                if t % 2 == 0 {
                    cache.put_frame(&k, &frame).unwrap();
                } else if let Some(got) = cache.get_frame(&k).unwrap() {
                    // Readers never see a partial or mixed file.
                    assert_bit_identical(&got, &frame);
                }
            }
        }));
    }
    for h in handles {
        h.join().unwrap();
    }
    assert_bit_identical(&cache.get_frame(&k).unwrap().unwrap(), &frame);
    assert!(
        temp_files_under(dir.path()).is_empty(),
        "temp files left behind"
    );
    assert!(
        !dir.path().join("quarantine").exists(),
        "a reader saw a bad file"
    );
}

const CHILD_ENV: &str = "GLIMPSE_CACHE_TEST_CHILD_DIR";

/// Not a test of its own: the body of the writer processes that
/// `concurrent_writers_of_one_key_processes` starts.
#[test]
#[ignore = "helper process of concurrent_writers_of_one_key_processes"]
fn child_writer_process() {
    let Some(dir) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let cache = FrameCache::open(PathBuf::from(dir)).unwrap();
    let frame = awkward_frame(64, 48, 6);
    for _ in 0..10 {
        cache.put_frame(&key(43), &frame).unwrap();
        if let Some(got) = cache.get_frame(&key(43)).unwrap() {
            assert_bit_identical(&got, &frame);
        }
    }
}

#[test]
fn concurrent_writers_of_one_key_processes() {
    let dir = tempfile::tempdir().unwrap();
    let exe = std::env::current_exe().unwrap();
    // The helper test's name in this binary: its module path without the crate's name.
    let helper = module_path!()
        .split_once("::")
        .map_or(String::new(), |(_, module)| format!("{module}::"))
        + "child_writer_process";
    let children: Vec<_> = (0..3)
        .map(|_| {
            std::process::Command::new(&exe)
                .args(["--exact", helper.as_str(), "--ignored", "--test-threads=1"])
                .env(CHILD_ENV, dir.path())
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    let cache = FrameCache::open(dir.path()).unwrap();
    let frame = awkward_frame(64, 48, 6);
    for _ in 0..10 {
        if let Some(got) = cache.get_frame(&key(43)).unwrap() {
            assert_bit_identical(&got, &frame);
        }
    }
    for mut c in children {
        assert!(c.wait().unwrap().success(), "a writer process failed");
    }
    assert_bit_identical(&cache.get_frame(&key(43)).unwrap().unwrap(), &frame);
    assert!(
        temp_files_under(dir.path()).is_empty(),
        "temp files left behind"
    );
    assert!(
        !dir.path().join("quarantine").exists(),
        "a reader saw a bad file"
    );
}

#[test]
fn failed_writes_leave_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    // The target is a directory: the rename fails after the temp file was written.
    let target = dir.path().join("occupied");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("x"), b"x").unwrap();
    let frame = awkward_frame(4, 4, 1);
    assert!(frame_io::write_exr(&target, &frame).is_err());
    assert!(temp_files_under(dir.path()).is_empty());
}

#[test]
fn disk_full_is_classified() {
    use std::io::Write;
    // /dev/full fails every write with ENOSPC: a real one, not a constructed one.
    if let Ok(mut f) = std::fs::OpenOptions::new().write(true).open("/dev/full") {
        let io = f
            .write_all(&[0u8; 4096])
            .and_then(|_| f.flush())
            .unwrap_err();
        let err = glimpse_common::Error::io("/dev/full", io);
        assert!(err.is_disk_full(), "{err}");
    }
    let err = glimpse_common::Error::io("x", std::io::Error::from_raw_os_error(libc::ENOSPC));
    assert!(err.is_disk_full());
    let other = glimpse_common::Error::io(
        "x",
        std::io::Error::from(std::io::ErrorKind::PermissionDenied),
    );
    assert!(!other.is_disk_full());
}

#[test]
fn blobs_round_trip_and_damaged_blobs_are_misses() {
    let dir = tempfile::tempdir().unwrap();
    let cache = FrameCache::open(dir.path()).unwrap();
    let k = CacheKey::derive("mask", &[b"one"]);
    assert_eq!(cache.get_blob(&k).unwrap(), None);
    for data in [
        Vec::new(),
        b"x".to_vec(),
        (0..100_000u32).map(|i| i as u8).collect(),
    ] {
        cache.put_blob(&k, &data).unwrap();
        assert!(cache.contains_blob(&k));
        assert_eq!(cache.get_blob(&k).unwrap().unwrap(), data);
    }
    let path = cache.blob_path_of(&k);
    let good = std::fs::read(&path).unwrap();
    type Damage = Box<dyn Fn(&mut Vec<u8>)>;
    let damages: Vec<Damage> = vec![
        Box::new(|b| b.truncate(b.len() - 1)),
        Box::new(|b| b.truncate(10)),
        Box::new(|b| {
            let i = b.len() / 2;
            b[i] ^= 1;
        }),
        Box::new(|b| b[0] = b'X'),
        Box::new(|b| b.push(0)),
    ];
    for damage in damages {
        let mut bytes = good.clone();
        damage(&mut bytes);
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(cache.get_blob(&k).unwrap(), None);
        assert!(!path.exists());
    }
    // JSON blobs.
    let j = CacheKey::derive("json", &[]);
    cache.put_json(&j, &vec![1.5_f64, 2.0]).unwrap();
    assert_eq!(
        cache.get_json::<Vec<f64>>(&j).unwrap(),
        Some(vec![1.5, 2.0])
    );
    assert!(temp_files_under(dir.path()).is_empty());
}

#[test]
fn keys_depend_on_every_input() {
    let a = CacheKey::derive("frame", &[b"ab", b"c"]);
    assert_eq!(a, CacheKey::derive("frame", &[b"ab", b"c"]));
    assert_ne!(a, CacheKey::derive("frame", &[b"a", b"bc"]));
    assert_ne!(a, CacheKey::derive("frame", &[b"c", b"ab"]));
    assert_ne!(a, CacheKey::derive("mask", &[b"ab", b"c"]));
    assert_eq!(a.as_str().len(), 64);
    assert!(!CODE_VERSION.is_empty());

    let cam = Camera::look_at(
        DVec3::new(0.0, 1.6, 8.0),
        DVec3::ZERO,
        DVec3::Y,
        50.0,
        64,
        36,
    )
    .unwrap();
    let settings = RenderSettings::default();
    let mask = CacheKey::derive("mask", &[b"m"]);
    let base = FrameKeyInputs {
        kind: "raytrace",
        scene_digest: "abc",
        camera: &cam,
        settings: &settings,
        frame: 3,
        seed: 1,
        mask: None,
        base: None,
        extra: &[],
    };
    let k0 = CacheKey::for_frame(&base);
    assert_eq!(k0, CacheKey::for_frame(&base));
    let moved = Camera {
        position: cam.position + DVec3::new(0.0, 0.0, 1e-12),
        ..cam
    };
    let resized = cam.with_size(65, 36);
    let more_spp = RenderSettings {
        spp: 8,
        ..settings.clone()
    };
    let variants = [
        FrameKeyInputs {
            kind: "warp",
            ..base
        },
        FrameKeyInputs {
            scene_digest: "abd",
            ..base
        },
        FrameKeyInputs {
            camera: &moved,
            ..base
        },
        FrameKeyInputs {
            camera: &resized,
            ..base
        },
        FrameKeyInputs {
            settings: &more_spp,
            ..base
        },
        FrameKeyInputs { frame: 4, ..base },
        FrameKeyInputs { seed: 2, ..base },
        FrameKeyInputs {
            mask: Some(&mask),
            ..base
        },
        FrameKeyInputs {
            base: Some(&mask),
            ..base
        },
        FrameKeyInputs {
            extra: &[b"x"],
            ..base
        },
    ];
    let mut keys: Vec<CacheKey> = variants.iter().map(CacheKey::for_frame).collect();
    keys.push(k0);
    let n = keys.len();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n, "some input does not change the key");
}

#[test]
fn parsed_keys_cannot_escape_the_cache() {
    let k = key(1);
    assert_eq!(CacheKey::parse(k.as_str()).unwrap(), k);
    assert_eq!(CacheKey::parse(&k.as_str().to_uppercase()).unwrap(), k);
    for bad in [
        "",
        "../../etc/passwd",
        &"a".repeat(63),
        &"g".repeat(64),
        &format!("{}/", &k.as_str()[..63]),
    ] {
        assert!(CacheKey::parse(bad).is_err(), "{bad:?} accepted");
    }
}

#[test]
fn png_preview_is_written_and_tone_mapped() {
    let dir = tempfile::tempdir().unwrap();
    let cam = Camera::look_at(DVec3::ZERO, DVec3::NEG_Z, DVec3::Y, 40.0, 32, 8).unwrap();
    let mut frame = Frame::new(cam);
    // A ramp over 6 decades, plus NaN and +∞ pixels.
    for (i, p) in frame.radiance.iter_mut().enumerate() {
        let v = 10f32.powf(-3.0 + 6.0 * (i % 32) as f32 / 31.0);
        *p = [v, v, v];
    }
    frame.radiance[0] = [f32::NAN; 3];
    frame.radiance[1] = [f32::INFINITY; 3];
    let path = dir.path().join("preview.png");
    let auto = display::auto_exposure(&frame.radiance, None);
    assert!(
        auto.warning.is_some(),
        "the NaN and +inf pixels are reported"
    );
    let shown = DisplayTransform {
        exposure: auto.exposure,
        tone_curve: ToneCurve::Filmic,
    };
    frame_io::write_png_preview(&path, &frame, &shown).unwrap();
    let img = image::open(&path).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (32, 8));
    assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0], "NaN shows black");
    assert_eq!(img.get_pixel(1, 0).0, [255, 255, 255], "+inf shows white");
    // Monotonic along the ramp, using most of the range.
    let row: Vec<u8> = (2..32).map(|x| img.get_pixel(x, 3).0[0]).collect();
    assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
    assert!(row[0] < 30 && row[29] > 225, "{row:?}");
    // A black frame stays black; a uniform frame maps to the same value whatever its scale.
    let auto_encode = |px: &[[f32; 3]]| {
        DisplayTransform {
            exposure: display::auto_exposure(px, None).exposure,
            tone_curve: ToneCurve::Filmic,
        }
        .encode_srgb8(px)
    };
    assert!(auto_encode(&[[0.0; 3]; 16]).iter().all(|&v| v == 0));
    let dim = auto_encode(&[[1e-6; 3]; 4]);
    let bright = auto_encode(&[[1e6; 3]; 4]);
    assert_eq!(dim, bright);
    assert!(
        dim[0] > 60 && dim[0] < 200,
        "mid grey lands mid-range: {}",
        dim[0]
    );
}

/// Opens a frame with the OpenEXR reference library (`scripts/check_exr.py`, Python `OpenEXR`
/// package) and checks channel names, types, size, a pixel and the camera attributes.
#[test]
fn frames_open_in_the_openexr_reference_library() {
    let has_openexr = std::process::Command::new("python3")
        .args(["-c", "import OpenEXR"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_openexr {
        eprintln!(
            "SKIPPED: python3 with the OpenEXR package is not available (pip install OpenEXR)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cam = Camera {
        position: DVec3::new(0.1 + 0.2, 1.6, -3.25),
        rotation: DQuat::from_rotation_y(0.3),
        yfov_deg: 47.5,
        width: 21,
        height: 13,
    };
    let mut frame = Frame::new(cam);
    let (x, y) = (17u32, 9u32);
    let i = frame.index(x, y);
    frame.radiance[i] = [1.25, 1e-7, 65504.5];
    frame.depth[i] = 7.125;
    frame.object_id[i] = 4_000_000_007;
    frame.material_class[i] = MaterialClass::Transmissive;
    let path = dir.path().join("check.exr");
    frame_io::write_exr(&path, &frame).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_exr.py");
    let pixel = format!("{x},{y}");
    let values = "1.25,1e-7,65504.5,7.125,4000000007,3";
    let camera = format!(
        "{:?},{:?},{:?},{:?},{:?},{:?},{:?},{:?}",
        cam.position.x,
        cam.position.y,
        cam.position.z,
        cam.rotation.x,
        cam.rotation.y,
        cam.rotation.z,
        cam.rotation.w,
        cam.yfov_deg
    );
    let run = |values: &str| {
        std::process::Command::new("python3")
            .arg(&script)
            .arg(&path)
            .args([
                "--size", "21x13", "--pixel", &pixel, "--values", values, "--camera", &camera,
            ])
            .output()
            .unwrap()
    };
    let out = run(values);
    assert!(
        out.status.success(),
        "check_exr.py failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    // The script can fail: a wrong expected value is reported.
    let wrong = run("1.25,1e-7,65504.5,7.125,4000000008,3");
    assert!(!wrong.status.success(), "check_exr.py accepted a wrong id");
    // Background depth is +inf in the reference reader too.
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(&path)
        .args([
            "--size",
            "21x13",
            "--pixel",
            "0,0",
            "--values",
            "0,0,0,inf,0,0",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_cache_id_is_created_once_and_read_back_by_every_viewer() {
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(
        glimpse_common::cache::read_cache_id(dir.path()).unwrap(),
        None
    );
    let cache = FrameCache::open(dir.path()).unwrap();
    let id = cache.ensure_id().unwrap();
    assert_eq!(id.len(), 32);
    // Idempotent, and what another process reading the same folder sees.
    assert_eq!(cache.ensure_id().unwrap(), id);
    assert_eq!(
        glimpse_common::cache::read_cache_id(dir.path()).unwrap(),
        Some(id.clone())
    );
    // Racing creators agree on one id.
    let other = tempfile::tempdir().unwrap();
    let ids: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|_| s.spawn(|| FrameCache::open(other.path()).unwrap().ensure_id().unwrap()))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(ids.iter().all(|i| i == &ids[0]), "{ids:?}");
    assert_ne!(ids[0], id, "two caches got the same id");
    // A damaged id file is an error naming it, not a silent new id.
    std::fs::write(
        dir.path().join(glimpse_common::cache::CACHE_ID_FILE),
        "garbage",
    )
    .unwrap();
    let err = cache.ensure_id().unwrap_err().to_string();
    assert!(err.contains("glimpse-cache-id"), "{err}");
}
