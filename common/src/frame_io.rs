//! Frames on disk: a [`Frame`] as one OpenEXR file, a tone-mapped sRGB PNG preview, and a job's
//! frames as one animated PNG ([`AnimatedPreview`]).
//!
//! This is the format of the frame cache ([`crate::cache`]) and of `glimpse render -o out.exr`.
//! Workers share frames only through these files, so the format is exact: warping and the AQM
//! read back precisely what the ray tracer wrote.
//!
//! # EXR layout (single part, scanlines, ZIP16 — lossless, deterministic bytes)
//! | channel | type | meaning |
//! |---|---|---|
//! | `R`, `G`, `B` | **f32** | linear radiance, W·sr⁻¹·m⁻² (f32, not f16: bit-exact round trip) |
//! | `Z` | f32 | view depth, metres; +∞ for background |
//! | `id` | u32 | item buffer: object id, 0 = background |
//! | `class` | u32 | [`MaterialClass`] as its `u8` value (0 diffuse, 1 glossy, 2 mirror, 3 transmissive) |
//!
//! Header: one string attribute `glimpse.frame` (`FRAME_ATTRIBUTE`; a single attribute keeps
//! the header bytes deterministic), one `key=value` per line:
//! ```text
//! format=1                                   (FRAME_FORMAT_VERSION)
//! camera.position=0.30000000000000004 1.6 -3.25
//! camera.rotation=0 0.14943813247359922 0 0.9887710779360422   (camera-to-world quaternion x y z w)
//! camera.yfov_deg=47.5
//! camera.size=640 360
//! checksum=<blake3 hex over the camera and every sample, see frame_checksum>
//! ```
//! The f64 values are written in shortest round-trip decimal form, so they parse back exactly
//! (in Rust and in Python). The checksum detects a truncated or corrupted file even where the
//! EXR decoder would accept it.
//!
//! Files are written atomically ([`write_file_atomic`]): a reader never sees a partial file.

use crate::display::DisplayTransform;
use std::fs::File;
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use exr::prelude::*;
use glam::{DQuat, DVec3};

use crate::camera::{Camera, MAX_IMAGE_PIXELS, validate_size};
use crate::error::{Error, Result};
use crate::frame::{Frame, MaterialClass};

/// Version of the EXR frame layout above; bumped on any change.
const FRAME_FORMAT_VERSION: i32 = 1;

/// The one custom header attribute (a string), so that the header's bytes are deterministic:
/// the `exr` crate writes custom attributes in hash-map order.
const FRAME_ATTRIBUTE: &str = "glimpse.frame";

/// Lossless and deterministic: ZIP over 16 scanlines, chunks in increasing order (so the bytes
/// do not depend on how many threads compressed them).
const ENCODING: Encoding = Encoding {
    compression: Compression::ZIP16,
    blocks: Blocks::ScanLines,
    line_order: LineOrder::Increasing,
};

fn frame_error(path: &Path, message: impl Into<String>) -> Error {
    Error::Frame {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Checks that every buffer of the frame has one entry per pixel of its camera.
fn check_buffers(path: &Path, frame: &Frame) -> Result<usize> {
    validate_size(frame.camera.width, frame.camera.height)?;
    let n = frame.camera.width as usize * frame.camera.height as usize;
    let lens = [
        frame.radiance.len(),
        frame.depth.len(),
        frame.object_id.len(),
        frame.material_class.len(),
    ];
    if lens.iter().any(|&l| l != n) {
        return Err(frame_error(
            path,
            format!(
                "buffers have lengths {lens:?} (radiance, depth, id, class) but the camera is {}×{} = {n} pixels",
                frame.camera.width, frame.camera.height
            ),
        ));
    }
    Ok(n)
}

/// blake3 (hex) over the camera and every sample, in a fixed little-endian layout. Stored in the
/// file's header and checked on read.
pub fn frame_checksum(frame: &Frame) -> String {
    let mut h = blake3::Hasher::new();
    h.update(b"glimpse-frame-v1");
    let c = &frame.camera;
    for v in [c.position.x, c.position.y, c.position.z] {
        h.update(&v.to_le_bytes());
    }
    for v in [c.rotation.x, c.rotation.y, c.rotation.z, c.rotation.w] {
        h.update(&v.to_le_bytes());
    }
    h.update(&c.yfov_deg.to_le_bytes());
    h.update(&c.width.to_le_bytes());
    h.update(&c.height.to_le_bytes());
    let mut buf = Vec::with_capacity(frame.radiance.len() * 24);
    for ((rgb, &z), (&id, &class)) in frame
        .radiance
        .iter()
        .zip(&frame.depth)
        .zip(frame.object_id.iter().zip(&frame.material_class))
    {
        for v in rgb {
            buf.extend_from_slice(&v.to_bits().to_le_bytes());
        }
        buf.extend_from_slice(&z.to_bits().to_le_bytes());
        buf.extend_from_slice(&id.to_le_bytes());
        buf.extend_from_slice(&(class as u8 as u32).to_le_bytes());
    }
    h.update(&buf);
    h.finalize().to_hex().to_string()
}

/// Encodes a frame as EXR bytes (the exact content [`write_exr`] puts on disk).
pub fn encode_exr(frame: &Frame) -> Result<Vec<u8>> {
    let path = Path::new("<memory>");
    check_buffers(path, frame)?;
    let size = (frame.camera.width as usize, frame.camera.height as usize);
    let channel = |name: &str, samples: FlatSamples| AnyChannel::new(name, samples);
    let r = frame.radiance.iter().map(|p| p[0]).collect();
    let g = frame.radiance.iter().map(|p| p[1]).collect();
    let b = frame.radiance.iter().map(|p| p[2]).collect();
    let class = frame
        .material_class
        .iter()
        .map(|&c| c as u8 as u32)
        .collect();
    let channels = AnyChannels::sort(smallvec_of(vec![
        channel("R", FlatSamples::F32(r)),
        channel("G", FlatSamples::F32(g)),
        channel("B", FlatSamples::F32(b)),
        channel("Z", FlatSamples::F32(frame.depth.clone())),
        channel("id", FlatSamples::U32(frame.object_id.clone())),
        channel("class", FlatSamples::U32(class)),
    ]));

    let mut attributes = LayerAttributes::default();
    attributes.other.insert(
        Text::from(FRAME_ATTRIBUTE),
        AttributeValue::Text(Text::from(frame_attribute_text(frame).as_str())),
    );

    let image = Image::from_layer(Layer::new(size, attributes, ENCODING, channels));
    let mut bytes = Vec::new();
    // Single-threaded: workers already keep every core busy with tasks, and `exr` would build a
    // thread pool per call.
    image
        .write()
        .non_parallel()
        .to_buffered(Cursor::new(&mut bytes))
        .map_err(|e| frame_error(path, format!("EXR encoding failed: {e}")))?;
    Ok(bytes)
}

/// Writes a frame as EXR, atomically (see the module docs for the layout).
pub fn write_exr(path: &Path, frame: &Frame) -> Result<()> {
    check_buffers(path, frame)?;
    let bytes = encode_exr(frame)?;
    write_file_atomic(path, &bytes)
}

/// Reads a frame written by [`write_exr`]. Any deviation — not an EXR, truncated, missing
/// channels or attributes, wrong sizes, checksum mismatch — is an error naming the file.
pub fn read_exr(path: &Path) -> Result<Frame> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_exr(path, &bytes)
}

/// Decodes EXR bytes as [`read_exr`] does; `path` only names the source in errors.
pub fn decode_exr(path: &Path, bytes: &[u8]) -> Result<Frame> {
    let image = decode_any(path, bytes)?;
    let layer = &image.layer_data;
    let attrs = &layer.attributes.other;

    let text = match attrs.get(&Text::from(FRAME_ATTRIBUTE)) {
        Some(AttributeValue::Text(t)) => t.to_string(),
        _ => {
            return Err(frame_error(
                path,
                format!("not a Glimpse frame: header attribute `{FRAME_ATTRIBUTE}` is missing"),
            ));
        }
    };
    let meta = parse_frame_attribute(&text)
        .map_err(|m| frame_error(path, format!("header attribute `{FRAME_ATTRIBUTE}`: {m}")))?;
    let size = layer.size;
    if (meta.width as usize, meta.height as usize) != (size.0, size.1) {
        return Err(frame_error(
            path,
            format!(
                "camera size {}×{} does not match the data window {}×{}",
                meta.width, meta.height, size.0, size.1
            ),
        ));
    }
    let camera = Camera {
        position: meta.position,
        rotation: meta.rotation,
        yfov_deg: meta.yfov_deg,
        width: meta.width,
        height: meta.height,
    };
    let checksum = meta.checksum;
    let n = size.0 * size.1;

    let find = |name: &str| -> Result<&FlatSamples> {
        let ch = layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name == *name)
            .ok_or_else(|| frame_error(path, format!("channel `{name}` is missing")))?;
        if ch.sample_data.len() != n {
            return Err(frame_error(
                path,
                format!(
                    "channel `{name}` has {} samples, expected {n}",
                    ch.sample_data.len()
                ),
            ));
        }
        Ok(&ch.sample_data)
    };
    let f32s = |name: &str| -> Result<&Vec<f32>> {
        match find(name)? {
            FlatSamples::F32(v) => Ok(v),
            _ => Err(frame_error(path, format!("channel `{name}` must be f32"))),
        }
    };
    let u32s = |name: &str| -> Result<&Vec<u32>> {
        match find(name)? {
            FlatSamples::U32(v) => Ok(v),
            _ => Err(frame_error(path, format!("channel `{name}` must be u32"))),
        }
    };
    let (r, g, b) = (f32s("R")?, f32s("G")?, f32s("B")?);
    let depth = f32s("Z")?.clone();
    let object_id = u32s("id")?.clone();
    let classes = u32s("class")?;
    if let Some(bad) = classes
        .iter()
        .find(|&&c| c > MaterialClass::Transmissive as u32)
    {
        return Err(frame_error(
            path,
            format!("channel `class` holds {bad}, not a material class"),
        ));
    }
    let frame = Frame {
        camera,
        radiance: (0..n).map(|i| [r[i], g[i], b[i]]).collect(),
        depth,
        object_id,
        material_class: classes
            .iter()
            .map(|&c| MaterialClass::from_u8(c as u8))
            .collect(),
    };
    let actual = frame_checksum(&frame);
    if actual != checksum {
        return Err(frame_error(
            path,
            format!("checksum mismatch: header says {checksum}, pixels hash to {actual}"),
        ));
    }
    Ok(frame)
}

fn smallvec_of(list: Vec<AnyChannel<FlatSamples>>) -> SmallVec<[AnyChannel<FlatSamples>; 4]> {
    SmallVec::from_vec(list)
}

/// The text of the [`FRAME_ATTRIBUTE`] header attribute.
fn frame_attribute_text(frame: &Frame) -> String {
    let c = &frame.camera;
    format!(
        "format={FRAME_FORMAT_VERSION}\ncamera.position={:?} {:?} {:?}\ncamera.rotation={:?} {:?} {:?} {:?}\n\
         camera.yfov_deg={:?}\ncamera.size={} {}\nchecksum={}\n",
        c.position.x,
        c.position.y,
        c.position.z,
        c.rotation.x,
        c.rotation.y,
        c.rotation.z,
        c.rotation.w,
        c.yfov_deg,
        c.width,
        c.height,
        frame_checksum(frame)
    )
}

struct FrameMeta {
    position: DVec3,
    rotation: DQuat,
    yfov_deg: f64,
    width: u32,
    height: u32,
    checksum: String,
}

fn parse_frame_attribute(text: &str) -> std::result::Result<FrameMeta, String> {
    let mut fields = std::collections::HashMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let (k, v) = line
            .split_once('=')
            .ok_or_else(|| format!("malformed line {line:?}"))?;
        fields.insert(k.trim(), v.trim());
    }
    let get = |k: &str| {
        fields
            .get(k)
            .copied()
            .ok_or_else(|| format!("`{k}` is missing"))
    };
    fn numbers<T: std::str::FromStr>(
        k: &str,
        v: &str,
        n: usize,
    ) -> std::result::Result<Vec<T>, String> {
        let out: Vec<T> = v
            .split_whitespace()
            .map(|t| t.parse::<T>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| format!("`{k}` is not {n} numbers: {v:?}"))?;
        if out.len() != n {
            return Err(format!("`{k}` is not {n} numbers: {v:?}"));
        }
        Ok(out)
    }
    let format: i32 = numbers("format", get("format")?, 1)?[0];
    if format != FRAME_FORMAT_VERSION {
        return Err(format!(
            "frame format version {format}, this build reads {FRAME_FORMAT_VERSION}"
        ));
    }
    let p: Vec<f64> = numbers("camera.position", get("camera.position")?, 3)?;
    let q: Vec<f64> = numbers("camera.rotation", get("camera.rotation")?, 4)?;
    let fov: Vec<f64> = numbers("camera.yfov_deg", get("camera.yfov_deg")?, 1)?;
    let size: Vec<u32> = numbers("camera.size", get("camera.size")?, 2)?;
    Ok(FrameMeta {
        position: DVec3::new(p[0], p[1], p[2]),
        rotation: DQuat::from_xyzw(q[0], q[1], q[2], q[3]),
        yfov_deg: fov[0],
        width: size[0],
        height: size[1],
        checksum: get("checksum")?.to_string(),
    })
}

type AnyImage = Image<Layer<AnyChannels<FlatSamples>>>;

/// Decodes the first layer of any scanline/tiled EXR, refusing absurd sizes before allocating.
fn decode_any(path: &Path, bytes: &[u8]) -> Result<AnyImage> {
    let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
        .map_err(|e| frame_error(path, format!("not a readable EXR file: {e}")))?;
    for header in meta.headers.iter() {
        let s = header.layer_size;
        if s.0 == 0 || s.1 == 0 || (s.0 as u64) * (s.1 as u64) > MAX_IMAGE_PIXELS {
            return Err(frame_error(
                path,
                format!("EXR data window {}×{} is outside the limits", s.0, s.1),
            ));
        }
    }
    read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .non_parallel()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| frame_error(path, format!("EXR decoding failed: {e}")))
}

/// An RGB image read from an arbitrary EXR file (e.g. one written by another renderer).
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    /// Linear RGB, row-major from the top.
    pub pixels: Vec<[f32; 3]>,
}

/// Reads the `R`, `G`, `B` channels (any sample type; a layer prefix such as `beauty.R` is
/// accepted; a lone `Y` channel is read as grey) of the first layer of any EXR file.
pub fn read_exr_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let image = decode_any(path, &bytes)?;
    let layer = &image.layer_data;
    let (w, h) = (layer.size.0, layer.size.1);
    let find = |name: &str| {
        layer.channel_data.list.iter().find(|c| {
            let full = c.name.to_string();
            full == name || full.rsplit('.').next() == Some(name)
        })
    };
    let values =
        |c: &AnyChannel<FlatSamples>| -> Vec<f32> { c.sample_data.values_as_f32().collect() };
    let pixels: Vec<[f32; 3]> = match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => {
            let (r, g, b) = (values(r), values(g), values(b));
            (0..w * h).map(|i| [r[i], g[i], b[i]]).collect()
        }
        (_, _, _, Some(y)) => values(y).into_iter().map(|v| [v; 3]).collect(),
        _ => {
            return Err(frame_error(path, "EXR has neither R, G, B nor Y channels"));
        }
    };
    Ok(RgbImage {
        width: w as u32,
        height: h as u32,
        pixels,
    })
}

// ---------------------------------------------------------------------------------------------
// Preview

/// Writes the frame as it is delivered — through `display` ([`DisplayTransform::encode_srgb8`])
/// — as an 8-bit sRGB PNG, atomically.
pub fn write_png_preview(path: &Path, frame: &Frame, display: &DisplayTransform) -> Result<()> {
    let bytes = encode_png_preview(path, frame, display)?;
    write_file_atomic(path, &bytes)
}

/// The PNG bytes [`write_png_preview`] writes; errors name `what` (the file or frame).
pub fn encode_png_preview(
    what: &Path,
    frame: &Frame,
    display: &DisplayTransform,
) -> Result<Vec<u8>> {
    check_buffers(what, frame)?;
    let rgb = display.encode_srgb8(&frame.radiance);
    let image = image::RgbImage::from_raw(frame.camera.width, frame.camera.height, rgb)
        .ok_or_else(|| frame_error(what, "preview buffer has the wrong size"))?;
    let mut bytes = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| frame_error(what, format!("PNG encoding failed: {e}")))?;
    Ok(bytes)
}

/// A job's delivered frames as one animated PNG (APNG, playable in every browser), written
/// frame by frame through the job's display transform at its frame rate, looping. The file
/// appears complete or not at all: it is written beside `path` and renamed by
/// [`AnimatedPreview::finish`] (dropped unfinished, nothing is left behind).
pub struct AnimatedPreview {
    path: PathBuf,
    temp: PathBuf,
    writer: Option<png::Writer<std::io::BufWriter<File>>>,
    size: (u32, u32),
    frames: u32,
    written: u32,
}

/// An APNG frame delay as png's (numerator, denominator) seconds: exactly 1/fps for a whole
/// frame rate, else to the millisecond.
fn frame_delay(fps: f64) -> (u16, u16) {
    if fps.fract() == 0.0 && (1.0..=65535.0).contains(&fps) {
        (1, fps as u16)
    } else {
        let ms = (1000.0 / fps).round();
        (
            if ms.is_finite() {
                ms.clamp(1.0, 65535.0) as u16
            } else {
                1000
            },
            1000,
        )
    }
}

impl AnimatedPreview {
    /// Starts `path` for `frames` frames of `width`×`height` shown at `fps` frames per second.
    pub fn create(path: &Path, width: u32, height: u32, frames: u32, fps: f64) -> Result<Self> {
        if frames == 0 || width == 0 || height == 0 {
            return Err(frame_error(
                path,
                "an animated preview needs at least one frame and pixel",
            ));
        }
        let temp = temp_path_for(path);
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&temp)
            .map_err(|e| Error::io(path, e))?;
        let png_error = |e: png::EncodingError| frame_error(path, format!("APNG encoding: {e}"));
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        encoder.set_animated(frames, 0).map_err(png_error)?;
        let (num, den) = frame_delay(fps);
        encoder.set_frame_delay(num, den).map_err(png_error)?;
        let writer = encoder.write_header().map_err(|e| {
            let _ = std::fs::remove_file(&temp);
            png_error(e)
        })?;
        Ok(AnimatedPreview {
            path: path.to_path_buf(),
            temp,
            writer: Some(writer),
            size: (width, height),
            frames,
            written: 0,
        })
    }

    /// Appends `frame` as the viewer sees it through `display`.
    pub fn push(&mut self, frame: &Frame, display: &DisplayTransform) -> Result<()> {
        check_buffers(&self.path, frame)?;
        let size = (frame.camera.width, frame.camera.height);
        self.push_srgb8(size, &display.encode_srgb8(&frame.radiance))
    }

    /// Appends a frame already encoded for the display: `size` pixels of 8-bit sRGB, RGB.
    pub fn push_srgb8(&mut self, size: (u32, u32), rgb: &[u8]) -> Result<()> {
        let pixels = size.0 as usize * size.1 as usize;
        if size != self.size || rgb.len() != 3 * pixels || self.written >= self.frames {
            return Err(frame_error(
                &self.path,
                format!(
                    "frame {} of the animated preview is {}×{}, the preview {}×{} of {} frames",
                    self.written, size.0, size.1, self.size.0, self.size.1, self.frames
                ),
            ));
        }
        let writer = self
            .writer
            .as_mut()
            .expect("an unfinished preview has its writer");
        writer
            .write_image_data(rgb)
            .map_err(|e| frame_error(&self.path, format!("APNG encoding: {e}")))?;
        self.written += 1;
        Ok(())
    }

    /// Closes the file and moves it into place; every frame must have been pushed.
    pub fn finish(mut self) -> Result<()> {
        if self.written != self.frames {
            return Err(frame_error(
                &self.path,
                format!("{} of {} frames written", self.written, self.frames),
            ));
        }
        let writer = self
            .writer
            .take()
            .expect("an unfinished preview has its writer");
        let done = writer
            .finish()
            .map_err(|e| frame_error(&self.path, format!("APNG encoding: {e}")))
            .and_then(|()| {
                File::open(&self.temp)
                    .and_then(|f| f.sync_all())
                    .and_then(|()| std::fs::rename(&self.temp, &self.path))
                    .map_err(|e| Error::io(&self.path, e))
            });
        if done.is_err() {
            let _ = std::fs::remove_file(&self.temp);
        }
        done
    }
}

impl Drop for AnimatedPreview {
    fn drop(&mut self) {
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Atomic files

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Prefix of the temporary files [`write_file_atomic`] creates beside their target.
pub const TEMP_PREFIX: &str = ".glimpse-tmp.";

/// The temporary path used to write `path`: same directory (so the rename is atomic), unique per
/// process and call.
fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let unique = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    path.with_file_name(format!(
        "{TEMP_PREFIX}{name}.{}.{unique}.{nanos}",
        std::process::id()
    ))
}

/// Writes `bytes` to `path` so that a reader sees either the old file or the complete new one:
/// a temporary file in the same directory, written, flushed and fsynced, then renamed over
/// `path`, then the directory fsynced. Concurrent writers of one path each rename a complete file;
/// the last rename wins. On error the temporary file is removed. A full disk surfaces as
/// [`Error::Io`] for which [`Error::is_disk_full`] is true.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let temp = temp_path_for(path);
    let result = (|| -> std::io::Result<()> {
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&temp)?;
        file.write_all(bytes)?;
        file.flush()?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&temp, path)?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&temp);
        return Err(Error::io(path, e));
    }
    // Make the rename itself durable.
    File::open(&dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| Error::io(&dir, e))
}

impl Error {
    /// Is this a full disk (ENOSPC / EDQUOT)? Workers classify it apart from other failures: the
    /// task may succeed on another worker, and this one should stop taking work.
    pub fn is_disk_full(&self) -> bool {
        match self {
            Error::Io { cause, .. } => {
                cause.kind() == std::io::ErrorKind::StorageFull
                    || cause.kind() == std::io::ErrorKind::QuotaExceeded
                    || matches!(
                        cause.raw_os_error(),
                        Some(libc::ENOSPC) | Some(libc::EDQUOT)
                    )
            }
            _ => false,
        }
    }
}
