//! The error type of `glimpse-common`: every variant names what was wrong and where.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An input file could not be read. (The cause is in the message, not also chained as a
    /// source, so an error report does not say it twice.)
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    /// A scene file is malformed or uses something we cannot render.
    #[error("{path}: {message}")]
    Scene { path: PathBuf, message: String },
    /// A job file is invalid; `field` is the dotted TOML path (`camera.keys[2].fov_deg`).
    #[error("{path}: field `{field}`: {message}")]
    JobField {
        path: PathBuf,
        field: String,
        message: String,
    },
    /// A job file is not valid TOML; `line` is 1-based.
    #[error("{path}:{line}: {message}")]
    JobSyntax {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// A value given on the command line or in a request is out of range.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// A frame file could not be written or decoded.
    #[error("frame {path}: {message}")]
    Frame { path: PathBuf, message: String },
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            cause: source,
        }
    }

    pub(crate) fn scene(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Scene {
            path: path.into(),
            message: message.into(),
        }
    }

    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}
