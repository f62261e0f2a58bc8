//! Lease bookkeeping: when each running task's lease expires, and whether a worker's
//! message names the lease its task currently runs under. Pure functions of the given
//! `now` and records, so the TTL and holder rules are testable without a scheduler or a
//! clock.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use super::LeaseRef;
use crate::model::{TaskId, TaskRecord, TaskState};

/// The expiry instant of every running task's lease. A lease lasts one TTL from its grant
/// or its latest renewal.
pub(super) struct LeaseExpiries {
    ttl: Duration,
    expiry_by_task: HashMap<TaskId, Instant>,
}

impl LeaseExpiries {
    pub(super) fn new(ttl: Duration) -> Self {
        LeaseExpiries {
            ttl,
            expiry_by_task: HashMap::new(),
        }
    }

    /// Starts `task_id`'s lease at `now`: it expires one TTL later.
    pub(super) fn grant(&mut self, task_id: &TaskId, now: Instant) {
        self.expiry_by_task.insert(task_id.clone(), now + self.ttl);
    }

    /// Extends `task_id`'s lease to one TTL after `now` (a heartbeat naming it).
    pub(super) fn renew(&mut self, task_id: &TaskId, now: Instant) {
        self.grant(task_id, now);
    }

    /// Makes `task_id`'s lease, if it has one, expire at `now` (its worker is known gone).
    pub(super) fn expire(&mut self, task_id: &TaskId, now: Instant) {
        if let Some(expiry) = self.expiry_by_task.get_mut(task_id) {
            *expiry = now;
        }
    }

    /// Forgets `task_id`'s lease (the task is no longer running).
    pub(super) fn remove(&mut self, task_id: &TaskId) {
        self.expiry_by_task.remove(task_id);
    }

    /// The tasks whose lease has expired at `now` (an expiry at `now` included), sorted by
    /// task id so they are handled in a deterministic order.
    pub(super) fn expired(&self, now: Instant) -> Vec<TaskId> {
        let mut expired: Vec<TaskId> = self
            .expiry_by_task
            .iter()
            .filter(|(_, expiry)| **expiry <= now)
            .map(|(id, _)| id.clone())
            .collect();
        expired.sort();
        expired
    }
}

/// Whether `task` is running under the lease `lease` names, held by `worker_id` (from any
/// session).
pub(super) fn held_by(task: &TaskRecord, worker_id: &str, lease: &LeaseRef) -> bool {
    task.state == TaskState::Running
        && task.attempt == lease.attempt
        && task
            .lease
            .as_ref()
            .is_some_and(|l| l.lease_id == lease.lease_id && l.worker_id == worker_id)
}

/// Whether a message from `worker_id`'s session `epoch` naming `lease` may act on `task`:
/// the worker holds the task's current lease, from the session it was granted (or re-bound)
/// in or a later one, and `epoch` is not newer than the worker's current session
/// (`worker_epoch`, `None` for an unknown worker).
pub(super) fn is_current(
    task: Option<&TaskRecord>,
    worker_epoch: Option<u64>,
    worker_id: &str,
    epoch: u64,
    lease: &LeaseRef,
) -> bool {
    task.is_some_and(|t| {
        held_by(t, worker_id, lease) && t.lease.as_ref().is_some_and(|l| epoch >= l.epoch)
    }) && worker_epoch.is_some_and(|current| epoch <= current)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Lease, TaskKind};

    const TTL: Duration = Duration::from_secs(10);

    fn secs(n: u64) -> Duration {
        Duration::from_secs(n)
    }

    #[test]
    fn a_lease_expires_exactly_one_ttl_after_its_grant() {
        let t0 = Instant::now();
        let mut leases = LeaseExpiries::new(TTL);
        leases.grant(&TaskId::from("t1"), t0);
        assert!(leases.expired(t0).is_empty());
        assert!(
            leases
                .expired(t0 + TTL - Duration::from_nanos(1))
                .is_empty()
        );
        assert_eq!(leases.expired(t0 + TTL), vec!["t1".to_string()]);
        assert_eq!(leases.expired(t0 + TTL + secs(1)), vec!["t1".to_string()]);
    }

    #[test]
    fn renewing_extends_a_lease_from_the_renewal() {
        let t0 = Instant::now();
        let mut leases = LeaseExpiries::new(TTL);
        leases.grant(&TaskId::from("t1"), t0);
        leases.renew(&TaskId::from("t1"), t0 + secs(5));
        assert!(leases.expired(t0 + TTL).is_empty());
        assert!(
            leases
                .expired(t0 + secs(5) + TTL - Duration::from_nanos(1))
                .is_empty()
        );
        assert_eq!(leases.expired(t0 + secs(5) + TTL), vec!["t1".to_string()]);
    }

    #[test]
    fn expire_and_remove() {
        let t0 = Instant::now();
        let mut leases = LeaseExpiries::new(TTL);
        leases.grant(&TaskId::from("t1"), t0);
        leases.grant(&TaskId::from("t2"), t0);
        leases.expire(&TaskId::from("t1"), t0 + secs(1));
        leases.expire(&TaskId::from("unknown"), t0 + secs(1));
        assert_eq!(leases.expired(t0 + secs(1)), vec!["t1".to_string()]);
        leases.remove(&TaskId::from("t1"));
        assert!(leases.expired(t0 + secs(1)).is_empty());
        assert_eq!(leases.expired(t0 + TTL), vec!["t2".to_string()]);
    }

    #[test]
    fn expired_leases_are_sorted_by_task_id() {
        let t0 = Instant::now();
        let mut leases = LeaseExpiries::new(TTL);
        for id in ["job-2.7", "job-1.3", "job-2.10", "job-1.1", "job-3.5"] {
            leases.grant(&TaskId::from(id), t0);
        }
        leases.renew(&TaskId::from("job-3.5"), t0 + secs(1));
        assert_eq!(
            leases.expired(t0 + TTL),
            vec!["job-1.1", "job-1.3", "job-2.10", "job-2.7"]
        );
    }

    fn running_task(worker_id: &str, lease_id: &str, attempt: u32, epoch: u64) -> TaskRecord {
        TaskRecord {
            id: "job-1.1".into(),
            job_id: "job-1".into(),
            kind: TaskKind::RayTrace,
            stage: "frames".into(),
            params_json: String::new(),
            input_keys: Vec::new(),
            output_keys: Vec::new(),
            priority: 0,
            seq: 1,
            state: TaskState::Running,
            attempt,
            failures: 0,
            max_attempts: 0,
            lease: Some(Lease {
                lease_id: lease_id.into(),
                worker_id: worker_id.into(),
                epoch,
                granted_unix_ms: 0,
            }),
            failed_workers: Vec::new(),
            completed_attempt: 0,
            result_json: String::new(),
            error: None,
            worker_id: Some(worker_id.into()),
            cpu_seconds: 0.0,
            wall_seconds: 0.0,
        }
    }

    fn lease_ref(lease_id: &str, attempt: u32) -> LeaseRef {
        LeaseRef {
            lease_id: lease_id.into(),
            task_id: "job-1.1".into(),
            attempt,
        }
    }

    #[test]
    fn the_holder_in_the_granting_or_a_later_session_is_current() {
        let task = running_task("w1", "l-1", 2, 3);
        let lease = lease_ref("l-1", 2);
        assert!(held_by(&task, "w1", &lease));
        assert!(is_current(Some(&task), Some(3), "w1", 3, &lease));
        assert!(is_current(Some(&task), Some(4), "w1", 4, &lease));
    }

    #[test]
    fn a_stale_epoch_is_not_current() {
        let task = running_task("w1", "l-1", 2, 3);
        let lease = lease_ref("l-1", 2);
        assert!(
            !is_current(Some(&task), Some(3), "w1", 2, &lease),
            "before the grant"
        );
        assert!(
            !is_current(Some(&task), Some(3), "w1", 4, &lease),
            "newer than the worker's session"
        );
        assert!(
            !is_current(Some(&task), None, "w1", 3, &lease),
            "unknown worker"
        );
    }

    #[test]
    fn another_worker_lease_or_attempt_is_not_current() {
        let task = running_task("w1", "l-1", 2, 3);
        assert!(!held_by(&task, "w2", &lease_ref("l-1", 2)));
        assert!(!is_current(
            Some(&task),
            Some(3),
            "w2",
            3,
            &lease_ref("l-1", 2)
        ));
        assert!(!is_current(
            Some(&task),
            Some(3),
            "w1",
            3,
            &lease_ref("l-2", 2)
        ));
        assert!(!is_current(
            Some(&task),
            Some(3),
            "w1",
            3,
            &lease_ref("l-1", 1)
        ));
        assert!(!is_current(None, Some(3), "w1", 3, &lease_ref("l-1", 2)));
    }

    #[test]
    fn a_task_that_is_not_running_has_no_current_lease() {
        let lease = lease_ref("l-1", 2);
        for state in [TaskState::Queued, TaskState::Succeeded, TaskState::Failed] {
            let task = TaskRecord {
                state,
                ..running_task("w1", "l-1", 2, 3)
            };
            assert!(!held_by(&task, "w1", &lease));
            assert!(!is_current(Some(&task), Some(3), "w1", 3, &lease));
        }
    }
}
