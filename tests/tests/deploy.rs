//! The deployment files agree with the binaries: every flag they pass exists in the binary's
//! `--help`, ports line up (listen address, container ports, Service, probes, worker URLs),
//! every mounted volume exists, the paths given to `--cache`/`--state`/token flags lie on the
//! right mounts, the cache is shared (ReadWriteMany), and tokens come from a Secret.
//!
//! The manifests are YAML, read with serde-saphyr into `serde_json::Value`s. The Kubernetes ones
//! are also checked against the API's schemas (`kubernetes-validate`); they cannot run here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use glimpse_tests::binaries;
use serde_json::Value;

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn load(rel: &str) -> Value {
    let path = deploy_dir().join(rel);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_saphyr::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn help(binary: &Path, args: &[&str]) -> String {
    let out = Command::new(binary)
        .args(args)
        .arg("--help")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{} {args:?} --help failed",
        binary.display()
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The `--flag value` pairs of an argument list (flags without a value map to "").
fn flags(args: &[String]) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut i = 0;
    while i < args.len() {
        if let Some(flag) = args[i].strip_prefix("--") {
            let value = args.get(i + 1).filter(|v| !v.starts_with("--")).cloned();
            if value.is_some() {
                i += 1;
            }
            out.insert(flag.to_string(), value.unwrap_or_default());
        }
        i += 1;
    }
    out
}

fn strings(v: &Value) -> Vec<String> {
    v.as_array()
        .map(|a| {
            a.iter()
                .map(|s| s.as_str().expect("string arg").to_string())
                .collect()
        })
        .unwrap_or_default()
}

fn assert_flags_in_help(used: &BTreeMap<String, String>, help: &str, what: &str) {
    for flag in used.keys() {
        assert!(
            help.contains(&format!("--{flag}")),
            "{what}: --{flag} is not in the binary's --help"
        );
    }
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':')
        .next()
        .unwrap()
        .trim_end_matches('/')
        .parse()
        .unwrap()
}

fn under(path: &str, mount: &str) -> bool {
    Path::new(path).starts_with(mount)
}

/// The items of `deploy/k8s/glimpse.yaml`, a `kind: List`.
fn k8s_items() -> Vec<Value> {
    let list = load("k8s/glimpse.yaml");
    assert_eq!(list["kind"], "List");
    list["items"]
        .as_array()
        .expect("the List has items")
        .clone()
}

fn find<'a>(items: &'a [Value], kind: &str, name: &str) -> &'a Value {
    items
        .iter()
        .find(|i| i["kind"] == kind && i["metadata"]["name"] == name)
        .unwrap_or_else(|| panic!("no {kind} {name}"))
}

/// A list of named entries (container ports, volume mounts) as name → `field`.
fn by_name<T>(list: &Value, field: impl Fn(&Value) -> T) -> BTreeMap<String, T> {
    list.as_array()
        .unwrap()
        .iter()
        .map(|e| (e["name"].as_str().unwrap().to_string(), field(e)))
        .collect()
}

/// A container's volume mounts: volume name → mount path.
fn mounts_of(container: &Value) -> BTreeMap<String, String> {
    by_name(&container["volumeMounts"], |m| {
        m["mountPath"].as_str().unwrap().to_string()
    })
}

/// The Secret behind a pod's `tokens` volume and the file names it projects.
fn token_secret(pod: &Value) -> (String, Vec<String>) {
    let v = pod["volumes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|v| v["name"] == "tokens")
        .unwrap();
    (
        v["secret"]["secretName"]
            .as_str()
            .expect("tokens come from a Secret")
            .to_string(),
        v["secret"]["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["path"].as_str().unwrap().to_string())
            .collect(),
    )
}

/// The claim behind a pod's `cache` volume.
fn cache_claim(pod: &Value) -> Value {
    pod["volumes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|v| v["name"] == "cache")
        .unwrap()["persistentVolumeClaim"]["claimName"]
        .clone()
}

/// What the workers and the Service must agree with.
struct Coordinator {
    grpc_port: u16,
    /// Container port name → number.
    ports: BTreeMap<String, u64>,
    token_secret: String,
}

/// The shared cache is ReadWriteMany.
fn check_cache_claim(items: &[Value]) {
    let cache_pvc = find(items, "PersistentVolumeClaim", "glimpse-cache");
    assert!(strings(&cache_pvc["spec"]["accessModes"]).contains(&"ReadWriteMany".to_string()));
}

/// The coordinator runs `glimpse serve` with flags from `glimpse [serve] --help`.
fn coordinator_flags(c: &Value) -> BTreeMap<String, String> {
    let serve_help = help(&binaries().glimpse, &["serve"]);
    let global_help = help(&binaries().glimpse, &[]);
    assert_eq!(strings(&c["command"]), ["/usr/local/bin/glimpse"]);
    let args = strings(&c["args"]);
    assert_eq!(args[0], "serve");
    let f = flags(&args[1..]);
    for flag in f.keys() {
        assert!(
            serve_help.contains(&format!("--{flag}")) || global_help.contains(&format!("--{flag}")),
            "coordinator: --{flag} not in `glimpse serve --help`"
        );
    }
    f
}

/// The container ports are the ones `--listen` and `--metrics` give, and the probes ask the
/// gRPC one. Returns the gRPC port and the container ports by name.
fn check_coordinator_ports(
    c: &Value,
    f: &BTreeMap<String, String>,
) -> (u16, BTreeMap<String, u64>) {
    let grpc_port = port_of(&f["listen"]);
    let metrics_port = port_of(&f["metrics"]);
    let ports = by_name(&c["ports"], |p| p["containerPort"].as_u64().unwrap());
    assert_eq!(ports["grpc"], grpc_port as u64);
    assert_eq!(ports["metrics"], metrics_port as u64);
    for probe in ["readinessProbe", "livenessProbe"] {
        assert_eq!(
            c[probe]["grpc"]["port"], grpc_port,
            "{probe} must hit the gRPC health service"
        );
    }
    (grpc_port, ports)
}

/// Every mount is a defined volume (or the journal's claim template), the paths of `--state`,
/// `--cache` and the token flags lie on the right mounts, the token files are in the Secret and
/// the cache is the shared claim. Returns the tokens' Secret.
fn check_coordinator_mounts(sts: &Value, c: &Value, f: &BTreeMap<String, String>) -> String {
    let pod = &sts["spec"]["template"]["spec"];
    let mounts = mounts_of(c);
    let mut volumes: BTreeSet<String> = pod["volumes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["name"].as_str().unwrap().to_string())
        .collect();
    for t in sts["spec"]["volumeClaimTemplates"].as_array().unwrap() {
        volumes.insert(t["metadata"]["name"].as_str().unwrap().to_string());
    }
    for name in mounts.keys() {
        assert!(
            volumes.contains(name),
            "coordinator mounts undefined volume {name}"
        );
    }
    assert!(
        under(&f["state"], &mounts["state"]),
        "--state is not on the journal claim"
    );
    assert!(under(&f["cache"], &mounts["cache"]));
    assert!(under(&f["submit-token-file"], &mounts["tokens"]));
    assert!(under(&f["worker-token-file"], &mounts["tokens"]));
    let (secret, paths) = token_secret(pod);
    for flag in ["submit-token-file", "worker-token-file"] {
        let file = Path::new(&f[flag]).strip_prefix(&mounts["tokens"]).unwrap();
        assert!(
            paths.contains(&file.display().to_string()),
            "{flag} file not in the Secret"
        );
    }
    assert_eq!(cache_claim(pod), "glimpse-cache");
    secret
}

/// Coordinator: a StatefulSet with a journal volume claim.
fn check_coordinator(items: &[Value]) -> Coordinator {
    let sts = find(items, "StatefulSet", "glimpse-coordinator");
    let c = &sts["spec"]["template"]["spec"]["containers"][0];
    let f = coordinator_flags(c);
    let (grpc_port, ports) = check_coordinator_ports(c, &f);
    let token_secret = check_coordinator_mounts(sts, c, &f);
    Coordinator {
        grpc_port,
        ports,
        token_secret,
    }
}

/// The Service exposes the named container ports and selects the coordinator's pods.
fn check_service(items: &[Value], coordinator: &Coordinator) {
    let ports = &coordinator.ports;
    let svc = find(items, "Service", "glimpse-coordinator");
    for p in svc["spec"]["ports"].as_array().unwrap() {
        let target = p["targetPort"].as_str().unwrap();
        assert!(
            ports.contains_key(target),
            "Service targets unknown port {target}"
        );
        assert_eq!(p["port"].as_u64().unwrap(), ports[target]);
    }
    let sts = find(items, "StatefulSet", "glimpse-coordinator");
    assert_eq!(
        svc["spec"]["selector"],
        sts["spec"]["template"]["metadata"]["labels"]
    );
}

/// Workers: flags in `glimpse-worker --help`, pointed at the Service's gRPC port, on the
/// same cache claim, token from the same Secret, env read by the worker.
fn check_workers(items: &[Value], coordinator: &Coordinator) {
    let worker_help = help(&binaries().worker, &[]);
    let dep = find(items, "Deployment", "glimpse-worker");
    let wpod = &dep["spec"]["template"]["spec"];
    let w = &wpod["containers"][0];
    assert_eq!(strings(&w["command"]), ["/usr/local/bin/glimpse-worker"]);
    let wf = flags(&strings(&w["args"]));
    assert_flags_in_help(&wf, &worker_help, "worker");
    assert_eq!(
        wf["coordinator"],
        format!("http://glimpse-coordinator:{}", coordinator.grpc_port)
    );
    let wmounts = mounts_of(w);
    assert!(under(&wf["cache"], &wmounts["cache"]));
    assert!(under(&wf["token-file"], &wmounts["tokens"]));
    assert_eq!(cache_claim(wpod), "glimpse-cache");
    let (wsecret, wpaths) = token_secret(wpod);
    assert_eq!(wsecret, coordinator.token_secret);
    let wfile = Path::new(&wf["token-file"])
        .strip_prefix(&wmounts["tokens"])
        .unwrap();
    assert!(wpaths.contains(&wfile.display().to_string()));
    for env in w["env"].as_array().unwrap() {
        let name = env["name"].as_str().unwrap();
        assert!(
            worker_help.contains(name),
            "worker env {name} is not read by glimpse-worker"
        );
    }
    check_worker_grace(wpod, &wf);
}

/// The pod's grace period covers the worker's own stop grace, which covers its drain.
fn check_worker_grace(wpod: &Value, wf: &BTreeMap<String, String>) {
    let drain: u64 = wf["drain-timeout-s"].parse().unwrap();
    let grace: u64 = wf["stop-grace-s"].parse().unwrap();
    assert!(grace > drain);
    assert!(wpod["terminationGracePeriodSeconds"].as_u64().unwrap() > grace);
}

/// The autoscaler scales the worker Deployment.
fn check_autoscaler(items: &[Value]) {
    let hpa = find(items, "HorizontalPodAutoscaler", "glimpse-worker");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["kind"], "Deployment");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["name"], "glimpse-worker");
}

#[test]
fn kubernetes_manifests_agree_with_the_binaries() {
    let items = k8s_items();
    check_cache_claim(&items);
    let coordinator = check_coordinator(&items);
    check_service(&items, &coordinator);
    check_workers(&items, &coordinator);
    check_autoscaler(&items);
}

#[test]
fn compose_file_agrees_with_the_binaries() {
    let serve_help = help(&binaries().glimpse, &["serve"]);
    let worker_help = help(&binaries().worker, &[]);
    let compose = load("compose.yaml");
    let services = &compose["services"];
    let coord = &services["coordinator"];
    let args = strings(&coord["command"]);
    assert_eq!(args[0], "serve");
    let f = flags(&args[1..]);
    assert_flags_in_help(&f, &serve_help, "compose coordinator");
    let grpc = port_of(&f["listen"]);
    assert!(strings(&coord["ports"]).contains(&format!("{grpc}:{grpc}")));
    let worker = &services["worker"];
    let wf = flags(&strings(&worker["command"]));
    assert_flags_in_help(&wf, &worker_help, "compose worker");
    assert_eq!(wf["coordinator"], format!("http://coordinator:{grpc}"));
    // Both mount the same named cache volume where their --cache points.
    let cache_mount = |svc: &Value| -> String {
        strings(&svc["volumes"])
            .into_iter()
            .find_map(|v| v.strip_prefix("cache:").map(str::to_string))
            .expect("cache volume mounted")
    };
    assert!(under(&f["cache"], &cache_mount(coord)));
    assert!(under(&wf["cache"], &cache_mount(worker)));
    assert!(compose["volumes"].get("cache").is_some());
    // Tokens are compose secrets, mounted under /run/secrets.
    for (flag, svc) in [
        ("submit-token-file", coord),
        ("worker-token-file", coord),
        ("token-file", worker),
    ] {
        let flags = if std::ptr::eq(svc, worker) { &wf } else { &f };
        let name = flags[flag]
            .strip_prefix("/run/secrets/")
            .expect("token from a compose secret");
        assert!(strings(&svc["secrets"]).contains(&name.to_string()));
        assert!(compose["secrets"].get(name).is_some());
    }
}

#[test]
fn dockerfile_ships_both_binaries_and_the_documented_ports() {
    let text = std::fs::read_to_string(deploy_dir().join("Dockerfile")).unwrap();
    for bin in ["glimpse", "glimpse-worker"] {
        assert!(
            text.contains(&format!("/usr/local/bin/{bin}")),
            "Dockerfile does not install {bin}"
        );
        assert!(
            text.contains(&format!("--bin {bin}")),
            "Dockerfile does not build {bin}"
        );
    }
    assert!(text.contains("EXPOSE 50051 9100"));
}

/// The Kubernetes manifests against the API's own schemas (the `kubernetes-validate` package
/// from PyPI, installed by `.ci/run`): every item of the list, strictly (unknown fields are
/// errors), for the oldest Kubernetes the manifests claim (1.30, for `grpc` probes and
/// `autoscaling/v2`). A deliberately broken copy must fail, so the check can fail.
#[test]
fn kubernetes_manifests_pass_the_api_schemas() {
    let validator = Command::new("kubernetes-validate")
        .arg("--version")
        .output();
    if !validator.is_ok_and(|o| o.status.success()) {
        eprintln!(
            "kubernetes manifests: schema check skipped: `kubernetes-validate` is not installed \
             (python3 -m pip install kubernetes-validate)"
        );
        return;
    }
    let list = load("k8s/glimpse.yaml");
    let tmp = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for (i, item) in list["items"].as_array().unwrap().iter().enumerate() {
        let path = tmp.path().join(format!("item-{i}.json"));
        std::fs::write(&path, serde_json::to_string(item).unwrap()).unwrap();
        files.push(path);
    }
    assert!(files.len() >= 5, "the list lost items");
    let check = |paths: &[PathBuf]| {
        Command::new("kubernetes-validate")
            .args(["--strict", "-k", "1.30"])
            .args(paths)
            .output()
            .unwrap()
    };
    let out = check(&files);
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let mut broken = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["kind"] == "Deployment")
        .unwrap()
        .clone();
    broken["spec"]["replicas"] = "two".into();
    let path = tmp.path().join("broken.json");
    std::fs::write(&path, serde_json::to_string(&broken).unwrap()).unwrap();
    assert!(
        !check(&[path]).status.success(),
        "the schema check accepts a broken manifest"
    );
}
