//! The job API: authentication, validation, idempotent submission, watching (snapshot, then
//! events, closed at the end), many concurrent clients, frames already cached, health,
//! reflection and metrics.

use std::time::{Duration, Instant};

use crate::common::*;
use glimpse_common::rpc::Secret;
use glimpse_coordinator::server::CoordinatorConfig;
use glimpse_proto::pb;

fn secured(dir: &std::path::Path) -> CoordinatorConfig {
    CoordinatorConfig {
        submit_token: Some(Secret::new("submit-secret")),
        worker_token: Some(Secret::new("worker-secret")),
        ..config(dir)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_or_missing_tokens_are_unauthenticated() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(secured(dir.path())).await;
    let list = pb::ListJobsRequest::default();
    for token in [None, Some("nope"), Some("worker-secret")] {
        let err = jobs(&c, token)
            .await
            .list_jobs(list.clone())
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated, "token {token:?}");
    }
    assert!(
        jobs(&c, Some("submit-secret"))
            .await
            .list_jobs(list)
            .await
            .is_ok()
    );
    let reg = pb::RegisterRequest {
        cache_id: c.cache_id().to_string(),
        ..Default::default()
    };
    for token in [None, Some("nope"), Some("submit-secret")] {
        let err = workers(&c, token)
            .await
            .register(reg.clone())
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated, "token {token:?}");
        assert!(
            !err.message().contains("secret"),
            "the message leaks a token"
        );
    }
    assert!(
        workers(&c, Some("worker-secret"))
            .await
            .register(reg)
            .await
            .is_ok()
    );
    // The config can be logged: tokens do not print.
    assert!(!format!("{:?}", secured(dir.path())).contains("secret\""));
    assert!(!format!("{:?}", secured(dir.path())).contains("submit-secret"));
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_jobs_are_invalid_arguments_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    for (toml, field) in [
        ("scene = \"a.gltf\"\nframes = 0\n", "frames"),
        ("scene = \"a.gltf\"\n", "frames"),
        ("frames = 2\n", "scene"),
        ("scene = \"a.gltf\"\nframes = 2\nmode = \"quick\"\n", "mode"),
        ("scene = \"a.gltf\"\nframes = 2\nsize = [640]\n", "size"),
    ] {
        let err = j
            .submit_job(pb::SubmitJobRequest {
                job_toml: toml.into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{toml}");
        assert!(
            err.message().contains(&format!("`{field}`")),
            "{toml}: {}",
            err.message()
        );
    }
    // Errors found by the full job model and the scene loader name their field too.
    for (toml, field) in [
        (format!("fps = -1.0\n{}", full_job(2)), "fps"),
        (
            "scene = \"/nonexistent/box.obj\"\nmode = \"full\"\nframes = 2\n".to_string(),
            "scene",
        ),
    ] {
        let err = j
            .submit_job(pb::SubmitJobRequest {
                job_toml: toml.clone(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{toml}");
        assert!(
            err.message().contains(&format!("`{field}`")),
            "{toml}: {}",
            err.message()
        );
    }
    let err = j
        .submit_job(pb::SubmitJobRequest {
            job_toml: "scene = [\n".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("line"), "{}", err.message());
    let err = j
        .submit_job(pb::SubmitJobRequest {
            job_toml: full_job(1),
            base_dir: "relative/dir".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(err.message().contains("base_dir"), "{}", err.message());
    assert!(
        j.list_jobs(pb::ListJobsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .jobs
            .is_empty()
    );
    let err = j
        .get_job(pb::GetJobRequest {
            job_id: "job-x".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn warnings_name_the_job_file_the_client_gave() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    // The box has no mirror: `max_specular_depth` is unused, and said so.
    let toml = format!("{}[render]\nmax_specular_depth = 3\n", full_job(1));
    let r = jobs(&c, None)
        .await
        .submit_job(pb::SubmitJobRequest {
            job_toml: toml,
            base_dir: dir.path().display().to_string(),
            job_file: "walk.toml".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let warning = r
        .warnings
        .iter()
        .find(|w| w.contains("max_specular_depth"))
        .unwrap_or_else(|| panic!("no warning: {:?}", r.warnings));
    assert!(warning.contains("walk.toml"), "{warning}");
    assert!(!warning.contains("job.toml"), "{warning}");
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn noop_jobs_are_refused_unless_the_coordinator_allows_them() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(CoordinatorConfig {
        allow_noop_jobs: false,
        ..config(dir.path())
    })
    .await;
    let err = jobs(&c, None)
        .await
        .submit_job(pb::SubmitJobRequest {
            job_toml: noop_job(2),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("field `mode`"), "{err:?}");
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_idempotency_key_returns_the_same_job_even_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let request = pb::SubmitJobRequest {
        job_toml: full_job(2),
        idempotency_key: "render-42".into(),
        ..Default::default()
    };
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let first = j.submit_job(request.clone()).await.unwrap().into_inner();
    assert!(first.created);
    let again = j.submit_job(request.clone()).await.unwrap().into_inner();
    assert!(!again.created);
    assert_eq!(again.job_id, first.job_id);
    let other = j
        .submit_job(pb::SubmitJobRequest {
            idempotency_key: "render-43".into(),
            ..request.clone()
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(other.job_id, first.job_id);
    // The key with another job is an error naming the key, never the old job.
    for changed in [
        pb::SubmitJobRequest {
            job_toml: full_job(3),
            ..request.clone()
        },
        pb::SubmitJobRequest {
            priority: 5,
            ..request.clone()
        },
    ] {
        let err = j.submit_job(changed).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::AlreadyExists, "{err:?}");
        assert!(err.message().contains("idempotency_key"), "{err:?}");
        assert!(err.message().contains("render-42"), "{err:?}");
    }
    drop(j);
    c.shutdown().await.unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let after = j.submit_job(request).await.unwrap().into_inner();
    assert_eq!(
        (after.job_id.as_str(), after.created),
        (first.job_id.as_str(), false)
    );
    assert_eq!(
        j.list_jobs(pb::ListJobsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .jobs
            .len(),
        2
    );
    c.shutdown().await.unwrap();
}

/// Drains a watch stream; returns its events.
async fn watch_all(mut j: Jobs, id: String) -> Vec<pb::JobEvent> {
    let mut stream = j
        .watch_job(pb::WatchJobRequest {
            job_id: id,
            backlog_lines: 0,
        })
        .await
        .expect("watch")
        .into_inner();
    let mut events = Vec::new();
    while let Some(e) = tokio::time::timeout(PATIENCE, stream.message())
        .await
        .expect("the watch stream stalled")
        .expect("watch stream error")
    {
        events.push(e);
    }
    events
}

fn final_state(events: &[pb::JobEvent]) -> Option<i32> {
    events.iter().rev().find_map(|e| match &e.event {
        Some(pb::job_event::Event::Progress(s) | pb::job_event::Event::Snapshot(s)) => {
            Some(s.state)
        }
        _ => None,
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watchers_get_a_snapshot_then_events_until_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(3)).await;
    let watcher = tokio::spawn(watch_all(jobs(&c, None).await, id.clone()));
    let mut w = SimWorker::register(&c, None).await;
    // Give the watcher time to subscribe (if it has not, it still gets a snapshot).
    tokio::time::sleep(Duration::from_millis(100)).await;
    for _ in 0..3 {
        let t = w.lease().await;
        assert!(w.complete(&t).await);
    }
    let events = watcher.await.unwrap();
    assert!(
        matches!(events[0].event, Some(pb::job_event::Event::Snapshot(_))),
        "first event must be a snapshot"
    );
    assert_eq!(final_state(&events), Some(pb::JobState::Succeeded as i32));
    let seqs: Vec<u64> = events.iter().skip(1).map(|e| e.sequence).collect();
    // Live events (after the backlog replay) are in order.
    let live: Vec<u64> = seqs
        .iter()
        .copied()
        .filter(|s| *s > events[0].sequence)
        .collect();
    assert!(live.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // A watcher joining after the end gets the final snapshot and the stream closes.
    let late = watch_all(jobs(&c, None).await, id.clone()).await;
    assert!(matches!(
        late[0].event,
        Some(pb::job_event::Event::Snapshot(_))
    ));
    assert_eq!(final_state(&late), Some(pb::JobState::Succeeded as i32));
    assert!(
        late.iter().any(|e| matches!(&e.event,
        Some(pb::job_event::Event::Log(l)) if l.message.contains("job succeeded"))),
        "the backlog carries the job's log"
    );
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hundred_submissions_and_hundred_watchers_all_complete() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let channel = channel(&c).await;
    let mk = || {
        glimpse_proto::pb::job_service_client::JobServiceClient::with_interceptor(
            channel.clone(),
            glimpse_common::rpc::AttachToken::default(),
        )
    };
    let mut submits = Vec::new();
    for i in 0..100 {
        let mut j = mk();
        submits.push(tokio::spawn(async move {
            j.submit_job(pb::SubmitJobRequest {
                job_toml: noop_job(2),
                idempotency_key: format!("k{i}"),
                ..Default::default()
            })
            .await
            .map(|r| r.into_inner().job_id)
        }));
    }
    let mut ids = Vec::new();
    for s in submits {
        ids.push(s.await.unwrap().expect("every submission succeeds"));
    }
    let unique: std::collections::HashSet<_> = ids.iter().collect();
    assert_eq!(unique.len(), 100);
    let watchers: Vec<_> = ids
        .iter()
        .map(|id| tokio::spawn(watch_all(mk(), id.clone())))
        .collect();
    let mut sims = Vec::new();
    for _ in 0..4 {
        sims.push(SimWorker::register(&c, None).await);
    }
    let runners: Vec<_> = sims
        .into_iter()
        .map(|mut w| {
            tokio::spawn(async move {
                let mut n = 0;
                while let Some(t) = w.try_lease(300).await {
                    assert!(w.complete(&t).await);
                    n += 1;
                    assert!(n <= 200);
                }
                n
            })
        })
        .collect();
    let mut total = 0;
    for r in runners {
        total += r.await.unwrap();
    }
    assert_eq!(total, 200, "every task ran exactly once");
    for w in watchers {
        let events = w.await.unwrap();
        assert_eq!(final_state(&events), Some(pb::JobState::Succeeded as i32));
    }
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_already_in_the_cache_are_not_recomputed() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(config(dir.path())).await;
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &full_job(3)).await;
    let mut w = SimWorker::register(&c, None).await;
    let t = w.lease().await;
    // The worker writes its frame to the cache, then completes.
    assert!(w.complete(&t).await);
    jobs(&c, None)
        .await
        .cancel_job(pb::CancelJobRequest {
            job_id: id,
            reason: String::new(),
        })
        .await
        .unwrap();
    // The same job again: the cached frame is skipped, the other two are computed.
    let id2 = submit(&mut j, &full_job(3)).await;
    let s = job(&mut j, &id2).await;
    assert_eq!(s.frames_done, 1);
    assert!(s.frame_keys.contains(&t.output_keys[0]));
    let mut leased = Vec::new();
    while let Some(t2) = w.try_lease(200).await {
        assert_ne!(
            t2.output_keys, t.output_keys,
            "a cached frame was recomputed"
        );
        leased.push(t2.clone());
        assert!(w.complete(&t2).await);
        assert!(leased.len() <= 2);
    }
    assert_eq!(leased.len(), 2);
    wait_state(&mut j, &id2, pb::JobState::Succeeded).await;
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reflection_and_metrics_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(CoordinatorConfig {
        metrics_listen: Some("127.0.0.1:0".parse().unwrap()),
        ..secured(dir.path())
    })
    .await;
    // Health needs no token (probes).
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel(&c).await);
    for service in ["", "glimpse.v1.JobService", "glimpse.v1.WorkerService"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    }
    // Reflection lists our services (what `grpcurl list` shows).
    {
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let mut reflection = ServerReflectionClient::new(channel(&c).await);
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut stream = reflection
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner();
        let response = stream.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
            panic!("unexpected reflection answer {response:?}");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in [
            "glimpse.v1.JobService",
            "glimpse.v1.WorkerService",
            "grpc.health.v1.Health",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
        }
    }
    // Some traffic, then the counters show it.
    let mut j = jobs(&c, Some("submit-secret")).await;
    let id = submit(&mut j, &noop_job(2)).await;
    let mut w = SimWorker::register(&c, Some("worker-secret")).await;
    for _ in 0..2 {
        let t = w.lease().await;
        assert!(w.complete(&t).await);
    }
    wait_state(&mut j, &id, pb::JobState::Succeeded).await;
    let addr = c.metrics_addr().unwrap();
    let body = {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        let mut out = String::new();
        let deadline = Instant::now() + PATIENCE;
        tokio::time::timeout_at(deadline.into(), s.read_to_string(&mut out))
            .await
            .unwrap()
            .unwrap();
        out
    };
    assert!(body.starts_with("HTTP/1.1 200"), "{body}");
    for metric in [
        "glimpse_tasks_dispatched_total",
        "glimpse_tasks_completed_total",
        "glimpse_queue_depth",
        "glimpse_workers_alive",
        "glimpse_task_duration_seconds",
    ] {
        assert!(
            body.contains(metric),
            "{metric} missing from /metrics:\n{body}"
        );
    }
    c.shutdown().await.unwrap();
}
