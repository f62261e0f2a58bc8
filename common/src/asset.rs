//! Reading a scene file and the files it refers to (glTF buffers and images, OBJ `mtllib` and
//! `map_Kd`), as a service that reads scenes for whoever holds a submit token must:
//!
//! - **confined**: a reference resolves (symbolic links and `..` included) to a file under the
//!   scene's own folder, or under one of the extra roots named in `GLIMPSE_ASSET_ROOTS`
//!   (colon-separated, for shared asset libraries). Anything else — an absolute path elsewhere,
//!   `../../etc/passwd`, `file:///…`, a link out of the folder — is refused with a message that
//!   names the reference, never the content of what it points at;
//! - **regular files only**: a device (`/dev/zero`), a FIFO or a socket would hang or flood the
//!   reader, so they are refused before they are opened for reading;
//! - **bounded**: a file larger than [`MAX_ASSET_BYTES`] is refused before it is read.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use crate::error::{Error, Result};

/// Largest file a scene may consist of or refer to.
const MAX_ASSET_BYTES: u64 = 2 << 30;

/// Extra folders references may point into (besides the scene's own).
const ASSET_ROOTS_ENV: &str = "GLIMPSE_ASSET_ROOTS";

/// Reads `path` if it is a regular file of at most [`MAX_ASSET_BYTES`].
pub(crate) fn read_regular(path: &Path) -> Result<Vec<u8>> {
    read_regular_capped(path, MAX_ASSET_BYTES)
}

fn read_regular_capped(path: &Path, cap: u64) -> Result<Vec<u8>> {
    check_regular(path, cap)?;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::new();
    // `take`: a file that grows after the check still cannot exceed the cap.
    file.take(cap + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > cap {
        return Err(Error::scene(path, too_large(cap)));
    }
    Ok(bytes)
}

/// Refuses anything but a regular file of at most `cap` bytes (following symbolic links).
fn check_regular(path: &Path, cap: u64) -> Result<()> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::scene(
            path,
            "is not a regular file (a device, FIFO, socket or folder): refused",
        ));
    }
    if meta.len() > cap {
        return Err(Error::scene(path, too_large(cap)));
    }
    Ok(())
}

fn too_large(cap: u64) -> String {
    format!("is larger than {} MiB: refused", cap >> 20)
}

/// The folders one scene's references may resolve into.
#[derive(Clone, Debug)]
pub(crate) struct AssetScope {
    /// The scene file, for messages.
    scene: PathBuf,
    /// The scene's folder, canonical: relative references resolve from here.
    base: PathBuf,
    /// Canonical roots a resolved reference must lie under (the base first).
    roots: Vec<PathBuf>,
}

impl AssetScope {
    /// The scope of the scene file `scene` (which must exist).
    pub(crate) fn of_scene(scene: &Path) -> Result<AssetScope> {
        let folder = match scene.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let base = folder.canonicalize().map_err(|e| Error::io(folder, e))?;
        let mut roots = vec![base.clone()];
        if let Some(extra) = std::env::var_os(ASSET_ROOTS_ENV) {
            roots.extend(
                std::env::split_paths(&extra)
                    .filter(|p| !p.as_os_str().is_empty())
                    .filter_map(|p| p.canonicalize().ok()),
            );
        }
        Ok(AssetScope {
            scene: scene.to_path_buf(),
            base,
            roots,
        })
    }

    /// The file a reference written in the scene names, once it is known to lie inside the
    /// scope. `what` says which reference it is (`buffer 0`, `mtllib`), for messages.
    fn resolve(&self, what: &str, reference: &str) -> Result<PathBuf> {
        let refuse = |why: &str| {
            Error::scene(
                &self.scene,
                format!("{what} `{}`: {why}", printable(reference)),
            )
        };
        if reference.is_empty() {
            return Err(refuse("is empty"));
        }
        if reference.contains('\0') {
            return Err(refuse("contains a NUL byte"));
        }
        let candidate = self.base.join(reference);
        // Plainly inside the folder (no `..`, not absolute): a missing file is an ordinary
        // I/O error. Otherwise a missing target is refused like an outside one, so that
        // errors do not tell which files exist elsewhere.
        let plainly_inside = Path::new(reference)
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
        let resolved = match candidate.canonicalize() {
            Ok(p) => p,
            Err(e) if plainly_inside => return Err(Error::io(&candidate, e)),
            Err(_) => {
                return Err(refuse(&format!(
                    "does not resolve to a file under the scene's folder {}: refused",
                    self.base.display()
                )));
            }
        };
        if !self.roots.iter().any(|root| resolved.starts_with(root)) {
            return Err(refuse(&format!(
                "is outside the scene's folder {} (extra folders may be allowed with \
                 {ASSET_ROOTS_ENV}): refused",
                self.base.display()
            )));
        }
        Ok(resolved)
    }

    /// [`Self::resolve`], then [`read_regular`].
    pub(crate) fn read(&self, what: &str, reference: &str) -> Result<Vec<u8>> {
        let path = self.resolve(what, reference)?;
        read_regular(&path).map_err(|e| match e {
            Error::Scene { message, .. } => Error::scene(
                &self.scene,
                format!("{what} `{}` {message}", printable(reference)),
            ),
            other => other,
        })
    }
}

/// A reference as shown in a message: at most 200 characters, control characters escaped.
pub(crate) fn printable(reference: &str) -> String {
    let mut shown: String = reference
        .chars()
        .take(200)
        .flat_map(|c| c.escape_debug())
        .collect();
    if reference.chars().count() > 200 {
        shown.push('…');
    }
    shown
}

/// Decodes `%XX` escapes of a URI path (RFC 3986 §2.1); `None` if an escape is malformed or
/// the result is not UTF-8.
pub(crate) fn percent_decode(uri: &str) -> Option<String> {
    let bytes = uri.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = bytes.get(i + 1..i + 3)?;
            let hex = std::str::from_utf8(hex).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_stay_in_the_scene_folder() {
        let dir = tempfile::tempdir().unwrap();
        let scene_dir = dir.path().join("scene");
        std::fs::create_dir_all(scene_dir.join("textures")).unwrap();
        std::fs::write(scene_dir.join("textures/a.png"), b"png").unwrap();
        std::fs::write(dir.path().join("secret.txt"), b"top secret").unwrap();
        std::fs::write(scene_dir.join("s.gltf"), b"{}").unwrap();
        std::os::unix::fs::symlink(dir.path().join("secret.txt"), scene_dir.join("link.bin"))
            .unwrap();
        let scope = AssetScope::of_scene(&scene_dir.join("s.gltf")).unwrap();
        assert_eq!(scope.read("image 0", "textures/a.png").unwrap(), b"png");
        assert_eq!(
            scope.read("image 0", "textures/../textures/a.png").unwrap(),
            b"png"
        );
        for outside in [
            "../secret.txt",
            "link.bin",
            "/etc/passwd",
            dir.path().join("secret.txt").to_str().unwrap(),
        ] {
            let err = scope.read("buffer 0", outside).unwrap_err().to_string();
            assert!(
                err.contains("outside the scene's folder") || err.contains("does not resolve"),
                "{outside}: {err}"
            );
            assert!(!err.contains("top secret"), "{err}");
            assert!(err.contains("refused"), "{err}");
            assert!(!err.contains("root:"), "{err}");
        }
    }

    #[test]
    fn special_files_and_huge_files_are_refused_before_reading() {
        let err = read_regular(Path::new("/dev/zero"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a regular file"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.bin");
        std::fs::File::create(&big).unwrap().set_len(4096).unwrap();
        let err = read_regular_capped(&big, 1024).unwrap_err().to_string();
        assert!(err.contains("larger than"), "{err}");
        assert_eq!(read_regular_capped(&big, 4096).unwrap().len(), 4096);
    }

    #[test]
    fn percent_escapes_decode_or_fail_cleanly() {
        assert_eq!(percent_decode("a%20b.bin").as_deref(), Some("a b.bin"));
        assert_eq!(percent_decode("plain.png").as_deref(), Some("plain.png"));
        assert_eq!(percent_decode("bad%2"), None);
        assert_eq!(percent_decode("bad%zz"), None);
        assert_eq!(percent_decode("%ff%fe"), None);
    }
}
