//! The plain reference renderer: every projected Gaussian at every pixel of its support rectangle, pixel by
//! pixel, with no tiles, no lanes and no early exits beyond the per-pixel blending rules. The tiled rasterizer must
//! produce the same images; the alpha of a pixel is computed by the same two functions in both, so any
//! difference comes from the tiling, the sorting or the rectangles.

// Index loops on purpose: the channel indices address several arrays at once.
#![allow(clippy::needless_range_loop)]

use dgsg_components::splat::{NO_GAUSSIAN, RasterSettings};

use super::project::Projected;
use super::rasterize::{RowDepth, RowPower, gaussian_alpha};
use super::sort::depth::depth_order_reference;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReferenceImages {
    pub color: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
    pub transmittance: Vec<f32>,
    /// Compact index of the Gaussian with the largest weight, or NO_GAUSSIAN.
    pub dominant: Vec<u32>,
}

pub fn render_reference(
    projected: &Projected,
    width: u32,
    height: u32,
    background: [f32; 3],
    settings: &RasterSettings,
) -> ReferenceImages {
    let order = depth_order_reference(&projected.depth);
    let n = width as usize * height as usize;
    let mut out = ReferenceImages {
        color: vec![[0.0; 3]; n],
        depth: vec![0.0; n],
        transmittance: vec![1.0; n],
        dominant: vec![NO_GAUSSIAN; n],
    };
    for y in 0..height {
        for x in 0..width {
            let p = (y * width + x) as usize;
            let (mut t, mut c, mut d) = (1.0f32, [0.0f32; 3], 0.0f32);
            let mut best = 0.0f32;
            for &g in &order {
                let g = g as usize;
                let splat = &projected.splats[g];
                let rect = splat.rect;
                // The rectangle is the support (see `project::Splat2d::rect`).
                if x < rect[0] || x >= rect[2] || y < rect[1] || y >= rect[3] {
                    continue;
                }
                let [mx, my] = splat.xy;
                let (dx, dy) = (x as f32 + 0.5 - mx, y as f32 + 0.5 - my);
                let power = RowPower::new(splat.conic, dy).at(dx);
                let (_, alpha) = gaussian_alpha(power, splat.opacity, settings.alpha_max);
                if power > 0.0 || alpha < settings.alpha_min {
                    continue;
                }
                let next_t = t * (1.0 - alpha);
                if next_t < settings.transmittance_min {
                    break;
                }
                let w = alpha * t;
                for ch in 0..3 {
                    c[ch] += w * splat.color[ch];
                }
                d += w * RowDepth::new(splat.depth, splat.depth_slope, dy).at(dx);
                if w > best {
                    best = w;
                    out.dominant[p] = g as u32;
                }
                t = next_t;
            }
            out.color[p] = [0, 1, 2].map(|ch| c[ch] + t * background[ch]);
            out.depth[p] = d;
            out.transmittance[p] = t;
        }
    }
    out
}
