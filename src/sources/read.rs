//! Helpers the readers share: image decoding with size checks, and pose parsing with finiteness checks.

use dgsg_components::image::{ColorImage, DepthImage, LabelImage};
use dgsg_components::Intrinsics;
use glam::{Affine3A, Mat3A, Vec3A};
use std::path::Path;

use super::SourceError;

fn open_image(path: &Path) -> Result<image::DynamicImage, SourceError> {
    if !path.is_file() {
        return Err(SourceError::Missing { path: path.to_path_buf(), what: "image file".into() });
    }
    image::ImageReader::open(path)
        .map_err(|source| SourceError::Io { path: path.to_path_buf(), source })?
        .with_guessed_format()
        .map_err(|source| SourceError::Io { path: path.to_path_buf(), source })?
        .decode()
        .map_err(|e| SourceError::Image { path: path.to_path_buf(), message: e.to_string() })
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

/// An 8-bit colour image; resized to `resize_to` when given, else it must have the `expected` size.
pub fn read_color(path: &Path, expected: (u32, u32), resize_to: bool) -> Result<ColorImage, SourceError> {
    let mut rgb = open_image(path)?.to_rgb8();
    if resize_to && rgb.dimensions() != expected {
        // Triangle filtering: colour exports (ScanNet) are larger than depth, and a box-like filter avoids
        // the aliasing of nearest-neighbour decimation.
        rgb = image::imageops::resize(&rgb, expected.0, expected.1, image::imageops::FilterType::Triangle);
    }
    check_size(path, "colour image", rgb.dimensions(), expected)?;
    let (width, height) = rgb.dimensions();
    let pixels = rgb.pixels().map(|p| p.0).collect();
    Ok(ColorImage { width, height, pixels })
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

/// A camera-to-world pose from a row-major 4×4 (the last row is ignored). `None` when it is not finite
/// or its rotation block is not a rotation (such poses are skipped, not fatal).
pub fn pose_from_row_major(m: &[f64]) -> Option<Affine3A> {
    if m.len() < 12 || !m[..12].iter().all(|v| v.is_finite()) {
        return None;
    }
    let col = |c: usize| Vec3A::new(m[c] as f32, m[4 + c] as f32, m[8 + c] as f32);
    let rotation = Mat3A::from_cols(col(0), col(1), col(2));
    let det = rotation.determinant();
    // Recorded poses carry a few decimals of rounding; 1e-2 tolerates that but rejects scaled or
    // mirrored matrices.
    if (det - 1.0).abs() > 1e-2 {
        return None;
    }
    Some(Affine3A::from_mat3_translation(rotation.into(), glam::Vec3::new(m[3] as f32, m[7] as f32, m[11] as f32)))
}

/// Reads a text file, naming it on failure.
pub fn read_text(path: &Path, what: &str) -> Result<String, SourceError> {
    if !path.is_file() {
        return Err(SourceError::Missing { path: path.to_path_buf(), what: what.to_string() });
    }
    std::fs::read_to_string(path).map_err(|source| SourceError::Io { path: path.to_path_buf(), source })
}

/// Lines that carry data: trimmed, numbered from 1, skipping blanks and `#` comments.
pub fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Image size the intrinsics promise.
pub fn size_of(k: &Intrinsics) -> (u32, u32) {
    (k.width, k.height)
}
