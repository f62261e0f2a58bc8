//! Store conformance: the in-memory and SQLite stores behave the same (upserts, atomic
//! batches, unique idempotency keys, load order); SQLite keeps it all across reopening.

use glimpse_coordinator::model::*;
use glimpse_coordinator::store::{MemoryStore, Mutation, SqliteStore, Store, StoreError};

fn job(id: &str, seq: u64, key: &str) -> JobRecord {
    JobRecord {
        id: id.into(),
        name: id.into(),
        idempotency_key: Some(key.to_string()).filter(|k| !k.is_empty()),
        job_toml: "mode = \"noop\"\nframes = 2\n".into(),
        base_dir: String::new(),
        mode: glimpse_common::job::Mode::Noop,
        frames: 2,
        priority: 0,
        seq,
        state: JobState::Queued,
        reason: None,
        submitted_unix_ms: 1,
        finished_unix_ms: 0,
        frame_keys: vec![None; 2],
        plan_state: String::new(),
        display_exposure: None,
    }
}

fn task(id: &str, job: &str, seq: u64) -> TaskRecord {
    TaskRecord {
        id: id.into(),
        job_id: job.into(),
        kind: TaskKind::RayTrace,
        stage: "frames".into(),
        params_json: "{\"kind\":\"noop\"}".into(),
        input_keys: vec![],
        output_keys: vec![glimpse_common::cache::CacheKey::derive(
            "frame",
            &[id.as_bytes()],
        )],
        priority: 0,
        seq,
        state: TaskState::Queued,
        attempt: 0,
        failures: 0,
        max_attempts: 0,
        lease: None,
        failed_workers: vec![],
        completed_attempt: 0,
        result_json: String::new(),
        error: None,
        worker_id: None,
        cpu_seconds: 0.0,
        wall_seconds: 0.0,
    }
}

fn conformance(store: &mut dyn Store) {
    assert_eq!(store.load().unwrap().jobs.len(), 0);
    // A job with its tasks and an event, in one batch.
    store
        .commit(&[
            Mutation::PutJob(job("j1", 1, "key-1")),
            Mutation::PutTask(task("t2", "j1", 2)),
            Mutation::PutTask(task("t1", "j1", 1)),
            Mutation::AppendEvent(EventRecord {
                job_id: "j1".into(),
                sequence: 1,
                body: EventBody::Log(LogLine {
                    unix_ms: 5,
                    level: LogLevel::Info,
                    message: "hello".into(),
                    worker_id: None,
                    task_id: None,
                }),
            }),
        ])
        .unwrap();
    // Upsert: a task's later state replaces the earlier one.
    let mut t1 = task("t1", "j1", 1);
    t1.state = TaskState::Running;
    t1.attempt = 1;
    t1.lease = Some(Lease {
        lease_id: "l1".into(),
        worker_id: "w1".into(),
        epoch: 3,
        granted_unix_ms: 9,
    });
    store.commit(&[Mutation::PutTask(t1.clone())]).unwrap();
    store
        .commit(&[Mutation::PutWorker(WorkerRecord {
            id: "w1".into(),
            hostname: "h".into(),
            address: "10.0.0.7".into(),
            threads: 2,
            capabilities: vec![TaskKind::RayTrace],
            epoch: 3,
            tasks_completed: 0,
            tasks_failed: 0,
        })])
        .unwrap();

    // A second job reusing the key fails, and nothing of its batch is applied.
    let err = store
        .commit(&[
            Mutation::PutTask(task("t9", "j2", 9)),
            Mutation::PutJob(job("j2", 2, "key-1")),
        ])
        .unwrap_err();
    match err {
        StoreError::DuplicateIdempotencyKey { key, job_id } => {
            assert_eq!(key, "key-1");
            assert_eq!(job_id, "j1");
        }
        other => panic!("expected a duplicate key error, got {other}"),
    }
    // The same job rewriting its own key is fine; jobs without a key never conflict.
    let mut j1 = job("j1", 1, "key-1");
    j1.state = JobState::Running;
    store
        .commit(&[
            Mutation::PutJob(j1.clone()),
            Mutation::PutJob(job("j3", 3, "")),
            Mutation::PutJob(job("j4", 4, "")),
        ])
        .unwrap();

    let snap = store.load().unwrap();
    let ids: Vec<&str> = snap.jobs.iter().map(|j| j.id.as_str()).collect();
    assert_eq!(ids, ["j1", "j3", "j4"], "jobs in submission order, no j2");
    assert_eq!(snap.jobs[0], j1);
    let tids: Vec<&str> = snap.tasks.iter().map(|t| t.id.as_str()).collect();
    assert_eq!(tids, ["t1", "t2"], "tasks in creation order, no t9");
    assert_eq!(snap.tasks[0], t1);
    assert_eq!(snap.workers.len(), 1);
    assert_eq!(snap.workers[0].epoch, 3);
    assert_eq!(snap.events.len(), 1);
}

#[test]
fn memory_store_conforms() {
    conformance(&mut MemoryStore::default());
}

#[test]
fn sqlite_store_conforms_and_persists() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.db");
    let before = {
        let mut store = SqliteStore::open(&path).unwrap();
        conformance(&mut store);
        store.load().unwrap()
    };
    let mut reopened = SqliteStore::open(&path).unwrap();
    assert_eq!(reopened.load().unwrap(), before);
    let mode: String = rusqlite::Connection::open(&path)
        .unwrap()
        .query_row("PRAGMA journal_mode", [], |r| r.get(0))
        .unwrap();
    assert_eq!(mode.to_lowercase(), "wal");
}

#[test]
fn a_second_store_on_one_state_file_is_refused_naming_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.db");
    let first = SqliteStore::open(&path).unwrap();
    let err = match SqliteStore::open(&path) {
        Ok(_) => panic!("two stores opened one state file"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("in use by another coordinator"), "{err}");
    assert!(
        err.contains(&format!("pid {}", std::process::id())),
        "the holder is not named: {err}"
    );
    assert!(err.contains(&path.display().to_string()), "{err}");
    // The lock goes with its holder.
    drop(first);
    SqliteStore::open(&path).expect("reopen after the holder closed");
}
