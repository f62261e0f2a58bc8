//! The dispatch index: the queue of tasks waiting for a worker, in dispatch order, with the
//! per-kind queue depths and which worker produced each cache key. Kept apart from the
//! scheduler's state so the choice of the next task ([`DispatchIndex::pick`]) is a pure
//! function of the queue, the producers and an eligibility test, and can be tested alone.

use std::cmp::Reverse;
use std::collections::{BTreeSet, HashMap};

use glimpse_common::cache::CacheKey;

use crate::model::{TaskId, TaskKind, WorkerId};

/// Candidates of equal priority scanned for a cache-locality match.
const AFFINITY_SCAN: usize = 16;

/// A queued task's place in the dispatch order: higher priority first, then the job's
/// submission order, then the task's creation order (FIFO). Fields compare in this order.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(super) struct QueueKey {
    priority: Reverse<i32>,
    job_seq: u64,
    task_seq: u64,
    task_id: TaskId,
}

impl QueueKey {
    pub(super) fn new(priority: i32, job_seq: u64, task_seq: u64, task_id: TaskId) -> Self {
        QueueKey {
            priority: Reverse(priority),
            job_seq,
            task_seq,
            task_id,
        }
    }

    pub(super) fn task_id(&self) -> &TaskId {
        &self.task_id
    }
}

/// The queued tasks in dispatch order and what choosing among them consults.
#[derive(Default)]
pub(super) struct DispatchIndex {
    queue: BTreeSet<QueueKey>,
    queued_by_kind: [u64; TaskKind::ALL.len()],
    /// Which worker wrote each cache key (for locality).
    producer_of_key: HashMap<CacheKey, WorkerId>,
}

impl DispatchIndex {
    /// Queues a task of `kind`.
    pub(super) fn push(&mut self, key: QueueKey, kind: TaskKind) {
        if self.queue.insert(key) {
            self.queued_by_kind[kind.index()] += 1;
        }
    }

    /// Takes a task of `kind` off the queue; returns whether it was queued.
    pub(super) fn remove(&mut self, key: &QueueKey, kind: TaskKind) -> bool {
        let removed = self.queue.remove(key);
        if removed {
            self.queued_by_kind[kind.index()] -= 1;
        }
        removed
    }

    /// Tasks queued, of every kind.
    #[cfg(test)]
    pub(super) fn len(&self) -> usize {
        self.queue.len()
    }

    /// Tasks of `kind` queued.
    pub(super) fn queued(&self, kind: TaskKind) -> u64 {
        self.queued_by_kind[kind.index()]
    }

    /// Sets the `glimpse_queue_depth` gauge of `kind` to the current depth.
    pub(super) fn publish_queue_depth(&self, kind: TaskKind) {
        metrics::gauge!("glimpse_queue_depth", "kind" => kind.as_str())
            .set(self.queued(kind) as f64);
    }

    /// Remembers that `worker_id` wrote the cache entry `key`.
    pub(super) fn record_producer(&mut self, key: CacheKey, worker_id: WorkerId) {
        self.producer_of_key.insert(key, worker_id);
    }

    /// The task `worker_id` should run next: the first queued task `eligible` accepts, unless
    /// one of the first [`AFFINITY_SCAN`] eligible candidates of the same priority has no
    /// inputs or an input the worker produced (cache locality), which is taken instead.
    /// `inputs_of` gives a queued task's input cache keys; both closures get task ids.
    pub(super) fn pick<'a>(
        &self,
        worker_id: &str,
        inputs_of: impl Fn(&TaskId) -> &'a [CacheKey],
        mut eligible: impl FnMut(&TaskId) -> bool,
    ) -> Option<QueueKey> {
        let mut chosen: Option<&QueueKey> = None;
        let mut scanned = 0;
        for key in &self.queue {
            if let Some(first) = chosen
                && (key.priority != first.priority || scanned >= AFFINITY_SCAN)
            {
                break;
            }
            if !eligible(&key.task_id) {
                continue;
            }
            let inputs = inputs_of(&key.task_id);
            let local = inputs
                .iter()
                .any(|k| self.producer_of_key.get(k).is_some_and(|w| w == worker_id));
            if local || inputs.is_empty() {
                chosen = Some(key);
                break;
            }
            if chosen.is_none() {
                chosen = Some(key);
            }
            scanned += 1;
        }
        chosen.cloned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cache key named `name` in a test.
    fn key(name: &str) -> CacheKey {
        CacheKey::derive("test", &[name.as_bytes()])
    }

    /// A queue of tasks with their input keys, for `pick`'s `inputs_of`.
    #[derive(Default)]
    struct Fixture {
        index: DispatchIndex,
        inputs: HashMap<TaskId, Vec<CacheKey>>,
    }

    impl Fixture {
        fn push(&mut self, priority: i32, job_seq: u64, task_seq: u64, inputs: &[&str]) -> TaskId {
            let id = TaskId::from(format!("job{job_seq}.{task_seq}"));
            self.inputs
                .insert(id.clone(), inputs.iter().map(|k| key(k)).collect());
            let key = QueueKey::new(priority, job_seq, task_seq, id.clone());
            self.index.push(key, TaskKind::RayTrace);
            id
        }

        fn pick_where(
            &self,
            worker: &str,
            eligible: impl FnMut(&TaskId) -> bool,
        ) -> Option<TaskId> {
            self.index
                .pick(worker, |id| self.inputs[id].as_slice(), eligible)
                .map(|key| key.task_id().clone())
        }

        fn pick(&self, worker: &str) -> Option<TaskId> {
            self.pick_where(worker, |_| true)
        }

        /// Picks and dequeues until the queue is empty.
        fn drain(&mut self, worker: &str) -> Vec<TaskId> {
            let mut order = Vec::new();
            while let Some(key) = self
                .index
                .pick(worker, |id| self.inputs[id].as_slice(), |_| true)
            {
                assert!(self.index.remove(&key, TaskKind::RayTrace));
                order.push(key.task_id().clone());
            }
            order
        }
    }

    #[test]
    fn dispatches_by_priority_then_job_then_task_order() {
        let mut f = Fixture::default();
        let late_task = f.push(0, 1, 9, &[]);
        let later_job = f.push(0, 2, 3, &[]);
        let urgent = f.push(5, 3, 10, &[]);
        let early_task = f.push(0, 1, 4, &[]);
        let low = f.push(-1, 0, 1, &[]);
        assert_eq!(
            f.drain("w"),
            vec![urgent, early_task, late_task, later_job, low]
        );
        assert_eq!(f.index.len(), 0);
    }

    #[test]
    fn removed_tasks_are_not_picked_and_counts_follow() {
        let mut f = Fixture::default();
        let first = f.push(0, 1, 1, &[]);
        let second = f.push(0, 1, 2, &[]);
        assert_eq!(f.index.len(), 2);
        assert_eq!(f.index.queued(TaskKind::RayTrace), 2);
        let key = QueueKey::new(0, 1, 1, first.clone());
        assert!(f.index.remove(&key, TaskKind::RayTrace));
        assert!(!f.index.remove(&key, TaskKind::RayTrace), "already removed");
        assert_eq!(f.index.len(), 1);
        assert_eq!(f.index.queued(TaskKind::RayTrace), 1);
        assert_eq!(f.pick("w"), Some(second));
    }

    #[test]
    fn prefers_a_task_whose_inputs_the_worker_produced() {
        let mut f = Fixture::default();
        let _first = f.push(0, 1, 1, &["a"]);
        let _second = f.push(0, 1, 2, &["b"]);
        let mine = f.push(0, 1, 3, &["c", "d"]);
        f.index.record_producer(key("a"), "other".into());
        f.index.record_producer(key("d"), "me".into());
        assert_eq!(f.pick("me"), Some(mine));
    }

    #[test]
    fn a_task_without_inputs_counts_as_local() {
        let mut f = Fixture::default();
        let _first = f.push(0, 1, 1, &["a"]);
        let no_inputs = f.push(0, 1, 2, &[]);
        assert_eq!(f.pick("me"), Some(no_inputs));
    }

    /// `non_local` tasks whose input another worker wrote, then one whose input "me" wrote;
    /// returns the queue, the first task's id and the local task's id.
    fn local_task_after(non_local: usize) -> (Fixture, TaskId, TaskId) {
        let mut f = Fixture::default();
        let first = f.push(0, 1, 0, &["x"]);
        for seq in 1..non_local as u64 {
            f.push(0, 1, seq, &["x"]);
        }
        let local = f.push(0, 1, non_local as u64, &["mine"]);
        f.index.record_producer(key("x"), "other".into());
        f.index.record_producer(key("mine"), "me".into());
        (f, first, local)
    }

    #[test]
    fn affinity_is_sought_only_within_the_scan_window() {
        // The last candidate inside the window is taken ...
        let (f, _first, local) = local_task_after(AFFINITY_SCAN - 1);
        assert_eq!(f.pick("me"), Some(local));
        // ... one past it is not: the first eligible task is.
        let (f, first, _local) = local_task_after(AFFINITY_SCAN);
        assert_eq!(f.pick("me"), Some(first));
    }

    #[test]
    fn ineligible_candidates_do_not_use_up_the_scan_window() {
        let mut f = Fixture::default();
        let _first = f.push(0, 1, 0, &["x"]);
        for seq in 1..=2 * AFFINITY_SCAN as u64 {
            f.push(0, 1, seq, &["x"]);
        }
        let mine = f.push(0, 1, 1000, &["mine"]);
        f.index.record_producer(key("mine"), "me".into());
        let blocked: Vec<TaskId> = (1..=2 * AFFINITY_SCAN as u64)
            .map(|seq| TaskId::from(format!("job1.{seq}")))
            .collect();
        let picked = f.pick_where("me", |id| !blocked.contains(id));
        assert_eq!(picked, Some(mine));
    }

    #[test]
    fn affinity_does_not_cross_a_priority_boundary() {
        let mut f = Fixture::default();
        let urgent = f.push(1, 1, 1, &["x"]);
        let _mine_but_lower = f.push(0, 1, 2, &["mine"]);
        f.index.record_producer(key("mine"), "me".into());
        assert_eq!(f.pick("me"), Some(urgent));
    }

    #[test]
    fn falls_back_to_the_first_eligible_task_without_affinity() {
        let mut f = Fixture::default();
        let ineligible = f.push(0, 1, 1, &["a"]);
        let first_eligible = f.push(0, 1, 2, &["b"]);
        let _third = f.push(0, 1, 3, &["c"]);
        f.index.record_producer(key("b"), "other".into());
        let picked = f.pick_where("me", |id| *id != ineligible);
        assert_eq!(picked, Some(first_eligible));
    }

    #[test]
    fn nothing_eligible_picks_nothing() {
        let mut f = Fixture::default();
        f.push(0, 1, 1, &[]);
        f.push(3, 2, 2, &["a"]);
        assert_eq!(f.pick_where("me", |_| false), None);
        assert_eq!(Fixture::default().pick("me"), None, "empty queue");
    }
}
