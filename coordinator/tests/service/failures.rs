//! Failure policy: a failed task is retried on another worker, a task out of attempts fails
//! its job with a reason, a worker failing a kind of task repeatedly is blocklisted for it.

use crate::common::*;
use glimpse_coordinator::model::TaskKind;
use glimpse_coordinator::server::CoordinatorConfig;
use glimpse_proto::pb;

fn policy(dir: &std::path::Path) -> CoordinatorConfig {
    CoordinatorConfig {
        max_attempts: 3,
        blocklist_after: 2,
        ..config(dir)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_task_out_of_attempts_fails_its_job_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(policy(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(1)).await;
    let mut ws = Vec::new();
    for _ in 0..3 {
        ws.push(SimWorker::register(&c, None).await);
    }
    let mut seen = Vec::new();
    for attempt in 1..=3 {
        // Whoever gets it fails it; it never goes back to a worker it failed on.
        let mut got = None;
        for (i, w) in ws.iter_mut().enumerate() {
            if let Some(t) = w.try_lease(100).await {
                got = Some((i, t));
                break;
            }
        }
        let (i, t) = got.expect("the task is offered again after each failure");
        assert_eq!(t.attempt, attempt);
        assert!(
            !seen.contains(&i),
            "retried on worker {i}, where it failed before"
        );
        seen.push(i);
        ws[i].fail(&t, false).await;
    }
    let s = wait_state(&mut j, &id, pb::JobState::Failed).await;
    assert!(s.reason.contains("failed after 3 attempts"), "{}", s.reason);
    assert!(s.reason.contains("simulated failure"), "{}", s.reason);
    assert!(s.reason.contains("frame 0"), "{}", s.reason);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lone_worker_may_retry_what_it_failed() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(policy(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    let t = w.lease().await;
    w.fail(&t, false).await;
    let again = w.lease().await;
    assert_eq!(again.task_id, t.task_id);
    assert!(w.complete(&again).await);
    wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_task_that_fails_on_every_worker_fails_its_job_instead_of_waiting_forever() {
    let dir = tempfile::tempdir().unwrap();
    // More attempts than the blocklist allows: only the blocklist can end this job.
    let c = boot(CoordinatorConfig {
        max_attempts: 10,
        ..policy(dir.path())
    })
    .await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    for _ in 0..2 {
        let t = w.lease().await;
        w.fail(&t, false).await;
    }
    let s = wait_state(&mut j, &id, pb::JobState::Failed).await;
    assert!(s.reason.contains("every available worker"), "{}", s.reason);
    assert!(s.reason.contains("simulated failure"), "{}", s.reason);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_faulty_worker_is_blocklisted_and_the_job_finishes_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(policy(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(6)).await;
    let mut bad = SimWorker::register(&c, None).await;
    let mut good = SimWorker::register(&c, None).await;
    // The bad worker's cache is unwritable: two worker faults.
    for _ in 0..2 {
        let t = bad.lease().await;
        bad.fail(&t, true).await;
    }
    // Now it gets nothing of this job, though tasks remain.
    assert!(
        bad.try_lease(200).await.is_none(),
        "a blocklisted worker got a task"
    );
    // The workers' views (the dashboard's workers table) say so while the job runs.
    let blocklisted = |id: &str| {
        let workers = c.scheduler().list_workers();
        let w = workers.iter().find(|w| w.record.id == id).unwrap();
        w.blocklisted.to_vec()
    };
    assert_eq!(
        blocklisted(&bad.id),
        vec![(id.clone().into(), TaskKind::RayTrace)]
    );
    assert!(blocklisted(&good.id).is_empty());
    let mut done = 0;
    while let Some(t) = good.try_lease(300).await {
        assert!(good.complete(&t).await);
        done += 1;
        assert!(done <= 6, "more completions than frames");
    }
    assert_eq!(done, 6);
    let s = wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    assert_eq!(s.frames_done, 6);
    // A finished job blocklists nobody; its CPU time is its completed tasks' (the simulated
    // worker reports 0.01 s each), not the failed attempts'.
    assert!(blocklisted(&bad.id).is_empty());
    let view = c.scheduler().get_job(&id).unwrap();
    assert!(
        (view.worker_cpu_seconds - 0.06).abs() < 1e-9,
        "{}",
        view.worker_cpu_seconds
    );
    // Worker faults do not use up the tasks' attempts, and a new job is not affected (other
    // frames: the first job's are in the cache now).
    let id2 = submit(
        &mut j,
        &full_job(1).replace("size = [8, 8]", "size = [8, 6]"),
    )
    .await;
    let t = bad.lease().await;
    assert!(bad.complete(&t).await);
    wait_state(&mut j, &id2, pb::JobState::Succeeded).await;
    let workers = c.scheduler().list_workers();
    let b = workers.iter().find(|w| w.record.id == bad.id).unwrap();
    assert_eq!((b.record.tasks_failed, b.record.tasks_completed), (2, 1));
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn priorities_then_fifo() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let mut submit_p = async |frames: u32, priority: i32| {
        j.submit_job(pb::SubmitJobRequest {
            job_toml: noop_job(frames),
            priority,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job_id
    };
    let low = submit_p(2, 0).await;
    let high = submit_p(2, 5).await;
    let low2 = submit_p(1, 0).await;
    let mut w = SimWorker::register(&c, None).await;
    let mut order = Vec::new();
    for _ in 0..5 {
        let t = w.lease().await;
        order.push(t.job_id.clone());
        assert!(w.complete(&t).await);
    }
    assert_eq!(order, [&high, &high, &low, &low, &low2].map(|s| s.clone()));
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_no_worker_can_take_says_why_in_its_status() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(policy(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(2)).await;
    let s = job(&mut j, &id).await;
    assert!(s.waiting.contains("none is connected"), "{s:?}");

    let mut w = SimWorker::register(&c, None).await;
    // The worker's cache is nearly full: it heartbeats, but may lease nothing.
    w.client
        .heartbeat(pb::HeartbeatRequest {
            worker_id: w.id.clone(),
            epoch: w.epoch,
            leases: Vec::new(),
            cache_free_bytes: 1 << 20,
        })
        .await
        .unwrap();
    let s = job(&mut j, &id).await;
    assert_eq!(s.state, pb::JobState::Queued as i32);
    assert!(s.waiting.contains("less free space"), "{s:?}");
    assert!(s.waiting.contains(&w.id), "the worker is not named: {s:?}");

    // Space again: the reason goes, the job runs.
    let t = w.lease().await;
    assert!(job(&mut j, &id).await.waiting.is_empty());
    assert!(w.complete(&t).await);
    let t = w.lease().await;
    assert!(w.complete(&t).await);
    let s = wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    assert!(s.waiting.is_empty());
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_completion_whose_outputs_do_not_verify_is_refused_and_the_task_runs_again() {
    let dir = tempfile::tempdir().unwrap();
    // Two refusals are two worker faults: keep the one worker off the blocklist.
    let c = boot(CoordinatorConfig {
        blocklist_after: 5,
        ..policy(dir.path())
    })
    .await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    // Reported done, but nothing was written.
    let t = w.lease().await;
    assert!(
        !w.complete_unwritten(&t, w.epoch).await,
        "accepted a missing output"
    );
    // Written, then damaged (truncated) before the report.
    let t = w.lease().await;
    w.write_outputs(&t);
    let key = glimpse_common::cache::CacheKey::parse(&t.output_keys[0]).unwrap();
    let cache = glimpse_common::cache::FrameCache::open(&w.cache).unwrap();
    let path = cache.path_of(&key);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    assert!(
        !w.complete_unwritten(&t, w.epoch).await,
        "accepted a truncated frame"
    );
    assert!(!path.exists(), "the damaged entry was not quarantined");
    assert!(w.cache.join("quarantine").is_dir());
    // Done properly: accepted.
    let t = w.lease().await;
    assert!(w.complete(&t).await);
    let s = wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    assert_eq!(s.frames_done, 1);
    c.shutdown().await.unwrap();
}
