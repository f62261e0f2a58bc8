//! The RPC plumbing both ends of a coordinator connection share: the client's lazily
//! connecting tonic channel (it reconnects by itself after a coordinator restart) with
//! optional TLS (a given CA, and a client certificate for mutual TLS); bearer tokens, attached
//! by clients and workers ([`AttachToken`]) and checked by the coordinator in constant time
//! ([`RequireToken`]).
//!
//! Tokens are wrapped in [`Secret`], whose `Debug` and `Display` never show the value, and the
//! metadata value is marked sensitive so tonic's own logging hides it too.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context;
use subtle::ConstantTimeEq;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Request, Status};

/// A credential (bearer token), on both sides of the connection: the coordinator checks
/// them, workers and clients present them. `Debug` and `Display` print `***`, so configs can
/// be logged.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(value: impl Into<String>) -> Secret {
        Secret(value.into())
    }
    /// The token text (for building an `authorization` header; never log it).
    pub fn expose(&self) -> &str {
        &self.0
    }
    /// Whether `presented` is this token, compared in constant time so the time taken does
    /// not reveal a matching prefix.
    pub fn matches(&self, presented: &str) -> bool {
        bool::from(presented.as_bytes().ct_eq(self.0.as_bytes()))
    }
    /// Reads a token file, trimming whitespace; an empty file is an error.
    pub fn from_file(path: &Path) -> anyhow::Result<Secret> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading token file {}", path.display()))?;
        let token = text.trim();
        anyhow::ensure!(!token.is_empty(), "token file {} is empty", path.display());
        Ok(Secret::new(token))
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(***)")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

impl FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Secret(s.to_string()))
    }
}

/// The token from `--token-file` if given, else from the flag/environment value; empty
/// values count as none.
pub fn resolve_token(
    value: Option<&Secret>,
    token_file: Option<&Path>,
) -> anyhow::Result<Option<Secret>> {
    if let Some(path) = token_file {
        return Secret::from_file(path).map(Some);
    }
    Ok(value
        .map(|s| s.expose().trim())
        .filter(|s| !s.is_empty())
        .map(Secret::new))
}

/// `127.0.0.1:50051` → `http://127.0.0.1:50051`; URLs with a scheme are kept.
pub fn normalize_url(url: &str) -> String {
    if url.contains("://") {
        url.to_string()
    } else {
        format!("http://{url}")
    }
}

/// The client side of TLS: the CA that signed the coordinator's certificate and, for a
/// coordinator that requires client certificates (mutual TLS), this client's certificate
/// chain and key (PEM files).
#[derive(Clone, Debug, Default)]
pub struct ClientTls {
    ca_cert: Option<PathBuf>,
    identity: Option<(PathBuf, PathBuf)>,
}

impl ClientTls {
    /// From the `--ca-cert`, `--tls-cert` and `--tls-key` flags.
    pub fn from_flags(
        ca_cert: Option<PathBuf>,
        cert: Option<PathBuf>,
        key: Option<PathBuf>,
    ) -> anyhow::Result<ClientTls> {
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((c, k)),
            (None, None) => None,
            _ => anyhow::bail!(
                "--tls-cert and --tls-key go together (a client certificate and its key)"
            ),
        };
        Ok(ClientTls { ca_cert, identity })
    }
}

/// A channel to the coordinator. Connects on first use and reconnects after failures.
pub fn channel(url: &str, tls: &ClientTls) -> anyhow::Result<Channel> {
    let url = normalize_url(url);
    let mut endpoint = Endpoint::from_shared(url.clone())
        .with_context(|| format!("bad coordinator URL {url:?}"))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .tcp_keepalive(Some(Duration::from_secs(30)))
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true);
    if url.starts_with("https://") || tls.ca_cert.is_some() || tls.identity.is_some() {
        anyhow::ensure!(
            url.starts_with("https://"),
            "{url}: TLS settings are given, so the coordinator URL must start with https://"
        );
        let mut config = ClientTlsConfig::new();
        match &tls.ca_cert {
            Some(path) => {
                let pem = std::fs::read(path)
                    .with_context(|| format!("reading CA certificate {}", path.display()))?;
                config = config.ca_certificate(Certificate::from_pem(pem));
            }
            None => anyhow::bail!("{url} uses TLS: pass the coordinator's CA with --ca-cert"),
        }
        if let Some((cert, key)) = &tls.identity {
            let cert_pem = std::fs::read(cert)
                .with_context(|| format!("reading client certificate {}", cert.display()))?;
            let key_pem = std::fs::read(key)
                .with_context(|| format!("reading client key {}", key.display()))?;
            config = config.identity(Identity::from_pem(cert_pem, key_pem));
        }
        endpoint = endpoint
            .tls_config(config)
            .context("configuring TLS for the coordinator connection")?;
    }
    Ok(endpoint.connect_lazy())
}

/// Adds `authorization: Bearer <token>` to every request when a token is set (clients and
/// workers).
#[derive(Clone, Default)]
pub struct AttachToken {
    header: Option<MetadataValue<Ascii>>,
}

impl AttachToken {
    pub fn new(token: Option<&Secret>) -> anyhow::Result<AttachToken> {
        let header = match token {
            Some(token) => {
                let mut value = MetadataValue::try_from(format!("Bearer {}", token.expose()))
                    .map_err(|_| {
                        anyhow::anyhow!(
                            "the token contains characters not allowed in an HTTP header"
                        )
                    })?;
                value.set_sensitive(true);
                Some(value)
            }
            None => None,
        };
        Ok(AttachToken { header })
    }
}

impl Interceptor for AttachToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(value) = &self.header {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The coordinator's check of `authorization: Bearer <token>` against the expected token
/// (`None`: open), compared by [`Secret::matches`].
#[derive(Clone, Debug)]
pub struct RequireToken {
    expected: Option<Secret>,
    role: &'static str,
}

impl RequireToken {
    /// `role` names the token in errors (`submit`, `worker`).
    pub fn new(expected: Option<Secret>, role: &'static str) -> Self {
        RequireToken { expected, role }
    }

    /// Whether `presented` is the expected token (always true when none is expected).
    fn accepts(&self, presented: &str) -> bool {
        self.expected.as_ref().is_none_or(|e| e.matches(presented))
    }
}

impl Interceptor for RequireToken {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        if self.expected.is_none() {
            return Ok(req);
        }
        let header = req
            .metadata()
            .get("authorization")
            .ok_or_else(|| Status::unauthenticated(format!("missing {} token", self.role)))?;
        let presented = header
            .to_str()
            .ok()
            .and_then(|h| h.strip_prefix("Bearer "))
            .ok_or_else(|| Status::unauthenticated("authorization must be `Bearer <token>`"))?;
        if self.accepts(presented) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(format!(
                "wrong {} token",
                self.role
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_never_print() {
        let s = Secret::new("hunter2");
        assert!(!format!("{s:?} {s}").contains("hunter2"));
    }

    #[test]
    fn token_file_wins_and_is_trimmed() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("t");
        std::fs::write(&f, "abc\n").unwrap();
        let t = resolve_token(Some(&Secret::new("flag")), Some(&f))
            .unwrap()
            .unwrap();
        assert_eq!(t.expose(), "abc");
        assert!(
            resolve_token(Some(&Secret::new(" ")), None)
                .unwrap()
                .is_none()
        );
        std::fs::write(&f, "\n").unwrap();
        assert!(resolve_token(None, Some(&f)).is_err());
    }

    #[test]
    fn interceptor_sets_the_header() {
        let mut auth = AttachToken::new(Some(&Secret::new("abc"))).unwrap();
        let req = auth.call(tonic::Request::new(())).unwrap();
        assert_eq!(req.metadata().get("authorization").unwrap(), "Bearer abc");
        let mut none = AttachToken::new(None).unwrap();
        assert!(
            none.call(tonic::Request::new(()))
                .unwrap()
                .metadata()
                .get("authorization")
                .is_none()
        );
        assert_eq!(normalize_url("127.0.0.1:1"), "http://127.0.0.1:1");
    }

    #[test]
    fn the_check_wants_the_exact_token() {
        let check = RequireToken::new(Some(Secret::new("abc")), "submit");
        assert!(check.accepts("abc"));
        assert!(!check.accepts("abd") && !check.accepts("abcd") && !check.accepts(""));
        assert!(RequireToken::new(None, "submit").accepts(""));
        let mut check = check;
        let mut attach = AttachToken::new(Some(&Secret::new("abc"))).unwrap();
        assert!(check.call(attach.call(Request::new(())).unwrap()).is_ok());
        let mut wrong = AttachToken::new(Some(&Secret::new("abx"))).unwrap();
        let err = check
            .call(wrong.call(Request::new(())).unwrap())
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
        assert!(err.message().contains("submit"), "{err}");
        assert!(check.call(Request::new(())).is_err());
    }
}
