//! The steps of [`Scheduler::submit`]: the cheap request checks, the bounded validation of
//! the scene and frame keys off the async runtime, the idempotency-key check, and admitting
//! a validated job (its record, its plan's first tasks, its opening log lines).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use super::{JobEntry, Policy, SchedError, Scheduler, State, SubmitRequest, SubmitResponse};
use crate::jobspec::{self, JobSummary};
use crate::journal::Commit;
use crate::model::{JobId, JobRecord, JobState, LogLevel, now_unix_ms};
use crate::plan::{JobContext, Plan};
use crate::store::Mutation;
use glimpse_common::job::Mode;

/// Longest a submission's validation (scene load, frame keys) may take.
const VALIDATION_TIMEOUT: Duration = Duration::from_secs(300);

/// Verifies the cached entries among `keys` (missing ones are skipped); damaged ones are
/// quarantined by the check.
fn quarantine_damaged(cache_dir: &Path, keys: &[glimpse_common::cache::CacheKey]) {
    let Ok(cache) = glimpse_common::cache::FrameCache::open(cache_dir) else {
        return;
    };
    for key in keys {
        if (cache.contains(key) || cache.contains_blob(key))
            && let Err(why) = cache.verify(key)
        {
            tracing::warn!("cached frame {why}: it will be rendered again");
        }
    }
}

/// The checks that need neither the scene nor the lock: an absolute base directory, a job
/// file that parses, and a mode the policy accepts. Parsing checks every frame's camera (up
/// to `MAX_FRAMES` of them), so it runs off the async runtime.
pub(super) async fn check_request(req: &SubmitRequest, policy: &Policy) -> Result<(), SchedError> {
    if !req.base_dir.is_empty() && !Path::new(&req.base_dir).is_absolute() {
        return Err(SchedError::InvalidArgument {
            field: "base_dir".into(),
            message: format!("must be an absolute path, got {:?}", req.base_dir),
        });
    }
    let job_path = Path::new(&req.base_dir).join("job.toml");
    let toml = req.job_toml.clone();
    let cheap = tokio::task::spawn_blocking(move || jobspec::validate(&toml, &job_path))
        .await
        .map_err(|e| SchedError::Internal(format!("job validation panicked: {e}")))?
        .map_err(|e| SchedError::InvalidArgument {
            field: e.field,
            message: e.message,
        })?;
    if cheap.mode() == Mode::Noop && !policy.allow_noop_jobs {
        return Err(SchedError::InvalidArgument {
            field: "mode".into(),
            message: "\"noop\" is internal (the dispatch benchmark's empty tasks): use \
                      \"full\", \"walkthrough\" or \"dynamic\""
                .into(),
        });
    }
    Ok(())
}

/// Loads the scene and derives the frame keys (off the async runtime), quarantining damaged
/// cached frames the plan would reuse.
pub(super) async fn validate_job(
    req: &SubmitRequest,
    policy: &Policy,
) -> Result<JobSummary, SchedError> {
    let (toml, base, file) = (
        req.job_toml.clone(),
        PathBuf::from(&req.base_dir),
        req.job_file.clone(),
    );
    // Bounded: a submission that cannot be validated in time is refused, not left
    // hanging (the scene is read from regular files only, but a slow share can stall).
    let cache_dir = policy.cache_dir.clone();
    let probe = policy.exposure_probe.clone();
    let validation = tokio::task::spawn_blocking(move || {
        let summary = jobspec::prepare(&toml, &base, &file, probe.as_deref())?;
        // Frames a plan would reuse must verify: a damaged one is quarantined here, so
        // the plan sees it missing and renders it again.
        quarantine_damaged(&cache_dir, &summary.frame_keys);
        Ok::<_, jobspec::JobError>(summary)
    });
    tokio::time::timeout(VALIDATION_TIMEOUT, validation)
        .await
        .map_err(|_| SchedError::InvalidArgument {
            field: "scene".into(),
            message: format!(
                "loading the scene and validating the job took longer than {} s: refused",
                VALIDATION_TIMEOUT.as_secs()
            ),
        })?
        .map_err(|e| SchedError::Internal(format!("job validation panicked: {e}")))?
        .map_err(|e| SchedError::InvalidArgument {
            field: e.field,
            message: e.message,
        })
}

impl Scheduler {
    /// Creates the job `req` describes: its record and entry, its plan's first step applied,
    /// all written in one journal transaction (returned, not awaited).
    pub(super) fn admit_job(
        &self,
        st: &mut State,
        req: SubmitRequest,
        summary: JobSummary,
        plan: Arc<dyn Plan>,
    ) -> (SubmitResponse, Commit) {
        let seq = st.next_job_seq;
        st.next_job_seq += 1;
        let id = JobId::from(format!("job-{seq:06}-{}", &st.boot[..4]));
        let idempotency_key = req.idempotency_key.clone();
        let record = new_job_record(&id, seq, req, &summary);
        let entry = JobEntry::new(record, summary.clone(), plan.clone());
        if let Some(key) = idempotency_key {
            st.idempotency.insert(key, id.clone());
        }
        st.job_order.insert(seq, id.clone());
        st.jobs.insert(id.clone(), entry);
        let mut tx = Vec::new();
        let step = {
            let job = &st.jobs[&id];
            let ctx = JobContext {
                job: &job.record,
                summary: &job.summary,
                cache_dir: &self.policy.cache_dir,
                open_tasks: 0,
            };
            plan.initial_tasks(&ctx)
        };
        metrics::counter!("glimpse_frames_cached_total").increment(step.frames_done.len() as u64);
        metrics::counter!("glimpse_jobs_submitted_total").increment(1);
        let n_tasks = step.new_tasks.len();
        st.log(
            &id,
            LogLevel::Info,
            format!(
                "job submitted: mode {}, {} frames, {} tasks",
                plan.name(),
                summary.frames(),
                n_tasks
            ),
            &mut tx,
        );
        for w in &summary.warnings {
            st.log(&id, LogLevel::Warn, w.clone(), &mut tx);
        }
        st.apply_step(&id, step, &mut tx);
        let job = &st.jobs[&id];
        tx.insert(0, Mutation::PutJob(job.record.clone()));
        let commit = self.journal.write(tx);
        (
            SubmitResponse {
                job_id: id,
                created: true,
                warnings: summary.warnings,
            },
            commit,
        )
    }
}

/// The record of a newly submitted job `id` (submission number `seq`), queued.
fn new_job_record(id: &JobId, seq: u64, req: SubmitRequest, summary: &JobSummary) -> JobRecord {
    JobRecord {
        id: id.clone(),
        name: if req.name.is_empty() {
            id.to_string()
        } else {
            req.name
        },
        idempotency_key: req.idempotency_key,
        job_toml: req.job_toml,
        base_dir: req.base_dir,
        mode: summary.mode(),
        frames: summary.frames(),
        priority: req.priority,
        seq,
        state: JobState::Queued,
        reason: None,
        submitted_unix_ms: now_unix_ms(),
        finished_unix_ms: 0,
        frame_keys: vec![None; summary.frames() as usize],
        plan_state: String::new(),
        display_exposure: summary.display_exposure,
    }
}

impl State {
    /// The job an earlier submission with this request's idempotency key created, if any.
    /// A key names one submission, as in every idempotent API (Stripe's, Google's AIP-155):
    /// a retry of the same request gets the job it made; the key with another request is an
    /// error, never a silent answer about a job the caller did not ask for.
    pub(super) fn resubmitted(&self, req: &SubmitRequest) -> Result<Option<JobId>, SchedError> {
        let Some(key) = &req.idempotency_key else {
            return Ok(None);
        };
        let Some(id) = self.idempotency.get(key) else {
            return Ok(None);
        };
        let Some(job) = self.jobs.get(id) else {
            return Ok(Some(id.clone()));
        };
        let r = &job.record;
        let same_name = if req.name.is_empty() {
            r.name == r.id.as_str()
        } else {
            r.name == req.name
        };
        let mut differs = Vec::new();
        if r.job_toml != req.job_toml {
            differs.push("job_toml");
        }
        if r.base_dir != req.base_dir {
            differs.push("base_dir");
        }
        if !same_name {
            differs.push("name");
        }
        if r.priority != req.priority {
            differs.push("priority");
        }
        if differs.is_empty() {
            Ok(Some(id.clone()))
        } else {
            Err(SchedError::AlreadyExists(format!(
                "field `idempotency_key`: {:?} already names job {id}, submitted with another \
                 {}: use a new key for a new job",
                key,
                differs.join(", ")
            )))
        }
    }
}
