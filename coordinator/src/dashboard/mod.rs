//! The web dashboard (`glimpse serve --http ADDR`; `glimpse run` turns it on and prints its
//! URL): the jobs with their progress, one job's tasks, log, frames and plan report, and the
//! workers, updated live by server-sent events fed by the scheduler's job events.
//!
//! It is read-only for everyone: the one thing it changes — cancelling a job — needs the
//! coordinator's submit token as a bearer token (compared in constant time); without a
//! configured submit token it changes nothing. Pages are static assets embedded in the binary
//! and build every element with `textContent`, so a name holding markup shows as text. Nothing
//! the request names becomes a file path: jobs are looked up by id in the scheduler and frames
//! by index in the job's record, so no request reaches a file outside the job's outputs.
//! Pages, API and security: docs/dashboard.md.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use glimpse_common::rpc::Secret;
use serde_json::{Value, json};
use tokio_util::sync::CancellationToken;

use crate::scheduler::{JobView, Scheduler};

const PAGE: &str = include_str!("page.html");
const SCRIPT: &str = include_str!("dashboard.js");

/// Log lines a job page shows.
const LOG_LINES: usize = 200;
/// A live view sends its state at least this often (workers' heartbeat ages move on their own).
const REFRESH: Duration = Duration::from_secs(2);
/// Changes closer together than this are sent as one.
const COALESCE: Duration = Duration::from_millis(150);

#[derive(Clone)]
struct Dashboard {
    sched: Arc<Scheduler>,
    /// The submit token cancelling needs; `None`: the dashboard cancels nothing.
    submit_token: Option<Secret>,
}

/// Serves the dashboard on `at` until `cancel`; the bound address.
pub(crate) async fn serve(
    at: SocketAddr,
    sched: Arc<Scheduler>,
    submit_token: Option<Secret>,
    cancel: CancellationToken,
) -> anyhow::Result<SocketAddr> {
    let app = router(Dashboard {
        sched,
        submit_token,
    });
    let listener = tokio::net::TcpListener::bind(at)
        .await
        .with_context(|| format!("dashboard: listen on {at}"))?;
    let addr = listener.local_addr()?;
    tokio::spawn(async move {
        let served = axum::serve(listener, app)
            .with_graceful_shutdown(cancel.cancelled_owned())
            .await;
        if let Err(e) = served {
            tracing::warn!("dashboard stopped: {e}");
        }
    });
    Ok(addr)
}

fn router(state: Dashboard) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/jobs/{id}", get(page))
        .route("/dashboard.js", get(script))
        .route("/api/state", get(farm_state))
        .route("/api/events", get(farm_events))
        .route("/api/jobs/{id}", get(job_state))
        .route("/api/jobs/{id}/events", get(job_events))
        .route("/api/jobs/{id}/frames/{frame}", get(frame_png))
        .route("/api/jobs/{id}/cancel", post(cancel_job))
        .with_state(state)
}

async fn page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self'; style-src 'self' 'unsafe-inline'",
            ),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        Html(PAGE),
    )
        .into_response()
}

async fn script() -> Response {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        SCRIPT,
    )
        .into_response()
}

fn job_json(v: &JobView) -> Value {
    let r = &v.record;
    json!({
        "id": r.id,
        "name": r.name,
        "state": r.state.as_str(),
        "mode": r.mode,
        "frames": r.frames,
        "frames_done": v.frames_done,
        "frames_ready": r.frame_keys.iter().map(Option::is_some).collect::<Vec<bool>>(),
        "stages": v.stages.iter().map(|s| json!({
            "stage": s.stage, "done": s.done, "total": s.total,
            "running": s.running, "failed": s.failed,
        })).collect::<Vec<Value>>(),
        "reason": r.reason.as_deref().unwrap_or(""),
        "waiting": v.waiting,
        "submitted_unix_ms": r.submitted_unix_ms,
        "finished_unix_ms": r.finished_unix_ms,
        "display_exposure": r.display_exposure,
        "worker_cpu_seconds": v.worker_cpu_seconds,
    })
}

fn farm_json(sched: &Scheduler) -> Value {
    let jobs: Vec<Value> = sched.list_jobs(&[], 0).iter().map(job_json).collect();
    let workers: Vec<Value> = sched
        .list_workers()
        .iter()
        .map(|w| {
            json!({
                "id": w.record.id,
                "host": w.record.hostname,
                "address": w.record.address,
                "threads": w.record.threads,
                "alive": w.alive,
                "running": w.running_task_ids,
                "tasks_completed": w.record.tasks_completed,
                "tasks_failed": w.record.tasks_failed,
                "last_heartbeat_unix_ms": w.last_heartbeat_unix_ms,
                "blocklisted": w.blocklisted.iter().map(|(job, kind)| json!({
                    "job_id": job, "kind": kind.as_str(),
                })).collect::<Vec<Value>>(),
            })
        })
        .collect();
    json!({ "jobs": jobs, "workers": workers, "now_unix_ms": crate::model::now_unix_ms() })
}

fn one_job_json(sched: &Scheduler, id: &str) -> Option<Value> {
    let view = sched.get_job(id).ok()?;
    let tasks: Vec<Value> = sched
        .job_tasks(id)
        .iter()
        .map(|t| {
            json!({
                "id": t.id, "kind": t.kind.as_str(), "stage": t.stage, "state": t.state.as_str(),
                "attempt": t.attempt, "worker_id": t.worker_id,
                "cpu_seconds": t.cpu_seconds, "wall_seconds": t.wall_seconds, "error": t.error.as_deref().unwrap_or(""),
            })
        })
        .collect();
    let log: Vec<Value> = sched
        .recent_logs(id, LOG_LINES)
        .iter()
        .map(|l| {
            json!({
                "unix_ms": l.unix_ms, "level": format!("{:?}", l.level).to_lowercase(),
                "message": l.message, "worker_id": l.worker_id, "task_id": l.task_id,
            })
        })
        .collect();
    let report = sched.job_report(id).map(|(_, r)| r).unwrap_or(Value::Null);
    Some(json!({
        "job": job_json(&view),
        "tasks": tasks,
        "log": log,
        "report": report,
        "now_unix_ms": crate::model::now_unix_ms(),
    }))
}

fn not_found(what: &str) -> Response {
    (StatusCode::NOT_FOUND, format!("{what} not found\n")).into_response()
}

async fn farm_state(State(d): State<Dashboard>) -> Response {
    axum::Json(farm_json(&d.sched)).into_response()
}

async fn job_state(State(d): State<Dashboard>, Path(id): Path<String>) -> Response {
    match one_job_json(&d.sched, &id) {
        Some(v) => axum::Json(v).into_response(),
        None => not_found("job"),
    }
}

/// A live view: `snapshot()` sent at once, on every scheduler change (coalesced) and at least
/// every [`REFRESH`], until the client leaves; `None` from `snapshot` ends the stream.
fn live(sched: &Arc<Scheduler>, snapshot: impl Fn() -> Option<Value> + Send + 'static) -> Response {
    let mut changes = sched.subscribe_changes();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tokio::spawn(async move {
        loop {
            let Some(state) = snapshot() else { return };
            let event = Event::default().event("state").data(state.to_string());
            if tx
                .send(Ok::<_, std::convert::Infallible>(event))
                .await
                .is_err()
            {
                return;
            }
            tokio::select! {
                _ = tx.closed() => return,
                changed = changes.changed() => {
                    if changed.is_err() {
                        return;
                    }
                    tokio::time::sleep(COALESCE).await;
                    changes.borrow_and_update();
                }
                _ = tokio::time::sleep(REFRESH) => {}
            }
        }
    });
    Sse::new(tokio_stream::wrappers::ReceiverStream::new(rx))
        .keep_alive(KeepAlive::default())
        .into_response()
}

async fn farm_events(State(d): State<Dashboard>) -> Response {
    let sched = d.sched.clone();
    live(&d.sched, move || Some(farm_json(&sched)))
}

async fn job_events(State(d): State<Dashboard>, Path(id): Path<String>) -> Response {
    if d.sched.get_job(&id).is_err() {
        return not_found("job");
    }
    let sched = d.sched.clone();
    live(&d.sched, move || one_job_json(&sched, &id))
}

/// Frame `frame` of job `id` as the viewer sees it (the job's display transform), once it is
/// done: the thumbnails and the frame viewer of the job page.
async fn frame_png(State(d): State<Dashboard>, Path((id, frame)): Path<(String, u32)>) -> Response {
    let Ok(view) = d.sched.get_job(&id) else {
        return not_found("job");
    };
    let record = view.record;
    let Some(key) = record.frame_keys.get(frame as usize).cloned().flatten() else {
        return not_found("frame");
    };
    let display = match crate::delivered::job_display(&record) {
        Ok((display, _)) => display,
        Err(e) => return (StatusCode::CONFLICT, format!("{e}\n")).into_response(),
    };
    let cache_dir = d.sched.policy().cache_dir.clone();
    let png = tokio::task::spawn_blocking(move || {
        crate::delivered::frame_png(&cache_dir, &key, &display)
    })
    .await
    .unwrap_or_else(|e| Err(e.to_string()));
    match png {
        // A done frame never changes: browsers keep it (the animation replays from them).
        Ok(png) => (
            [
                (header::CONTENT_TYPE, "image/png"),
                (header::CACHE_CONTROL, "private, max-age=86400, immutable"),
            ],
            png,
        )
            .into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("{e}\n")).into_response(),
    }
}

/// Whether `headers` carry `Authorization: Bearer <token>` with the submit token.
fn authorised(headers: &HeaderMap, token: &Option<Secret>) -> bool {
    let Some(token) = token else { return false };
    let Some(given) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    else {
        return false;
    };
    token.matches(given)
}

async fn cancel_job(
    State(d): State<Dashboard>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Response {
    if d.submit_token.is_none() {
        return (
            StatusCode::FORBIDDEN,
            "the coordinator has no submit token: its dashboard is read-only\n",
        )
            .into_response();
    }
    if !authorised(&headers, &d.submit_token) {
        return (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            "cancelling needs the submit token (Authorization: Bearer …)\n",
        )
            .into_response();
    }
    match d
        .sched
        .cancel_job(&id, "cancelled from the dashboard")
        .await
    {
        Ok(view) => axum::Json(job_json(&view)).into_response(),
        Err(crate::scheduler::SchedError::NotFound(_)) => not_found("job"),
        Err(e) => (StatusCode::CONFLICT, format!("{e}\n")).into_response(),
    }
}
