//! The job API against a real `glimpse serve` process: authentication, validation errors that
//! name the field, idempotent submission, cancellation reaching a running worker, and many
//! concurrent submitters and watchers. Plus the `glimpse` client subcommands' exit codes.

use std::process::Command;
use std::time::{Duration, Instant};

use glimpse_proto::pb;
use glimpse_tests::*;

const SUBMIT_TOKEN: &str = "submit-token-for-tests";
const WORKER_TOKEN: &str = "worker-token-for-tests";

fn secured(dir: &std::path::Path) -> Coordinator {
    let mut options = CoordinatorOptions::in_dir(dir);
    options.submit_token = Some(SUBMIT_TOKEN.into());
    options.worker_token = Some(WORKER_TOKEN.into());
    Coordinator::start(options, dir, "coordinator").unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_or_missing_tokens_are_unauthenticated() {
    let tmp = tempfile::tempdir().unwrap();
    let coordinator = secured(tmp.path());
    let job = full_job_toml(2, 8, 8, 1);
    for token in [None, Some("wrong"), Some(WORKER_TOKEN)] {
        let mut client = job_client(&coordinator.url(), token);
        let err = client
            .submit_job(submit_request(&job, tmp.path(), "k"))
            .await
            .unwrap_err();
        assert_eq!(
            err.code(),
            tonic::Code::Unauthenticated,
            "token {token:?}: {err}"
        );
        let err = client
            .list_jobs(pb::ListJobsRequest::default())
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
    }
    let mut good = job_client(&coordinator.url(), Some(SUBMIT_TOKEN));
    good.list_jobs(pb::ListJobsRequest::default())
        .await
        .unwrap();

    // A worker with a wrong token is refused and exits with its "unauthenticated" code.
    let mut opts = WorkerOptions::new(&tmp.path().join("cache"));
    opts.token = Some("wrong".into());
    let mut bad = start_worker(&coordinator.url(), &opts, tmp.path(), "bad-worker").unwrap();
    let status = bad
        .wait_timeout(Duration::from_secs(30))
        .expect("worker should exit");
    assert_eq!(status.code(), Some(2), "{}", bad.log_text());
    // And the token never appears in its log.
    assert!(!bad.log_text().contains("wrong\""));
    opts.token = Some(WORKER_TOKEN.into());
    let _ok = start_worker(&coordinator.url(), &opts, tmp.path(), "good-worker").unwrap();
    wait_workers(&mut good, 1, Duration::from_secs(30))
        .await
        .unwrap();
    assert!(!coordinator.process.log_text().contains(SUBMIT_TOKEN));
    assert!(!coordinator.process.log_text().contains(WORKER_TOKEN));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_jobs_are_invalid_argument_naming_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let coordinator = Coordinator::start(
        CoordinatorOptions::in_dir(tmp.path()),
        tmp.path(),
        "coordinator",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    for (job, field) in [
        (
            "scene = \"box.obj\"\nmode = \"full\"\nframes = -1\n",
            "frames",
        ),
        (
            "scene = \"box.obj\"\nmode = \"sideways\"\nframes = 3\n",
            "mode",
        ),
        ("mode = \"full\"\nframes = 3\n", "scene"),
        ("scene = \"box.obj\"\nframes = 3\nsize = [0, 10]\n", "size"),
    ] {
        let err = client
            .submit_job(submit_request(job, tmp.path(), field))
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{job}: {err}");
        assert!(
            err.message().contains(field),
            "{job}: message {:?} does not name {field}",
            err.message()
        );
    }
    // The CLI prints the code and message and exits non-zero.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "scene = \"box.obj\"\nframes = 0\n").unwrap();
    let out = Command::new(&binaries().glimpse)
        .args(["submit"])
        .arg(&bad)
        .args(["--coordinator", &coordinator.url()])
        .env_remove("GLIMPSE_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("InvalidArgument") && stderr.contains("frames"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_idempotency_key_returns_the_same_job_and_its_report() {
    let tmp = tempfile::tempdir().unwrap();
    let coordinator = Coordinator::start(
        CoordinatorOptions::in_dir(tmp.path()),
        tmp.path(),
        "coordinator",
    )
    .unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let job = "mode = \"noop\"\nframes = 3\n";
    let first = client
        .submit_job(submit_request(job, tmp.path(), "same-key"))
        .await
        .unwrap()
        .into_inner();
    let second = client
        .submit_job(submit_request(job, tmp.path(), "same-key"))
        .await
        .unwrap()
        .into_inner();
    let other = client
        .submit_job(submit_request(job, tmp.path(), "other-key"))
        .await
        .unwrap()
        .into_inner();
    assert!(first.created && !second.created);
    assert_eq!(first.job_id, second.job_id);
    assert_ne!(first.job_id, other.job_id);
    let jobs = client
        .list_jobs(pb::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(jobs.len(), 2);

    // The plan report: the noop plan has none; an unknown job is NOT_FOUND naming it.
    let report = client
        .get_job_report(pb::GetJobReportRequest {
            job_id: first.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (report.mode.as_str(), report.report_json.as_str()),
        ("noop", "null")
    );
    let missing = client
        .get_job_report(pb::GetJobReportRequest {
            job_id: "job-nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);
    assert!(
        missing.message().contains("job-nope"),
        "{}",
        missing.message()
    );

    // `glimpse submit --idempotency-key` prints the same id.
    let path = tmp.path().join("noop.toml");
    std::fs::write(&path, job).unwrap();
    let ids: Vec<String> = (0..2)
        .map(|_| {
            let out = Command::new(&binaries().glimpse)
                .arg("submit")
                .arg(&path)
                .args([
                    "--idempotency-key",
                    "cli-key",
                    "--coordinator",
                    &coordinator.url(),
                ])
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            String::from_utf8_lossy(&out.stdout).trim().to_string()
        })
        .collect();
    assert_eq!(ids[0], ids[1]);
    assert!(!ids[0].is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_stops_the_running_worker_within_a_heartbeat() {
    let tmp = tempfile::tempdir().unwrap();
    let mut options = CoordinatorOptions::in_dir(tmp.path());
    options.heartbeat_ms = 300;
    options.lease_ttl_ms = 3000;
    let coordinator = Coordinator::start(options.clone(), tmp.path(), "coordinator").unwrap();
    let mut client = job_client(&coordinator.url(), None);
    let job_dir = tmp.path().join("job");
    // 24 rows = 3 bands of 8; 2 s per band: a task runs ≥ 6 s unless cancelled.
    let job = full_job_toml(4, 16, 24, 1);
    write_box_job(&job_dir, &job);
    let mut slow = WorkerOptions::new(&options.cache);
    slow.band_delay_ms = 2000;
    let worker = start_worker(&coordinator.url(), &slow, tmp.path(), "worker").unwrap();
    let job_id = client
        .submit_job(submit_request(&job, &job_dir, "cancel"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    wait_running(&mut client, "worker", Duration::from_secs(30))
        .await
        .unwrap();
    let cancelled_at = Instant::now();
    let status = client
        .cancel_job(pb::CancelJobRequest {
            job_id: job_id.clone(),
            reason: "test".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::JobState::Cancelled as i32);
    assert!(
        worker.wait_for_log(
            "lease cancelled by the coordinator",
            Duration::from_secs(10)
        ),
        "{}",
        worker.log_text()
    );
    let abandoned_after = cancelled_at.elapsed();
    // Within a heartbeat (plus the band in progress), long before the task would finish.
    assert!(
        abandoned_after < Duration::from_secs(6),
        "took {abandoned_after:?}"
    );
    assert!(
        worker.wait_for_log("result dropped", Duration::from_secs(5)),
        "{}",
        worker.log_text()
    );
    // Nothing of the cancelled job was written.
    let s = client
        .get_job(pb::GetJobRequest { job_id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.frames_done, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_concurrent_submissions_and_watchers_all_complete() {
    let tmp = tempfile::tempdir().unwrap();
    let options = CoordinatorOptions::in_dir(tmp.path());
    let coordinator = Coordinator::start(options.clone(), tmp.path(), "coordinator").unwrap();
    let _w1 = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        tmp.path(),
        "w1",
    )
    .unwrap();
    let _w2 = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        tmp.path(),
        "w2",
    )
    .unwrap();
    let url = coordinator.url();
    let base = tmp.path().to_path_buf();
    let mut handles = Vec::new();
    for i in 0..100 {
        let url = url.clone();
        let base = base.clone();
        handles.push(tokio::spawn(async move {
            let mut client = job_client(&url, None);
            let job = "mode = \"noop\"\nframes = 2\n";
            let id = client
                .submit_job(submit_request(job, &base, &format!("job-{i}")))
                .await?
                .into_inner()
                .job_id;
            // Watch until the stream closes (the job ended).
            let mut stream = client
                .watch_job(pb::WatchJobRequest {
                    job_id: id.clone(),
                    backlog_lines: 0,
                })
                .await?
                .into_inner();
            let mut snapshot = false;
            let mut events = 0u32;
            let deadline = Instant::now() + Duration::from_secs(120);
            while let Some(event) = stream.message().await? {
                anyhow::ensure!(Instant::now() < deadline, "watch of {id} did not end");
                events += 1;
                if let Some(pb::job_event::Event::Snapshot(_)) = event.event {
                    snapshot = true;
                }
                anyhow::ensure!(snapshot, "watcher of {id}: first event was not a snapshot");
            }
            anyhow::ensure!(events > 0, "watcher of {id} got no event");
            let end = client
                .get_job(pb::GetJobRequest { job_id: id.clone() })
                .await?
                .into_inner();
            anyhow::ensure!(end.state == pb::JobState::Succeeded as i32, "{id}: {end:?}");
            anyhow::Ok(id)
        }));
    }
    let mut ids = std::collections::HashSet::new();
    for h in handles {
        let id = tokio::time::timeout(Duration::from_secs(180), h)
            .await
            .expect("a submitter/watcher hung")
            .unwrap()
            .unwrap();
        ids.insert(id);
    }
    assert_eq!(ids.len(), 100);
}

#[test]
fn client_commands_report_an_unreachable_coordinator_and_exit_non_zero() {
    let port = free_port();
    for args in [
        vec!["status"],
        vec!["workers"],
        vec!["cancel", "job-x"],
        vec!["watch", "job-x"],
    ] {
        let out = Command::new(&binaries().glimpse)
            .args(&args)
            .args(["--coordinator", &format!("http://127.0.0.1:{port}")])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("Unavailable"), "{args:?}: {stderr}");
    }
}
