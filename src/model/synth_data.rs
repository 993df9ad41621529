//! Training pairs that never run out and never repeat: procedural frames ([`crate::synth`])
//! rendered at the network's input size, their exact collision images computed on the fly.
//!
//! - **Indexing**: pair `p` of epoch `e` of the training stream is item `e * 2^32 + p`. Items
//!   come in blocks of [`BLOCK`]: block `b` holds the frames of scenes `b * 32 .. b * 32 + 32`
//!   ([`FRAMES_PER_SCENE_USED`] of each, far apart on the path), in an order drawn from
//!   (seed, b). A pair is a function of its index: a run resumed from a checkpoint continues at
//!   the same frame, whatever the thread count.
//! - **Test pairs**: [`SynthSpec::test_frames`] frames of another seed stream, made once and
//!   kept: the same every evaluation, never in training.
//! - **Workers**: a block is rendered in parallel over its scenes (rayon), the next block while
//!   the current one is drawn from; memory is two blocks.
//! - **Mixing**: with logs, [`SynthSpec::share`] of the training stream is synthetic, spread
//!   evenly between the log pairs ([`synth_before`]).

use std::sync::{Arc, OnceLock};

use rayon::prelude::*;

use super::pair::{Pair, Split};
use super::rng::Rng;
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::synth::{rng::hash3, FamilySet, SensorSet, Synth, SynthConfig, FRAMES_PER_SCENE};
use crate::{Error, RangeLimits, Result};

/// Pairs per block.
pub const BLOCK: u64 = 64;
/// Frames used of each scene's path (poses 0 and 4 of its 8): more scenes for the same work.
pub const FRAMES_PER_SCENE_USED: u64 = 2;
const SCENES_PER_BLOCK: u64 = BLOCK / FRAMES_PER_SCENE_USED;
/// `Pair::source` of a synthetic pair (it has no log).
pub const SYNTH_SOURCE: usize = usize::MAX;

/// What the synthetic stream draws: recorded in checkpoints and in the data's fingerprint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SynthSpec {
    /// Scene families (`FamilySet` names, comma-separated).
    pub families: String,
    /// Sensor models (`SensorSet` names, comma-separated).
    pub sensors: String,
    /// Horizontal field of view range per scene, degrees.
    pub hfov_range_deg: (f64, f64),
    /// Share of scenes rounded to millimetres.
    pub quantise_mm_share: f32,
    pub seed: u64,
    /// Pairs per epoch when training on synthetic data only.
    pub frames_per_epoch: u64,
    /// Held-out synthetic test pairs.
    pub test_frames: u64,
    /// Share of the training stream that is synthetic when logs are given too; 1 without logs.
    pub share: f64,
    /// Frames are rendered, and their collision images computed, at this many times the
    /// network's size, then resized to it (nearest), as `dce collide` on a camera's frames and
    /// training on the small preset do: a noisy sensor's collision image depends on its
    /// resolution (more points, nearer outliers), and thin wires show in fewer pixels of the
    /// input than of the truth.
    #[serde(default = "one")]
    pub render_scale: u32,
    /// Training items each rendered pair serves (1, 2 or 4): the pair and its left-right mirror
    /// (the same camera seeing the mirrored scene, whose collision image is the mirrored one; a
    /// plain repeat where the principal point is off centre), taking turns, all in the same
    /// shuffled block. Rendering is most of a synthetic run's work. Left out of the JSON at 1,
    /// so that the streams (and fingerprints) of runs from before it stay what they were.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub echo: u32,
    /// Per scene, the world scaled by a factor from this range ([`SynthConfig::scale_range`]);
    /// left out of the JSON when unset, as `echo` is at 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_range: Option<(f64, f64)>,
}

fn one() -> u32 {
    1
}

fn is_one(n: &u32) -> bool {
    *n == 1
}

impl SynthSpec {
    /// The training defaults: every family but the held-out warehouse and scaffold, ideal and
    /// stereo depth (not the held-out time-of-flight), 60-110 degrees, half the scenes in
    /// millimetres.
    pub fn training(seed: u64) -> Self {
        SynthSpec {
            families: FamilySet::TRAINING.to_string(),
            sensors: SensorSet::TRAINING.to_string(),
            hfov_range_deg: (60.0, 110.0),
            quantise_mm_share: 0.5,
            seed,
            frames_per_epoch: 16384,
            test_frames: 256,
            share: 1.0,
            render_scale: 1,
            echo: 1,
            scale_range: None,
        }
    }

    fn check(&self) -> Result<(FamilySet, SensorSet)> {
        let families = FamilySet::parse(&self.families).map_err(Error::usage)?;
        let sensors = SensorSet::parse(&self.sensors).map_err(Error::usage)?;
        if !(self.share > 0.0 && self.share <= 1.0) {
            return Err(Error::usage(format!(
                "--synth-share {}: need 0 < share <= 1",
                self.share
            )));
        }
        if !(1..=8).contains(&self.render_scale) {
            return Err(Error::usage(format!(
                "--synth-render-scale {}: need 1 to 8",
                self.render_scale
            )));
        }
        if ![1, 2, 4].contains(&self.echo) {
            return Err(Error::usage(format!(
                "--synth-echo {}: need 1, 2 or 4",
                self.echo
            )));
        }
        if self.frames_per_epoch == 0 || self.test_frames == 0 {
            return Err(Error::usage(
                "--synth-epoch and --synth-test-frames need at least one frame",
            ));
        }
        Ok((families, sensors))
    }
}

/// Synthetic pairs at one size; see the module docs.
pub struct SynthSource {
    spec: SynthSpec,
    train: Synth,
    test: Synth,
    robot: RobotShape,
    limits: RangeLimits,
    with_collision: bool,
    /// The pairs' (width, height): the network's.
    size: (u32, u32),
    test_pairs: OnceLock<Vec<Pair>>,
}

impl std::fmt::Debug for SynthSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SynthSource")
            .field("spec", &self.spec)
            .finish()
    }
}

impl SynthSource {
    /// Pairs of `size` (width, height), with collision images for `robot_radius_m` when given.
    pub fn new(
        spec: SynthSpec,
        size: (u32, u32),
        robot_radius_m: Option<f32>,
        limits: RangeLimits,
    ) -> Result<Self> {
        let (families, sensors) = spec.check()?;
        let scale = spec.render_scale;
        let config = |seed: u64| SynthConfig {
            width: size.0 * scale,
            height: size.1 * scale,
            hfov_deg: (spec.hfov_range_deg.0 + spec.hfov_range_deg.1) / 2.0,
            seed,
            noise: None,
            families,
            sensors: Some(sensors),
            hfov_range_deg: Some(spec.hfov_range_deg),
            quantise_mm_share: spec.quantise_mm_share,
            scale_range: spec.scale_range,
        };
        Ok(SynthSource {
            train: Synth::new(config(spec.seed))?,
            // Another stream of the same seed: test scenes are never training scenes.
            test: Synth::new(config(hash3(spec.seed, 0x7e57, 1)))?,
            robot: RobotShape::cube(robot_radius_m.unwrap_or(0.0))?,
            with_collision: robot_radius_m.is_some(),
            limits,
            size,
            spec,
            test_pairs: OnceLock::new(),
        })
    }

    pub fn spec(&self) -> &SynthSpec {
        &self.spec
    }

    /// The pair of a rendered frame, stamped with `item`: collision image at the rendered
    /// size, then both resized to the network's.
    fn pair_of(&self, f: crate::synth::SynthFrame, item: u64, split: Split) -> Pair {
        let depth = f.canonical(self.limits);
        let (w, h) = self.size;
        let collision = self.with_collision.then(|| {
            let c = collision_image(
                &depth,
                &f.intrinsics,
                &self.robot,
                CollisionMethod::Exact,
                self.limits,
            );
            crate::DepthImage {
                width: c.width,
                height: c.height,
                depth_m: c.depth_m,
            }
            .resized_nearest(w, h)
        });
        Pair {
            source: SYNTH_SOURCE,
            topic: "synth".to_string(),
            log_time_ns: item,
            split,
            depth: depth.resized_nearest(w, h),
            collision,
            intrinsics: if (f.intrinsics.width, f.intrinsics.height) == (w, h) {
                f.intrinsics
            } else {
                f.intrinsics.scaled_to(w, h)
            },
        }
    }

    /// The pairs of the used frames of scenes `scenes` of `synth`, in parallel over scenes,
    /// each scene built once.
    fn scenes(&self, synth: &Synth, scenes: std::ops::Range<u64>, split: Split) -> Vec<Pair> {
        let step = FRAMES_PER_SCENE / FRAMES_PER_SCENE_USED;
        scenes
            .into_par_iter()
            .flat_map_iter(|scene| {
                let episode = synth.episode(scene);
                (0..FRAMES_PER_SCENE_USED)
                    .map(|k| {
                        let frame = scene * FRAMES_PER_SCENE + k * step;
                        self.pair_of(synth.frame_in(&episode, frame), frame, split)
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// Training block `block`, in its drawn order (its items are `block * BLOCK ..`): the pairs
    /// of `SCENES_PER_BLOCK / echo` scenes, each `echo` times ([`SynthSpec::echo`]).
    pub fn train_block(&self, block: u64) -> Vec<Pair> {
        let echo = self.spec.echo.max(1) as u64;
        let scenes = SCENES_PER_BLOCK / echo;
        let first = block * scenes;
        let fresh = self.scenes(&self.train, first..first + scenes, Split::Train);
        let mut pairs = Vec::with_capacity(BLOCK as usize);
        for pair in fresh {
            for copy in 1..echo {
                let mut p = pair.clone();
                if copy % 2 == 1 && super::augment::principal_point_centred(&p.intrinsics) {
                    super::augment::flip_rows(&mut p.depth);
                    if let Some(c) = p.collision.as_mut() {
                        super::augment::flip_rows(c);
                    }
                }
                pairs.push(p);
            }
            pairs.push(pair);
        }
        Rng::derive(self.spec.seed, "synth-block", &[block]).shuffle(&mut pairs);
        for (i, p) in pairs.iter_mut().enumerate() {
            p.log_time_ns = block * BLOCK + i as u64;
        }
        pairs
    }

    /// The held-out test pairs (made on first use, then kept).
    pub fn test_pairs(&self) -> &[Pair] {
        self.test_pairs.get_or_init(|| {
            let scenes = self.spec.test_frames.div_ceil(FRAMES_PER_SCENE_USED);
            let mut pairs = self.scenes(&self.test, 0..scenes, Split::Test);
            pairs.truncate(self.spec.test_frames as usize);
            pairs
        })
    }
}

/// The first item of epoch `epoch`.
pub fn epoch_start(epoch: u64) -> u64 {
    epoch << 32
}

/// Synthetic items in the first `k` items of a stream whose log pairs are mixed with synthetic
/// ones at `share`: after log pair j (1-based) the stream has had floor(j * share / (1 - share))
/// synthetic ones, each placed before the log pair that follows it.
pub fn synth_before(log_pairs: u64, share: f64) -> u64 {
    if share >= 1.0 {
        return u64::MAX;
    }
    ((log_pairs as f64) * share / (1.0 - share)).floor() as u64
}

/// Synthetic training pairs from item `start` on, a block ahead on a worker thread.
pub struct SynthStream {
    source: Arc<SynthSource>,
    next_item: u64,
    current: Option<(u64, Vec<Option<Pair>>)>,
    ahead: Option<(u64, std::thread::JoinHandle<Vec<Pair>>)>,
}

impl SynthStream {
    pub fn new(source: Arc<SynthSource>, start: u64) -> Self {
        SynthStream {
            source,
            next_item: start,
            current: None,
            ahead: None,
        }
    }

    fn fetch(&mut self, block: u64) -> Vec<Pair> {
        if let Some((b, handle)) = self.ahead.take() {
            if b == block {
                if let Ok(pairs) = handle.join() {
                    return pairs;
                }
            }
        }
        self.source.train_block(block)
    }

    /// The next pair (an infinite stream).
    pub fn next_pair(&mut self) -> Pair {
        let item = self.next_item;
        self.next_item += 1;
        let block = item / BLOCK;
        if self.current.as_ref().map(|c| c.0) != Some(block) {
            let pairs = self.fetch(block);
            self.current = Some((block, pairs.into_iter().map(Some).collect()));
            let source = Arc::clone(&self.source);
            let next = block + 1;
            self.ahead = Some((next, std::thread::spawn(move || source.train_block(next))));
        }
        let (_, pairs) = self.current.as_mut().expect("the block was set just above");
        pairs[(item % BLOCK) as usize]
            .take()
            .expect("each item of a block is taken once")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(seed: u64) -> SynthSource {
        SynthSource::new(
            SynthSpec {
                test_frames: 6,
                ..SynthSpec::training(seed)
            },
            (64, 36),
            Some(0.2),
            RangeLimits::default(),
        )
        .unwrap()
    }

    #[test]
    fn an_echoed_block_holds_each_pair_and_its_mirror_from_half_the_scenes() {
        let spec = SynthSpec {
            test_frames: 6,
            echo: 2,
            ..SynthSpec::training(3)
        };
        let s =
            SynthSource::new(spec.clone(), (64, 36), Some(0.2), RangeLimits::default()).unwrap();
        let a = s.train_block(5);
        assert_eq!(a.len(), BLOCK as usize);
        let again = SynthSource::new(spec, (64, 36), Some(0.2), RangeLimits::default())
            .unwrap()
            .train_block(5);
        for (x, y) in a.iter().zip(&again) {
            assert_eq!(x.depth.depth_m, y.depth.depth_m);
        }
        // Every pair has its mirror in the block (depth and collision image alike): at most
        // half the block is fresh.
        let mirror = |img: &crate::DepthImage| {
            let mut m = img.clone();
            crate::model::augment::flip_rows(&mut m);
            m.depth_m
        };
        let centred = a
            .iter()
            .filter(|p| crate::model::augment::principal_point_centred(&p.intrinsics))
            .count();
        assert!(centred > 0);
        for p in &a {
            let partner = a
                .iter()
                .filter(|q| q.depth.depth_m == mirror(&p.depth))
                .count();
            if crate::model::augment::principal_point_centred(&p.intrinsics) {
                assert!(partner >= 1);
                let q = a
                    .iter()
                    .find(|q| q.depth.depth_m == mirror(&p.depth))
                    .unwrap();
                assert_eq!(
                    q.collision.as_ref().map(|c| c.depth_m.clone()),
                    p.collision.as_ref().map(mirror)
                );
            }
        }
        let distinct: std::collections::HashSet<Vec<u32>> = a
            .iter()
            .map(|p| p.depth.depth_m.iter().map(|v| v.to_bits()).collect())
            .collect();
        assert!(distinct.len() <= BLOCK as usize && distinct.len() >= BLOCK as usize / 2);
        let items: Vec<u64> = a.iter().map(|p| p.log_time_ns).collect();
        assert_eq!(items, (5 * BLOCK..6 * BLOCK).collect::<Vec<_>>());
        // At echo 1 the spec reads as before the option (the same data fingerprint on resume).
        let plain = serde_json::to_string(&SynthSpec::training(3)).unwrap();
        assert!(!plain.contains("echo"), "{plain}");
        assert!(serde_json::to_string(&s.spec)
            .unwrap()
            .contains("\"echo\":2"));
        let bad = SynthSpec {
            echo: 3,
            ..SynthSpec::training(3)
        };
        let e = SynthSource::new(bad, (64, 36), Some(0.2), RangeLimits::default()).unwrap_err();
        assert!(e.to_string().contains("--synth-echo 3"), "{e}");
    }

    #[test]
    fn blocks_are_reproducible_distinct_and_paired_with_exact_collision_images() {
        let s = source(3);
        let a = s.train_block(5);
        let b = source(3).train_block(5);
        assert_eq!(a.len(), BLOCK as usize);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.depth.depth_m, y.depth.depth_m);
            assert_eq!(x.log_time_ns, y.log_time_ns);
        }
        let c = s.train_block(6);
        assert_ne!(a[0].depth.depth_m, c[0].depth.depth_m);
        for p in &a {
            let col = p.collision.as_ref().unwrap();
            let exact = collision_image(
                &p.depth,
                &p.intrinsics,
                &RobotShape::cube(0.2).unwrap(),
                CollisionMethod::Exact,
                RangeLimits::default(),
            );
            assert_eq!(col.depth_m, exact.depth_m);
            assert!(col
                .depth_m
                .iter()
                .zip(&p.depth.depth_m)
                .all(|(c, d)| !d.is_finite()
                    || *d <= 0.0
                    || *c <= d.max(0.0) + 1e-6
                    || *c == 10.0));
        }
        // Many fields of view: the cameras differ within a block.
        let fx: std::collections::BTreeSet<u64> =
            a.iter().map(|p| p.intrinsics.fx.to_bits()).collect();
        assert!(fx.len() > 5, "{} distinct cameras", fx.len());
    }

    #[test]
    fn the_stream_resumes_at_the_same_pair_and_test_pairs_are_not_training_pairs() {
        let s = Arc::new(source(4));
        let mut full = SynthStream::new(Arc::clone(&s), epoch_start(1));
        let all: Vec<Pair> = (0..BLOCK + 10).map(|_| full.next_pair()).collect();
        let mut resumed = SynthStream::new(Arc::clone(&s), epoch_start(1) + BLOCK + 3);
        let p = resumed.next_pair();
        assert_eq!(p.depth.depth_m, all[BLOCK as usize + 3].depth.depth_m);
        assert_eq!(p.log_time_ns, epoch_start(1) + BLOCK + 3);
        let test = s.test_pairs();
        assert_eq!(test.len(), 6);
        assert!(test.iter().all(|t| t.split == Split::Test));
        assert!(all
            .iter()
            .all(|p| test.iter().all(|t| t.depth.depth_m != p.depth.depth_m)));
    }

    #[test]
    fn mixing_spreads_synthetic_pairs_evenly() {
        assert_eq!(synth_before(10, 0.5), 10);
        assert_eq!(synth_before(3, 0.25), 1);
        assert_eq!(synth_before(0, 0.9), 0);
        assert_eq!(synth_before(5, 1.0), u64::MAX);
        let bad = SynthSpec {
            share: 0.0,
            ..SynthSpec::training(0)
        };
        assert!(SynthSource::new(bad, (64, 36), None, RangeLimits::default()).is_err());
    }
}
