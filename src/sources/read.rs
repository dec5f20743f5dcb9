//! Helpers the readers share: image decoding with size checks, and pose parsing with finiteness checks.

use dgsg_components::Intrinsics;
use dgsg_components::image::{ColorImage, DepthImage, LabelImage};
use dgsg_components::textfile::read_text_file;
use glam::{Affine3A, Mat3A, Vec3A};
use std::path::Path;

use super::SourceError;

fn open_image(path: &Path) -> Result<image::DynamicImage, SourceError> {
    if !path.is_file() {
        return Err(SourceError::Missing { path: path.to_path_buf(), what: "image file".into() });
    }
    let mut reader = image::ImageReader::open(path)
        .map_err(|error| SourceError::Io { path: path.to_path_buf(), error })?
        .with_guessed_format()
        .map_err(|error| SourceError::Io { path: path.to_path_buf(), error })?;
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_IMAGE_BYTES);
    reader.limits(limits);
    reader.decode().map_err(|e| SourceError::Image { path: path.to_path_buf(), message: e.to_string() })
}

fn check_size(path: &Path, what: &str, found: (u32, u32), expected: (u32, u32)) -> Result<(), SourceError> {
    if found != expected {
        return Err(SourceError::Format {
            path: path.to_path_buf(),
            field: format!("{what} size"),
            found: format!("{}×{}", found.0, found.1),
            expected: format!("{}×{} (from the intrinsics; override with [source.intrinsics])", expected.0, expected.1),
        });
    }
    Ok(())
}

/// Most memory decoding or resizing one image may take: the `image` crate's default decoding limit, which
/// [`open_image`] applies. A corrupt header can claim any size; beyond this it is an error, not an
/// allocation that aborts the process.
pub const MAX_IMAGE_BYTES: u64 = 512 << 20;

/// An 8-bit colour image; resized to `resize_to` when given, else it must have the `expected` size.
pub fn read_color(path: &Path, expected: (u32, u32), resize_to: bool) -> Result<ColorImage, SourceError> {
    let mut rgb = open_image(path)?.to_rgb8();
    if resize_to && rgb.dimensions() != expected {
        // The resize works in four f32 channels (16 bytes a pixel) at the larger of the two sizes.
        let (width, height) = rgb.dimensions();
        let working = width.max(expected.0) as u64 * height.max(expected.1) as u64 * 16;
        if working > MAX_IMAGE_BYTES {
            return Err(SourceError::Format {
                path: path.to_path_buf(),
                field: "colour image size".into(),
                found: format!("{width}×{height}"),
                expected: format!(
                    "a size that resizes to {}×{} within {} MiB (check the intrinsics' size)",
                    expected.0,
                    expected.1,
                    MAX_IMAGE_BYTES >> 20
                ),
            });
        }
        // Triangle filtering: colour exports (ScanNet) are larger than depth, and a box-like filter avoids
        // the aliasing of nearest-neighbour decimation.
        rgb = image::imageops::resize(&rgb, expected.0, expected.1, image::imageops::FilterType::Triangle);
    }
    check_size(path, "colour image", rgb.dimensions(), expected)?;
    Ok(color_of(rgb))
}

/// An 8-bit colour image at the size it has (a frame given on the command line).
pub fn read_color_as_is(path: &Path) -> Result<ColorImage, SourceError> {
    Ok(color_of(open_image(path)?.to_rgb8()))
}

fn color_of(rgb: image::RgbImage) -> ColorImage {
    let (width, height) = rgb.dimensions();
    ColorImage { width, height, pixels: rgb.pixels().map(|p| p.0).collect() }
}

/// A 16-bit depth image in stored units, divided by `scale` to metres. 8-bit or colour depth is refused:
/// it cannot carry metric depth.
pub fn read_depth(path: &Path, expected: (u32, u32), scale: f32) -> Result<DepthImage, SourceError> {
    let raw = read_u16(path, "depth image")?;
    check_size(path, "depth image", (raw.width, raw.height), expected)?;
    let pixels = raw.pixels.iter().map(|&d| d as f32 / scale).collect();
    Ok(DepthImage { width: raw.width, height: raw.height, pixels })
}

/// A 16-bit label image (instance ids).
pub fn read_labels(path: &Path, expected: (u32, u32)) -> Result<LabelImage, SourceError> {
    let raw = read_u16(path, "instance image")?;
    check_size(path, "instance image", (raw.width, raw.height), expected)?;
    Ok(raw)
}

fn read_u16(path: &Path, what: &str) -> Result<LabelImage, SourceError> {
    let image = open_image(path)?;
    let luma = match image {
        image::DynamicImage::ImageLuma16(buffer) => buffer,
        other => {
            return Err(SourceError::Format {
                path: path.to_path_buf(),
                field: format!("{what} pixel format"),
                found: format!("{:?}", other.color()),
                expected: "16-bit single-channel (L16)".into(),
            });
        }
    };
    let (width, height) = luma.dimensions();
    Ok(LabelImage { width, height, pixels: luma.into_raw() })
}

/// Parses whitespace-separated floats of a line.
pub fn parse_floats(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>, SourceError> {
    line.split_whitespace()
        .map(|tok| {
            tok.parse::<f64>().map_err(|_| SourceError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                message: format!("`{tok}` is not a number"),
            })
        })
        .collect()
}

/// A camera-to-world pose from a row-major 4×4 (the last row is ignored), or why it is unusable: not finite,
/// or its rotation block is not a rotation (such poses are skipped, not fatal).
pub fn pose_from_row_major(m: &[f64]) -> Result<Affine3A, String> {
    if m.len() < 12 {
        return Err(format!("{} numbers, expected a 4×4 matrix", m.len()));
    }
    if !m[..12].iter().all(|v| v.is_finite()) {
        return Err("non-finite pose (inf or NaN)".into());
    }
    // Finite as f64 but not as f32 (beyond ±3.4e38) would be an infinite pose once converted.
    if !m[..12].iter().all(|&v| (v as f32).is_finite()) {
        return Err("a pose value beyond the range of f32 (±3.4e38)".into());
    }
    let col = |c: usize| Vec3A::new(m[c] as f32, m[4 + c] as f32, m[8 + c] as f32);
    let rotation = Mat3A::from_cols(col(0), col(1), col(2));
    let det = rotation.determinant();
    // Recorded poses carry a few decimals of rounding; 1e-2 tolerates that but rejects scaled or
    // mirrored matrices. Written so that a NaN determinant (an overflowing product) is rejected too.
    if det.is_nan() || (det - 1.0).abs() > 1e-2 {
        return Err(format!("the rotation block has determinant {det:.4}, not 1 (not a rotation)"));
    }
    Ok(Affine3A::from_mat3_translation(rotation.into(), glam::Vec3::new(m[3] as f32, m[7] as f32, m[11] as f32)))
}

/// Largest trajectory or image list read: a TUM ground truth sampled at 100 Hz for an hour is about 30 MB,
/// so 256 MiB refuses no real recording while bounding what a wrong path (a huge log file) costs.
pub const MAX_LIST_BYTES: u64 = 256 << 20;

/// Reads a text file, naming it on failure. Only regular files are read (a FIFO would block, a device
/// never ends), and at most [`MAX_LIST_BYTES`].
pub fn read_text(path: &Path, what: &str) -> Result<String, SourceError> {
    match read_text_file(path, MAX_LIST_BYTES) {
        Ok(text) => Ok(text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(SourceError::Missing { path: path.to_path_buf(), what: what.to_string() })
        }
        Err(error) => Err(SourceError::Io { path: path.to_path_buf(), error }),
    }
}

/// The data lines of a list file that must not be empty: an empty trajectory or association file is a
/// broken recording, not one of zero frames.
pub fn non_empty_data_lines<'a>(
    path: &Path,
    text: &'a str,
    expected: &str,
) -> Result<Vec<(usize, &'a str)>, SourceError> {
    let lines: Vec<(usize, &str)> = data_lines(text).collect();
    if lines.is_empty() {
        return Err(SourceError::Empty { path: path.to_path_buf(), expected: expected.to_string() });
    }
    Ok(lines)
}

/// Lines that carry data: trimmed, numbered from 1, skipping blanks and `#` comments.
pub fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Image size the intrinsics promise.
pub fn size_of(k: &Intrinsics) -> (u32, u32) {
    (k.width, k.height)
}
