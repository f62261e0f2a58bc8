//! Leases: expiry requeues, stale (lease, epoch) completions are rejected and never
//! overwrite, completions are idempotent, heartbeats renew leases and carry cancellations,
//! low cache space withholds work.

use std::time::{Duration, Instant};

use crate::common::*;
use glimpse_coordinator::server::CoordinatorConfig;
use glimpse_proto::pb;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expired_lease_is_requeued_and_its_late_completion_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    let id = submit(&mut jobs, &full_job(1)).await;

    let mut stalled = SimWorker::register(&c, None).await;
    let mut other = SimWorker::register(&c, None).await;
    let first = stalled.lease().await;
    assert_eq!(first.attempt, 1);
    assert_eq!(first.output_keys.len(), 1);

    // The stalled worker stops heartbeating: the other one gets the task after the TTL.
    let second = other.lease().await;
    assert_eq!(second.task_id, first.task_id);
    assert_eq!(second.attempt, 2);
    assert_ne!(second.lease_id, first.lease_id);

    // The stalled worker's heartbeat now tells it to abandon its lease.
    let hb = stalled.heartbeat(&[&first]).await;
    assert!(!hb.reregister);
    assert_eq!(hb.cancelled.len(), 1);
    assert_eq!(hb.cancelled[0].lease_id, first.lease_id);

    assert!(other.complete(&second).await, "the current lease completes");
    // SIGCONT: the late completion under the old lease is rejected…
    assert!(
        !stalled.complete(&first).await,
        "a stale lease must be rejected"
    );
    let s = wait_state(&mut jobs, &id, pb::JobState::Succeeded).await;
    // …and the committed result is the current lease's.
    let tasks = c.scheduler().list_workers();
    let by_other = tasks.iter().find(|w| w.record.id == other.id).unwrap();
    assert_eq!(by_other.record.tasks_completed, 1);
    let by_stalled = tasks.iter().find(|w| w.record.id == stalled.id).unwrap();
    assert_eq!(by_stalled.record.tasks_completed, 0);
    assert_eq!(s.frame_keys, second.output_keys);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heartbeats_keep_a_lease_alive() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    submit(&mut jobs, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    let mut idle = SimWorker::register(&c, None).await;
    let t = w.lease().await;
    // Three TTLs of heartbeats: the lease stays, nobody else gets the task.
    let until = Instant::now() + Duration::from_millis(3000);
    while Instant::now() < until {
        let hb = w.heartbeat(&[&t]).await;
        assert!(hb.cancelled.is_empty(), "a renewed lease was cancelled");
        assert!(
            idle.try_lease(100).await.is_none(),
            "a renewed task was re-leased"
        );
    }
    assert!(w.complete(&t).await);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn completion_is_idempotent_per_task_attempt() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    let id = submit(&mut jobs, &full_job(2)).await;
    let mut w = SimWorker::register(&c, None).await;
    let t = w.lease().await;
    assert!(w.complete(&t).await);
    // Retried after a lost acknowledgement: accepted again, counted once.
    assert!(w.complete(&t).await);
    assert!(w.complete(&t).await);
    let s = job(&mut jobs, &id).await;
    assert_eq!(s.frames_done, 1);
    let frames = s.stages.iter().find(|s| s.stage == "frames").unwrap();
    assert_eq!((frames.done, frames.total), (1, 2));
    // A forged attempt number is not the same completion.
    let mut forged = t.clone();
    forged.attempt = 7;
    assert!(!w.complete(&forged).await);
    let t2 = w.lease().await;
    assert!(w.complete(&t2).await);
    wait_state(&mut jobs, &id, pb::JobState::Succeeded).await;
    let workers = c.scheduler().list_workers();
    assert_eq!(workers[0].record.tasks_completed, 2);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stale_epoch_must_register_again() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    submit(&mut jobs, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    let err = w
        .client
        .lease_task(pb::LeaseTaskRequest {
            worker_id: w.id.clone(),
            epoch: w.epoch + 5,
            wait_ms: 10,
            cache_free_bytes: u64::MAX,
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
    let hb = w
        .client
        .heartbeat(pb::HeartbeatRequest {
            worker_id: "w-unknown".into(),
            epoch: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(hb.reregister);
    // A completion from an older session of the same worker is rejected.
    let t = w.lease().await;
    assert!(!w.complete_as(&t, w.epoch - 1).await);
    assert!(w.complete(&t).await);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_reaches_the_worker_in_its_next_heartbeat() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    let id = submit(&mut jobs, &full_job(3)).await;
    let mut w = SimWorker::register(&c, None).await;
    let t = w.lease().await;
    assert!(w.heartbeat(&[&t]).await.cancelled.is_empty());
    let s = jobs
        .cancel_job(pb::CancelJobRequest {
            job_id: id.clone(),
            reason: "test".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.state, pb::JobState::Cancelled as i32);
    assert!(s.reason.contains("test"), "{}", s.reason);
    let hb = w.heartbeat(&[&t]).await;
    assert_eq!(
        hb.cancelled.len(),
        1,
        "the cancelled lease comes back in the heartbeat"
    );
    assert_eq!(hb.cancelled[0].task_id, t.task_id);
    // No more tasks of the cancelled job, and its late completion is not accepted.
    assert!(w.try_lease(200).await.is_none());
    assert!(!w.complete(&t).await);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_low_on_cache_space_gets_no_lease() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    submit(&mut jobs, &full_job(1)).await;
    let mut w = SimWorker::register(&c, None).await;
    let r = w
        .client
        .lease_task(pb::LeaseTaskRequest {
            worker_id: w.id.clone(),
            epoch: w.epoch,
            wait_ms: 200,
            cache_free_bytes: 1 << 20,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        r.task.is_none(),
        "a worker with 1 MiB free must get no work"
    );
    assert!(w.try_lease(200).await.is_some(), "with space it does");
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn long_poll_wakes_when_work_arrives() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut jobs = jobs(&c, None).await;
    let mut w = SimWorker::register(&c, None).await;
    let waiting = tokio::spawn(async move {
        let t = w.try_lease(15_000).await;
        (w, t)
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    submit(&mut jobs, &noop_job(1)).await;
    let (_, t) = tokio::time::timeout(PATIENCE, waiting)
        .await
        .unwrap()
        .unwrap();
    assert!(t.is_some(), "the waiting worker received the new task");
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_known_to_have_exited_loses_its_leases_at_once() {
    let dir = tempfile::tempdir().unwrap();
    // A long lease: only the exit notice can requeue the task in time.
    let c = boot(CoordinatorConfig {
        lease_ttl: Duration::from_secs(30),
        heartbeat_interval: Duration::from_secs(5),
        ..config(dir.path())
    })
    .await;
    let mut jobs = jobs(&c, None).await;
    submit(&mut jobs, &full_job(1)).await;
    let mut dying = SimWorker::register_named(&c, None, "local-0").await;
    let mut alive = SimWorker::register_named(&c, None, "local-1").await;
    let first = dying.lease().await;
    let noticed = Instant::now();
    assert_eq!(c.scheduler().worker_exited("local-0"), 1);
    let second = alive.try_lease(1000).await.expect("the task is free again");
    assert!(noticed.elapsed() < Duration::from_secs(5));
    assert_eq!(second.task_id, first.task_id);
    assert_eq!(second.attempt, 2);
    assert!(alive.complete(&second).await);
    let listed = c.scheduler().list_workers();
    let gone = listed
        .iter()
        .find(|w| w.record.hostname == "local-0")
        .unwrap();
    assert!(!gone.alive, "the exited worker still counts as alive");
    c.shutdown().await.unwrap();
}
