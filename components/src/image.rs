//! A plain row-major image buffer shared by frames, masks and renders.

use serde::{Deserialize, Serialize};

/// Row-major pixels, `pixels[y * width + x]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Image<T> {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<T>,
}

impl<T: Clone> Image<T> {
    pub fn filled(width: u32, height: u32, value: T) -> Self {
        Self { width, height, pixels: vec![value; width as usize * height as usize] }
    }
}

impl<T> Image<T> {
    /// Wraps a buffer; `None` when its length is not `width * height`.
    pub fn from_pixels(width: u32, height: u32, pixels: Vec<T>) -> Option<Self> {
        (pixels.len() == width as usize * height as usize).then_some(Self { width, height, pixels })
    }

    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    #[inline]
    pub fn index(&self, x: u32, y: u32) -> usize {
        y as usize * self.width as usize + x as usize
    }

    #[inline]
    pub fn get(&self, x: u32, y: u32) -> &T {
        &self.pixels[self.index(x, y)]
    }

    pub fn same_size<U>(&self, other: &Image<U>) -> bool {
        self.width == other.width && self.height == other.height
    }
}

impl Image<bool> {
    /// The box [x0, y0, x1, y1) of the set pixels and their count, or `None` when none is set.
    pub fn extent(&self) -> Option<([u32; 4], u32)> {
        let mut b = [u32::MAX, u32::MAX, 0, 0];
        let mut area = 0;
        for (i, _) in self.pixels.iter().enumerate().filter(|(_, m)| **m) {
            let (x, y) = ((i % self.width as usize) as u32, (i / self.width as usize) as u32);
            b = [b[0].min(x), b[1].min(y), b[2].max(x + 1), b[3].max(y + 1)];
            area += 1;
        }
        (area > 0).then_some((b, area))
    }
}

/// 8-bit sRGB colour as stored.
pub type ColorImage = Image<[u8; 3]>;
/// Depth in metres; 0 means invalid.
pub type DepthImage = Image<f32>;
/// Per-pixel instance or class ids; 0 means none.
pub type LabelImage = Image<u16>;
/// A binary mask.
pub type MaskImage = Image<bool>;
