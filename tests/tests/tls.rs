//! TLS between the coordinator and its workers and clients, with certificates made in the
//! test: server TLS (workers and clients verify the coordinator against its CA; plaintext and
//! a wrong CA are refused) and mutual TLS (the coordinator admits only workers whose client
//! certificate its client CA signed).

use std::path::{Path, PathBuf};
use std::time::Duration;

use glimpse_proto::pb;
use glimpse_proto::pb::job_service_client::JobServiceClient;
use glimpse_tests::*;
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

/// A CA and the PEM files it signed.
struct Authority {
    ca_pem: PathBuf,
    issuer: Issuer<'static, KeyPair>,
    dir: PathBuf,
}

impl Authority {
    fn new(dir: &Path, name: &str) -> Authority {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(DnType::CommonName, format!("{name} test CA"));
        let cert = params.self_signed(&key).unwrap();
        let ca_pem = dir.join(format!("{name}-ca.pem"));
        std::fs::write(&ca_pem, cert.pem()).unwrap();
        Authority {
            ca_pem,
            issuer: Issuer::new(params, key),
            dir: dir.to_path_buf(),
        }
    }

    /// A certificate for `127.0.0.1` and `localhost`: (certificate PEM, key PEM) files.
    fn issue(&self, name: &str) -> (PathBuf, PathBuf) {
        let key = KeyPair::generate().unwrap();
        let mut params =
            CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        params.distinguished_name.push(DnType::CommonName, name);
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        let (cert_path, key_path) = (
            self.dir.join(format!("{name}.pem")),
            self.dir.join(format!("{name}.key")),
        );
        std::fs::write(&cert_path, cert.pem()).unwrap();
        std::fs::write(&key_path, key.serialize_pem()).unwrap();
        (cert_path, key_path)
    }
}

fn flags(pairs: &[(&str, &Path)]) -> Vec<String> {
    pairs
        .iter()
        .flat_map(|(flag, path)| [flag.to_string(), path.display().to_string()])
        .collect()
}

/// A job client over TLS, verifying the coordinator against `ca`, optionally with a client
/// certificate.
fn tls_client(url: &str, ca: &Path, identity: Option<&(PathBuf, PathBuf)>) -> JobClient {
    let mut tls =
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(std::fs::read(ca).unwrap()));
    if let Some((cert, key)) = identity {
        tls = tls.identity(Identity::from_pem(
            std::fs::read(cert).unwrap(),
            std::fs::read(key).unwrap(),
        ));
    }
    let channel = Endpoint::from_shared(url.to_string())
        .unwrap()
        .connect_timeout(Duration::from_secs(5))
        .tls_config(tls)
        .unwrap()
        .connect_lazy();
    JobServiceClient::with_interceptor(channel, glimpse_common::rpc::AttachToken::default())
}

async fn registered_names(client: &mut JobClient) -> Vec<String> {
    let mut names: Vec<String> = workers(client)
        .await
        .unwrap()
        .into_iter()
        .map(|w| w.hostname)
        .collect();
    names.sort();
    names
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_tls_serves_verified_workers_and_refuses_plaintext_and_a_wrong_ca() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let ca = Authority::new(dir, "glimpse");
    let stranger = Authority::new(dir, "stranger");
    let (server_cert, server_key) = ca.issue("coordinator");
    let mut options = CoordinatorOptions::in_dir(dir);
    options.extra = flags(&[("--tls-cert", &server_cert), ("--tls-key", &server_key)]);
    let coordinator = Coordinator::start(options.clone(), dir, "coordinator").unwrap();
    let https = format!("https://127.0.0.1:{}", options.port);

    let with_ca = |ca_pem: &Path| {
        let mut w = WorkerOptions::new(&options.cache);
        w.extra = flags(&[("--ca-cert", ca_pem)]);
        w
    };
    let mut good = start_worker(&https, &with_ca(&ca.ca_pem), dir, "good").unwrap();
    let _wrong_ca = start_worker(&https, &with_ca(&stranger.ca_pem), dir, "wrong-ca").unwrap();
    let _plaintext = start_worker(
        &coordinator.url(),
        &WorkerOptions::new(&options.cache),
        dir,
        "plain",
    )
    .unwrap();

    let mut client = tls_client(&https, &ca.ca_pem, None);
    wait_workers(&mut client, 1, Duration::from_secs(30))
        .await
        .unwrap();
    // The refused ones keep retrying (a coordinator may come back with the right
    // certificate) but never get in.
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(registered_names(&mut client).await, vec!["good"]);

    // Work flows over TLS.
    let job_dir = dir.join("job");
    let toml = full_job_toml(2, 16, 12, 1);
    write_box_job(&job_dir, &toml);
    let job_id = client
        .submit_job(submit_request(&toml, &job_dir, "tls"))
        .await
        .unwrap()
        .into_inner()
        .job_id;
    let status = wait_job_end(&mut client, &job_id, Duration::from_secs(120))
        .await
        .unwrap();
    assert_eq!(status.state, pb::JobState::Succeeded as i32, "{status:?}");
    assert!(good.is_running());

    // A plaintext client and a client trusting another CA get nothing.
    let mut plain = job_client(&coordinator.url(), None);
    assert!(
        plain
            .list_jobs(pb::ListJobsRequest::default())
            .await
            .is_err()
    );
    let mut fooled = tls_client(&https, &stranger.ca_pem, None);
    assert!(
        fooled
            .list_jobs(pb::ListJobsRequest::default())
            .await
            .is_err()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_admits_only_workers_whose_certificate_the_client_ca_signed() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let ca = Authority::new(dir, "glimpse");
    let stranger = Authority::new(dir, "stranger");
    let (server_cert, server_key) = ca.issue("coordinator");
    let member = ca.issue("member-worker");
    let outsider = stranger.issue("outsider-worker");
    let client_identity = ca.issue("client");
    let mut options = CoordinatorOptions::in_dir(dir);
    options.extra = flags(&[
        ("--tls-cert", &server_cert),
        ("--tls-key", &server_key),
        ("--tls-client-ca", &ca.ca_pem),
    ]);
    let _coordinator = Coordinator::start(options.clone(), dir, "coordinator").unwrap();
    let https = format!("https://127.0.0.1:{}", options.port);

    let worker = |name: &str, identity: Option<&(PathBuf, PathBuf)>| {
        let mut w = WorkerOptions::new(&options.cache);
        w.extra = flags(&[("--ca-cert", &ca.ca_pem)]);
        if let Some((cert, key)) = identity {
            w.extra
                .extend(flags(&[("--tls-cert", cert), ("--tls-key", key)]));
        }
        start_worker(&https, &w, dir, name).unwrap()
    };
    let _member = worker("member", Some(&member));
    let _anonymous = worker("anonymous", None);
    let _outsider = worker("outsider", Some(&outsider));

    let mut client = tls_client(&https, &ca.ca_pem, Some(&client_identity));
    wait_workers(&mut client, 1, Duration::from_secs(30))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(registered_names(&mut client).await, vec!["member"]);
    // A client without a certificate is refused too.
    let mut anonymous = tls_client(&https, &ca.ca_pem, None);
    assert!(
        anonymous
            .list_jobs(pb::ListJobsRequest::default())
            .await
            .is_err()
    );
}
