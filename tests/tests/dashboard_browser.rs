//! The dashboard in a real browser: Debian's `chromium`, headless, driven over the DevTools
//! protocol, against real `glimpse serve` and `glimpse-worker` processes. The job page is
//! opened while the job waits for a worker; the worker starts only then, so the page can show
//! the job succeeded only through its live updates (it never reloads). A screenshot is kept in
//! the target directory (`target/tmp/dashboard-job.png`). Without a browser the tests say so
//! and pass.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use glimpse_proto::pb;
use glimpse_tests::*;
use serde_json::{Value, json};

const TOKEN: &str = "dashboard-submit-token";
const PATIENCE: Duration = Duration::from_secs(60);

fn chromium() -> Option<&'static str> {
    ["chromium", "chromium-browser"].into_iter().find(|b| {
        Command::new(b)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// A headless browser showing one page, driven over the DevTools protocol.
struct Browser {
    child: Child,
    socket: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn open(binary: &str, url: &str) -> Browser {
        let port = free_port();
        let profile = tempfile::tempdir().unwrap();
        let child = Command::new(binary)
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--window-size=1200,900",
            ])
            .arg(format!("--remote-debugging-port={port}"))
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg(url)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start the browser");
        let start = Instant::now();
        let ws = loop {
            let page = http_get(port, "/json/list")
                .and_then(|body| serde_json::from_str::<Value>(&body).ok())
                .and_then(|list| {
                    list.as_array()?
                        .iter()
                        .find(|t| t["type"] == "page")
                        .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(str::to_string))
                });
            if let Some(ws) = page {
                break ws;
            }
            assert!(
                start.elapsed() < PATIENCE,
                "the browser offers no page to drive"
            );
            std::thread::sleep(Duration::from_millis(200));
        };
        let (socket, _) = tungstenite::connect(ws).expect("the DevTools WebSocket");
        Browser {
            child,
            socket,
            next_id: 1,
            _profile: profile,
        }
    }

    /// Calls DevTools `method`; its result.
    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let message = json!({ "id": id, "method": method, "params": params });
        self.socket
            .send(tungstenite::Message::text(message.to_string()))
            .unwrap();
        loop {
            let reply = self.socket.read().expect("a DevTools reply");
            if let tungstenite::Message::Text(text) = reply {
                let v: Value = serde_json::from_str(text.as_str()).unwrap();
                if v["id"] == id {
                    return v["result"].clone();
                }
            }
        }
    }

    /// The value of JavaScript `expression` in the page.
    fn eval(&mut self, expression: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expression, "returnByValue": true }),
        );
        r["result"]["value"].clone()
    }

    /// Waits (bounded) until `expression` is true in the page.
    fn wait_for(&mut self, expression: &str) {
        let start = Instant::now();
        while self.eval(expression) != Value::Bool(true) {
            assert!(
                start.elapsed() < PATIENCE,
                "never true in the page: {expression}\n{}",
                self.eval("document.getElementById('app').innerText")
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    fn screenshot(&mut self, path: &Path) {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().expect("screenshot data"))
            .unwrap();
        std::fs::write(path, png).unwrap();
    }
}

fn farm(dir: &Path) -> (Coordinator, u16) {
    let http = free_port();
    let mut options = CoordinatorOptions::in_dir(dir);
    options.submit_token = Some(TOKEN.into());
    options
        .extra
        .extend(["--http".into(), format!("127.0.0.1:{http}")]);
    (
        Coordinator::start(options, dir, "coordinator").unwrap(),
        http,
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_page_follows_the_job_to_the_end_without_reloading() {
    let Some(binary) = chromium() else {
        eprintln!("skipping: no chromium on the PATH");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (coordinator, http) = farm(tmp.path());
    // A small walkthrough (two segments of five frames), so the page has a split tree to draw.
    let job_toml = full_job_toml(9, 48, 32, 2).replace("mode = \"full\"", "mode = \"walkthrough\"")
        + "[quality]\ninitial_segment = 5\nantialias = true\n";
    assert!(job_toml.contains("walkthrough"));
    let job_dir = tmp.path().join("job");
    write_box_job(&job_dir, &job_toml);
    let mut client = job_client(&coordinator.url(), Some(TOKEN));
    let job_id = client
        .submit_job(submit_request(&job_toml, &job_dir, "browser"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let page = format!("http://127.0.0.1:{http}/jobs/{job_id}");
    let mut browser = Browser::open(binary, &page);
    // The page shows the job queued (no worker yet); it is marked so that a reload would show.
    browser.wait_for("document.querySelector('#app .state')?.textContent === 'queued'");
    browser.eval("window.glimpseNotReloaded = true");
    // A worker comes only now; the page follows the job to its end by itself.
    let options = WorkerOptions::new(&coordinator.options.cache);
    let _worker = start_worker(&coordinator.url(), &options, tmp.path(), "worker-0").unwrap();
    browser.wait_for("document.querySelector('#app .state')?.textContent === 'succeeded'");
    assert_eq!(
        browser.eval("window.glimpseNotReloaded === true"),
        Value::Bool(true)
    );
    let status = client
        .get_job(pb::GetJobRequest {
            job_id: job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::JobState::Succeeded as i32);
    // Thumbnails of the frames done, loaded; the plan report and its charts (the split tree
    // with a line per segment evaluated, the ray-traced pixels by frame); the playing
    // animation.
    browser.wait_for(
        "[...document.querySelectorAll('#thumbs img')].filter(i => i.complete && i.naturalWidth === 48).length === 9",
    );
    assert_eq!(
        browser.eval("document.getElementById('report') !== null"),
        Value::Bool(true)
    );
    browser.wait_for("document.querySelectorAll('#split-tree svg line[stroke-width]').length >= 2");
    browser.wait_for("document.querySelectorAll('#ray-traced svg rect').length >= 2");
    browser.wait_for("document.getElementById('player')?.naturalWidth === 48");
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard-job.png");
    browser.screenshot(&shot);
    assert!(std::fs::metadata(&shot).is_ok_and(|m| m.len() > 0));
    eprintln!("screenshot: {}", shot.display());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_token_the_page_offers_no_cancel_and_the_endpoint_refuses() {
    let Some(binary) = chromium() else {
        eprintln!("skipping: no chromium on the PATH");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (coordinator, http) = farm(tmp.path());
    let mut client = job_client(&coordinator.url(), Some(TOKEN));
    // A job no worker will run: it stays cancellable, and its name is markup.
    let job_id = client
        .submit_job(pb::SubmitJobRequest {
            job_toml: "mode = \"noop\"\nframes = 2\n".into(),
            base_dir: tmp.path().display().to_string(),
            name: "<img src=x onerror=\"window.pwned=1\">".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let jobs = format!("http://127.0.0.1:{http}/");
    let listed = format!("document.getElementById('app').textContent.includes('{job_id}')");
    let mut anonymous = Browser::open(binary, &jobs);
    anonymous.wait_for(&listed);
    assert_eq!(
        anonymous.eval("document.querySelectorAll('button.cancel').length"),
        json!(0),
        "a cancel button without the token"
    );
    // The name is shown as text, not run as markup.
    assert_eq!(
        anonymous.eval("document.getElementById('app').textContent.includes('<img src=x')"),
        Value::Bool(true)
    );
    assert_eq!(
        anonymous.eval("window.pwned === undefined"),
        Value::Bool(true)
    );
    // The endpoint refuses the page's origin without the token.
    let status = anonymous.call(
        "Runtime.evaluate",
        json!({
            "expression": format!(
                "fetch('/api/jobs/{job_id}/cancel', {{ method: 'POST' }}).then(r => r.status)"
            ),
            "awaitPromise": true,
            "returnByValue": true,
        }),
    )["result"]["value"]
        .clone();
    assert_eq!(status, json!(401));
    drop(anonymous);
    let mut trusted = Browser::open(binary, &format!("{jobs}#token={TOKEN}"));
    trusted.wait_for(&listed);
    assert_eq!(
        trusted.eval("document.querySelectorAll('button.cancel').length"),
        json!(1),
        "the cancel button with the token"
    );
    assert_eq!(
        trusted.eval("location.hash"),
        json!(""),
        "the token is taken out of the address bar"
    );
}
