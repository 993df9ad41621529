//! The paper's compression baselines: keep the largest coefficients of a transform, invert.
//!
//! Both take the same preprocessed depth, made by [`baseline_input`]: metres, no return
//! (and anything beyond max range) at max range, invalid pixels 0. Both return metres
//! of the same size, unclipped (a truncated transform over- and undershoots near edges).
//! - [`fft::FftCompressor`]: the n/2 largest-magnitude complex coefficients of the 2D FFT.
//! - [`wavelet::WaveletCompressor`]: the n largest-magnitude coefficients of a full-depth 2D
//!   Haar ('db1') decomposition, exactly as PyWavelets `wavedec2` / `waverec2` compute it.
//!
//! `n` is the latent size the baseline is compared at; both keep positions for free, so they
//! hold more than n numbers (REFERENCE.md section 1).

use crate::{DepthImage, Error, Result};

pub mod fft;
pub mod wavelet;

/// A baseline method by name.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Baseline {
    Fft,
    Wavelet,
}

impl Baseline {
    /// Every baseline, in the order the tables list them (wavelet above FFT, as in the paper).
    pub const ALL: [Baseline; 2] = [Baseline::Wavelet, Baseline::Fft];

    /// The name used on the command line and in score files: "fft" or "wavelet".
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Fft => "fft",
            Baseline::Wavelet => "wavelet",
        }
    }
}

impl std::fmt::Display for Baseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Baseline {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fft" => Ok(Baseline::Fft),
            "wavelet" | "wavelets" | "db1" => Ok(Baseline::Wavelet),
            other => Err(Error::usage(format!(
                "unknown baseline {other:?}: expected fft or wavelet"
            ))),
        }
    }
}

/// The preprocessed depth both baselines (and the metrics' Table 1 truth) use, in metres:
/// valid depths as they are (capped at `max_range_m`), no return at `max_range_m`, invalid 0.
pub fn baseline_input(image: &DepthImage, max_range_m: f32) -> Vec<f32> {
    image
        .depth_m
        .iter()
        .map(|&d| {
            if d == f32::INFINITY {
                max_range_m
            } else if d > 0.0 {
                d.min(max_range_m)
            } else {
                0.0
            }
        })
        .collect()
}

/// Either compressor, built once per image size and shared by every frame (and thread).
pub enum Compressor {
    Fft(fft::FftCompressor),
    Wavelet(wavelet::WaveletCompressor),
}

impl Compressor {
    /// Plans the transform for images of `width` x `height`.
    pub fn new(baseline: Baseline, width: usize, height: usize) -> Result<Self> {
        Ok(match baseline {
            Baseline::Fft => Compressor::Fft(fft::FftCompressor::new(width, height)?),
            Baseline::Wavelet => {
                Compressor::Wavelet(wavelet::WaveletCompressor::new(width, height)?)
            }
        })
    }

    /// Which baseline this is.
    pub fn baseline(&self) -> Baseline {
        match self {
            Compressor::Fft(_) => Baseline::Fft,
            Compressor::Wavelet(_) => Baseline::Wavelet,
        }
    }

    /// Reconstructions of `input_m` (row-major metres) at each latent size, transforming once.
    pub fn compress_many(&self, input_m: &[f32], latents: &[usize]) -> Result<Vec<Vec<f32>>> {
        match self {
            Compressor::Fft(c) => c.compress_many(input_m, latents),
            Compressor::Wavelet(c) => c.compress_many(input_m, latents),
        }
    }

    /// The reconstruction of `input_m` at one latent size.
    pub fn compress(&self, input_m: &[f32], latent: usize) -> Result<Vec<f32>> {
        let mut v = self.compress_many(input_m, &[latent])?;
        Ok(v.pop().unwrap_or_default())
    }
}

/// Indices of the `keep` largest values of `magnitude` (ties broken by index), in no order.
/// Linear time: a selection, not a sort.
pub(crate) fn largest_indices(magnitude: &[f64], keep: usize) -> Vec<usize> {
    let keep = keep.min(magnitude.len());
    if keep == 0 {
        return Vec::new();
    }
    let mut idx: Vec<u32> = (0..magnitude.len() as u32).collect();
    let by_size_desc = |a: &u32, b: &u32| {
        magnitude[*b as usize]
            .total_cmp(&magnitude[*a as usize])
            .then(a.cmp(b))
    };
    if keep < idx.len() {
        idx.select_nth_unstable_by(keep - 1, by_size_desc);
        idx.truncate(keep);
    }
    idx.into_iter().map(|i| i as usize).collect()
}

/// Indices of the `keep` largest values of `magnitude`, largest first, so that the first `k`
/// of them are the `k` largest for every `k <= keep` (one selection serves every latent size).
pub(crate) fn largest_indices_sorted(magnitude: &[f64], keep: usize) -> Vec<usize> {
    let mut idx = largest_indices(magnitude, keep);
    idx.sort_unstable_by(|a, b| magnitude[*b].total_cmp(&magnitude[*a]).then(a.cmp(b)));
    idx
}

pub(crate) fn check_input(what: &str, input_m: &[f32], width: usize, height: usize) -> Result<()> {
    if input_m.len() != width * height {
        return Err(Error::usage(format!(
            "{what}: input has {} pixels, the transform was planned for {width}x{height} = {}",
            input_m.len(),
            width * height
        )));
    }
    if let Some(bad) = input_m.iter().position(|x| !x.is_finite()) {
        return Err(Error::usage(format!(
            "{what}: pixel {bad} is {}; baselines take preprocessed depth (no return = max range, invalid = 0)",
            input_m[bad]
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preprocesses_like_the_paper() {
        let img = DepthImage {
            width: 4,
            height: 1,
            depth_m: vec![f32::INFINITY, 0.0, 3.5, 12.0],
        };
        assert_eq!(baseline_input(&img, 10.0), vec![10.0, 0.0, 3.5, 10.0]);
    }

    #[test]
    fn selection_prefixes_are_the_largest() {
        let m = [0.5, 3.0, -1.0, 3.0, 2.0, 0.0];
        assert_eq!(largest_indices_sorted(&m, 3), vec![1, 3, 4]);
        let mut two = largest_indices(&m, 2);
        two.sort();
        assert_eq!(two, vec![1, 3]);
        assert_eq!(largest_indices(&m, 0), Vec::<usize>::new());
        assert_eq!(largest_indices(&m, 99).len(), 6);
    }

    #[test]
    fn parses_names() {
        assert_eq!("FFT".parse::<Baseline>().unwrap(), Baseline::Fft);
        assert_eq!("wavelet".parse::<Baseline>().unwrap(), Baseline::Wavelet);
        assert!("dct".parse::<Baseline>().is_err());
    }
}
