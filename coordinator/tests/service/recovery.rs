//! Coordinator restart: state comes back from the SQLite file; running tasks wait one TTL
//! for their worker to re-register, then requeue; completed tasks stay completed.

use std::time::{Duration, Instant};

use crate::common::*;
use glimpse_proto::pb;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_recovers_jobs_tasks_and_leases() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(4)).await;
    let mut a = SimWorker::register(&c, None).await;
    let mut b = SimWorker::register(&c, None).await;
    let done = a.lease().await;
    assert!(a.complete(&done).await);
    let held = a.lease().await; // a keeps running this one across the restart
    let orphan = b.lease().await; // b dies with the coordinator
    drop(j);
    c.shutdown().await.unwrap();

    // Start again on the same file.
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let s = job(&mut j, &id).await;
    assert_eq!(s.state, pb::JobState::Running as i32);
    assert_eq!(s.frames_done, 1, "the completed frame stays completed");
    let frames = s.stages.iter().find(|s| s.stage == "frames").unwrap();
    assert_eq!((frames.done, frames.running, frames.total), (1, 2, 4));
    // Worker counters are journalled with the results they count.
    let listed = j
        .list_workers(pb::ListWorkersRequest {})
        .await
        .unwrap()
        .into_inner()
        .workers;
    let counted = listed.iter().find(|w| w.worker_id == a.id).unwrap();
    assert_eq!((counted.tasks_completed, counted.tasks_failed), (1, 0));
    // Where it registered from survives the restart too.
    assert_eq!(counted.address, "127.0.0.1");

    // a's old session is unknown to the new process: its heartbeat asks it to re-register…
    a.client = workers(&c, None).await;
    let hb = a.heartbeat(&[&held]).await;
    assert!(
        hb.reregister,
        "a worker from before the restart must re-register"
    );
    // …and it does, keeping the lease it still holds.
    let r = a
        .client
        .register(pb::RegisterRequest {
            hostname: "sim".into(),
            threads: 1,
            capabilities: vec![pb::TaskKind::RayTrace as i32],
            previous_worker_id: a.id.clone(),
            held_leases: vec![lease_ref(&held)],
            cache_id: c.cache_id().to_string(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.worker_id, a.id, "the worker keeps its id");
    assert!(r.epoch > a.epoch, "a new session epoch");
    a.epoch = r.epoch;
    assert!(a.heartbeat(&[&held]).await.cancelled.is_empty());
    // a keeps heartbeating its lease (as the real worker does) while the test goes on.
    let beating = {
        let (mut client, id, epoch, lease) =
            (a.client.clone(), a.id.clone(), a.epoch, lease_ref(&held));
        tokio::spawn(async move {
            loop {
                let r = client
                    .heartbeat(pb::HeartbeatRequest {
                        worker_id: id.clone(),
                        epoch,
                        leases: vec![lease.clone()],
                        cache_free_bytes: u64::MAX,
                    })
                    .await
                    .unwrap()
                    .into_inner();
                assert!(r.cancelled.is_empty(), "the held lease was cancelled");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };

    // b never comes back: its task is requeued after one TTL, not before; the task that
    // was still queued is available at once.
    let restarted = Instant::now();
    let mut fresh = SimWorker::register(&c, None).await;
    let queued = fresh.lease().await;
    assert_ne!(queued.task_id, orphan.task_id);
    assert_ne!(queued.task_id, held.task_id);
    assert!(fresh.complete(&queued).await);
    let t = fresh.lease().await;
    let waited = restarted.elapsed();
    assert_eq!(t.task_id, orphan.task_id, "the orphaned task is requeued");
    assert!(t.attempt > orphan.attempt);
    assert!(
        waited >= Duration::from_millis(700),
        "requeued after {waited:?}, before its worker had one TTL to return"
    );
    // The re-registered worker's completion is accepted; the rest finishes.
    assert!(!beating.is_finished(), "the heartbeat loop failed");
    beating.abort();
    assert!(a.complete(&held).await);
    assert!(fresh.complete(&t).await);
    let s = wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    assert!(s.frame_keys.iter().all(|k| !k.is_empty()));
    drop(j);
    c.shutdown().await.unwrap();

    // And once more: a finished job stays finished.
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    assert_eq!(job(&mut j, &id).await.state, pb::JobState::Succeeded as i32);
    let mut w = SimWorker::register(&c, None).await;
    assert!(w.try_lease(200).await.is_none(), "nothing is recomputed");
    c.shutdown().await.unwrap();
}

/// The job's one display exposure (docs/display.md) is resolved at submission, journalled, and
/// handed to every task — before and after a restart — so no worker probes it again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_display_exposure_is_resolved_once_and_journalled_with_the_job() {
    let dir = tempfile::tempdir().unwrap();
    let toml = full_job(3);
    let spec =
        glimpse_common::job::JobSpec::parse(&toml, std::path::Path::new("/work/jobs/job.toml"))
            .unwrap();
    let probed = glimpse_worker::render::exposure::job_display(&spec)
        .unwrap()
        .transform
        .exposure;
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &toml).await;
    let fixed = submit(&mut j, &format!("{toml}\n[display]\nexposure = 2.5\n")).await;
    assert_eq!(job(&mut j, &id).await.display_exposure, Some(probed));
    assert_eq!(job(&mut j, &fixed).await.display_exposure, Some(2.5));
    let mut w = SimWorker::register(&c, None).await;
    let first = w.lease().await;
    assert_eq!(first.job_id, id);
    assert_eq!(first.display_exposure, Some(probed));
    drop(j);
    c.shutdown().await.unwrap();

    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    assert_eq!(job(&mut j, &id).await.display_exposure, Some(probed));
    let mut w = SimWorker::register(&c, None).await;
    let next = w.lease().await;
    assert_eq!(next.job_id, id);
    assert_eq!(next.display_exposure, Some(probed));
}
