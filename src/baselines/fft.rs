//! FFT baseline: keep the n/2 largest-magnitude complex coefficients of the 2D FFT, invert,
//! take the real part (as numpy `ifft2(kept).real`).
//!
//! Why n/2: a complex coefficient is two numbers, so n/2 of them hold n numbers, the latent
//! size they are compared at. Coefficients of a real image come in conjugate pairs of equal
//! magnitude; when the cut falls inside a pair either member gives the same real part.
//!
//! The transform is separable: FFTs along rows, a transpose, FFTs along columns, planned once
//! per image size and run over rows in parallel. The inverse only transforms the columns that
//! hold a kept coefficient (at most n/2 of them), then every row.

use std::sync::Arc;

use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use super::{check_input, largest_indices_sorted};
use crate::{Error, Result};

/// Plans for one image size; shareable across threads.
pub struct FftCompressor {
    width: usize,
    height: usize,
    row_forward: Arc<dyn Fft<f64>>,
    row_inverse: Arc<dyn Fft<f64>>,
    col_forward: Arc<dyn Fft<f64>>,
    col_inverse: Arc<dyn Fft<f64>>,
}

/// The 2D spectrum of an image, stored column-major (`[k_u][k_v]`, each column `height` long)
/// because that is the order the forward pass leaves it in.
pub struct Spectrum {
    width: usize,
    height: usize,
    coefficients: Vec<Complex<f64>>,
}

impl Spectrum {
    /// The coefficient at horizontal frequency `k_u` and vertical frequency `k_v`
    /// (numpy's `fft2(img)[k_v, k_u]`).
    pub fn get(&self, k_u: usize, k_v: usize) -> Option<Complex<f64>> {
        if k_u < self.width && k_v < self.height {
            self.coefficients.get(k_u * self.height + k_v).copied()
        } else {
            None
        }
    }
}

impl FftCompressor {
    /// Plans the row and column transforms for `width` x `height` images.
    pub fn new(width: usize, height: usize) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::usage(format!(
                "fft baseline: image is {width}x{height}: no pixels"
            )));
        }
        let mut planner = FftPlanner::<f64>::new();
        Ok(FftCompressor {
            width,
            height,
            row_forward: planner.plan_fft_forward(width),
            row_inverse: planner.plan_fft_inverse(width),
            col_forward: planner.plan_fft_forward(height),
            col_inverse: planner.plan_fft_inverse(height),
        })
    }

    /// The 2D FFT of a row-major image (unnormalised, as numpy's `fft2`).
    pub fn spectrum(&self, input_m: &[f32]) -> Result<Spectrum> {
        check_input("fft baseline", input_m, self.width, self.height)?;
        let (w, h) = (self.width, self.height);
        let mut rows: Vec<Complex<f64>> = input_m
            .iter()
            .map(|&x| Complex::new(x as f64, 0.0))
            .collect();
        transform_chunks(&self.row_forward, &mut rows, w);
        let mut columns = vec![Complex::new(0.0, 0.0); w * h];
        transpose(&rows, &mut columns, w, h);
        transform_chunks(&self.col_forward, &mut columns, h);
        Ok(Spectrum {
            width: w,
            height: h,
            coefficients: columns,
        })
    }

    /// Reconstructions at each latent size `n` (keeping `n / 2` coefficients), transforming once.
    pub fn compress_many(&self, input_m: &[f32], latents: &[usize]) -> Result<Vec<Vec<f32>>> {
        let spectrum = self.spectrum(input_m)?;
        let magnitude: Vec<f64> = spectrum.coefficients.iter().map(|c| c.norm_sqr()).collect();
        let most = latents.iter().map(|n| n / 2).max().unwrap_or(0);
        let order = largest_indices_sorted(&magnitude, most);
        Ok(latents
            .iter()
            .map(|&n| self.invert_kept(&spectrum, &order[..(n / 2).min(order.len())]))
            .collect())
    }

    /// The reconstruction at one latent size.
    pub fn compress(&self, input_m: &[f32], latent: usize) -> Result<Vec<f32>> {
        Ok(self
            .compress_many(input_m, &[latent])?
            .pop()
            .unwrap_or_default())
    }

    fn invert_kept(&self, spectrum: &Spectrum, kept: &[usize]) -> Vec<f32> {
        let (w, h) = (self.width, self.height);
        let mut columns = vec![Complex::new(0.0, 0.0); w * h];
        let mut touched = vec![false; w];
        for &i in kept {
            columns[i] = spectrum.coefficients[i];
            touched[i / h] = true;
        }
        // Columns without a kept coefficient stay zero through the inverse: skip them.
        columns
            .par_chunks_mut(h)
            .zip(touched.par_iter())
            .filter(|(_, t)| **t)
            .for_each_init(
                || vec![Complex::new(0.0, 0.0); self.col_inverse.get_inplace_scratch_len()],
                |scratch, (column, _)| self.col_inverse.process_with_scratch(column, scratch),
            );
        let mut rows = vec![Complex::new(0.0, 0.0); w * h];
        transpose(&columns, &mut rows, h, w);
        transform_chunks(&self.row_inverse, &mut rows, w);
        let scale = 1.0 / (w * h) as f64;
        rows.iter().map(|c| (c.re * scale) as f32).collect()
    }
}

/// Runs `fft` over every `len`-long chunk of `data` in parallel, one scratch buffer per task.
fn transform_chunks(fft: &Arc<dyn Fft<f64>>, data: &mut [Complex<f64>], len: usize) {
    data.par_chunks_mut(len).for_each_init(
        || vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()],
        |scratch, chunk| fft.process_with_scratch(chunk, scratch),
    );
}

/// `dst[c * rows + r] = src[r * cols + c]` for a row-major `rows` x `cols` `src`, in tiles so
/// both sides stay in cache; parallel over tiles of output rows.
fn transpose(src: &[Complex<f64>], dst: &mut [Complex<f64>], cols: usize, rows: usize) {
    const TILE: usize = 32;
    dst.par_chunks_mut(rows * TILE)
        .enumerate()
        .for_each(|(tile, out)| {
            let c0 = tile * TILE;
            let c1 = (c0 + TILE).min(cols);
            for r0 in (0..rows).step_by(TILE) {
                let r1 = (r0 + TILE).min(rows);
                for c in c0..c1 {
                    let o = &mut out[(c - c0) * rows..(c - c0 + 1) * rows];
                    for r in r0..r1 {
                        o[r] = src[r * cols + c];
                    }
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectrum_matches_the_definition() {
        let (w, h) = (5, 3);
        let img: Vec<f32> = (0..w * h).map(|i| ((i * 7) % 11) as f32 * 0.5).collect();
        let s = FftCompressor::new(w, h).unwrap().spectrum(&img).unwrap();
        for kv in 0..h {
            for ku in 0..w {
                let mut want = Complex::new(0.0, 0.0);
                for v in 0..h {
                    for u in 0..w {
                        let phase = -2.0 * std::f64::consts::PI * (ku * u) as f64 / w as f64
                            - 2.0 * std::f64::consts::PI * (kv * v) as f64 / h as f64;
                        want += Complex::from_polar(img[v * w + u] as f64, phase);
                    }
                }
                let got = s.get(ku, kv).unwrap();
                assert!((got - want).norm() < 1e-9, "({ku},{kv}): {got} vs {want}");
            }
        }
    }

    #[test]
    fn keeping_everything_gives_the_input_back_and_dc_gives_the_mean() {
        let (w, h) = (6, 4);
        let img: Vec<f32> = (0..w * h).map(|i| (i as f32 * 0.37).sin() + 2.0).collect();
        let c = FftCompressor::new(w, h).unwrap();
        let out = c.compress_many(&img, &[2 * w * h, 2]).unwrap();
        for (a, b) in out[0].iter().zip(&img) {
            assert!((a - b).abs() < 1e-5);
        }
        let mean = img.iter().sum::<f32>() / img.len() as f32;
        assert!(
            out[1].iter().all(|x| (x - mean).abs() < 1e-5),
            "{:?}",
            out[1]
        );
    }

    #[test]
    fn rejects_wrong_sizes_and_non_finite_input() {
        let c = FftCompressor::new(4, 2).unwrap();
        assert!(c.compress(&[0.0; 7], 4).is_err());
        let mut img = [1.0f32; 8];
        img[3] = f32::INFINITY;
        assert!(c.compress(&img, 4).is_err());
        assert!(FftCompressor::new(0, 2).is_err());
    }
}
