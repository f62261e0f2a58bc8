//! Bearer-token authentication: clients present the submit token, workers the worker token,
//! as `authorization: Bearer <token>` metadata, checked by a tonic interceptor in constant
//! time. Tokens are held in [`Secret`], whose `Debug` never prints them.

use tonic::{Request, Status};

/// One credential type for both sides of the connection.
pub use glimpse_worker::daemon::connect::Secret;

/// Compares without an early exit, so the time taken does not reveal a matching prefix.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u64;
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0xff);
        diff |= u64::from(x ^ y);
    }
    diff == 0
}

/// Checks `authorization: Bearer <token>` against the expected token (`None`: open).
#[derive(Clone, Debug)]
pub struct BearerAuth {
    expected: Option<Secret>,
    role: &'static str,
}

impl BearerAuth {
    pub fn new(expected: Option<Secret>, role: &'static str) -> Self {
        BearerAuth { expected, role }
    }
}

impl tonic::service::Interceptor for BearerAuth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        let header = req
            .metadata()
            .get("authorization")
            .ok_or_else(|| Status::unauthenticated(format!("missing {} token", self.role)))?;
        let presented = header
            .to_str()
            .ok()
            .and_then(|h| h.strip_prefix("Bearer "))
            .ok_or_else(|| Status::unauthenticated("authorization must be `Bearer <token>`"))?;
        if constant_time_eq(presented.as_bytes(), expected.expose().as_bytes()) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(format!(
                "wrong {} token",
                self.role
            )))
        }
    }
}

/// Adds `authorization: Bearer <token>` to outgoing requests (for clients and workers).
#[derive(Clone, Debug)]
pub struct AttachToken(pub Option<Secret>);

impl tonic::service::Interceptor for AttachToken {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(token) = &self.0 {
            let value = format!("Bearer {}", token.expose())
                .parse()
                .map_err(|_| Status::invalid_argument("the token is not valid header text"))?;
            req.metadata_mut().insert("authorization", value);
        }
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secret_never_prints() {
        let s = Secret::new("hunter2");
        assert!(!format!("{s:?} {s}").contains("hunter2"));
    }

    #[test]
    fn compare() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
        assert!(!constant_time_eq(b"", b"a"));
        assert!(constant_time_eq(b"", b""));
    }
}
