//! Training data: (depth, collision) pairs streamed out of `dce collide` logs.
//!
//! A log holds depth frames on a topic `T` and their collision images on `T/collision`; a pair
//! is the two frames with the same log time. Any number of logs (MCAP files, bags, or folders
//! of them) make one [`TrainingSet`].
//!
//! - **Split**: each frame's split is decided by a hash of its log's content id (SHA-256 of the
//!   file) and its log time ([`split_of`]): stable whatever the order or names of the logs, and
//!   the same for every command that reads the set. A dataset from `dce dataset build` carries
//!   its split per frame (`/dce/split`): that stored split is used as it is ([`StoredSplit`]).
//! - **Streaming, bounded memory**: the unit of reading is one chunk of one log
//!   ([`crate::log::Log::frames_in_chunk`]). A training epoch reads the chunks in a shuffled
//!   order into a shuffle buffer of a fixed number of pairs and draws pairs from it at random
//!   ([`TrainingSet::shuffled`]); memory is the buffer plus one chunk, whatever the data size.
//! - **Resizing**: pairs are resized on the fly to the network's input size (nearest, as the
//!   authors did) with the intrinsics scaled, before they enter the buffer.
//!
//! A pair whose collision frame ended up in the neighbouring chunk is still found: unmatched
//! depth frames are looked up in the chunks either side.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use sha2::{Digest, Sha256};

pub use super::pair::{split_of, Pair, Split};
use super::rng::Rng;
use super::synth_data::{self, SynthSource, SynthSpec, SynthStream};
use super::ModelKind;
use crate::log::{FrameItem, Log, ReadOptions};
use crate::{DepthImage, Error, Result};

/// The content id of a log: SHA-256 of the file, or for a bag folder of its files (relative
/// name and bytes, in name order).
/// A content id as lowercase hex (how files and model headers write it).
pub fn content_id_hex(id: &[u8; 32]) -> String {
    id.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn content_id(path: &Path) -> Result<[u8; 32]> {
    let mut h = Sha256::new();
    if crate::storage::is_dir(path) {
        for rel in crate::storage::list_files(path)? {
            h.update(rel.to_string_lossy().as_bytes());
            h.update([0u8]);
            let full = crate::storage::join(path, &rel);
            let mut f = crate::storage::open(&full).map_err(|e| Error::io(&full, e))?;
            std::io::copy(&mut f, &mut h).map_err(|e| Error::io(&full, e))?;
        }
    } else {
        let mut f = crate::storage::open(path).map_err(|e| Error::io(path, e))?;
        std::io::copy(&mut f, &mut h).map_err(|e| Error::io(path, e))?;
    }
    Ok(h.finalize().into())
}

/// Expands the paths given on the command line: files and bags as they are; a folder that is
/// not a bag gives its `.mcap` and `.bag` files and bag folders, in name order.
pub fn expand_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    Ok(expand_paths_named(paths)?
        .into_iter()
        .map(|(p, _)| p)
        .collect())
}

/// [`expand_paths`], each log with its relative name: the path below the folder it was found
/// in, or its file name when it was given by itself (what `--shard` hashes: [`crate::shard`]).
/// A folder of logs is walked down (a fleet's `robot/date/` layout), in order of relative name;
/// a ROS 2 bag folder inside it is one log.
pub fn expand_paths_named(paths: &[PathBuf]) -> Result<Vec<(PathBuf, String)>> {
    let mut out = Vec::new();
    for p in paths {
        if crate::log::Input::is_folder_of_logs(p) {
            let entries: Vec<PathBuf> = log_entries(p)?
                .into_iter()
                .map(|rel| entry_path(p, &rel))
                .collect();
            if entries.is_empty() {
                return Err(Error::usage(format!(
                    "{}: a folder with no .mcap or .bag logs or ROS 2 bag folders in it",
                    p.display()
                )));
            }
            let mut named: Vec<(PathBuf, String)> = entries
                .into_iter()
                .map(|e| {
                    let name = crate::shard::relative_name(&e, Some(p));
                    (e, name)
                })
                .collect();
            named.sort_by(|a, b| a.1.cmp(&b.1));
            out.extend(named);
        } else {
            let name = crate::shard::relative_name(p, None);
            out.push((p.clone(), name));
        }
    }
    Ok(out)
}

/// The path of an entry [`log_entries`] gave. Under a URL a ROS 2 bag folder gets a trailing
/// `/`: it is a prefix, not an object (asking for it as an object costs a request, and some
/// servers answer it with an error rather than 404).
pub fn entry_path(dir: &Path, rel: &Path) -> PathBuf {
    let p = crate::storage::join(dir, rel);
    let is_file = rel.extension().is_some_and(|x| x == "mcap" || x == "bag");
    if crate::storage::is_url(dir) && !is_file {
        PathBuf::from(format!("{}/", p.to_string_lossy()))
    } else {
        p
    }
}

/// The logs under a folder or prefix, relative to it, in name order: `.mcap` and `.bag` files
/// at any depth, and ROS 2 bag folders (a folder with a `metadata.yaml` or `.db3` files; the
/// files in it are the bag's, not logs of their own).
pub fn log_entries(dir: &Path) -> Result<Vec<PathBuf>> {
    let files = crate::storage::list_files(dir)?;
    let bags: std::collections::BTreeSet<PathBuf> = files
        .iter()
        .filter(|rel| {
            rel.file_name().is_some_and(|n| n == "metadata.yaml")
                || rel.extension().is_some_and(|x| x == "db3")
        })
        .filter_map(|rel| rel.parent().map(Path::to_path_buf))
        .filter(|p| !p.as_os_str().is_empty())
        .collect();
    let mut out = bags.clone();
    for rel in files {
        if bags.iter().any(|b| rel.starts_with(b)) {
            continue;
        }
        let ext = rel.extension().and_then(|x| x.to_str()).unwrap_or("");
        if ext == "mcap" || ext == "bag" {
            out.insert(rel);
        }
    }
    Ok(out.into_iter().collect())
}

/// The stored split of a dataset built by `dce dataset build` (its `dce.dataset` metadata
/// record says so); `None` for any other log.
fn stored_split_of(path: &Path) -> Result<Option<StoredSplit>> {
    if crate::storage::is_dir(path) {
        return Ok(None);
    }
    // Not a finished MCAP (a bag, no summary): not a dataset; the log layer reads it as a log.
    let Ok(meta) = crate::dataset::read_metadata(path) else {
        return Ok(None);
    };
    let Some(record) = meta.get(crate::dataset::META_DATASET) else {
        return Ok(None);
    };
    Ok(Some(StoredSplit {
        test_at: crate::dataset::read_splits(path)?,
        test_fraction: record
            .get("test_fraction")
            .and_then(|f| f.parse::<f64>().ok()),
    }))
}

/// How to read a training set.
#[derive(Debug, Clone)]
pub struct DataOptions {
    /// Range limits, depth topics (empty: every depth stream), intrinsics override, recover.
    pub read: ReadOptions,
    /// A DCE needs collision images (`<T>/collision`); a VAE reads depth only.
    pub kind: ModelKind,
    pub test_fraction: f64,
    /// (width, height) to resize pairs to; `None` keeps the frames' own size.
    pub resize_to: Option<(u32, u32)>,
}

/// One log of a training set.
#[derive(Debug)]
pub struct Source {
    pub path: PathBuf,
    pub log: Log,
    /// SHA-256 of the log ([`content_id`]).
    pub id: [u8; 32],
    /// The depth topics read (each with `<T>/collision` for a DCE).
    pub depth_topics: Vec<String>,
    pub chunks: usize,
    /// The log's `dce.collision` record, if it has one ([`crate::log::summary_metadata`]).
    pub collision: Option<std::collections::BTreeMap<String, String>>,
    /// For a dataset (`dce dataset build`): its stored split, see [`StoredSplit`].
    pub stored_split: Option<StoredSplit>,
}

/// The split a dataset stores per frame (`/dce/split`), used instead of [`split_of`] so that
/// every command reads the split the dataset was built with.
#[derive(Debug)]
pub struct StoredSplit {
    /// Dataset log time -> `true` for the test split ([`crate::dataset::read_splits`]).
    pub test_at: HashMap<u64, bool>,
    /// The `--test-fraction` the dataset was built with (its `dce.dataset` record).
    pub test_fraction: Option<f64>,
}

/// One reading unit: a chunk of a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Unit {
    pub source: usize,
    pub chunk: usize,
}

/// What reading went past, for the summary.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReadStats {
    /// Frames the reader could not decode (reasons in `skipped_reasons`, the first few).
    pub skipped_frames: u64,
    pub skipped_reasons: Vec<String>,
    /// Depth frames without a collision image at the same log time.
    pub unpaired: u64,
}

/// Training data from any number of `dce collide` logs. See the module docs.
#[derive(Debug)]
pub struct TrainingSet {
    sources: Vec<Source>,
    opts: DataOptions,
    fingerprint: String,
    stats: Mutex<ReadStats>,
    /// Fresh procedural pairs mixed into training ([`TrainingSet::with_synth`]).
    synth: Option<Arc<SynthSource>>,
}

/// The collision topic of a depth topic.
pub fn collision_topic(depth_topic: &str) -> String {
    format!("{depth_topic}/collision")
}

impl TrainingSet {
    /// Opens the logs (after [`expand_paths`]), finds their depth streams (and collision
    /// topics for a DCE), and hashes each log for its content id.
    pub fn open(paths: &[PathBuf], opts: DataOptions) -> Result<Self> {
        if !(0.0..1.0).contains(&opts.test_fraction) {
            return Err(Error::usage(format!(
                "--test-fraction {}: need 0 <= f < 1",
                opts.test_fraction
            )));
        }
        let paths = expand_paths(paths)?;
        if paths.is_empty() {
            return Err(Error::usage("no training logs given"));
        }
        Self::open_expanded(paths, opts)
    }

    /// A set with no logs, for synthetic data only ([`TrainingSet::with_synth`]).
    pub fn without_logs(opts: DataOptions) -> Result<Self> {
        Self::open_expanded(Vec::new(), opts)
    }

    fn open_expanded(paths: Vec<PathBuf>, opts: DataOptions) -> Result<Self> {
        let mut sources = Vec::new();
        for path in paths {
            let log = Log::open(&path)?;
            let streams = log.depth_streams(&opts.read)?;
            let channels = log.channels()?;
            let has = |t: &str| channels.iter().any(|c| c.topic == t && c.messages > 0);
            let mut depth_topics = Vec::new();
            let mut without = Vec::new();
            for s in streams {
                if opts.kind == ModelKind::Vae || has(&collision_topic(&s.topic)) {
                    depth_topics.push(s.topic);
                } else {
                    without.push(s.topic);
                }
            }
            if depth_topics.is_empty() {
                return Err(Error::usage(format!(
                    "{}: no collision images for depth topic(s) {} (expected {}): run `dce collide` on the log first",
                    path.display(),
                    without.join(", "),
                    without.iter().map(|t| collision_topic(t)).collect::<Vec<_>>().join(", ")
                )));
            }
            let chunks = log.chunk_count()?;
            let id = content_id(&path)?;
            let collision = crate::log::summary_metadata(log.input(), "dce.collision")?;
            let stored_split = stored_split_of(&path)?;
            sources.push(Source {
                path,
                log,
                id,
                depth_topics,
                chunks,
                collision,
                stored_split,
            });
        }
        let mut h = Sha256::new();
        h.update(b"dce-training-data-1");
        h.update(opts.test_fraction.to_le_bytes());
        h.update(opts.kind.name().as_bytes());
        for s in &sources {
            h.update(s.id);
            for t in &s.depth_topics {
                h.update(t.as_bytes());
                h.update([0u8]);
            }
        }
        let fingerprint = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        Ok(TrainingSet {
            sources,
            opts,
            fingerprint,
            stats: Mutex::new(ReadStats::default()),
            synth: None,
        })
    }

    /// Mixes fresh synthetic pairs of `spec` into training (and its held-out synthetic test
    /// pairs into the test split), at the set's resize size, with collision images for
    /// `robot_radius_m` (a DCE). The fingerprint then covers the spec too.
    pub fn with_synth(mut self, spec: SynthSpec, robot_radius_m: Option<f32>) -> Result<Self> {
        let size = self.opts.resize_to.ok_or_else(|| {
            Error::usage("synthetic training data needs the network's input size")
        })?;
        let mut spec = spec;
        if self.sources.is_empty() {
            spec.share = 1.0;
        } else if spec.share >= 1.0 {
            return Err(Error::usage(
                "--synth-share 1 with logs given: the logs would never be read; give a share below 1",
            ));
        }
        let radius = (self.opts.kind == ModelKind::Dce).then_some(robot_radius_m.unwrap_or(0.2));
        let source = SynthSource::new(spec, size, radius, self.opts.read.limits)?;
        let mut h = Sha256::new();
        h.update(b"dce-training-data-synth-1");
        h.update(self.fingerprint.as_bytes());
        h.update(
            serde_json::to_string(source.spec())
                .unwrap_or_default()
                .as_bytes(),
        );
        h.update(radius.unwrap_or(0.0).to_le_bytes());
        h.update(size.0.to_le_bytes());
        h.update(size.1.to_le_bytes());
        self.fingerprint = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
        self.synth = Some(Arc::new(source));
        Ok(self)
    }

    /// The synthetic part's spec, if any.
    pub fn synth_spec(&self) -> Option<&SynthSpec> {
        self.synth.as_deref().map(SynthSource::spec)
    }

    pub fn sources(&self) -> &[Source] {
        &self.sources
    }

    pub fn options(&self) -> &DataOptions {
        &self.opts
    }

    /// SHA-256 (hex) over the logs' content ids, topics, kind and test fraction: the
    /// `training_data` of a model trained on this set.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// The robot radius the logs' collision images were made with, from their `dce.collision`
    /// records: `Ok(None)` when no log says, an error when two logs disagree.
    pub fn robot_radius_m(&self) -> Result<Option<f32>> {
        let mut found: Option<(f32, &Path)> = None;
        for s in &self.sources {
            let Some(r) = s
                .collision
                .as_ref()
                .and_then(|m| m.get("robot_radius_m"))
                .and_then(|r| r.parse::<f32>().ok())
            else {
                continue;
            };
            match found {
                Some((r0, p0)) if (r0 - r).abs() > 1e-6 => {
                    return Err(Error::usage(format!(
                        "the logs' collision images were made for different robots: radius {r0} m in {}, {r} m in {}",
                        p0.display(),
                        s.path.display()
                    )))
                }
                Some(_) => {}
                None => found = Some((r, &s.path)),
            }
        }
        Ok(found.map(|f| f.0))
    }

    /// The method (`exact` / `paper`) the logs' collision images were made with, from their
    /// `dce.collision` records: `Ok(None)` when no log says, an error when two logs disagree.
    pub fn collision_method(&self) -> Result<Option<String>> {
        let mut found: Option<(&str, &Path)> = None;
        for s in &self.sources {
            let Some(m) = s.collision.as_ref().and_then(|c| c.get("method")) else {
                continue;
            };
            match found {
                Some((m0, p0)) if m0 != m.as_str() => {
                    return Err(Error::usage(format!(
                        "the logs' collision images were made with different methods: {m0} in {}, {m} in {}",
                        p0.display(),
                        s.path.display()
                    )))
                }
                Some(_) => {}
                None => found = Some((m, &s.path)),
            }
        }
        Ok(found.map(|f| f.0.to_string()))
    }

    /// The max range the logs' collision images were capped at, where their records say.
    pub fn collision_max_ranges(&self) -> Vec<(PathBuf, f32)> {
        self.sources
            .iter()
            .filter_map(|s| {
                let m = s
                    .collision
                    .as_ref()?
                    .get("max_range_m")?
                    .parse::<f32>()
                    .ok()?;
                Some((s.path.clone(), m))
            })
            .collect()
    }

    /// The datasets among the sources, with the test fraction each was built with.
    pub fn dataset_test_fractions(&self) -> Vec<(PathBuf, Option<f64>)> {
        self.sources
            .iter()
            .filter_map(|s| Some((s.path.clone(), s.stored_split.as_ref()?.test_fraction)))
            .collect()
    }

    /// Refuses a `--test-fraction` that was `given` on the command line when a source is a
    /// dataset built with another: a dataset keeps the split it was built with.
    pub fn check_test_fraction(&self, given: Option<f64>) -> Result<()> {
        for (path, built) in self.dataset_test_fractions() {
            if let (Some(given), Some(built)) = (given, built) {
                if (given - built).abs() > 1e-12 {
                    return Err(Error::usage(format!(
                        "--test-fraction {given}: {} is a dataset built with --test-fraction {built}, and its stored split is used as it is; \
                         leave --test-fraction out (or rebuild the dataset)",
                        path.display()
                    )));
                }
            }
        }
        Ok(())
    }

    /// Where every source's collision images disagree with `robot_radius_m`, `method` or
    /// `limits` (what a model was trained with), in words naming both values; empty when all
    /// agree or a source does not say (no `dce.collision` record). Compared: robot radius and
    /// method (when given), min range, max range.
    pub fn collision_mismatches(
        &self,
        robot_radius_m: Option<f32>,
        method: Option<&str>,
        limits: crate::RangeLimits,
    ) -> Vec<String> {
        let mut out = Vec::new();
        for s in &self.sources {
            let Some(c) = &s.collision else { continue };
            if let (Some(model), Some(data)) = (method, c.get("method")) {
                if model != data.as_str() {
                    out.push(format!(
                        "{}: its collision images were made with method {data} (method in its dce.collision record), the model with {model}",
                        s.path.display()
                    ));
                }
            }
            let value = |k: &str| c.get(k).and_then(|v| v.parse::<f32>().ok());
            let mut checks = vec![
                ("min range", "min_range_m", Some(limits.min_m)),
                ("max range", "max_range_m", Some(limits.max_m)),
            ];
            checks.insert(0, ("robot radius", "robot_radius_m", robot_radius_m));
            for (what, key, model) in checks {
                let (Some(model), Some(data)) = (model, value(key)) else {
                    continue;
                };
                if (model - data).abs() > 1e-6 {
                    out.push(format!(
                        "{}: its collision images were made with {what} {data} m ({key} in its dce.collision record), the model with {model} m",
                        s.path.display()
                    ));
                }
            }
        }
        out
    }

    /// The data's first pair (a preview for `dce train --rerun-*`). Reading it leaves
    /// [`TrainingSet::stats`] as they were: training reads that chunk again and counts its
    /// skipped frames itself.
    pub fn first_pair(&self) -> Result<Option<Pair>> {
        let before = self.stats();
        let first = self.pairs(None).next().transpose();
        if let Ok(mut s) = self.stats.lock() {
            *s = before;
        }
        first
    }

    /// Training pairs per epoch where every source is a dataset with a stored split (the frames
    /// it marks as training); `None` otherwise (known only once an epoch has been read).
    pub fn stored_train_pairs(&self) -> Option<u64> {
        if let Some(spec) = self.synth_spec() {
            if self.sources.is_empty() {
                return Some(spec.frames_per_epoch);
            }
        }
        let mut n = 0u64;
        for s in &self.sources {
            let split = s.stored_split.as_ref()?;
            let per_topic = split.test_at.values().filter(|&&test| !test).count() as u64;
            n += per_topic;
        }
        Some(match self.synth_spec() {
            Some(spec) => n + synth_data::synth_before(n, spec.share),
            None => n,
        })
    }

    /// What reading has gone past so far.
    pub fn stats(&self) -> ReadStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Every reading unit, in file order.
    pub fn units(&self) -> Vec<Unit> {
        self.sources
            .iter()
            .enumerate()
            .flat_map(|(source, s)| (0..s.chunks).map(move |chunk| Unit { source, chunk }))
            .collect()
    }

    fn note_skipped(&self, reason: String) {
        if let Ok(mut s) = self.stats.lock() {
            s.skipped_frames += 1;
            if s.skipped_reasons.len() < 5 {
                s.skipped_reasons.push(reason);
            }
        }
    }

    /// Options for reading: min range 0 so that collision images keep values below the depth's
    /// min range (the depth's own limit is applied afterwards).
    fn raw_read_options(&self) -> ReadOptions {
        let mut o = self.opts.read.clone();
        o.limits.min_m = 0.0;
        o
    }

    fn frames_of(&self, unit: Unit, topics: &[String]) -> Result<Vec<crate::log::DepthFrame>> {
        let src = &self.sources[unit.source];
        let items = src
            .log
            .frames_in_chunk(unit.chunk, topics, &self.raw_read_options())?;
        let mut out = Vec::with_capacity(items.len());
        for item in items {
            match item {
                FrameItem::Frame(f) => out.push(*f),
                FrameItem::Skipped {
                    topic,
                    log_time_ns,
                    reason,
                } => self.note_skipped(format!(
                    "{}: {topic} at {log_time_ns} ns: {reason}",
                    src.path.display()
                )),
            }
        }
        Ok(out)
    }

    /// The pairs of one unit (all splits), in log-time order per topic.
    pub fn read_unit(&self, unit: Unit) -> Result<Vec<Pair>> {
        let src = self
            .sources
            .get(unit.source)
            .ok_or_else(|| Error::usage(format!("no source {}", unit.source)))?;
        let dce = self.opts.kind == ModelKind::Dce;
        let mut topics = Vec::new();
        for t in &src.depth_topics {
            topics.push(t.clone());
            if dce {
                topics.push(collision_topic(t));
            }
        }
        let frames = self.frames_of(unit, &topics)?;
        let depth_of: HashMap<&str, &str> = src
            .depth_topics
            .iter()
            .map(|t| (t.as_str(), t.as_str()))
            .collect();
        let mut depths = Vec::new();
        // (depth topic, log time) -> collision image.
        let mut collisions: HashMap<(String, u64), DepthImage> = HashMap::new();
        for f in frames {
            if depth_of.contains_key(f.topic.as_str()) {
                depths.push(f);
            } else if let Some(t) = f.topic.strip_suffix("/collision") {
                collisions.insert((t.to_string(), f.log_time_ns), f.image);
            }
        }
        if dce
            && depths
                .iter()
                .any(|d| !collisions.contains_key(&(d.topic.clone(), d.log_time_ns)))
        {
            let collision_topics: Vec<String> = src
                .depth_topics
                .iter()
                .map(|t| collision_topic(t))
                .collect();
            for neighbour in [unit.chunk.checked_add(1), unit.chunk.checked_sub(1)]
                .into_iter()
                .flatten()
            {
                if neighbour >= src.chunks {
                    continue;
                }
                for f in self.frames_of(
                    Unit {
                        source: unit.source,
                        chunk: neighbour,
                    },
                    &collision_topics,
                )? {
                    if let Some(t) = f.topic.strip_suffix("/collision") {
                        collisions
                            .entry((t.to_string(), f.log_time_ns))
                            .or_insert(f.image);
                    }
                }
                if depths
                    .iter()
                    .all(|d| collisions.contains_key(&(d.topic.clone(), d.log_time_ns)))
                {
                    break;
                }
            }
        }
        let min_m = self.opts.read.limits.min_m;
        let mut out = Vec::with_capacity(depths.len());
        for f in depths {
            let collision = if dce {
                match collisions.remove(&(f.topic.clone(), f.log_time_ns)) {
                    Some(c) => Some(c),
                    None => {
                        if let Ok(mut s) = self.stats.lock() {
                            s.unpaired += 1;
                        }
                        continue;
                    }
                }
            } else {
                None
            };
            let mut depth = f.image;
            for d in depth.depth_m.iter_mut() {
                if *d < min_m {
                    *d = 0.0;
                }
            }
            if let Some(c) = &collision {
                if (c.width, c.height) != (depth.width, depth.height) {
                    self.note_skipped(format!(
                        "{}: {} at {} ns: collision image is {}x{}, the depth {}x{}",
                        src.path.display(),
                        f.topic,
                        f.log_time_ns,
                        c.width,
                        c.height,
                        depth.width,
                        depth.height
                    ));
                    continue;
                }
            }
            let split = match &src.stored_split {
                None => split_of(&src.id, f.log_time_ns, self.opts.test_fraction),
                Some(stored) => match stored.test_at.get(&f.log_time_ns) {
                    Some(true) => Split::Test,
                    Some(false) => Split::Train,
                    None => {
                        self.note_skipped(format!(
                            "{}: {} at {} ns: no {} message at this log time (a damaged dataset?)",
                            src.path.display(),
                            f.topic,
                            f.log_time_ns,
                            crate::dataset::SPLIT_TOPIC
                        ));
                        continue;
                    }
                },
            };
            let mut pair = Pair {
                source: unit.source,
                topic: f.topic,
                log_time_ns: f.log_time_ns,
                split,
                depth,
                collision,
                intrinsics: f.intrinsics,
            };
            if let Some((w, h)) = self.opts.resize_to {
                if (pair.depth.width, pair.depth.height) != (w, h) {
                    pair.depth = pair.depth.resized_nearest(w, h);
                    pair.collision = pair.collision.map(|c| c.resized_nearest(w, h));
                    pair.intrinsics = pair.intrinsics.scaled_to(w, h);
                }
            }
            out.push(pair);
        }
        Ok(out)
    }

    /// The pairs of `split` (`None`: all), in file order; then, with synthetic data, its
    /// held-out test pairs (for `Test` and `None`) or the first epoch's training pairs (`Train`).
    pub fn pairs(&self, split: Option<Split>) -> Pairs<'_> {
        let synth = self.synth.as_ref().map(|s| match split {
            Some(Split::Train) => SynthTail::Train(
                SynthStream::new(Arc::clone(s), synth_data::epoch_start(0)),
                s.spec().frames_per_epoch,
            ),
            _ => SynthTail::Test(0),
        });
        Pairs {
            set: self,
            units: self.units(),
            next: 0,
            queue: std::collections::VecDeque::new(),
            split,
            failed: false,
            synth,
        }
    }

    /// [`TrainingSet::shuffled`], from its `skip`-th pair on, with the synthetic pairs mixed in
    /// (for `Train`): what one training epoch reads. A synthetic pair is skipped without being
    /// made.
    pub fn epoch_pairs(
        &self,
        split: Split,
        seed: u64,
        epoch: u64,
        buffer: usize,
        skip: u64,
    ) -> Box<dyn Iterator<Item = Result<Pair>> + '_> {
        let synth = match (&self.synth, split) {
            (Some(s), Split::Train) => s,
            _ => return Box::new(skip_pairs(self.shuffled(split, seed, epoch, buffer), skip)),
        };
        let share = synth.spec().share;
        let has_logs = !self.sources.is_empty();
        // How many of the first `skip` pairs were log pairs and how many synthetic.
        let (mut log_skip, mut synth_skip) = (0u64, 0u64);
        if has_logs {
            for _ in 0..skip {
                if synth_skip < synth_data::synth_before(log_skip, share) {
                    synth_skip += 1;
                } else {
                    log_skip += 1;
                }
            }
        } else {
            synth_skip = skip;
        }
        let logs = has_logs.then(|| self.shuffled(split, seed, epoch, buffer));
        let mut logs = logs.map(|l| skip_pairs(l, log_skip));
        let mut stream = SynthStream::new(
            Arc::clone(synth),
            synth_data::epoch_start(epoch) + synth_skip,
        );
        let limit = synth.spec().frames_per_epoch;
        let (mut log_n, mut synth_n) = (log_skip, synth_skip);
        Box::new(std::iter::from_fn(move || match logs.as_mut() {
            None => (synth_n < limit).then(|| {
                synth_n += 1;
                Ok(stream.next_pair())
            }),
            Some(logs) => {
                if synth_n < synth_data::synth_before(log_n, share) {
                    synth_n += 1;
                    return Some(Ok(stream.next_pair()));
                }
                let next = logs.next();
                if next.is_some() {
                    log_n += 1;
                }
                next
            }
        }))
    }

    /// The pairs of `split` for one epoch, in an order drawn from `seed` and `epoch`: units in a
    /// shuffled order into a buffer of `buffer` pairs, each pair drawn at random from it.
    pub fn shuffled(&self, split: Split, seed: u64, epoch: u64, buffer: usize) -> Shuffled<'_> {
        let mut units = self.units();
        Rng::derive(seed, "units", &[epoch]).shuffle(&mut units);
        Shuffled {
            set: self,
            split,
            units,
            next: 0,
            buffer: Vec::new(),
            capacity: buffer.max(1),
            rng: Rng::derive(seed, "buffer", &[epoch]),
            failed: false,
        }
    }
}

/// `pairs` without its first `n` good pairs; an error is passed on, not skipped.
fn skip_pairs<'a>(
    mut pairs: impl Iterator<Item = Result<Pair>> + 'a,
    n: u64,
) -> impl Iterator<Item = Result<Pair>> + 'a {
    let mut left = n;
    std::iter::from_fn(move || loop {
        let item = pairs.next()?;
        if left > 0 && item.is_ok() {
            left -= 1;
            continue;
        }
        return Some(item);
    })
}

/// See [`TrainingSet::pairs`].
pub struct Pairs<'a> {
    set: &'a TrainingSet,
    units: Vec<Unit>,
    next: usize,
    queue: std::collections::VecDeque<Pair>,
    split: Option<Split>,
    failed: bool,
    synth: Option<SynthTail>,
}

/// The synthetic pairs after the logs' ones: the next test pair's index, or a training stream
/// and how many pairs are left of it.
enum SynthTail {
    Test(usize),
    Train(SynthStream, u64),
}

impl Iterator for Pairs<'_> {
    type Item = Result<Pair>;
    fn next(&mut self) -> Option<Result<Pair>> {
        loop {
            if self.failed {
                return None;
            }
            if let Some(p) = self.queue.pop_front() {
                return Some(Ok(p));
            }
            if self.next >= self.units.len() {
                let synth = self.set.synth.as_deref()?;
                return match self.synth.as_mut()? {
                    SynthTail::Test(i) => {
                        let p = synth.test_pairs().get(*i)?.clone();
                        *i += 1;
                        Some(Ok(p))
                    }
                    SynthTail::Train(stream, left) => {
                        if *left == 0 {
                            return None;
                        }
                        *left -= 1;
                        Some(Ok(stream.next_pair()))
                    }
                };
            }
            let unit = self.units[self.next];
            self.next += 1;
            match self.set.read_unit(unit) {
                Ok(pairs) => self.queue.extend(
                    pairs
                        .into_iter()
                        .filter(|p| self.split.is_none_or(|s| s == p.split)),
                ),
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
    }
}

/// See [`TrainingSet::shuffled`].
pub struct Shuffled<'a> {
    set: &'a TrainingSet,
    split: Split,
    units: Vec<Unit>,
    next: usize,
    buffer: Vec<Pair>,
    capacity: usize,
    rng: Rng,
    failed: bool,
}

impl Iterator for Shuffled<'_> {
    type Item = Result<Pair>;
    fn next(&mut self) -> Option<Result<Pair>> {
        if self.failed {
            return None;
        }
        while self.buffer.len() < self.capacity && self.next < self.units.len() {
            let unit = self.units[self.next];
            self.next += 1;
            match self.set.read_unit(unit) {
                Ok(pairs) => self
                    .buffer
                    .extend(pairs.into_iter().filter(|p| p.split == self.split)),
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
        if self.buffer.is_empty() {
            return None;
        }
        let j = self.rng.below(self.buffer.len() as u64) as usize;
        Some(Ok(self.buffer.swap_remove(j)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_stable_and_near_the_fraction() {
        let id = [7u8; 32];
        let n = 20000;
        let test = (0..n)
            .filter(|t| split_of(&id, *t * 33_333_333, 0.15) == Split::Test)
            .count();
        assert!((test as f64 / n as f64 - 0.15).abs() < 0.01, "{test}");
        assert_eq!(split_of(&id, 5, 0.15), split_of(&id, 5, 0.15));
        assert!((0..100).all(|t| split_of(&id, t, 0.0) == Split::Train));
        // A different log gives a different assignment.
        let other = [8u8; 32];
        assert!((0..200).any(|t| split_of(&id, t, 0.5) != split_of(&other, t, 0.5)));
    }
}
