//! The journal writer: one thread that owns the [`Store`] and commits batches of mutations
//! sent by the scheduler. Batches waiting while a commit runs are merged into the next
//! transaction (group commit), so journal writes stay off the dispatch path's critical
//! section and cost one SQLite transaction per burst, not per RPC.
//!
//! The scheduler sends while holding its state lock, so the journal sees changes in the
//! order they were made in memory. Callers that must not answer before their change is
//! durable (completions, submissions, registrations) await the [`Commit`] they get back.

use std::collections::HashSet;
use std::sync::mpsc;

use tokio::sync::oneshot;

use crate::store::{Mutation, Store, StoreError};

/// Resolves when a batch is durable.
pub(crate) type Commit = oneshot::Receiver<Result<(), String>>;

struct Batch {
    mutations: Vec<Mutation>,
    done: Option<oneshot::Sender<Result<(), String>>>,
}

/// Most batches merged into one transaction.
const MAX_GROUP: usize = 4096;

#[derive(Clone)]
pub(crate) struct Journal {
    tx: mpsc::Sender<Batch>,
}

impl Journal {
    /// Starts the writer thread over `store`. It ends when every `Journal` clone is dropped.
    pub(crate) fn start(store: Box<dyn Store>) -> (Journal, std::thread::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel::<Batch>();
        let handle = std::thread::Builder::new()
            .name("glimpse-journal".into())
            .spawn(move || writer(store, rx))
            .expect("spawn the journal thread");
        (Journal { tx }, handle)
    }

    /// Queues `mutations`; the returned [`Commit`] resolves once they are durable.
    pub(crate) fn write(&self, mutations: Vec<Mutation>) -> Commit {
        let (done, commit) = oneshot::channel();
        if mutations.is_empty() {
            let _ = done.send(Ok(()));
            return commit;
        }
        if let Err(mpsc::SendError(batch)) = self.tx.send(Batch {
            mutations,
            done: Some(done),
        }) && let Some(done) = batch.done
        {
            let _ = done.send(Err("the journal writer has stopped".into()));
        }
        commit
    }

    /// Queues `mutations` without waiting for them (changes that are safe to lose in a crash,
    /// such as a lease grant: its worker's completion would then be rejected and the task
    /// re-run, which content-addressed outputs make harmless).
    pub(crate) fn write_async(&self, mutations: Vec<Mutation>) {
        if !mutations.is_empty() {
            let _ = self.tx.send(Batch {
                mutations,
                done: None,
            });
        }
    }
}

fn writer(mut store: Box<dyn Store>, rx: mpsc::Receiver<Batch>) {
    while let Ok(first) = rx.recv() {
        let mut group = vec![first];
        while group.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(b) => group.push(b),
                Err(_) => break,
            }
        }
        let merged = merge(&group);
        let result = match store.commit(&merged) {
            Ok(()) => Ok(()),
            // One bad batch must not fail the others merged with it: retry them one by one.
            Err(_) if group.len() > 1 => {
                for batch in group {
                    let r = store.commit(&batch.mutations).map_err(report);
                    if let Some(done) = batch.done {
                        let _ = done.send(r);
                    }
                }
                continue;
            }
            Err(err) => Err(report(err)),
        };
        for batch in group {
            if let Some(done) = batch.done {
                let _ = done.send(result.clone());
            }
        }
    }
}

fn report(err: StoreError) -> String {
    tracing::error!(%err, "journal commit failed");
    err.to_string()
}

/// The group's mutations with only the last write of each record kept (records are written
/// whole); events are all kept.
fn merge(group: &[Batch]) -> Vec<Mutation> {
    let mut seen: HashSet<(u8, &str)> = HashSet::new();
    let mut out: Vec<Mutation> = Vec::new();
    for m in group.iter().rev().flat_map(|b| b.mutations.iter().rev()) {
        let key = match m {
            Mutation::PutJob(j) => Some((0, j.id.as_str())),
            Mutation::PutTask(t) => Some((1, t.id.as_str())),
            Mutation::PutWorker(w) => Some((2, w.id.as_str())),
            Mutation::AppendEvent(_) => None,
        };
        if key.is_none_or(|k| seen.insert(k)) {
            out.push(m.clone());
        }
    }
    out.reverse();
    out
}
