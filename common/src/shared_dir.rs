//! Where the third-party reference material lives (`../shared` beside the repository), for tests
//! and benchmarks. `GLIMPSE_SHARED_DIR` overrides it.

use std::path::PathBuf;

/// The `shared/` directory: `$GLIMPSE_SHARED_DIR`, else `<workspace>/../shared`.
fn shared_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("GLIMPSE_SHARED_DIR") {
        return PathBuf::from(dir);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("..")
        .join("shared")
}

/// `shared/scenes`.
pub fn shared_scenes_dir() -> PathBuf {
    shared_dir().join("scenes")
}
