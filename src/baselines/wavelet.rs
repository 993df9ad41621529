//! Wavelet baseline: a 2D Haar ('db1') decomposition to full depth, keep the n largest-magnitude
//! coefficients over every subband (approximation included), invert.
//!
//! Computed exactly as PyWavelets `wavedec2(img, 'db1', mode='symmetric')` and `waverec2`:
//! - each level halves a side of length s to floor((s + 1) / 2); an odd side is extended by
//!   half-sample symmetry, which for a 2-tap filter repeats the last row or column;
//! - the depth is pywt's `dwt_max_level(min(h, w), 2)` = floor(log2(min(h, w))), so 270x480
//!   decomposes 8 times down to a 2x2 approximation;
//! - with filters (1, 1)/sqrt 2 and (1, -1)/sqrt 2 along rows (axis 0) then columns (axis 1),
//!   a 2x2 block p becomes approximation (p00 + p01 + p10 + p11)/2 and details
//!   cH (p00 + p01 - p10 - p11)/2, cV (p00 - p01 + p10 - p11)/2, cD (p00 - p01 - p10 + p11)/2;
//! - the inverse at each level crops the approximation to the next finer detail size, and the
//!   result is cropped to the input size (what pywt's one extra row or column would hold).

use super::{check_input, largest_indices_sorted};
use crate::{Error, Result};

/// Level sizes and coefficient offsets for one image size; shareable across threads.
pub struct WaveletCompressor {
    width: usize,
    height: usize,
    /// `sizes[l]` = (height, width) of the subbands at level l; `sizes[0]` is the image.
    sizes: Vec<(usize, usize)>,
    /// `detail_offsets[l - 1]` = where level l's three detail bands (cH, cV, cD) start.
    detail_offsets: Vec<usize>,
    total: usize,
}

/// pywt's `dwt_max_level(data_len, filter_len)`: how many times a side can be halved while the
/// filter still fits, floor(log2(data_len / (filter_len - 1))), 0 when it does not fit at all.
pub fn dwt_max_level(data_len: usize, filter_len: usize) -> usize {
    if filter_len < 2 || data_len < filter_len - 1 {
        return 0;
    }
    let ratio = data_len / (filter_len - 1);
    // floor(log2(x)) of an integer: the index of its top bit. Integer division first is exact
    // here because floor(log2(a / b)) = floor(log2(floor(a / b))) for positive integers.
    (usize::BITS - 1 - ratio.leading_zeros()) as usize
}

impl WaveletCompressor {
    /// The full-depth decomposition layout for `width` x `height` images.
    pub fn new(width: usize, height: usize) -> Result<Self> {
        Self::with_level(width, height, None)
    }

    /// A decomposition of `level` levels (at most the full depth), as `wavedec2(.., level=level)`;
    /// `None` is the full depth. The authors' sister project used `level = 7`.
    pub fn with_level(width: usize, height: usize, level: Option<usize>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::usage(format!(
                "wavelet baseline: image is {width}x{height}: no pixels"
            )));
        }
        let max_level = dwt_max_level(width.min(height), 2);
        let levels = match level {
            None => max_level,
            Some(l) if l <= max_level => l,
            Some(l) => {
                return Err(Error::usage(format!(
                    "wavelet baseline: level {l} is deeper than {max_level}, the most a {width}x{height} image allows"
                )))
            }
        };
        let mut sizes = vec![(height, width)];
        for _ in 0..levels {
            let (h, w) = sizes[sizes.len() - 1];
            sizes.push((h.div_ceil(2), w.div_ceil(2)));
        }
        let (ah, aw) = sizes[levels];
        let mut offset = ah * aw;
        let mut detail_offsets = Vec::with_capacity(levels);
        for &(h, w) in &sizes[1..] {
            detail_offsets.push(offset);
            offset += 3 * h * w;
        }
        Ok(WaveletCompressor {
            width,
            height,
            sizes,
            detail_offsets,
            total: offset,
        })
    }

    /// How many levels the decomposition has.
    pub fn levels(&self) -> usize {
        self.sizes.len() - 1
    }

    /// How many coefficients a decomposition holds (all subbands).
    pub fn coefficient_count(&self) -> usize {
        self.total
    }

    /// The (height, width) of the subbands at `level` (0 = the image itself).
    pub fn level_size(&self, level: usize) -> Option<(usize, usize)> {
        self.sizes.get(level).copied()
    }

    /// The coefficients of a row-major image: the coarsest approximation, then for each level
    /// from coarsest to finest its cH, cV and cD bands, each row-major (the order of
    /// `wavedec2`'s list, flattened).
    pub fn decompose(&self, input_m: &[f32]) -> Result<Vec<f64>> {
        check_input("wavelet baseline", input_m, self.width, self.height)?;
        let mut coefficients = vec![0.0f64; self.total];
        let mut current: Vec<f64> = input_m.iter().map(|&x| x as f64).collect();
        let (mut h, mut w) = (self.height, self.width);
        for level in 1..=self.levels() {
            let (hc, wc) = self.sizes[level];
            let band = hc * wc;
            let at = self.detail_offsets[level - 1];
            let (ch, rest) = coefficients[at..at + 3 * band].split_at_mut(band);
            let (cv, cd) = rest.split_at_mut(band);
            let mut approx = vec![0.0f64; band];
            for k in 0..hc {
                let r0 = 2 * k;
                let r1 = (2 * k + 1).min(h - 1);
                for j in 0..wc {
                    let c0 = 2 * j;
                    let c1 = (2 * j + 1).min(w - 1);
                    let p00 = current[r0 * w + c0];
                    let p01 = current[r0 * w + c1];
                    let p10 = current[r1 * w + c0];
                    let p11 = current[r1 * w + c1];
                    let o = k * wc + j;
                    approx[o] = 0.5 * ((p00 + p01) + (p10 + p11));
                    ch[o] = 0.5 * ((p00 + p01) - (p10 + p11));
                    cv[o] = 0.5 * ((p00 - p01) + (p10 - p11));
                    cd[o] = 0.5 * ((p00 - p01) - (p10 - p11));
                }
            }
            current = approx;
            (h, w) = (hc, wc);
        }
        coefficients[..h * w].copy_from_slice(&current);
        Ok(coefficients)
    }

    /// The image (row-major metres, input size) that a set of coefficients describes.
    pub fn reconstruct(&self, coefficients: &[f64]) -> Result<Vec<f32>> {
        if coefficients.len() != self.total {
            return Err(Error::usage(format!(
                "wavelet baseline: {} coefficients, a {}x{} decomposition has {}",
                coefficients.len(),
                self.width,
                self.height,
                self.total
            )));
        }
        let levels = self.levels();
        let (mut h, mut w) = self.sizes[levels];
        let mut current = coefficients[..h * w].to_vec();
        for level in (1..=levels).rev() {
            debug_assert_eq!((h, w), self.sizes[level]);
            let band = h * w;
            let at = self.detail_offsets[level - 1];
            let ch = &coefficients[at..at + band];
            let cv = &coefficients[at + band..at + 2 * band];
            let cd = &coefficients[at + 2 * band..at + 3 * band];
            // The finer level: twice the size, cropped to what it was before halving.
            let (hf, wf) = self.sizes[level - 1];
            let mut finer = vec![0.0f64; hf * wf];
            for k in 0..h {
                for j in 0..w {
                    let o = k * w + j;
                    let (a, dh, dv, dd) = (current[o], ch[o], cv[o], cd[o]);
                    let p00 = 0.5 * ((a + dh) + (dv + dd));
                    let p01 = 0.5 * ((a + dh) - (dv + dd));
                    let p10 = 0.5 * ((a - dh) + (dv - dd));
                    let p11 = 0.5 * ((a - dh) - (dv - dd));
                    let (r0, c0) = (2 * k, 2 * j);
                    finer[r0 * wf + c0] = p00;
                    if c0 + 1 < wf {
                        finer[r0 * wf + c0 + 1] = p01;
                    }
                    if r0 + 1 < hf {
                        finer[(r0 + 1) * wf + c0] = p10;
                        if c0 + 1 < wf {
                            finer[(r0 + 1) * wf + c0 + 1] = p11;
                        }
                    }
                }
            }
            current = finer;
            (h, w) = (hf, wf);
        }
        Ok(current.into_iter().map(|x| x as f32).collect())
    }

    /// Reconstructions keeping the `n` largest-magnitude coefficients for each latent size `n`,
    /// decomposing once.
    pub fn compress_many(&self, input_m: &[f32], latents: &[usize]) -> Result<Vec<Vec<f32>>> {
        let coefficients = self.decompose(input_m)?;
        let magnitude: Vec<f64> = coefficients.iter().map(|c| c.abs()).collect();
        let most = latents.iter().copied().max().unwrap_or(0);
        let order = largest_indices_sorted(&magnitude, most);
        let mut kept = vec![0.0f64; self.total];
        latents
            .iter()
            .map(|&n| {
                kept.iter_mut().for_each(|c| *c = 0.0);
                for &i in &order[..n.min(order.len())] {
                    kept[i] = coefficients[i];
                }
                self.reconstruct(&kept)
            })
            .collect()
    }

    /// The reconstruction at one latent size.
    pub fn compress(&self, input_m: &[f32], latent: usize) -> Result<Vec<f32>> {
        Ok(self
            .compress_many(input_m, &[latent])?
            .pop()
            .unwrap_or_default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_level_follows_pywt() {
        assert_eq!(dwt_max_level(270, 2), 8);
        assert_eq!(dwt_max_level(480, 2), 8);
        assert_eq!(dwt_max_level(27, 2), 4);
        assert_eq!(dwt_max_level(256, 2), 8);
        assert_eq!(dwt_max_level(255, 2), 7);
        assert_eq!(dwt_max_level(1, 2), 0);
        assert_eq!(dwt_max_level(0, 2), 0);
        // db2 (4 taps): floor(log2(10 / 3)) = 1.
        assert_eq!(dwt_max_level(10, 4), 1);
    }

    #[test]
    fn sizes_halve_rounding_up() {
        let c = WaveletCompressor::new(480, 270).unwrap();
        assert_eq!(c.levels(), 8);
        let heights: Vec<usize> = (0..=8).map(|l| c.level_size(l).unwrap().0).collect();
        assert_eq!(heights, vec![270, 135, 68, 34, 17, 9, 5, 3, 2]);
        assert_eq!(c.level_size(8), Some((2, 2)));
    }

    #[test]
    fn one_level_of_a_3x3_matches_pywt() {
        // pywt.dwt2(np.arange(9.).reshape(3, 3), 'db1'): cA [[4, 7], [13, 16]],
        // cH [[-3, -3], [0, 0]], cV [[-1, 0], [-1, 0]], cD [[0, 0], [0, 0]].
        let c = WaveletCompressor::with_level(3, 3, Some(1)).unwrap();
        let img: Vec<f32> = (0..9).map(|x| x as f32).collect();
        let k = c.decompose(&img).unwrap();
        let want = [
            4.0, 7.0, 13.0, 16.0, -3.0, -3.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        assert_eq!(k.len(), want.len());
        for (g, w) in k.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{k:?}");
        }
    }

    #[test]
    fn perfect_reconstruction_on_odd_sizes() {
        for (w, h) in [(7, 5), (48, 27), (1, 9), (16, 16)] {
            let c = WaveletCompressor::new(w, h).unwrap();
            let img: Vec<f32> = (0..w * h).map(|i| ((i * 31) % 17) as f32 * 0.25).collect();
            let back = c.reconstruct(&c.decompose(&img).unwrap()).unwrap();
            for (a, b) in back.iter().zip(&img) {
                assert!((a - b).abs() < 1e-5, "{w}x{h}");
            }
            let all = c.compress(&img, c.coefficient_count()).unwrap();
            assert_eq!(all.len(), img.len());
        }
    }

    #[test]
    fn the_approximation_alone_gives_block_means() {
        let c = WaveletCompressor::new(8, 4).unwrap();
        let img: Vec<f32> = (0..32).map(|i| 5.0 + (i % 3) as f32 * 0.01).collect();
        // 4x8 decomposes twice to a 1x2 approximation: its two coefficients are by far the largest,
        // and alone they give each 4x4 half its mean.
        let out = c.compress(&img, 2).unwrap();
        let left: f32 = (0..4)
            .flat_map(|v| (0..4).map(move |u| v * 8 + u))
            .map(|i| img[i])
            .sum::<f32>()
            / 16.0;
        assert!((out[0] - left).abs() < 1e-4, "{} vs {left}", out[0]);
    }
}
