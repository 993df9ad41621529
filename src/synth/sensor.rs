//! Depth sensor models applied to a clean rendered frame: what a real camera does to the depth
//! it reports. Every draw is a hash of (seed, frame, pixel), so the output does not depend on
//! the thread count.
//!
//! - [`SensorModel::Stereo`]: an active stereo camera (RealSense-like). Depth comes from a
//!   disparity measured in the camera's native pixels: noise on the disparity (so depth noise
//!   grows with depth squared), quantised to sub-pixel steps; shadow bands where the second
//!   camera cannot see the background beside a foreground edge; speckle holes (small blobs of
//!   failed matches); nothing under its minimum range, nothing beyond its maximum.
//! - [`SensorModel::Tof`]: a time-of-flight camera. Noise proportional to depth; flying pixels
//!   at depth edges (a mix of foreground and background, floating in free space); dark-surface
//!   dropouts (low-frequency patches that return nothing at distance); a short maximum range.
//!   **Held out**: no training mix draws it; it makes the shift benchmark.
//!
//! Output conventions are those of [`crate::synth`]: 0.0 for no valid return (REP 118 invalid),
//! `f32::INFINITY` for no return at all (sky, beyond range). With `quantise_mm` depths are
//! rounded to whole millimetres, as a 16UC1 camera reports them.

use rayon::prelude::*;

use super::rng::{hash3, normal_from_bits, unit_from_bits, Stream};
use crate::{DepthImage, Intrinsics};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoModel {
    /// Baseline between the two imagers, metres.
    pub baseline_m: f32,
    /// The width of the camera's native images: disparity is measured in its pixels.
    pub native_width_px: f32,
    /// Standard deviation of the disparity, native pixels.
    pub disparity_sigma_px: f32,
    /// Disparities are reported in steps of 1 / subpixel native pixels.
    pub subpixel: f32,
    /// Share of 4x4-pixel cells that are speckle holes.
    pub speckle: f32,
    pub min_range_m: f32,
    pub max_range_m: f32,
}

impl Default for StereoModel {
    /// Close to a RealSense D435 at 848x480.
    fn default() -> Self {
        StereoModel {
            baseline_m: 0.05,
            native_width_px: 848.0,
            disparity_sigma_px: 0.08,
            subpixel: 8.0,
            speckle: 0.01,
            min_range_m: 0.28,
            max_range_m: 20.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TofModel {
    /// Standard deviation as a share of depth.
    pub sigma_share: f32,
    /// Probability that an edge pixel is a flying pixel.
    pub flying: f32,
    /// Share of the image in dark patches.
    pub dark_share: f32,
    /// Dark patches return nothing beyond this depth.
    pub dark_range_m: f32,
    pub min_range_m: f32,
    pub max_range_m: f32,
}

impl Default for TofModel {
    /// Close to an indoor ToF module (Azure Kinect NFOV, pmd).
    fn default() -> Self {
        TofModel {
            sigma_share: 0.006,
            flying: 0.5,
            dark_share: 0.12,
            dark_range_m: 1.5,
            min_range_m: 0.15,
            max_range_m: 6.0,
        }
    }
}

/// What a depth camera does to the clean depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorModel {
    /// The clean depth (only quantisation, if asked).
    Ideal,
    Stereo(StereoModel),
    Tof(TofModel),
}

impl SensorModel {
    pub const NAMES: [&'static str; 3] = ["ideal", "stereo", "tof"];

    pub fn name(&self) -> &'static str {
        match self {
            SensorModel::Ideal => "ideal",
            SensorModel::Stereo(_) => "stereo",
            SensorModel::Tof(_) => "tof",
        }
    }

    /// The model of that name with its default parameters.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "ideal" => Some(SensorModel::Ideal),
            "stereo" => Some(SensorModel::Stereo(StereoModel::default())),
            "tof" => Some(SensorModel::Tof(TofModel::default())),
            _ => None,
        }
    }

    /// The frame this sensor reports for a clean frame (finite depths, +Inf for no hit).
    pub fn apply(
        &self,
        clean: &DepthImage,
        k: &Intrinsics,
        seed: u64,
        frame: u64,
        quantise_mm: bool,
    ) -> DepthImage {
        let key = hash3(seed, Stream::Sensor as u64, frame);
        let mut depth_m = match self {
            SensorModel::Ideal => clean.depth_m.clone(),
            SensorModel::Stereo(m) => stereo(m, clean, k, key),
            SensorModel::Tof(m) => tof(m, clean, key),
        };
        if quantise_mm {
            for d in depth_m.iter_mut().filter(|d| d.is_finite()) {
                *d = (*d * 1000.0).round() / 1000.0;
            }
        }
        DepthImage {
            width: clean.width,
            height: clean.height,
            depth_m,
        }
    }
}

/// A set of sensor models; an episode draws one of them, uniformly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SensorSet(u8);

impl SensorSet {
    /// What `dce train --synth` draws from by default: all but the held-out time-of-flight.
    pub const TRAINING: SensorSet = SensorSet(0b011);
    pub const IDEAL: SensorSet = SensorSet(0b001);

    /// `ideal`, `stereo,tof`, `training` or `all`.
    pub fn parse(text: &str) -> Result<Self, String> {
        match text {
            "training" => return Ok(Self::TRAINING),
            "all" => return Ok(SensorSet(0b111)),
            _ => {}
        }
        let mut bits = 0u8;
        for name in text.split(',').map(str::trim) {
            let i = SensorModel::NAMES
                .iter()
                .position(|n| *n == name)
                .ok_or_else(|| {
                    format!(
                    "unknown sensor model {name:?}: expected {}, training or all (comma-separated)",
                    SensorModel::NAMES.join(", ")
                )
                })?;
            bits |= 1 << i;
        }
        Ok(SensorSet(bits))
    }

    pub fn names(self) -> Vec<&'static str> {
        (0..3)
            .filter(|i| self.0 & (1 << i) != 0)
            .map(|i| SensorModel::NAMES[i])
            .collect()
    }

    pub fn contains(self, name: &str) -> bool {
        self.names().contains(&name)
    }

    /// The model that `draw` (a uniform 64-bit word) picks, with default parameters.
    pub fn pick(self, draw: u64) -> SensorModel {
        let names = self.names();
        let name = names[super::rng::index_below(draw, names.len())];
        SensorModel::parse(name).expect("a name of SensorModel::NAMES")
    }
}

impl std::fmt::Display for SensorSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.names().join(","))
    }
}

fn stereo(m: &StereoModel, clean: &DepthImage, k: &Intrinsics, key: u64) -> Vec<f32> {
    let (w, h) = (clean.width as usize, clean.height as usize);
    let src = &clean.depth_m;
    // Native pixels per rendered pixel, and the focal length in native pixels.
    let scale = m.native_width_px / w.max(1) as f32;
    let fb = k.fx as f32 * scale * m.baseline_m;
    let disparity = |z: f32| {
        if z.is_finite() && z > 0.0 {
            fb / z
        } else {
            0.0
        }
    };
    let band_px = (fb / m.min_range_m / scale).ceil() as usize + 1;
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                let z = src[v * w + u];
                if !z.is_finite() {
                    *px = f32::INFINITY;
                    continue;
                }
                let i = (v * w + u) as u64;
                // Shadow: a nearer pixel to the right hides this one from the right imager when
                // its disparity exceeds ours by more than the distance between them.
                let d = disparity(z);
                let shadowed = (1..band_px.min(w - u)).any(|du| {
                    let dn = disparity(src[v * w + u + du]);
                    dn - d >= du as f32 * scale
                });
                let cell = hash3(key, ((v / 4) * w.div_ceil(4) + u / 4) as u64, 7);
                if shadowed || unit_from_bits(cell) < m.speckle || z < m.min_range_m {
                    *px = 0.0;
                    continue;
                }
                let noisy = d + m.disparity_sigma_px * normal_from_bits(hash3(key, i, 1));
                let q = (noisy * m.subpixel).round() / m.subpixel;
                let zq = if q > 0.0 { fb / q } else { f32::INFINITY };
                *px = if zq > m.max_range_m {
                    f32::INFINITY
                } else {
                    zq
                };
            }
        });
    out
}

fn tof(m: &TofModel, clean: &DepthImage, key: u64) -> Vec<f32> {
    let (w, h) = (clean.width as usize, clean.height as usize);
    let src = &clean.depth_m;
    // Dark patches: value noise on a coarse grid, bilinear, thresholded at the asked share.
    let cell = (w.max(h) / 12).max(4);
    let gw = w / cell + 2;
    let darkness = |u: usize, v: usize| {
        let (fu, fv) = (u as f32 / cell as f32, v as f32 / cell as f32);
        let (iu, iv) = (fu as usize, fv as usize);
        let (tu, tv) = (fu - iu as f32, fv - iv as f32);
        let g = |a: usize, b: usize| unit_from_bits(hash3(key, (b * gw + a) as u64, 9));
        let top = g(iu, iv) * (1.0 - tu) + g(iu + 1, iv) * tu;
        let bottom = g(iu, iv + 1) * (1.0 - tu) + g(iu + 1, iv + 1) * tu;
        top * (1.0 - tv) + bottom * tv
    };
    // Bilinear value noise is bunched in the middle: this threshold leaves about dark_share above it.
    let threshold = 1.0 - (2.0 * m.dark_share).sqrt() * 0.5;
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                let z = src[v * w + u];
                if !z.is_finite() || z > m.max_range_m {
                    *px = f32::INFINITY;
                    continue;
                }
                if z < m.min_range_m {
                    *px = 0.0;
                    continue;
                }
                let i = (v * w + u) as u64;
                if z > m.dark_range_m && darkness(u, v) > threshold {
                    *px = 0.0;
                    continue;
                }
                // A flying pixel: the pixel sees both sides of an edge and reports a depth between them.
                let far_neighbour = [(0isize, -1isize), (0, 1), (-1, 0), (1, 0)]
                    .iter()
                    .filter_map(|(du, dv)| {
                        let (nu, nv) = (u as isize + du, v as isize + dv);
                        if nu < 0 || nv < 0 || nu as usize >= w || nv as usize >= h {
                            return None;
                        }
                        let n = src[nv as usize * w + nu as usize];
                        (n.is_finite() && n > z * 1.1).then_some(n)
                    })
                    .fold(None, |a: Option<f32>, n| Some(a.map_or(n, |a| a.max(n))));
                let mut depth = z;
                if let Some(n) = far_neighbour {
                    if unit_from_bits(hash3(key, i, 3)) < m.flying {
                        let t = 0.15 + 0.7 * unit_from_bits(hash3(key, i, 4));
                        depth = z + (n.min(m.max_range_m) - z) * t;
                    }
                }
                let noisy = depth * (1.0 + m.sigma_share * normal_from_bits(hash3(key, i, 1)));
                *px = noisy.max(0.0);
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall at `bg` metres with a bar at `fg` metres across columns 40..50.
    fn step_image(fg: f32, bg: f32) -> (DepthImage, Intrinsics) {
        let (w, h) = (120u32, 40u32);
        let mut d = vec![bg; (w * h) as usize];
        for v in 0..h as usize {
            for u in 40..50 {
                d[v * w as usize + u] = fg;
            }
        }
        (
            DepthImage {
                width: w,
                height: h,
                depth_m: d,
            },
            Intrinsics::from_hfov(w, h, 87.0),
        )
    }

    #[test]
    fn stereo_noise_grows_with_depth_squared_and_is_quantised() {
        let m = StereoModel {
            speckle: 0.0,
            ..StereoModel::default()
        };
        let spread = |z: f32| {
            let img = DepthImage {
                width: 200,
                height: 100,
                depth_m: vec![z; 20000],
            };
            let k = Intrinsics::from_hfov(200, 100, 87.0);
            let out = SensorModel::Stereo(m).apply(&img, &k, 1, 0, false);
            let valid: Vec<f32> = out
                .depth_m
                .iter()
                .copied()
                .filter(|d| *d > 0.0 && d.is_finite())
                .collect();
            let var =
                valid.iter().map(|d| ((d - z) as f64).powi(2)).sum::<f64>() / valid.len() as f64;
            (var.sqrt(), valid)
        };
        let (s1, _) = spread(1.5);
        let (s4, v4) = spread(6.0);
        let ratio = s4 / s1;
        assert!(
            (10.0..22.0).contains(&ratio),
            "sigma {s1} at 1.5 m, {s4} at 6 m: ratio {ratio}"
        );
        let mut levels: Vec<i64> = v4.iter().map(|d| (d * 1e4) as i64).collect();
        levels.sort();
        levels.dedup();
        assert!(
            levels.len() < 40,
            "{} distinct depths: not quantised",
            levels.len()
        );
    }

    #[test]
    fn stereo_shadows_the_background_left_of_a_near_edge_only() {
        // Disparities 22.3 / 0.5 = 44.7 and 22.3 / 6 = 3.7 native px, 7.07 native px per pixel:
        // a band of 5-6 pixels.
        let (img, k) = step_image(0.5, 6.0);
        let m = StereoModel {
            speckle: 0.0,
            disparity_sigma_px: 0.0,
            ..StereoModel::default()
        };
        let out = SensorModel::Stereo(m).apply(&img, &k, 1, 0, false);
        let row = &out.depth_m[20 * 120..21 * 120];
        assert_eq!(
            row[39],
            0.0,
            "left of the bar is shadowed: {:?}",
            &row[30..52]
        );
        let band = row[30..40].iter().filter(|d| **d == 0.0).count();
        assert!(
            (5..=6).contains(&band),
            "band of {band}: {:?}",
            &row[25..52]
        );
        assert!(
            row[50..60].iter().all(|d| *d > 5.0),
            "right of the bar is seen: {:?}",
            &row[48..60]
        );
        assert!(row[40..50].iter().all(|d| (*d - 0.5).abs() < 0.01));
    }

    #[test]
    fn tof_has_flying_pixels_between_the_surfaces_and_a_short_range() {
        let (img, _) = step_image(1.0, 5.0);
        let m = TofModel {
            dark_share: 0.0,
            flying: 1.0,
            sigma_share: 0.0,
            ..TofModel::default()
        };
        let out =
            SensorModel::Tof(m).apply(&img, &Intrinsics::from_hfov(120, 40, 87.0), 2, 0, false);
        let row = &out.depth_m[20 * 120..21 * 120];
        for u in [40, 49] {
            assert!(
                row[u] > 1.3 && row[u] < 4.7,
                "edge pixel {u} floats: {}",
                row[u]
            );
        }
        assert!((row[45] - 1.0).abs() < 1e-6);
        let (far, _) = step_image(1.0, 8.0);
        let out =
            SensorModel::Tof(m).apply(&far, &Intrinsics::from_hfov(120, 40, 87.0), 2, 0, false);
        assert!(
            out.depth_m[20 * 120 + 10].is_infinite(),
            "beyond 6 m: no return"
        );
    }

    #[test]
    fn tof_dark_patches_drop_about_their_share_at_distance() {
        let img = DepthImage {
            width: 240,
            height: 135,
            depth_m: vec![3.0; 240 * 135],
        };
        let m = TofModel {
            flying: 0.0,
            ..TofModel::default()
        };
        let mut dropped = 0usize;
        for frame in 0..20 {
            let out = SensorModel::Tof(m).apply(
                &img,
                &Intrinsics::from_hfov(240, 135, 87.0),
                5,
                frame,
                false,
            );
            dropped += out.depth_m.iter().filter(|d| **d == 0.0).count();
        }
        let share = dropped as f64 / (20.0 * 240.0 * 135.0);
        assert!((0.03..0.3).contains(&share), "dark share {share}");
    }

    #[test]
    fn quantising_rounds_to_millimetres_and_sets_parse() {
        let img = DepthImage {
            width: 2,
            height: 1,
            depth_m: vec![1.23456, f32::INFINITY],
        };
        let out = SensorModel::Ideal.apply(&img, &Intrinsics::from_hfov(2, 1, 87.0), 0, 0, true);
        assert!((out.depth_m[0] - 1.235).abs() < 1e-6);
        assert!(out.depth_m[1].is_infinite());
        assert_eq!(
            SensorSet::parse("training").unwrap().names(),
            vec!["ideal", "stereo"]
        );
        assert!(!SensorSet::TRAINING.contains("tof"));
        assert!(SensorSet::parse("lidar").unwrap_err().contains("lidar"));
    }
}
