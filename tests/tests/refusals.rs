//! Set-ups that would lose or corrupt work are refused at start, with a message that names
//! the cause: a second coordinator on a state file that one already uses, and a worker that
//! does not see the coordinator's frame cache.

use std::time::Duration;

use glimpse_tests::*;

#[test]
fn a_second_coordinator_on_one_state_file_refuses_to_start_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let options = CoordinatorOptions::in_dir(dir);
    let first = Coordinator::start(options.clone(), dir, "first").unwrap();
    let second = CoordinatorOptions {
        port: free_port(),
        ..options.clone()
    };
    let err = match Coordinator::start(second, dir, "second") {
        Ok(_) => panic!("two coordinators run on one state file"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("in use by another coordinator"), "{err}");
    assert!(
        err.contains(&format!("pid {}", first.process.pid())),
        "the holder is not named: {err}"
    );
    // The first one is unharmed.
    assert!(std::net::TcpStream::connect(("127.0.0.1", options.port)).is_ok());
}

#[test]
fn a_worker_that_does_not_see_the_coordinators_cache_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let options = CoordinatorOptions::in_dir(dir);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator").unwrap();
    // A private folder (a wrong --cache, an unmounted share), and another cache's id.
    let elsewhere = dir.join("private-cache");
    let foreign = dir.join("foreign-cache");
    glimpse_common::cache::FrameCache::open(&foreign)
        .unwrap()
        .ensure_id()
        .unwrap();
    for (name, cache) in [("private", &elsewhere), ("foreign", &foreign)] {
        let mut worker =
            start_worker(&coordinator.url(), &WorkerOptions::new(cache), dir, name).unwrap();
        let status = worker
            .wait_timeout(Duration::from_secs(30))
            .unwrap_or_else(|| panic!("{name}: a worker with the wrong cache kept running"));
        let log = worker.log_text();
        assert_eq!(status.code(), Some(3), "{name}: {log}");
        assert!(
            log.contains("does not see the shared frame cache"),
            "{name}: {log}"
        );
    }
    // The right cache is accepted.
    let mut worker = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        dir,
        "right",
    )
    .unwrap();
    assert!(
        worker.wait_for_log("registered", Duration::from_secs(30)),
        "{}",
        worker.log_text()
    );
    assert!(worker.is_running());
}
