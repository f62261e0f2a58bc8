//! The content-addressed frame cache: the only way workers share frames and other bulk data.
//!
//! Every entry lives under a [`CacheKey`], a blake3 hash of every input that determines its
//! content (scene digest, camera, size, render settings, frame, seed, mask …) plus
//! [`CODE_VERSION`], so a key names one content forever and recomputing an entry is idempotent.
//! Frames are EXR files ([`crate::frame_io`]); other data (pixel masks, JSON results, photon
//! accumulators) are *blobs*: a small header with length and blake3 checksum, then the bytes.
//!
//! Layout: `<dir>/<first two hex digits>/<key>.exr` for frames and `….blob` for blobs.
//! Entries that fail verification are moved to `<dir>/quarantine/` and reported with a warning;
//! the lookup is a miss, never a panic. All writes are atomic (temp file, fsync, rename, fsync
//! directory), so a reader never sees a partial entry, and concurrent writers of one key (which
//! write identical content) cannot corrupt it: the last rename wins.

use std::fmt;
use std::io::Read;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::frame_io;
use crate::render_settings::RenderSettings;

/// Mixed into every key: entries written by another code or format version are never reused.
/// Bump the suffix when the output of any stage changes for the same inputs.
pub const CODE_VERSION: &str = concat!("glimpse-", env!("CARGO_PKG_VERSION"), "/cache-format-1");

const BLOB_MAGIC: &[u8; 8] = b"GLBLOB1\0";
const BLOB_HEADER_LEN: usize = 8 + 8 + 32;
const FRAME_EXT: &str = "exr";
const BLOB_EXT: &str = "blob";
const QUARANTINE_DIR: &str = "quarantine";

/// A cache key: 64 lowercase hex digits of a blake3 hash.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CacheKey(String);

impl CacheKey {
    /// The key of `kind` (e.g. `"frame"`, `"mask"`, `"aqm"`) for the given input parts. Parts are
    /// length-prefixed, so `["ab", "c"]` and `["a", "bc"]` give different keys; order matters.
    pub fn derive(kind: &str, parts: &[&[u8]]) -> CacheKey {
        let mut h = blake3::Hasher::new();
        let mut part = |bytes: &[u8]| {
            h.update(&(bytes.len() as u64).to_le_bytes());
            h.update(bytes);
        };
        part(CODE_VERSION.as_bytes());
        part(kind.as_bytes());
        for p in parts {
            part(p);
        }
        CacheKey(h.finalize().to_hex().to_string())
    }

    /// The key of a rendered frame (see [`FrameKeyInputs`]).
    pub fn for_frame(inputs: &FrameKeyInputs<'_>) -> CacheKey {
        let settings = serde_json::to_vec(inputs.settings).expect("render settings serialise");
        let camera = camera_bytes(inputs.camera);
        let frame = inputs.frame.to_le_bytes();
        let seed = inputs.seed.to_le_bytes();
        fn opt(k: Option<&CacheKey>) -> &[u8] {
            k.map_or(&b""[..], |k| k.0.as_bytes())
        }
        let mut parts: Vec<&[u8]> = vec![
            inputs.scene_digest.as_bytes(),
            &camera,
            &settings,
            &frame,
            &seed,
            opt(inputs.mask),
            opt(inputs.base),
        ];
        parts.extend_from_slice(inputs.extra);
        CacheKey::derive(inputs.kind, &parts)
    }

    /// Parses a key received from elsewhere (task parameters): exactly 64 hex digits, so a key
    /// can never name a path outside the cache.
    pub fn parse(s: &str) -> Result<CacheKey> {
        if s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit()) {
            Ok(CacheKey(s.to_ascii_lowercase()))
        } else {
            Err(Error::invalid(
                "cache key",
                format!("expected 64 hex digits, got {s:?}"),
            ))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The key's hex digits as bytes (what a key derived from it hashes).
    pub fn as_bytes(&self) -> &[u8] {
        self.0.as_bytes()
    }
}

impl fmt::Display for CacheKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A key is its hex string in JSON (task records, journals, plan state); reading one checks it
/// as [`CacheKey::parse`] does.
impl serde::Serialize for CacheKey {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

impl<'de> serde::Deserialize<'de> for CacheKey {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<CacheKey, D::Error> {
        let s = String::deserialize(d)?;
        CacheKey::parse(&s).map_err(serde::de::Error::custom)
    }
}

impl std::str::FromStr for CacheKey {
    type Err = Error;
    fn from_str(s: &str) -> Result<CacheKey> {
        CacheKey::parse(s)
    }
}

/// Every input that determines a rendered frame's pixels.
#[derive(Clone, Copy, Debug)]
pub struct FrameKeyInputs<'a> {
    /// What produced the frame: `"raytrace"`, `"warp"`, `"composite"` …
    pub kind: &'a str,
    /// [`crate::scene::Scene::digest`].
    pub scene_digest: &'a str,
    /// Camera, including the image size.
    pub camera: &'a Camera,
    pub settings: &'a RenderSettings,
    /// Frame index in the job's camera path.
    pub frame: u32,
    /// Job seed.
    pub seed: u64,
    /// Key of the pixel mask traced, if only some pixels were.
    pub mask: Option<&'a CacheKey>,
    /// Key of the frame the untraced pixels come from.
    pub base: Option<&'a CacheKey>,
    /// Anything else a stage depends on (its own parameters, input keys), in a fixed order.
    pub extra: &'a [&'a [u8]],
}

/// The camera's exact bits, for hashing.
pub fn camera_bytes(c: &Camera) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 * 8 + 8);
    for v in [
        c.position.x,
        c.position.y,
        c.position.z,
        c.rotation.x,
        c.rotation.y,
        c.rotation.z,
        c.rotation.w,
        c.yfov_deg,
    ] {
        out.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    out.extend_from_slice(&c.width.to_le_bytes());
    out.extend_from_slice(&c.height.to_le_bytes());
    out
}

/// The file in a cache's root that names the cache. The coordinator creates it; a worker
/// reads it from its own view of the cache when it registers, so a worker that looks at
/// another folder (a wrong `--cache`, an unmounted share) is refused instead of writing
/// frames that nobody else sees.
pub const CACHE_ID_FILE: &str = "glimpse-cache-id";

/// The id of the cache rooted at `dir`; `Ok(None)` when it has none (yet).
pub fn read_cache_id(dir: &Path) -> Result<Option<String>> {
    let path = dir.join(CACHE_ID_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let id = text.trim();
            if id.len() == 32 && id.bytes().all(|b| b.is_ascii_hexdigit()) {
                Ok(Some(id.to_string()))
            } else {
                Err(Error::invalid(
                    path.display().to_string(),
                    "is not a Glimpse cache id (32 hex digits)",
                ))
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// A frame cache in one directory (local disk or a shared file system).
#[derive(Clone, Debug)]
pub struct FrameCache {
    dir: PathBuf,
}

impl FrameCache {
    /// Opens (creating if needed) the cache in `dir`.
    pub fn open(dir: impl Into<PathBuf>) -> Result<FrameCache> {
        let dir = dir.into();
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(FrameCache { dir })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The cache's id ([`CACHE_ID_FILE`]), created if the cache has none. Two processes
    /// creating it at once agree: the file appears by a link that fails if it exists.
    pub fn ensure_id(&self) -> Result<String> {
        if let Some(id) = read_cache_id(&self.dir)? {
            return Ok(id);
        }
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut hasher = blake3::Hasher::new();
        hasher.update(&now.as_nanos().to_le_bytes());
        hasher.update(&call.to_le_bytes());
        hasher.update(&std::process::id().to_le_bytes());
        hasher.update(self.dir.as_os_str().as_encoded_bytes());
        let id = hasher.finalize().to_hex()[..32].to_string();
        let path = self.dir.join(CACHE_ID_FILE);
        let temp = self.dir.join(format!("{CACHE_ID_FILE}.{id}.tmp"));
        frame_io::write_file_atomic(&temp, format!("{id}\n").as_bytes())?;
        let linked = std::fs::hard_link(&temp, &path);
        let _ = std::fs::remove_file(&temp);
        match linked {
            Ok(()) => Ok(id),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => read_cache_id(&self.dir)?
                .ok_or_else(|| Error::invalid(path.display().to_string(), "vanished while read")),
            Err(e) => Err(Error::io(path, e)),
        }
    }

    fn shard_dir(&self, key: &CacheKey) -> PathBuf {
        self.dir.join(&key.0[..2])
    }

    /// Where the frame of `key` is (or would be) stored.
    pub fn path_of(&self, key: &CacheKey) -> PathBuf {
        self.shard_dir(key).join(format!("{}.{FRAME_EXT}", key.0))
    }

    /// Where the blob of `key` is (or would be) stored.
    pub fn blob_path_of(&self, key: &CacheKey) -> PathBuf {
        self.shard_dir(key).join(format!("{}.{BLOB_EXT}", key.0))
    }

    /// Is there a frame stored under `key`? (Not verified: [`FrameCache::get_frame`] verifies.)
    pub fn contains(&self, key: &CacheKey) -> bool {
        self.path_of(key).is_file()
    }

    /// Is there a blob stored under `key`?
    pub fn contains_blob(&self, key: &CacheKey) -> bool {
        self.blob_path_of(key).is_file()
    }

    fn ensure_shard(&self, key: &CacheKey) -> Result<()> {
        let shard = self.shard_dir(key);
        std::fs::create_dir_all(&shard).map_err(|e| Error::io(&shard, e))
    }

    /// Is the entry under `key` (a frame or a blob) present and intact (its checksum)? A
    /// damaged one is quarantined, as every read does, and reported as `Err`.
    pub fn verify(&self, key: &CacheKey) -> std::result::Result<(), String> {
        let verdict = if self.contains(key) {
            self.get_frame(key).map(|f| f.is_some())
        } else if self.contains_blob(key) {
            self.get_blob(key).map(|b| b.is_some())
        } else {
            return Err(format!("{key} is not in the cache"));
        };
        match verdict {
            Ok(true) => Ok(()),
            Ok(false) => Err(format!("{key} failed verification and was quarantined")),
            Err(e) => Err(format!("{key}: {e}")),
        }
    }

    /// Stores a frame under `key`, atomically. Full disk: [`Error::is_disk_full`].
    pub fn put_frame(&self, key: &CacheKey, frame: &Frame) -> Result<()> {
        self.ensure_shard(key)?;
        frame_io::write_exr(&self.path_of(key), frame)
    }

    /// The frame stored under `key`; `Ok(None)` when there is none or it fails verification
    /// (then it is reported with a warning and quarantined). Errors only for I/O failures other
    /// than a missing file.
    pub fn get_frame(&self, key: &CacheKey) -> Result<Option<Frame>> {
        let path = self.path_of(key);
        let Some((bytes, ino)) = read_entry(&path)? else {
            return Ok(None);
        };
        match frame_io::decode_exr(&path, &bytes) {
            Ok(frame) => Ok(Some(frame)),
            Err(err) => {
                self.quarantine(&path, ino, &err.to_string());
                Ok(None)
            }
        }
    }

    /// Stores bytes under `key`, atomically, with a length and checksum header.
    pub fn put_blob(&self, key: &CacheKey, data: &[u8]) -> Result<()> {
        self.ensure_shard(key)?;
        let mut bytes = Vec::with_capacity(BLOB_HEADER_LEN + data.len());
        bytes.extend_from_slice(BLOB_MAGIC);
        bytes.extend_from_slice(&(data.len() as u64).to_le_bytes());
        bytes.extend_from_slice(blake3::hash(data).as_bytes());
        bytes.extend_from_slice(data);
        frame_io::write_file_atomic(&self.blob_path_of(key), &bytes)
    }

    /// The bytes stored under `key`; `Ok(None)` when missing or failing verification (warned
    /// and quarantined, as for frames).
    pub fn get_blob(&self, key: &CacheKey) -> Result<Option<Vec<u8>>> {
        let path = self.blob_path_of(key);
        let Some((bytes, ino)) = read_entry(&path)? else {
            return Ok(None);
        };
        match verify_blob(&bytes) {
            Ok(()) => Ok(Some(bytes[BLOB_HEADER_LEN..].to_vec())),
            Err(why) => {
                self.quarantine(&path, ino, &why);
                Ok(None)
            }
        }
    }

    /// Serialises `value` as JSON into a blob.
    pub fn put_json<T: serde::Serialize>(&self, key: &CacheKey, value: &T) -> Result<()> {
        let data = serde_json::to_vec(value)
            .map_err(|e| Error::invalid("cache blob", format!("cannot serialise: {e}")))?;
        self.put_blob(key, &data)
    }

    /// A JSON blob; one that does not parse as `T` is treated like a corrupt entry (miss).
    pub fn get_json<T: serde::de::DeserializeOwned>(&self, key: &CacheKey) -> Result<Option<T>> {
        let Some(data) = self.get_blob(key)? else {
            return Ok(None);
        };
        match serde_json::from_slice(&data) {
            Ok(v) => Ok(Some(v)),
            Err(e) => {
                let path = self.blob_path_of(key);
                let ino = std::fs::metadata(&path).map(|m| m.ino()).unwrap_or(0);
                self.quarantine(&path, ino, &format!("JSON does not parse: {e}"));
                Ok(None)
            }
        }
    }

    /// Free bytes available to this (unprivileged) process on the cache's file system.
    pub fn free_bytes(&self) -> Result<u64> {
        free_bytes(&self.dir)
    }

    /// Moves a bad entry aside, unless it was replaced meanwhile (a writer renamed a fresh,
    /// good file over it: same path, other inode), and warns.
    fn quarantine(&self, path: &Path, ino: u64, why: &str) {
        let still_same = std::fs::metadata(path).is_ok_and(|m| m.ino() == ino);
        if !still_same {
            tracing::warn!(path = %path.display(), reason = why,
                "cache entry failed verification (already replaced); treating it as a miss");
            return;
        }
        let qdir = self.dir.join(QUARANTINE_DIR);
        let name = format!(
            "{}.{}.{}",
            path.file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default(),
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0)
        );
        let moved = std::fs::create_dir_all(&qdir)
            .and_then(|_| std::fs::rename(path, qdir.join(&name)))
            .or_else(|_| std::fs::remove_file(path));
        match moved {
            Ok(()) => tracing::warn!(path = %path.display(), reason = why,
                quarantine = %qdir.join(&name).display(),
                "corrupt cache entry moved aside; treating it as a miss"),
            Err(e) => tracing::warn!(path = %path.display(), reason = why, error = %e,
                "corrupt cache entry could not be moved aside; treating it as a miss"),
        }
    }
}

/// Reads a whole entry with the inode it was read from; `None` if there is no such file.
fn read_entry(path: &Path) -> Result<Option<(Vec<u8>, u64)>> {
    let mut file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    let meta = file.metadata().map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    Ok(Some((bytes, meta.ino())))
}

fn verify_blob(bytes: &[u8]) -> std::result::Result<(), String> {
    if bytes.len() < BLOB_HEADER_LEN || &bytes[..8] != BLOB_MAGIC {
        return Err("not a Glimpse cache blob (bad header)".into());
    }
    let len = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
    let data = &bytes[BLOB_HEADER_LEN..];
    if data.len() as u64 != len {
        return Err(format!(
            "blob is {} bytes, header says {len} (truncated?)",
            data.len()
        ));
    }
    if blake3::hash(data).as_bytes() != &bytes[16..48] {
        return Err("blob checksum mismatch".into());
    }
    Ok(())
}

/// Free bytes available to unprivileged users on the file system holding `path` (statvfs
/// `f_bavail × f_frsize`).
#[allow(unsafe_code)]
pub fn free_bytes(path: &Path) -> Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|_| {
        Error::invalid(
            "cache dir",
            format!("{} contains a NUL byte", path.display()),
        )
    })?;
    let mut stat = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: `c_path` is a valid NUL-terminated string and `stat` points to writable memory of
    // the right type; statvfs only writes into it.
    let rc = unsafe { libc::statvfs(c_path.as_ptr(), stat.as_mut_ptr()) };
    if rc != 0 {
        return Err(Error::io(path, std::io::Error::last_os_error()));
    }
    // SAFETY: statvfs returned 0, so it filled the struct (and it was zeroed before).
    let stat = unsafe { stat.assume_init() };
    // The field types differ between platforms (u32 on some), hence the casts.
    #[allow(clippy::unnecessary_cast)]
    Ok((stat.f_bavail as u64).saturating_mul(stat.f_frsize as u64))
}
