//! Building a dataset (the library behind `dce dataset build`): every depth frame of the
//! sources, resized and filtered, with its collision image, camera info and split, written in
//! source order so that a rebuild is byte-identical (layout in [`crate::dataset`]). A sharded
//! build writes part of the sources, at the dataset times the whole build gives them, and a
//! [`ds::META_PART`] record that [`super::merge`] checks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use rayon::prelude::*;

use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::dataset::{self as ds, add_channels, Channels, Histogram, SplitRecord, Totals};
use crate::log::{DepthFrame, FrameItem, Log, LogWriter, ReadOptions};
use crate::model::data::{content_id, expand_paths_named, split_of, Split};
use crate::msg::{encode_camera_info, encode_image, CameraInfo, ImageFamily, RawImage};
use crate::progress::Progress;
use crate::shard::{Shard, ShardSpec};

/// Frames decoded and processed together (bounds memory: a batch of frames at a time).
const BATCH_FRAMES: usize = 32;

/// What to build: the options of `dce dataset build`, checked by the caller (`every` at least
/// 1, the fractions in range, the size positive).
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Logs, bag folders or folders of them.
    pub inputs: Vec<PathBuf>,
    /// The dataset MCAP to write (atomically; never one of the inputs).
    pub output: PathBuf,
    pub robot: RobotShape,
    pub method: CollisionMethod,
    /// Keep every Nth depth frame of each stream.
    pub every: u64,
    /// Resize every frame (nearest) to (width, height).
    pub resize: Option<(u32, u32)>,
    /// The resize as the user named it (`small`, `240x135`), recorded in [`ds::META_DATASET`].
    pub resize_text: Option<String>,
    /// Skip frames whose share of valid pixels is below this.
    pub min_valid: f64,
    /// Share of frames in the test split.
    pub test_fraction: f64,
    /// Build only this part of the inputs.
    pub shard: Option<ShardSpec>,
    pub read: ReadOptions,
}

/// What a build wrote.
#[derive(Debug, Clone)]
pub struct Built {
    pub totals: Totals,
    /// The sources of this build (all, or the shard's), each with its place k among all inputs.
    pub sources: Vec<(usize, SourceSummary)>,
    /// All inputs, whatever the shard.
    pub sources_total: usize,
    pub shard: Option<Shard>,
    pub seconds: f64,
}

impl Built {
    /// Frames written (train and test).
    pub fn written(&self) -> u64 {
        self.totals.train + self.totals.test
    }
}

/// What one source contributed.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SourceSummary {
    pub path: PathBuf,
    pub size_bytes: u64,
    pub sha256: String,
    pub depth_topics: Vec<String>,
    pub frames_read: u64,
    pub frames_written: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: Option<u64>,
}

/// Ties the parts of a sharded build to one set of inputs: SHA-256 of their relative names,
/// one per line, in build order.
fn inputs_fingerprint(names: &[String]) -> String {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    for n in names {
        h.update(n.as_bytes());
        h.update(b"\n");
    }
    crate::model::data::content_id_hex(&h.finalize().into())
}

fn size_of(path: &Path) -> std::io::Result<u64> {
    crate::storage::size(path).map_err(|e| std::io::Error::other(e.to_string()))
}

/// A frame ready to write.
struct Processed {
    frame: Box<DepthFrame>,
    depth_out: Vec<f32>,
    collision: Vec<f32>,
    cam: crate::Intrinsics,
    width: u32,
    height: u32,
    depth_hist: Histogram,
    collision_hist: Histogram,
}

/// Builds the dataset `opts` describes; `progress` counts the frames read.
pub fn build(opts: &BuildOptions, progress: &dyn Progress) -> anyhow::Result<Built> {
    let (robot, method, resize) = (opts.robot, opts.method, opts.resize);
    let limits = opts.read.limits;
    let named = expand_paths_named(&opts.inputs)?;
    let names: Vec<String> = named.iter().map(|(_, n)| n.clone()).collect();
    let shard: Option<Shard> = opts.shard.map(|s| s.resolve()).transpose()?;
    // Sources keep their place k in the whole set: it decides their dataset times, so a part
    // holds exactly the records a build of everything writes for its sources.
    let sources: Vec<(usize, PathBuf)> = named
        .into_iter()
        .enumerate()
        .filter(|(_, (_, name))| shard.is_none_or(|s| s.contains(name)))
        .map(|(k, (path, _))| (k, path))
        .collect();
    for (_, s) in &sources {
        // URLs do not canonicalize: the same name is the same object.
        if *s == opts.output
            || s.canonicalize()
                .ok()
                .is_some_and(|c| opts.output.canonicalize().ok().is_some_and(|o| o == c))
        {
            anyhow::bail!(
                "{}: the output would replace one of the inputs",
                opts.output.display()
            );
        }
    }

    let started = Instant::now();
    // Open every source first so that a bad one fails before any work.
    let mut logs = Vec::new();
    let mut total_frames = 0u64;
    for (k, path) in &sources {
        let log = Log::open(path).with_context(|| format!("opening {}", path.display()))?;
        let streams = log
            .depth_streams(&opts.read)
            .with_context(|| format!("{}: finding depth streams", path.display()))?;
        if streams.is_empty() {
            anyhow::bail!(
                "{}: no depth stream (use --depth-topic to name one)",
                path.display()
            );
        }
        total_frames += streams.iter().map(|s| s.frames).sum::<u64>();
        logs.push((*k, log, streams));
    }

    let mut w = LogWriter::create(&opts.output, "ros2")?;
    let fam = ImageFamily::Ros2Cdr;
    let Channels {
        depth: depth_ch,
        collision: coll_ch,
        camera_info: info_ch,
        split: split_ch,
    } = add_channels(&mut w)?;

    let progress = progress.bar(Some(total_frames), "dataset");
    let mut totals = Totals::default();
    let mut summaries = Vec::new();
    // Hashing reads every byte of every source: all logs at once, so a set of many logs is not
    // hashed one file after another. Frames are then parallel within each log, and the logs
    // are written in order so that a rebuild is byte-identical.
    let paths: Vec<PathBuf> = logs
        .iter()
        .map(|(_, log, _)| log.path().to_path_buf())
        .collect();
    let ids: Vec<[u8; 32]> = paths
        .par_iter()
        .map(|p| content_id(p))
        .collect::<crate::Result<_>>()?;
    for (i, (k, log, streams)) in logs.iter().enumerate() {
        let k = *k;
        let path = log.path().to_path_buf();
        let id = ids[i];
        let size_bytes = size_of(&path).map_err(|e| crate::Error::io(&path, e))?;
        let base_ns = streams
            .iter()
            .filter_map(|s| s.first_log_time_ns)
            .min()
            .unwrap_or(0);
        let mut src = SourceSummary {
            path: path.clone(),
            size_bytes,
            sha256: crate::model::data::content_id_hex(&id),
            depth_topics: streams.iter().map(|s| s.topic.clone()).collect(),
            frames_read: 0,
            frames_written: 0,
            first_log_time_ns: None,
            last_log_time_ns: None,
        };
        let mut kept_per_topic: BTreeMap<String, u64> = BTreeMap::new();
        let mut frames = log
            .frames(&opts.read)
            .with_context(|| format!("reading {}", path.display()))?;
        loop {
            let mut batch = Vec::with_capacity(BATCH_FRAMES);
            for item in frames.by_ref() {
                match item.with_context(|| format!("reading {}", path.display()))? {
                    FrameItem::Frame(f) => {
                        src.frames_read += 1;
                        progress.inc(1);
                        let n = kept_per_topic.entry(f.topic.clone()).or_insert(0);
                        let keep = (*n).is_multiple_of(opts.every);
                        *n += 1;
                        if keep {
                            batch.push(f);
                        } else {
                            totals.skipped_by_every += 1;
                        }
                    }
                    FrameItem::Skipped { .. } => {
                        progress.inc(1);
                        totals.skipped_unreadable += 1;
                    }
                }
                if batch.len() == BATCH_FRAMES {
                    break;
                }
            }
            if batch.is_empty() {
                break;
            }
            let processed: Vec<Option<Processed>> = batch
                .into_par_iter()
                .map(|frame| {
                    let (width, height) = resize.unwrap_or((frame.image.width, frame.image.height));
                    let depth = frame.image.resized_nearest(width, height);
                    if depth.valid_fraction() < opts.min_valid {
                        return None;
                    }
                    let cam = frame.intrinsics.scaled_to(width, height);
                    let coll = collision_image(&depth, &cam, &robot, method, limits);
                    let mut depth_hist = Histogram::default();
                    depth_hist.add(&depth.depth_m, f32::INFINITY);
                    let mut collision_hist = Histogram::default();
                    collision_hist.add(&coll.depth_m, limits.max_m);
                    // Stored form: no return as NaN (REP 118), invalid 0.
                    let depth_out = depth
                        .depth_m
                        .iter()
                        .map(|&d| if d == f32::INFINITY { f32::NAN } else { d })
                        .collect();
                    Some(Processed {
                        frame,
                        depth_out,
                        collision: coll.depth_m,
                        cam,
                        width,
                        height,
                        depth_hist,
                        collision_hist,
                    })
                })
                .collect();
            for p in processed {
                let Some(p) = p else {
                    totals.skipped_low_valid += 1;
                    continue;
                };
                let t = p.frame.log_time_ns;
                let offset = t.saturating_sub(base_ns);
                if offset >= ds::SOURCE_GAP_NS {
                    anyhow::bail!(
                        "{}: spans more than {} s of log time; split it",
                        path.display(),
                        ds::SOURCE_GAP_NS / 1_000_000_000
                    );
                }
                let time_ns = k as u64 * ds::SOURCE_GAP_NS + offset;
                let split = split_of(&id, t, opts.test_fraction);
                match split {
                    Split::Train => totals.train += 1,
                    Split::Test => totals.test += 1,
                }
                match (totals.width, totals.height) {
                    (None, _) | (_, None) => {
                        totals.width = Some(p.width);
                        totals.height = Some(p.height);
                    }
                    (Some(w0), Some(h0)) if (w0, h0) != (p.width, p.height) => {
                        totals.mixed_sizes = true
                    }
                    _ => {}
                }
                totals.depth_hist.merge(&p.depth_hist);
                totals.collision_hist.merge(&p.collision_hist);
                src.frames_written += 1;
                src.first_log_time_ns = Some(src.first_log_time_ns.map_or(t, |a| a.min(t)));
                src.last_log_time_ns = Some(src.last_log_time_ns.map_or(t, |a| a.max(t)));

                let header = p.frame.header.clone();
                let image = |metres: &[f32]| RawImage {
                    header: header.clone(),
                    height: p.height,
                    width: p.width,
                    encoding: "32FC1".to_string(),
                    is_bigendian: false,
                    step: p.width * 4,
                    data: crate::depth::encode_32fc1_le(metres),
                };
                // The camera scaled to the frame: its width and height are the frame's.
                let info = CameraInfo::pinhole(&p.cam, header.clone());
                let rec = SplitRecord {
                    split: if split == Split::Test {
                        "test"
                    } else {
                        "train"
                    }
                    .to_string(),
                    source: k,
                    source_topic: p.frame.topic.clone(),
                    source_log_time_ns: t,
                };
                w.write(info_ch, time_ns, time_ns, &encode_camera_info(fam, &info))?;
                w.write(
                    depth_ch,
                    time_ns,
                    time_ns,
                    &encode_image(fam, &image(&p.depth_out)),
                )?;
                w.write(
                    coll_ch,
                    time_ns,
                    time_ns,
                    &encode_image(fam, &image(&p.collision)),
                )?;
                w.write(
                    split_ch,
                    time_ns,
                    time_ns,
                    serde_json::to_string(&rec)?.as_bytes(),
                )?;
            }
        }
        summaries.push((k, src));
    }
    progress.finish_and_clear();

    let written = totals.train + totals.test;
    // A part may hold nothing (more shards than logs): merge still needs it.
    if written == 0 && shard.is_none() {
        anyhow::bail!(
            "no frame left to write (all skipped: {} below --min-valid, {} unreadable)",
            totals.skipped_low_valid,
            totals.skipped_unreadable
        );
    }

    // Metadata: no wall-clock time anywhere, so that a rebuild is byte-identical.
    for (k, s) in &summaries {
        let m = BTreeMap::from([
            ("path".to_string(), s.path.display().to_string()),
            ("size_bytes".to_string(), s.size_bytes.to_string()),
            ("sha256".to_string(), s.sha256.clone()),
            ("depth_topics".to_string(), s.depth_topics.join(",")),
            ("frames_read".to_string(), s.frames_read.to_string()),
            ("frames_written".to_string(), s.frames_written.to_string()),
            (
                "first_log_time_ns".to_string(),
                s.first_log_time_ns
                    .map(|t| t.to_string())
                    .unwrap_or_default(),
            ),
            (
                "last_log_time_ns".to_string(),
                s.last_log_time_ns
                    .map(|t| t.to_string())
                    .unwrap_or_default(),
            ),
            (
                "dataset_time_base_ns".to_string(),
                (*k as u64 * ds::SOURCE_GAP_NS).to_string(),
            ),
        ]);
        w.write_metadata(&format!("{}{k}", ds::META_SOURCE_PREFIX), &m)?;
    }
    w.write_metadata(
        "dce.collision",
        &crate::collision::metadata_record(&robot, method, limits),
    )?;
    // The inputs as given, not the command line: the output's name and --shard are not part of
    // what the dataset is, and a merge of parts must write the same record as one build.
    let inputs: Vec<String> = opts
        .inputs
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    let size_text = totals.size_text();
    w.write_metadata(
        ds::META_DATASET,
        &BTreeMap::from([
            ("dce_version".to_string(), crate::VERSION.to_string()),
            ("inputs".to_string(), serde_json::to_string(&inputs)?),
            ("sources".to_string(), names.len().to_string()),
            ("every".to_string(), opts.every.to_string()),
            ("resize".to_string(), opts.resize_text.clone().unwrap_or_else(|| "none".to_string())),
            ("min_valid".to_string(), opts.min_valid.to_string()),
            ("test_fraction".to_string(), opts.test_fraction.to_string()),
            ("split_rule".to_string(), "sha256(source sha256 bytes, source log time u64 LE)[0..8] BE / 2^64 < test_fraction => test".to_string()),
            ("image_size".to_string(), size_text),
            ("depth_topic".to_string(), ds::DEPTH_TOPIC.to_string()),
            ("collision_topic".to_string(), ds::COLLISION_TOPIC.to_string()),
            ("camera_info_topic".to_string(), ds::CAMERA_INFO_TOPIC.to_string()),
            ("split_topic".to_string(), ds::SPLIT_TOPIC.to_string()),
        ]),
    )?;
    w.write_metadata(ds::META_STATS, &totals.stats_record())?;
    if let Some(shard) = shard {
        w.write_metadata(
            ds::META_PART,
            &BTreeMap::from([
                ("shard".to_string(), shard.to_string()),
                ("sources_total".to_string(), names.len().to_string()),
                (
                    "sources".to_string(),
                    summaries
                        .iter()
                        .map(|(k, _)| k.to_string())
                        .collect::<Vec<_>>()
                        .join(","),
                ),
                ("inputs_sha256".to_string(), inputs_fingerprint(&names)),
            ]),
        )?;
    }
    w.finish()?;

    Ok(Built {
        totals,
        sources: summaries,
        sources_total: names.len(),
        shard,
        seconds: started.elapsed().as_secs_f64(),
    })
}
