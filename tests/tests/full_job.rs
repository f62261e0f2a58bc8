//! `full` jobs end to end: real `glimpse serve` / `glimpse run` and `glimpse-worker`
//! processes on 127.0.0.1. Determinism across worker counts, and `glimpse run`'s output
//! directory (frames, report, re-runs from the cache).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use glimpse_proto::pb;
use glimpse_tests::*;

const FRAMES: u32 = 12;

/// Run the job on a fresh coordinator with `workers` workers; returns the final status and
/// the frames from that run's cache.
async fn render_with(
    dir: &Path,
    job_dir: &Path,
    job_toml: &str,
    workers: usize,
) -> anyhow::Result<(pb::JobStatus, Vec<glimpse_common::frame::Frame>, u64)> {
    std::fs::create_dir_all(dir)?;
    let options = CoordinatorOptions::in_dir(dir);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator")?;
    let mut procs = Vec::new();
    for i in 0..workers {
        procs.push(start_worker(
            &coordinator.url(),
            &WorkerOptions::new(&options.cache),
            dir,
            &format!("worker-{i}"),
        )?);
    }
    let mut client = job_client(&coordinator.url(), None);
    wait_workers(&mut client, workers, Duration::from_secs(30)).await?;
    let job_id = client
        .submit_job(submit_request(job_toml, job_dir, "determinism"))
        .await?
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, Duration::from_secs(120)).await?;
    let completed = total_completed(&mut client).await?;
    let frames = read_frames(&options.cache, &status)?;
    Ok((status, frames, completed))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_workers_give_bit_identical_frames_to_one() {
    let tmp = tempfile::tempdir().unwrap();
    let job_toml = full_job_toml(FRAMES, 32, 24, 4);
    let job_dir = tmp.path().join("job");
    write_box_job(&job_dir, &job_toml);

    let (one, frames_one, completed_one) =
        render_with(&tmp.path().join("one"), &job_dir, &job_toml, 1)
            .await
            .unwrap();
    let (three, frames_three, completed_three) =
        render_with(&tmp.path().join("three"), &job_dir, &job_toml, 3)
            .await
            .unwrap();

    for status in [&one, &three] {
        assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
        assert_eq!(status.frames_done, FRAMES);
        assert_eq!(status.frame_keys.len(), FRAMES as usize);
    }
    // Each frame committed exactly once.
    assert_eq!(completed_one, FRAMES as u64);
    assert_eq!(completed_three, FRAMES as u64);
    assert_eq!(one.frame_keys, three.frame_keys);
    assert_eq!(frames_one.len(), frames_three.len());
    for (i, (a, b)) in frames_one.iter().zip(&frames_three).enumerate() {
        assert!(
            frames_identical(a, b),
            "frame {i} differs between 1 and 3 workers"
        );
        // Not a trivially black frame: the light and walls are visible.
        assert!(a.radiance.iter().any(|p| p[0] > 0.0), "frame {i} is black");
    }
    // Frames along the camera path differ from each other.
    assert!(!frames_identical(
        &frames_one[0],
        &frames_one[FRAMES as usize - 1]
    ));
}

fn read_report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// One frame of an animated PNG: its delay (numerator, denominator seconds) and RGB bytes.
type ApngFrame = ((u16, u16), Vec<u8>);

/// An animated PNG decoded; `None` when the file is not animated.
fn decode_apng(path: &Path) -> Option<Vec<ApngFrame>> {
    let bytes = std::fs::read(path).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let count = reader.info().animation_control?.num_frames;
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let mut frames = Vec::new();
    for _ in 0..count {
        let info = reader.next_frame(&mut buf).unwrap();
        let control = reader
            .info()
            .frame_control
            .expect("each frame has its fcTL");
        frames.push((
            (control.delay_num, control.delay_den),
            buf[..info.buffer_size()].to_vec(),
        ));
    }
    Some(frames)
}

fn decode_png(path: &Path) -> Vec<u8> {
    let bytes = std::fs::read(path).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    buf
}

fn glimpse_run(job: &Path, out: &Path, workers: usize) -> std::process::Output {
    let output = Command::new(&binaries().glimpse)
        .arg("run")
        .arg(job)
        .arg("--out")
        .arg(out)
        .arg("--workers")
        .arg(workers.to_string())
        .arg("--threads-per-worker")
        .arg("1")
        .output()
        .expect("run glimpse run");
    assert!(
        output.status.success(),
        "glimpse run failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

#[test]
fn glimpse_run_writes_frames_and_report_then_reuses_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let job = write_box_job(&tmp.path().join("job"), &full_job_toml(FRAMES, 32, 24, 2));
    let out = tmp.path().join("out");

    glimpse_run(&job, &out, 2);
    let report = read_report(&out);
    assert_eq!(report["state"], "succeeded");
    assert_eq!(report["tasks"]["ray_trace"]["count"], FRAMES);
    assert!(
        report["tasks"]["ray_trace"]["cpu_seconds"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert_eq!(report["totals"]["frames_ray_traced"], FRAMES);
    assert!(report["totals"]["wall_seconds"].as_f64().unwrap() > 0.0);
    let cache = glimpse_common::cache::FrameCache::open(out.join("cache")).unwrap();
    for f in 0..FRAMES as usize {
        let entry = &report["frames"][f];
        assert_eq!(entry["frame"], f);
        assert_eq!(entry["produced"], "ray traced");
        let exr = out.join(format!("frames/{f:04}.exr"));
        assert!(out.join(format!("frames/{f:04}.png")).is_file());
        // The exported EXR is the cached frame, bit for bit.
        let exported = glimpse_common::frame_io::read_exr(&exr).unwrap();
        let key =
            glimpse_common::cache::CacheKey::parse(entry["cache_key"].as_str().unwrap()).unwrap();
        let cached = cache.get_frame(&key).unwrap().unwrap();
        assert!(frames_identical(&exported, &cached), "frame {f}");
    }
    let first_exr = std::fs::read(out.join("frames/0003.exr")).unwrap();
    // The animated preview: every frame in order, each the frame's own PNG, shown for
    // 1/fps s (the job runs at `fps = FRAMES`).
    assert_eq!(report["preview"]["apng"], "preview.png");
    let animation = decode_apng(&out.join("preview.png")).expect("preview.png is animated");
    assert_eq!(animation.len(), FRAMES as usize);
    for (f, (delay, rgb)) in animation.iter().enumerate() {
        assert_eq!(*delay, (1, FRAMES as u16), "frame {f}");
        assert!(
            *rgb == decode_png(&out.join(format!("frames/{f:04}.png"))),
            "frame {f} of the animation is not the frame's preview"
        );
    }
    let ffmpeg = Command::new("ffmpeg").arg("-version").output().is_ok();
    if ffmpeg {
        assert_eq!(report["preview"]["mp4"], "preview.mp4");
        assert!(std::fs::metadata(out.join("preview.mp4")).unwrap().len() > 0);
    } else {
        eprintln!("no ffmpeg on the PATH: the MP4 preview is not checked");
        assert!(report["preview"]["mp4"].is_null());
        assert!(!out.join("preview.mp4").exists());
    }

    // The same job again in the same directory: nothing is traced, every frame comes from
    // the cache, and the exported frames are the same.
    glimpse_run(&job, &out, 1);
    let again = read_report(&out);
    assert_eq!(again["state"], "succeeded");
    assert_eq!(again["totals"]["tasks"], 0, "{again}");
    assert_eq!(again["totals"]["frames_from_cache"], FRAMES);
    assert_eq!(again["totals"]["frames_ray_traced"], 0);
    for f in 0..FRAMES as usize {
        assert_eq!(again["frames"][f]["produced"], "from cache");
        assert_eq!(
            again["frames"][f]["cache_key"],
            report["frames"][f]["cache_key"]
        );
    }
    assert_eq!(
        std::fs::read(out.join("frames/0003.exr")).unwrap(),
        first_exr
    );
}

/// `glimpse export` against a running coordinator, with no access to its cache: the PNG
/// sequence and the animated PNG are the cached frames as the viewer sees them (through the
/// job's journalled display transform), at the job's fps; an MP4 when ffmpeg is there; an
/// unknown job is an error naming it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn glimpse_export_writes_the_frames_the_viewer_sees_from_the_coordinator() {
    let frames_n = 4u32;
    let tmp = tempfile::tempdir().unwrap();
    let job_toml = full_job_toml(frames_n, 32, 24, 2);
    let job = write_box_job(&tmp.path().join("job"), &job_toml);
    let farm = tmp.path().join("farm");
    std::fs::create_dir_all(&farm).unwrap();
    let options = CoordinatorOptions::in_dir(&farm);
    let coordinator = Coordinator::start(options.clone(), &farm, "coordinator").unwrap();
    let _worker = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &farm,
        "worker-0",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let job_id = client
        .submit_job(submit_request(&job_toml, job.parent().unwrap(), "export"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, Duration::from_secs(120))
        .await
        .unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    let spec = glimpse_common::job::JobSpec::parse(&job_toml, &job).unwrap();
    let display = spec
        .display
        .transform(status.display_exposure.expect("the exposure is journalled"));
    let seen: Vec<Vec<u8>> = read_frames(&options.cache, &status)
        .unwrap()
        .iter()
        .map(|f| display.encode_srgb8(&f.radiance))
        .collect();
    let export = |job: &str, format: &str, out: &Path| {
        Command::new(&binaries().glimpse)
            .args(["export", job, "--format", format, "--coordinator"])
            .arg(coordinator.url())
            .arg("--out")
            .arg(out)
            .output()
            .expect("run glimpse export")
    };
    let ok = |o: std::process::Output| {
        assert!(
            o.status.success(),
            "glimpse export failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };

    let sequence = tmp.path().join("sequence");
    ok(export(&job_id, "png-sequence", &sequence));
    for (f, rgb) in seen.iter().enumerate() {
        let png = decode_png(&sequence.join(format!("frames/{f:04}.png")));
        assert!(
            png == *rgb,
            "exported frame {f} is not what the viewer sees"
        );
    }
    let animated = tmp.path().join("animated");
    ok(export(&job_id, "apng", &animated));
    let frames = decode_apng(&animated.join("preview.png")).expect("an animated PNG");
    assert_eq!(frames.len(), frames_n as usize);
    for (f, (delay, rgb)) in frames.iter().enumerate() {
        assert_eq!(*delay, (1, frames_n as u16), "frame {f}: 1/fps s");
        assert!(
            *rgb == seen[f],
            "frame {f} of the animation is not what the viewer sees"
        );
    }
    let video = tmp.path().join("video");
    if Command::new("ffmpeg").arg("-version").output().is_ok() {
        ok(export(&job_id, "mp4", &video));
        assert!(std::fs::metadata(video.join("preview.mp4")).unwrap().len() > 0);
    } else {
        eprintln!("no ffmpeg on the PATH: `glimpse export --format mp4` is not checked");
    }
    let unknown = export("job-nope", "apng", &tmp.path().join("nope"));
    assert!(!unknown.status.success());
    let said = String::from_utf8_lossy(&unknown.stderr);
    assert!(said.contains("job-nope"), "{said}");
}

#[test]
fn glimpse_run_keep_serving_serves_the_finished_job_until_interrupted() {
    use std::io::BufRead;
    let tmp = tempfile::tempdir().unwrap();
    let job = write_box_job(&tmp.path().join("job"), &full_job_toml(2, 16, 12, 1));
    let out = tmp.path().join("out");
    let mut child = Command::new(&binaries().glimpse)
        .arg("run")
        .arg(&job)
        .arg("--out")
        .arg(&out)
        .args(["--threads-per-worker", "1", "--keep-serving"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start glimpse run");
    // The run says where the dashboard keeps serving once the job's outputs are written; the
    // rest of its messages are drained (a closed pipe would fail its last line).
    let (lines, said) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    let drain = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = lines.send(line);
        }
    });
    let mut seen = Vec::new();
    let page = loop {
        let Ok(line) = said.recv_timeout(Duration::from_secs(300)) else {
            let _ = child.kill();
            panic!("no keep-serving line:\n{}", seen.join("\n"));
        };
        if let Some(at) = line.find("keeps serving the job at http://") {
            let url = line[at + "keeps serving the job at ".len()..]
                .split_whitespace()
                .next()
                .unwrap()
                .to_string();
            break url;
        }
        seen.push(line);
    };
    assert!(out.join("report.json").is_file(), "the outputs come first");
    // http://127.0.0.1:PORT/jobs/ID: the job's state from the live dashboard.
    let rest = page
        .strip_prefix("http://127.0.0.1:")
        .expect("a loopback URL");
    let (port, path) = rest.split_once('/').unwrap();
    let port: u16 = port.parse().unwrap();
    let state: serde_json::Value = serde_json::from_str(
        &http_get(port, &format!("/api/{path}")).expect("the dashboard answers"),
    )
    .unwrap();
    assert_eq!(state["job"]["state"], "succeeded", "{state}");
    assert!(
        state["job"]["worker_cpu_seconds"].as_f64().unwrap() > 0.0,
        "{state}"
    );
    assert!(http_get(port, &format!("/api/{path}/frames/1")).is_some());
    // Ctrl-C ends it cleanly.
    signal(child.id(), libc::SIGINT);
    let status = child.wait().unwrap();
    drain.join().unwrap();
    let rest: Vec<String> = said.try_iter().collect();
    assert!(status.success(), "{status}:\n{}", rest.join("\n"));
    assert!(
        rest.iter().any(|l| l.contains("frames in")),
        "{}",
        rest.join("\n")
    );
    assert!(http_get(port, "/").is_none(), "the dashboard still answers");
}
