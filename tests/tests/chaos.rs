//! Fault injection with real processes on 127.0.0.1: `kill -9` a worker mid-task, `kill -9`
//! the coordinator mid-job and restart it on the same state file, SIGSTOP a worker past its
//! lease, and a worker whose cache directory is unusable. Each test checks the invariants:
//! the job completes, its frames are bit-identical to an undisturbed run, no frame is
//! committed twice, and a committed frame is never rewritten.
//!
//! "Mid-task" is made reliable, not timed: the victim worker runs with the hidden
//! `--fault-band-delay-ms` flag (it sleeps before each band of rows), and the tests wait until
//! the coordinator lists it as running a task before they strike.

use std::path::{Path, PathBuf};
use std::time::Duration;

use glimpse_proto::pb;
use glimpse_tests::*;

const FRAMES: u32 = 12;

/// Task id → the attempts whose completion the coordinator accepted, from a worker's JSON log.
fn acknowledged_completions(
    log: &str,
) -> std::collections::BTreeMap<String, std::collections::BTreeSet<u64>> {
    let mut acked = std::collections::BTreeMap::<String, std::collections::BTreeSet<u64>>::new();
    for line in log.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["message"] == "completion acknowledged" {
            acked
                .entry(v["task"].as_str().unwrap_or_default().to_string())
                .or_default()
                .insert(v["attempt"].as_u64().unwrap_or_default());
        }
    }
    acked
}
const TIMEOUT: Duration = Duration::from_secs(120);

struct Setup {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    job_dir: PathBuf,
    job_toml: String,
}

fn setup() -> Setup {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let job_toml = full_job_toml(FRAMES, 32, 24, 2);
    let job_dir = dir.join("job");
    write_box_job(&job_dir, &job_toml);
    Setup {
        _tmp: tmp,
        dir,
        job_dir,
        job_toml,
    }
}

/// The frames of an undisturbed one-worker run, for comparison.
async fn reference_frames(s: &Setup) -> Vec<glimpse_common::frame::Frame> {
    let dir = s.dir.join("reference");
    std::fs::create_dir_all(&dir).unwrap();
    let options = CoordinatorOptions::in_dir(&dir);
    let coordinator = Coordinator::start(options.clone(), &dir, "ref-coordinator").unwrap();
    let _worker = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &dir,
        "ref-worker",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let job_id = client
        .submit_job(submit_request(&s.job_toml, &s.job_dir, "reference"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    read_frames(&options.cache, &status).unwrap()
}

fn assert_same_frames(
    cache: &Path,
    status: &pb::JobStatus,
    reference: &[glimpse_common::frame::Frame],
) {
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    let frames = read_frames(cache, status).unwrap();
    assert_eq!(frames.len(), reference.len());
    for (i, (a, b)) in frames.iter().zip(reference).enumerate() {
        assert!(
            frames_identical(a, b),
            "frame {i} differs from the undisturbed run"
        );
    }
}

async fn submit(client: &mut JobClient, s: &Setup, key: &str) -> String {
    client
        .submit_job(submit_request(&s.job_toml, &s.job_dir, key))
        .await
        .unwrap()
        .into_inner()
        .job_id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_a_worker_mid_task() {
    let s = setup();
    let reference = reference_frames(&s).await;
    let options = CoordinatorOptions::in_dir(&s.dir);
    let coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    // The victim alone first, so it certainly holds a task when it dies.
    let mut victim_opts = WorkerOptions::new(&options.cache);
    victim_opts.band_delay_ms = 400;
    let mut victim = start_worker(&coordinator.url(), &victim_opts, &s.dir, "victim").unwrap();
    let job_id = submit(&mut client, &s, "kill-worker").await;
    let task = wait_running(&mut client, "victim", Duration::from_secs(30))
        .await
        .unwrap();
    victim.kill9();
    let _a = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "a",
    )
    .unwrap();
    let _b = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "b",
    )
    .unwrap();

    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_same_frames(&options.cache, &status, &reference);
    // Every frame committed once: the killed worker's task was re-run, not double counted.
    assert_eq!(total_completed(&mut client).await.unwrap(), FRAMES as u64);
    let ws = workers(&mut client).await.unwrap();
    let dead = ws.iter().find(|w| w.hostname == "victim").unwrap();
    assert_eq!(dead.tasks_completed, 0, "the victim never finished {task}");
    assert!(dead.running_task_ids.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_the_coordinator_mid_job_and_restart_on_the_same_state() {
    let s = setup();
    let reference = reference_frames(&s).await;
    let options = CoordinatorOptions::in_dir(&s.dir);
    let mut coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator-1").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let mut slow = WorkerOptions::new(&options.cache);
    slow.band_delay_ms = 60;
    let worker = start_worker(&coordinator.url(), &slow, &s.dir, "worker").unwrap();
    let job_id = submit(&mut client, &s, "kill-coordinator").await;
    let before = wait_job_until(&mut client, &job_id, TIMEOUT, |st| st.frames_done >= 4)
        .await
        .unwrap();
    coordinator.process.kill9();
    // What was committed before the crash, and the identity of those cache files.
    let committed: Vec<(String, (u64, i128))> = before
        .frame_keys
        .iter()
        .filter(|k| !k.is_empty())
        .map(|k| (k.clone(), file_identity(&frame_path(&options.cache, k))))
        .collect();
    assert!(committed.len() >= 4);

    coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator-2").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_same_frames(&options.cache, &status, &reference);
    // Frames committed before the crash were not recomputed: same keys, same files untouched.
    for (key, identity) in &committed {
        assert!(status.frame_keys.contains(key));
        assert_eq!(
            file_identity(&frame_path(&options.cache, key)),
            *identity,
            "frame {key} was rewritten after the restart"
        );
    }
    // And no frame was committed twice over both coordinator lives: the worker (one process
    // throughout) saw exactly one accepted attempt per task, and no completion was refused.
    let acked = acknowledged_completions(&worker.log_text());
    assert_eq!(acked.len(), FRAMES as usize, "{acked:?}");
    assert!(
        acked.values().all(|attempts| attempts.len() == 1),
        "{acked:?}"
    );
    // The worker reconnected by itself (same process, new epoch).
    assert!(
        workers(&mut client)
            .await
            .unwrap()
            .iter()
            .any(|w| w.hostname == "worker" && w.alive)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_stopped_past_its_lease_cannot_commit_late() {
    let s = setup();
    let reference = reference_frames(&s).await;
    let mut options = CoordinatorOptions::in_dir(&s.dir);
    options.lease_ttl_ms = 1500;
    options.heartbeat_ms = 300;
    let coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let mut slow = WorkerOptions::new(&options.cache);
    slow.band_delay_ms = 300;
    let paused = start_worker(&coordinator.url(), &slow, &s.dir, "paused").unwrap();
    let job_id = submit(&mut client, &s, "sigstop").await;
    wait_running(&mut client, "paused", Duration::from_secs(30))
        .await
        .unwrap();
    paused.sigstop();
    let _other = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "other",
    )
    .unwrap();

    // The paused worker's lease expires; its task is finished elsewhere and the job ends.
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_same_frames(&options.cache, &status, &reference);
    let identities: Vec<_> = status
        .frame_keys
        .iter()
        .map(|k| file_identity(&frame_path(&options.cache, k)))
        .collect();

    paused.sigcont();
    // It wakes up, learns its lease is gone (heartbeat) or has its completion rejected.
    assert!(
        paused.wait_for_log("lease", Duration::from_secs(20))
            && (paused.wait_for_log("result dropped", Duration::from_secs(20))
                || paused.wait_for_log("completion rejected", Duration::from_secs(1))),
        "the paused worker did not drop its stale result:\n{}",
        paused.log_text()
    );
    // Nothing it did overwrote a committed frame, and no frame counts twice.
    for (key, identity) in status.frame_keys.iter().zip(&identities) {
        assert_eq!(
            &file_identity(&frame_path(&options.cache, key)),
            identity,
            "frame {key} rewritten"
        );
    }
    assert_eq!(total_completed(&mut client).await.unwrap(), FRAMES as u64);
    let again = client
        .get_job(pb::GetJobRequest {
            job_id: job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.frame_keys, status.frame_keys);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_with_an_unusable_cache_is_blocklisted_and_the_job_finishes() {
    let s = setup();
    let reference = reference_frames(&s).await;
    let options = CoordinatorOptions::in_dir(&s.dir);
    let coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    // The shared cache's id (the worker passes registration), but every shard folder is a
    // regular file: every write fails (also as root, where permission bits would not stop it).
    let bad_cache = s.dir.join("poisoned-cache");
    std::fs::create_dir_all(&bad_cache).unwrap();
    let id = glimpse_common::cache::CACHE_ID_FILE;
    std::fs::copy(options.cache.join(id), bad_cache.join(id)).unwrap();
    for shard in 0..=255u8 {
        std::fs::write(bad_cache.join(format!("{shard:02x}")), b"").unwrap();
    }
    let broken = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&bad_cache),
        &s.dir,
        "broken",
    )
    .unwrap();
    wait_workers(&mut client, 1, Duration::from_secs(30))
        .await
        .unwrap();
    let job_id = submit(&mut client, &s, "bad-cache").await;
    // Let the broken worker fail alone until it is blocklisted, then add a good one.
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let ws = workers(&mut client).await.unwrap();
        if ws
            .iter()
            .any(|w| w.hostname == "broken" && w.tasks_failed >= 2)
        {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "broken worker never failed twice"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _good = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "good",
    )
    .unwrap();
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_same_frames(&options.cache, &status, &reference);
    let ws = workers(&mut client).await.unwrap();
    let broken_info = ws.iter().find(|w| w.hostname == "broken").unwrap();
    assert_eq!(broken_info.tasks_completed, 0);
    // Blocklisted: it stopped receiving this job's tasks after its failures, so it failed only
    // as often as the blocklist threshold allows, not once per frame.
    assert!(broken_info.tasks_failed < FRAMES as u64, "{broken_info:?}");
    assert!(
        broken.log_text().contains("worker_fault\":true"),
        "failures were not reported as worker faults:\n{}",
        broken.log_text()
    );
    // The coordinator says so in the job's log.
    let mut stream = client
        .watch_job(pb::WatchJobRequest {
            job_id: job_id.clone(),
            backlog_lines: 1000,
        })
        .await
        .unwrap()
        .into_inner();
    let mut log = String::new();
    while let Ok(Some(event)) = tokio::time::timeout(Duration::from_secs(10), stream.message())
        .await
        .unwrap()
    {
        if let Some(pb::job_event::Event::Log(l)) = event.event {
            log.push_str(&l.message);
            log.push('\n');
        }
    }
    assert!(
        log.contains("blocklisted"),
        "no blocklist line in the job log:\n{log}"
    );
}

/// The pids of `parent`'s child processes whose command line contains `needle`.
fn children_with(parent: u32, needle: &str) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            // Field 4 (after the parenthesised command) is the parent pid.
            let ppid = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            ppid == Some(parent) && String::from_utf8_lossy(&cmdline).contains(needle)
        })
        .collect()
}

/// The pids of `parent`'s children named `names` (one each), once all have started.
fn wait_for_children(parent: u32, names: &[&str]) -> Vec<u32> {
    let deadline = std::time::Instant::now() + TIMEOUT;
    loop {
        let found: Vec<u32> = names
            .iter()
            .filter_map(|name| children_with(parent, name).first().copied())
            .collect();
        if found.len() == names.len() {
            return found;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{names:?} never all started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn exported_frames(out: &Path) -> Vec<glimpse_common::frame::Frame> {
    (0..FRAMES)
        .map(|i| {
            glimpse_common::frame_io::read_exr(&out.join(format!("frames/{i:04}.exr"))).unwrap()
        })
        .collect()
}

#[test]
fn glimpse_run_restarts_a_killed_local_worker_and_finishes_bit_identical() {
    let s = setup();
    let job = s.job_dir.join("job.toml");
    let run = |out: &Path, workers: usize, band_delay_ms: u64| {
        std::process::Command::new(&binaries().glimpse)
            .arg("run")
            .arg(&job)
            .arg("--out")
            .arg(out)
            .args([
                "--workers",
                &workers.to_string(),
                "--threads-per-worker",
                "1",
            ])
            .env("GLIMPSE_FAULT_BAND_DELAY_MS", band_delay_ms.to_string())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("start glimpse run")
    };
    let reference_out = s.dir.join("reference-run");
    let reference = run(&reference_out, 1, 0).wait_with_output().unwrap();
    assert!(
        reference.status.success(),
        "{}",
        String::from_utf8_lossy(&reference.stderr)
    );

    // Two workers, each task slowed to a few hundred milliseconds; kill -9 one of them once
    // it has worked for a while.
    let out = s.dir.join("killed-run");
    let child = run(&out, 2, 150);
    let victim = wait_for_children(child.id(), &["local-0"])[0];
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        std::path::Path::new(&format!("/proc/{victim}")).exists(),
        "local-0 ended before it was killed: the job is too short to test this"
    );
    signal(victim, libc::SIGKILL);
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "the run failed after a worker died: {stderr}"
    );
    assert!(
        stderr.contains("restarting it"),
        "no restart logged: {stderr}"
    );
    let (a, b) = (exported_frames(&reference_out), exported_frames(&out));
    for (i, (a, b)) in a.iter().zip(&b).enumerate() {
        assert!(
            frames_identical(a, b),
            "frame {i} differs from the undisturbed run"
        );
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["state"], "succeeded");
    assert_eq!(report["totals"]["frames"], FRAMES);
}

/// Is `pid` gone (or a zombie nobody has reaped yet)?
fn process_gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .is_some_and(|state| state == "Z" || state == "X"),
    }
}

#[test]
fn kill_9_of_glimpse_run_takes_its_local_workers_with_it() {
    let s = setup();
    let mut run = std::process::Command::new(&binaries().glimpse)
        .arg("run")
        .arg(s.job_dir.join("job.toml"))
        .arg("--out")
        .arg(s.dir.join("orphan-run"))
        .args(["--workers", "2", "--threads-per-worker", "1"])
        // Slow enough that the job is far from done when its runner dies.
        .env("GLIMPSE_FAULT_BAND_DELAY_MS", "300")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start glimpse run");
    let workers = wait_for_children(run.id(), &["local-0", "local-1"]);
    std::thread::sleep(Duration::from_millis(1000));
    signal(run.id(), libc::SIGKILL);
    let _ = run.wait();
    // Orphaned workers would keep retrying the dead coordinator for minutes.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !workers.iter().all(|&pid| process_gone(pid)) {
        assert!(
            std::time::Instant::now() < deadline,
            "local workers {workers:?} outlived their `glimpse run` by 10 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_stops_a_worker_within_its_grace_while_its_report_hangs() {
    let s = setup();
    let reference = reference_frames(&s).await;
    let options = CoordinatorOptions::in_dir(&s.dir);
    let coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let mut slow = WorkerOptions::new(&options.cache);
    slow.band_delay_ms = 300;
    slow.extra = ["--drain-timeout-s", "1", "--stop-grace-s", "3"]
        .map(String::from)
        .to_vec();
    let mut worker = start_worker(&coordinator.url(), &slow, &s.dir, "stopping").unwrap();
    let job_id = submit(&mut client, &s, "stop-grace").await;
    wait_running(&mut client, "stopping", Duration::from_secs(30))
        .await
        .unwrap();
    // The coordinator counts the task running when it grants the lease; the worker must
    // have the grant too before the coordinator stops answering.
    assert!(
        worker.wait_for_log("task leased", Duration::from_secs(30)),
        "the worker never received its lease:\n{}",
        worker.log_text()
    );
    // A coordinator that stops answering (a partition looks the same): the worker finishes
    // its task, and its completion hangs.
    coordinator.process.sigstop();
    assert!(
        worker.wait_for_log("task done; outputs in the cache", Duration::from_secs(60)),
        "the worker never finished its task:\n{}",
        worker.log_text()
    );
    std::thread::sleep(Duration::from_millis(300));
    let asked = std::time::Instant::now();
    worker.sigterm();
    let status = worker.wait_timeout(Duration::from_secs(15));
    let took = asked.elapsed();
    coordinator.process.sigcont();
    let status = status.unwrap_or_else(|| {
        panic!(
            "the worker ignored SIGTERM for 15 s:\n{}",
            worker.log_text()
        )
    });
    assert!(
        took < Duration::from_secs(7),
        "stopped after {took:?}, grace 3 s"
    );
    assert_eq!(status.code(), Some(4), "{}", worker.log_text());
    // Another worker finishes the job with the same frames; nothing was lost.
    let _b = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "b",
    )
    .unwrap();
    let status = wait_job_end(&mut client, &job_id, TIMEOUT).await.unwrap();
    assert_same_frames(&options.cache, &status, &reference);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cached_frame_damaged_after_success_is_rendered_again_by_the_rerun() {
    let s = setup();
    let options = CoordinatorOptions::in_dir(&s.dir);
    let coordinator = Coordinator::start(options.clone(), &s.dir, "coordinator").unwrap();
    let _worker = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        &s.dir,
        "worker",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let first = submit(&mut client, &s, "first").await;
    let status = wait_job_end(&mut client, &first, TIMEOUT).await.unwrap();
    let reference = read_frames(&options.cache, &status).unwrap();
    // A frame file truncated on the shared storage after the job succeeded.
    let damaged = frame_path(&options.cache, &status.frame_keys[3]);
    let bytes = std::fs::read(&damaged).unwrap();
    std::fs::write(&damaged, &bytes[..bytes.len() / 3]).unwrap();
    let second = submit(&mut client, &s, "second").await;
    let rerun = wait_job_end(&mut client, &second, TIMEOUT).await.unwrap();
    // The rerun renders it again (and only it); the job's frames all verify.
    assert_same_frames(&options.cache, &rerun, &reference);
    assert_eq!(
        total_completed(&mut client).await.unwrap(),
        FRAMES as u64 + 1,
        "more than the damaged frame was rendered again"
    );
}
