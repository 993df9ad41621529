//! Built-in synthetic depth data: cluttered procedural scenes (trees with thin branches, window
//! frames, open boxes and shelves, poles, fences, walls with openings, boulders, ground) ray cast
//! with parry3d through a bounding volume hierarchy, so that every command can be tried without
//! a simulator.
//!
//! Frames come in episodes of [`FRAMES_PER_SCENE`]: one scene, a camera moving 0.25 m per frame
//! through it. Everything random is a function of (seed, episode) or (seed, frame, pixel), so a
//! seed gives bit-identical frames whatever the thread count and whichever frames are asked for.
//!
//! The frames are raw depth, in metres along the optical axis: finite for a hit (it may be
//! under min range or beyond max range), `f32::INFINITY` where the ray meets nothing within
//! [`FAR_M`] (sky, far ground), `0.0` for a noise dropout. [`SynthFrame::canonical`] gives the
//! [`DepthImage`] canonical form for given range limits.

mod families;
mod generate;
mod noise;
pub mod rng;
mod scene;
mod sensor;
pub mod write;

pub use families::{FamilySet, SceneFamily};
pub use generate::{Episode, FRAMES_PER_SCENE};
pub use noise::NoiseModel;
pub use scene::{render, CameraPose, Primitive, Scene};
pub use sensor::{SensorModel, SensorSet, StereoModel, TofModel};

/// The parry3d vector type the scenes are built from (glam, f32).
pub use parry3d::math::Vector;

use crate::{DepthImage, Error, Intrinsics, RangeLimits, Result};
use rng::{SplitMix64, Stream};

/// Rays that meet nothing nearer than this count as no return.
pub const FAR_M: f32 = 100.0;

/// What to render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view in degrees (square pixels, principal point at the centre).
    pub hfov_deg: f64,
    pub seed: u64,
    /// Stereo-like noise and dropouts on top of the exact depth (`--noise`; `sensors` replaces
    /// it when set).
    pub noise: Option<NoiseModel>,
    /// The scene families an episode is drawn from.
    pub families: FamilySet,
    /// The sensor models an episode is drawn from; `None`: clean depth (or `noise`).
    pub sensors: Option<SensorSet>,
    /// Per episode, a horizontal field of view drawn uniformly from this range (degrees) and a
    /// pixel aspect fy / fx from {1, 0.9, 0.75} (16:9, 16:10 and 4:3 cameras resized to this
    /// image size); `None`: `hfov_deg`, square pixels.
    pub hfov_range_deg: Option<(f64, f64)>,
    /// Share of episodes whose depth is rounded to millimetres (a 16UC1 camera).
    pub quantise_mm_share: f32,
    /// Per episode, the whole world (its geometry and the camera's path) scaled by a factor
    /// drawn log-uniformly from this range, while the robot keeps its size: corridors, aisles,
    /// trees and rooms in sizes beyond their generator's own, and the clean depth times the
    /// factor (exactly what rendering the scaled world gives). `None`: as generated.
    pub scale_range: Option<(f64, f64)>,
}

/// What an episode is made of besides its scene: drawn per episode from the config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditions {
    pub family: SceneFamily,
    pub sensor: Option<SensorModel>,
    pub intrinsics: Intrinsics,
    pub quantise_mm: bool,
    /// The world's scale ([`SynthConfig::scale_range`]); 1 as generated.
    pub scale: f32,
}

impl Default for SynthConfig {
    /// The paper's camera: 480x270, 87 degrees, no noise.
    fn default() -> Self {
        SynthConfig {
            width: 480,
            height: 270,
            hfov_deg: 87.0,
            seed: 0,
            noise: None,
            families: FamilySet::single(SceneFamily::Yard),
            sensors: None,
            hfov_range_deg: None,
            quantise_mm_share: 0.0,
            scale_range: None,
        }
    }
}

/// One rendered frame.
#[derive(Debug, Clone)]
pub struct SynthFrame {
    pub index: u64,
    /// Raw depth (see the module docs).
    pub image: DepthImage,
    pub intrinsics: Intrinsics,
    pub pose: CameraPose,
}

impl SynthFrame {
    /// The frame in the canonical form of [`DepthImage`] for `limits`.
    pub fn canonical(&self, limits: RangeLimits) -> DepthImage {
        let depth_m = self
            .image
            .depth_m
            .iter()
            .map(|d| DepthImage::canonical(*d, limits))
            .collect();
        DepthImage {
            width: self.image.width,
            height: self.image.height,
            depth_m,
        }
    }
}

/// A clean depth of the world scaled by `scale`: hits move out or in by the factor, a hit
/// pushed beyond [`FAR_M`] becomes no return as it would have rendered.
fn scale_depth(depth_m: f32, scale: f32) -> f32 {
    let d = depth_m * scale;
    if d.is_finite() && d <= FAR_M {
        d
    } else {
        f32::INFINITY
    }
}

/// A renderer of the synthetic frames of one configuration.
#[derive(Debug, Clone)]
pub struct Synth {
    config: SynthConfig,
    intrinsics: Intrinsics,
}

impl Synth {
    pub fn new(config: SynthConfig) -> Result<Self> {
        if config.width == 0 || config.height == 0 || config.width > 16384 || config.height > 16384
        {
            return Err(Error::usage(format!(
                "image size {}x{}: width and height must be 1 to 16384",
                config.width, config.height
            )));
        }
        if !(config.hfov_deg > 1.0 && config.hfov_deg < 179.0) {
            return Err(Error::usage(format!(
                "--hfov {}: must be between 1 and 179 degrees",
                config.hfov_deg
            )));
        }
        if let Some((lo, hi)) = config.hfov_range_deg {
            if !(lo > 1.0 && hi < 179.0 && lo <= hi) {
                return Err(Error::usage(format!(
                    "field of view range {lo}-{hi} degrees: need 1 < low <= high < 179"
                )));
            }
        }
        if let Some((lo, hi)) = config.scale_range {
            if !(lo >= 0.1 && hi <= 10.0 && lo <= hi) {
                return Err(Error::usage(format!(
                    "world scale range {lo}-{hi}: need 0.1 <= low <= high <= 10"
                )));
            }
        }
        let intrinsics = Intrinsics::from_hfov(config.width, config.height, config.hfov_deg);
        Ok(Synth { config, intrinsics })
    }

    /// The family, sensor and camera of episode `episode`. With one family, no sensor set and
    /// no field-of-view range nothing is drawn (the frames of older versions, bit for bit).
    pub fn conditions(&self, episode: u64) -> Conditions {
        let c = &self.config;
        let mut rng = SplitMix64::derive(c.seed, Stream::Conditions, episode);
        let families = c.families.families();
        let family = match families.as_slice() {
            [one] => *one,
            _ => c.families.pick(rng.next_u64()),
        };
        let sensor = c.sensors.map(|s| s.pick(rng.next_u64()));
        let intrinsics = match c.hfov_range_deg {
            None => self.intrinsics,
            Some((lo, hi)) => {
                let hfov = lo + (hi - lo) * rng.unit() as f64;
                let aspect = [1.0, 0.9, 0.75][rng.int(0, 2) as usize];
                let k = Intrinsics::from_hfov(c.width, c.height, hfov);
                Intrinsics {
                    fy: k.fx * aspect,
                    ..k
                }
            }
        };
        let quantise_mm = c.quantise_mm_share > 0.0 && rng.chance(c.quantise_mm_share);
        // Drawn last, so that configurations without a range draw what they always drew.
        let scale = match c.scale_range {
            None => 1.0,
            Some((lo, hi)) => (lo.ln() + (hi.ln() - lo.ln()) * rng.unit() as f64).exp() as f32,
        };
        Conditions {
            family,
            sensor,
            intrinsics,
            quantise_mm,
            scale,
        }
    }

    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// The scene and camera path of episode `episode` (frames `episode * FRAMES_PER_SCENE ..`).
    pub fn episode(&self, episode: u64) -> Episode {
        self.conditions(episode)
            .family
            .episode(&mut SplitMix64::derive(
                self.config.seed,
                Stream::Scene,
                episode,
            ))
    }

    /// Frame `index`, built from scratch (prefer [`Synth::frames`] for runs of frames: it
    /// builds each scene once).
    pub fn frame(&self, index: u64) -> SynthFrame {
        self.frame_in(&self.episode(index / FRAMES_PER_SCENE), index)
    }

    /// Frame `index` of `episode`, which must be episode `index / FRAMES_PER_SCENE`.
    pub fn frame_in(&self, episode: &Episode, index: u64) -> SynthFrame {
        let mut pose = episode.poses[(index % FRAMES_PER_SCENE) as usize];
        let cond = self.conditions(index / FRAMES_PER_SCENE);
        let k = cond.intrinsics;
        let mut clean = render(&episode.scene, &pose, &k, FAR_M);
        if cond.scale != 1.0 {
            pose.position *= cond.scale;
            for d in &mut clean.depth_m {
                *d = scale_depth(*d, cond.scale);
            }
        }
        let seed = self.config.seed;
        let image = match (&cond.sensor, &self.config.noise) {
            (Some(sensor), _) => sensor.apply(&clean, &k, seed, index, cond.quantise_mm),
            (None, Some(model)) => model.apply(&clean, seed, index),
            (None, None) if cond.quantise_mm => {
                SensorModel::Ideal.apply(&clean, &k, seed, index, true)
            }
            (None, None) => clean,
        };
        SynthFrame {
            index,
            image,
            intrinsics: k,
            pose,
        }
    }

    /// Frames `start .. start + count` in order, each scene built once.
    pub fn frames(&self, start: u64, count: u64) -> impl Iterator<Item = SynthFrame> + '_ {
        let mut current: Option<(u64, Episode)> = None;
        (start..start.saturating_add(count)).map(move |index| {
            let e = index / FRAMES_PER_SCENE;
            if current.as_ref().map(|(k, _)| *k) != Some(e) {
                current = Some((e, self.episode(e)));
            }
            let (_, episode) = current.as_ref().expect("episode set just above");
            self.frame_in(episode, index)
        })
    }
}
