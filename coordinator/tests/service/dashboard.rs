//! The web dashboard over real HTTP (`crate::dashboard`): its pages and live state, that it
//! changes nothing without the submit token, that requests cannot reach files, and that the
//! page script never parses data as markup.

use std::net::SocketAddr;

use crate::common::*;
use glimpse_common::rpc::Secret;
use glimpse_coordinator::server::CoordinatorConfig;
use glimpse_proto::pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TOKEN: &str = "submit-secret";

fn with_dashboard(dir: &std::path::Path, token: Option<&str>) -> CoordinatorConfig {
    CoordinatorConfig {
        submit_token: token.map(Secret::new),
        http_listen: Some("127.0.0.1:0".parse().unwrap()),
        ..config(dir)
    }
}

/// One HTTP/1.1 request; the status code, the headers (lower-cased names) and the body.
async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
) -> (u16, String, String) {
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut request = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        request += &format!("{k}: {v}\r\n");
    }
    request += "Content-Length: 0\r\n\r\n";
    conn.write_all(request.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    tokio::time::timeout(PATIENCE, conn.read_to_end(&mut raw))
        .await
        .expect("the response ends")
        .unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, head.to_lowercase(), body.to_string())
}

/// The first `event: state` of a server-sent event stream, as JSON.
async fn first_state(addr: SocketAddr, path: &str) -> serde_json::Value {
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    let request =
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n");
    conn.write_all(request.as_bytes()).await.unwrap();
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = tokio::time::Instant::now() + PATIENCE;
    loop {
        let n = tokio::time::timeout_at(deadline, conn.read(&mut buf))
            .await
            .expect("an event arrives")
            .unwrap();
        assert!(n > 0, "the stream closed before an event");
        seen.extend_from_slice(&buf[..n]);
        let text = String::from_utf8_lossy(&seen);
        if let Some(start) = text.find("event: state\ndata: ") {
            let rest = &text[start + "event: state\ndata: ".len()..];
            if let Some(end) = rest.find('\n') {
                return serde_json::from_str(&rest[..end]).unwrap();
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_shows_jobs_live_and_cancels_only_with_the_submit_token() {
    let dir = tempfile::tempdir().unwrap();
    let c = boot(with_dashboard(dir.path(), Some(TOKEN))).await;
    let addr = c.http_addr().expect("the dashboard was asked for");
    assert!(addr.ip().is_loopback());
    let mut j = jobs(&c, Some(TOKEN)).await;
    // A job whose name is markup.
    let id = j
        .submit_job(pb::SubmitJobRequest {
            job_toml: noop_job(3),
            base_dir: "/work/jobs".into(),
            name: "<script>alert(1)</script>".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job_id;

    let (status, head, page) = http(addr, "GET", "/", &[]).await;
    assert_eq!(status, 200);
    assert!(head.contains("content-type: text/html"), "{head}");
    assert!(head.contains("content-security-policy"), "{head}");
    assert!(page.contains("<script src=\"/dashboard.js\">"));
    let (status, _, _) = http(addr, "GET", &format!("/jobs/{id}"), &[]).await;
    assert_eq!(status, 200);
    let (status, head, script) = http(addr, "GET", "/dashboard.js", &[]).await;
    assert_eq!(status, 200);
    assert!(head.contains("text/javascript"), "{head}");
    // Every element is built from text: nothing the coordinator sends is parsed as markup.
    for markup in [
        "innerHTML",
        "outerHTML",
        "insertAdjacentHTML",
        "document.write",
    ] {
        assert!(!script.contains(markup), "the script uses {markup}");
    }

    // The live views: the jobs page's first state lists the job with its name as sent.
    let farm = first_state(addr, "/api/events").await;
    let listed = farm["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|job| job["id"] == id.as_str())
        .expect("the job is listed");
    assert_eq!(listed["name"], "<script>alert(1)</script>");
    let one = first_state(addr, &format!("/api/jobs/{id}/events")).await;
    assert_eq!(one["job"]["id"], id.as_str());
    assert_eq!(one["job"]["frames"], 3);

    // Cancelling: refused without the token or with a wrong one, done with it.
    let cancel = format!("/api/jobs/{id}/cancel");
    let (status, _, _) = http(addr, "POST", &cancel, &[]).await;
    assert_eq!(status, 401);
    let (status, _, _) = http(addr, "POST", &cancel, &[("Authorization", "Bearer nope")]).await;
    assert_eq!(status, 401);
    let (status, _, _) = http(addr, "GET", &cancel, &[]).await;
    assert_eq!(status, 405, "cancelling is a POST");
    assert_eq!(job(&mut j, &id).await.state, pb::JobState::Queued as i32);
    let bearer = format!("Bearer {TOKEN}");
    let (status, _, body) = http(addr, "POST", &cancel, &[("Authorization", &bearer)]).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(job(&mut j, &id).await.state, pb::JobState::Cancelled as i32);
    c.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_cannot_reach_files_and_an_open_coordinator_cancels_nothing() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("secret.txt"), "do not serve").unwrap();
    let c = boot(with_dashboard(dir.path(), None)).await;
    let addr = c.http_addr().unwrap();
    let mut j = jobs(&c, None).await;
    let id = submit(&mut j, &noop_job(2)).await;
    for path in [
        "/../secret.txt".to_string(),
        "/secret.txt".to_string(),
        "/api/jobs/..%2F..%2Fsecret.txt".to_string(),
        format!("/api/jobs/{id}/frames/..%2F..%2Fsecret.txt"),
        format!("/api/jobs/{id}/frames/0"),
        "/api/jobs/job-nope".to_string(),
        "/dashboard.js/../../secret.txt".to_string(),
    ] {
        let (status, _, body) = http(addr, "GET", &path, &[]).await;
        assert!(
            (400..500).contains(&status) && !body.contains("do not serve"),
            "{path}: {status} {body}"
        );
    }
    // Without a submit token the dashboard is read-only, whatever the request carries.
    let (status, _, _) = http(
        addr,
        "POST",
        &format!("/api/jobs/{id}/cancel"),
        &[("Authorization", "Bearer anything")],
    )
    .await;
    assert_eq!(status, 403);
    assert_ne!(job(&mut j, &id).await.state, pb::JobState::Cancelled as i32);
    // No dashboard unless it is asked for.
    let quiet = boot(config(&dir.path().join("quiet"))).await;
    assert!(quiet.http_addr().is_none());
    quiet.shutdown().await.unwrap();
    c.shutdown().await.unwrap();
}
