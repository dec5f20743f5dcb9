//! Keyframe and archived-view images in the map folder, stored losslessly so that a loaded map optimizes
//! and relocalizes exactly as the one in memory: colour as 8-bit RGB PNG; depth as a 16-bit PNG in the
//! units of a depth scale under which every pixel is exactly representable (the recording's own, whatever
//! it was), or, when no such scale exists (depth a program computed), as raw deflated floats.
//! Archived views keep their colour as the JPEG the archive already holds.

use dgsg_components::image::{ColorImage, DepthImage};
use serde::{Deserialize, Serialize};
use std::path::Path;

use super::bin::{ByteReader, ByteWriter, decode_part, encode_part};

/// Depth scales tried, in units per metre: millimetres (ScanNet, dgsg's sequences), TUM's 5000, Replica's
/// 6553.5, and 4000 (some Azure Kinect exports). A depth image read from a 16-bit file with one of them
/// round-trips bit for bit.
const DEPTH_SCALES: [f32; 4] = [1000.0, 5000.0, 6553.5, 4000.0];
const DEPTH_MAGIC: &[u8; 8] = b"DGSGDPTH";

/// How a depth image is stored.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DepthEncoding {
    /// 16-bit PNG; metres = value / scale.
    Png16 { scale: f32 },
    /// Raw little-endian floats, deflated (`DGSGDPTH` part).
    F32,
}

impl DepthEncoding {
    pub fn extension(self) -> &'static str {
        match self {
            DepthEncoding::Png16 { .. } => "depth.png",
            DepthEncoding::F32 => "depth.bin",
        }
    }
}

pub fn encode_color_png(image: &ColorImage) -> Vec<u8> {
    let bytes: Vec<u8> = image.pixels.iter().flatten().copied().collect();
    png(&bytes, image.width, image.height, image::ExtendedColorType::Rgb8)
}

fn png(bytes: &[u8], width: u32, height: u32, kind: image::ExtendedColorType) -> Vec<u8> {
    let mut out = Vec::new();
    // Fast deflate: a save of the living room's keyframes stays well under a second; the best level saves
    // about a tenth of the size at several times the cost.
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(encoder, bytes, width, height, kind).expect("encoding a PNG into memory");
    out
}

/// The depth image's bytes and how they are stored.
pub fn encode_depth(depth: &DepthImage) -> (Vec<u8>, DepthEncoding) {
    let exact = |scale: f32| -> Option<Vec<u16>> {
        depth
            .pixels
            .iter()
            .map(|&d| {
                let q = (d * scale).round();
                ((0.0..=65535.0).contains(&q) && (q as u16) as f32 / scale == d).then_some(q as u16)
            })
            .collect()
    };
    for scale in DEPTH_SCALES {
        if let Some(values) = exact(scale) {
            // The encoder takes 16-bit samples in native byte order (it writes PNG's big-endian itself).
            let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
            return (
                png(&bytes, depth.width, depth.height, image::ExtendedColorType::L16),
                DepthEncoding::Png16 { scale },
            );
        }
    }
    let mut w = ByteWriter::default();
    w.u32(depth.width);
    w.u32(depth.height);
    w.shuffled_f32s(&depth.pixels);
    (encode_part(DEPTH_MAGIC, 1, &w.bytes), DepthEncoding::F32)
}

fn decode_image(path: &Path, bytes: &[u8]) -> anyhow::Result<image::DynamicImage> {
    image::load_from_memory(bytes).map_err(|e| anyhow::anyhow!("{}: not a readable image: {e}", path.display()))
}

pub fn decode_color(path: &Path, bytes: &[u8], width: u32, height: u32) -> anyhow::Result<ColorImage> {
    let image = decode_image(path, bytes)?;
    if (image.width(), image.height()) != (width, height) {
        anyhow::bail!(
            "{}: {}×{} pixels, the keyframe's intrinsics say {width}×{height}",
            path.display(),
            image.width(),
            image.height()
        );
    }
    let rgb = image.to_rgb8();
    Ok(ColorImage { width, height, pixels: rgb.pixels().map(|p| p.0).collect() })
}

pub fn decode_depth(
    path: &Path,
    bytes: &[u8],
    encoding: DepthEncoding,
    width: u32,
    height: u32,
) -> anyhow::Result<DepthImage> {
    let image = match encoding {
        DepthEncoding::Png16 { scale } => {
            if !(scale.is_finite() && scale > 0.0) {
                anyhow::bail!("{}: depth scale {scale}, expected a finite number > 0", path.display());
            }
            let image = decode_image(path, bytes)?;
            let image::DynamicImage::ImageLuma16(gray) = image else {
                anyhow::bail!("{}: expected a 16-bit grey depth image", path.display());
            };
            DepthImage {
                width: gray.width(),
                height: gray.height(),
                pixels: gray.pixels().map(|p| p.0[0] as f32 / scale).collect(),
            }
        }
        DepthEncoding::F32 => {
            let body = decode_part(path, bytes, DEPTH_MAGIC, 1)?;
            let mut r = ByteReader::new(path, &body);
            let (w, h) = (r.u32("width")?, r.u32("height")?);
            let pixels = r.shuffled_f32s("pixels")?;
            r.finish("depth")?;
            if pixels.len() as u64 != u64::from(w) * u64::from(h) {
                anyhow::bail!("{}: {} pixels for a {w}×{h} image", path.display(), pixels.len());
            }
            DepthImage { width: w, height: h, pixels }
        }
    };
    if (image.width, image.height) != (width, height) {
        anyhow::bail!("{}: {}×{} pixels, expected {width}×{height}", path.display(), image.width, image.height);
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_round_trips_bit_for_bit_in_both_encodings() {
        let recorded = DepthImage {
            width: 3,
            height: 2,
            pixels: [0u16, 1, 1234, 65535, 800, 7].map(|d| d as f32 / 5000.0).to_vec(),
        };
        let (bytes, encoding) = encode_depth(&recorded);
        assert_eq!(encoding, DepthEncoding::Png16 { scale: 5000.0 });
        let back = decode_depth(Path::new("d.png"), &bytes, encoding, 3, 2).unwrap();
        assert_eq!(
            back.pixels.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
            recorded.pixels.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
        );

        let computed = DepthImage { width: 2, height: 1, pixels: vec![1.0 / 3.0, std::f32::consts::PI] };
        let (bytes, encoding) = encode_depth(&computed);
        assert_eq!(encoding, DepthEncoding::F32);
        assert_eq!(decode_depth(Path::new("d.bin"), &bytes, encoding, 2, 1).unwrap().pixels, computed.pixels);
        assert!(decode_depth(Path::new("d.bin"), &bytes, encoding, 3, 1).is_err());
    }
}
