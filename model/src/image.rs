//! An 8-bit grey image in memory: what a camera driver hands the feature extractor.

use std::fmt;

/// Row-major 8-bit pixels, no padding between rows.
#[derive(Clone, PartialEq, Eq)]
pub struct GrayImage {
    width_px: u32,
    height_px: u32,
    pixels: Vec<u8>,
}

impl fmt::Debug for GrayImage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "GrayImage({}×{})", self.width_px, self.height_px)
    }
}

/// Why bytes do not make an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{len} bytes do not make a {width_px}×{height_px} 8-bit image")]
pub struct ImageSizeError {
    pub width_px: u32,
    pub height_px: u32,
    pub len: usize,
}

impl GrayImage {
    /// A black image.
    pub fn new(width_px: u32, height_px: u32) -> Self {
        GrayImage {
            width_px,
            height_px,
            pixels: vec![0; width_px as usize * height_px as usize],
        }
    }

    pub fn from_pixels(width_px: u32, height_px: u32, pixels: Vec<u8>) -> Result<Self, ImageSizeError> {
        if width_px == 0 || height_px == 0 || pixels.len() != width_px as usize * height_px as usize {
            return Err(ImageSizeError {
                width_px,
                height_px,
                len: pixels.len(),
            });
        }
        Ok(GrayImage {
            width_px,
            height_px,
            pixels,
        })
    }

    pub fn width_px(&self) -> u32 {
        self.width_px
    }

    pub fn height_px(&self) -> u32 {
        self.height_px
    }

    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }

    pub fn pixels_mut(&mut self) -> &mut [u8] {
        &mut self.pixels
    }

    pub fn into_pixels(self) -> Vec<u8> {
        self.pixels
    }

    /// The pixel at column `x`, row `y` (panics outside the image, as slice indexing does).
    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.pixels[y as usize * self.width_px as usize + x as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_is_checked() {
        assert!(GrayImage::from_pixels(4, 3, vec![0; 12]).is_ok());
        let err = GrayImage::from_pixels(4, 3, vec![0; 11]).unwrap_err();
        assert_eq!(err.to_string(), "11 bytes do not make a 4×3 8-bit image");
        assert!(GrayImage::from_pixels(0, 3, vec![]).is_err());
        let mut img = GrayImage::new(4, 3);
        img.pixels_mut()[4 + 2] = 7;
        assert_eq!(img.get(2, 1), 7);
    }
}
