//! Depth images in one canonical form, decoded from the REP 118 pixel encodings.
//!
//! Every pixel of a [`DepthImage`] is one `f32` whose value says its class, so that the
//! math downstream (collision, model, baselines) never sees encodings:
//! - a finite value in `[min_m, max_m]`: a valid depth in metres along the optical axis;
//! - `f32::INFINITY`: no return, or beyond max range: free out to max range;
//! - `0.0`: invalid (below min range, zero, negative, -Inf, 16-bit 0 = no data).

use crate::{Error, Result};

/// Depth limits shared by every command (`--min-range`, `--max-range`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RangeLimits {
    pub min_m: f32,
    pub max_m: f32,
}

impl Default for RangeLimits {
    fn default() -> Self {
        RangeLimits {
            min_m: 0.2,
            max_m: 10.0,
        }
    }
}

/// What a pixel of a [`DepthImage`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelClass {
    Valid,
    /// No return or beyond max range: free out to max range.
    NoReturn,
    Invalid,
}

/// REP 118 depth pixel encodings: wire names, so they live in [`crate::msg`] (the log layer
/// parses them without calling up into the math).
pub use crate::msg::PixelEncoding;

/// A depth image in the canonical form described in the module docs. Row-major, `width * height`.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub depth_m: Vec<f32>,
}

impl DepthImage {
    /// An image of all-invalid pixels.
    pub fn new(width: u32, height: u32) -> Self {
        DepthImage {
            width,
            height,
            depth_m: vec![0.0; width as usize * height as usize],
        }
    }

    /// Classifies a depth in metres as read from a 32FC1 pixel (or a 16-bit pixel / 1000).
    #[inline]
    pub fn canonical(depth_m: f32, limits: RangeLimits) -> f32 {
        if depth_m.is_nan() || depth_m == f32::INFINITY || depth_m > limits.max_m {
            f32::INFINITY
        } else if depth_m >= limits.min_m && depth_m > 0.0 {
            depth_m
        } else {
            0.0
        }
    }

    #[inline]
    pub fn class_of(value: f32) -> PixelClass {
        if value == f32::INFINITY {
            PixelClass::NoReturn
        } else if value > 0.0 {
            PixelClass::Valid
        } else {
            PixelClass::Invalid
        }
    }

    #[inline]
    pub fn class(&self, u: u32, v: u32) -> PixelClass {
        Self::class_of(self.depth_m[v as usize * self.width as usize + u as usize])
    }

    #[inline]
    pub fn get(&self, u: u32, v: u32) -> f32 {
        self.depth_m[v as usize * self.width as usize + u as usize]
    }

    /// Share of pixels that are valid (a return within range).
    pub fn valid_fraction(&self) -> f64 {
        let n = self
            .depth_m
            .iter()
            .filter(|d| Self::class_of(**d) == PixelClass::Valid)
            .count();
        n as f64 / self.depth_m.len().max(1) as f64
    }

    /// Decodes raw pixel bytes (any row stride, either byte order), checking every size first.
    pub fn from_pixels(
        data: &[u8],
        width: u32,
        height: u32,
        step: u32,
        encoding: PixelEncoding,
        is_bigendian: bool,
        limits: RangeLimits,
    ) -> Result<Self> {
        let bpp = encoding.bytes_per_pixel();
        let row = (width as u64) * bpp as u64;
        if width == 0 || height == 0 {
            return Err(Error::decode(format!(
                "image is {width}x{height}: no pixels"
            )));
        }
        if (step as u64) < row {
            return Err(Error::decode(format!(
                "step {step} is smaller than width {width} x {bpp} bytes per pixel = {row}"
            )));
        }
        // The last row needs only `row` bytes, but ROS drivers always send step * height.
        let needed = step as u64 * height as u64;
        if (data.len() as u64) < needed {
            return Err(Error::decode(format!(
                "data has {} bytes, step {step} x height {height} needs {needed}",
                data.len()
            )));
        }
        let (w, h, step) = (width as usize, height as usize, step as usize);
        let mut out = Vec::with_capacity(w * h);
        for v in 0..h {
            let r = &data[v * step..v * step + w * bpp];
            match encoding {
                PixelEncoding::Float32Metres => out.extend(r.chunks_exact(4).map(|b| {
                    let b = [b[0], b[1], b[2], b[3]];
                    let d = if is_bigendian {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    };
                    Self::canonical(d, limits)
                })),
                _ => out.extend(r.chunks_exact(2).map(|b| {
                    let b = [b[0], b[1]];
                    let mm = if is_bigendian {
                        u16::from_be_bytes(b)
                    } else {
                        u16::from_le_bytes(b)
                    };
                    if mm == 0 {
                        0.0
                    } else {
                        Self::canonical(mm as f32 / 1000.0, limits)
                    }
                })),
            }
        }
        Ok(DepthImage {
            width,
            height,
            depth_m: out,
        })
    }

    /// Nearest-neighbour resize (as the authors did): output pixel u' samples u = floor(u' * w / w').
    pub fn resized_nearest(&self, width: u32, height: u32) -> Self {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let mut out = Vec::with_capacity(width as usize * height as usize);
        for v in 0..height as u64 {
            let sv = (v * self.height as u64 / height as u64) as u32;
            for u in 0..width as u64 {
                let su = (u * self.width as u64 / width as u64) as u32;
                out.push(self.get(su, sv));
            }
        }
        DepthImage {
            width,
            height,
            depth_m: out,
        }
    }
}

/// A collision image: per pixel, the collision-free depth (metres along the optical axis)
/// a robot can travel along the pixel's ray, capped at max range; 0 where the input was invalid.
#[derive(Debug, Clone, PartialEq)]
pub struct CollisionImage {
    pub width: u32,
    pub height: u32,
    pub depth_m: Vec<f32>,
}

/// 32FC1 little-endian pixel bytes (step = width * 4) of metres: a wire format, in
/// [`crate::msg`].
pub use crate::msg::encode_32fc1_le;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_like_rep118() {
        let l = RangeLimits::default();
        assert_eq!(DepthImage::canonical(f32::NAN, l), f32::INFINITY);
        assert_eq!(DepthImage::canonical(f32::INFINITY, l), f32::INFINITY);
        assert_eq!(DepthImage::canonical(12.0, l), f32::INFINITY);
        assert_eq!(DepthImage::canonical(f32::NEG_INFINITY, l), 0.0);
        assert_eq!(DepthImage::canonical(-1.0, l), 0.0);
        assert_eq!(DepthImage::canonical(0.1, l), 0.0);
        assert_eq!(DepthImage::canonical(3.5, l), 3.5);
    }

    #[test]
    fn decodes_16bit_with_stride_and_byte_order() {
        // 2x2, step 6 (2 bytes of padding per row), big-endian millimetres.
        let data = [
            0x0b, 0xb8, 0x00, 0x00, 0xff, 0xff, 0x00, 0x64, 0x27, 0x10, 0xee, 0xee,
        ];
        let img = DepthImage::from_pixels(
            &data,
            2,
            2,
            6,
            PixelEncoding::Uint16Millimetres,
            true,
            RangeLimits::default(),
        )
        .unwrap();
        assert_eq!(img.depth_m, vec![3.0, 0.0, 0.0, 10.0]);
        assert!(DepthImage::from_pixels(
            &data[..11],
            2,
            2,
            6,
            PixelEncoding::Uint16Millimetres,
            true,
            RangeLimits::default()
        )
        .is_err());
        assert!(DepthImage::from_pixels(
            &data,
            4,
            2,
            6,
            PixelEncoding::Uint16Millimetres,
            true,
            RangeLimits::default()
        )
        .is_err());
    }
}
