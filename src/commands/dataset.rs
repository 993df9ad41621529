//! `dce dataset build LOGS... -o DATASET.mcap --robot-radius R` and `dce dataset info DATASET.mcap`:
//! one archival MCAP of depth, collision and camera info per frame, with its split and provenance
//! (layout in [`crate::dataset`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use rayon::prelude::*;

use super::{Context, Outcome};
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::dataset::{
    self as ds, add_channels, metadata_field as get, Channels, Histogram, SplitRecord, Totals,
};
use crate::log::{DepthFrame, FrameItem, Log, LogWriter, ReadArgs};
use crate::model::data::{content_id, expand_paths_named, split_of, Split};
use crate::model::Preset;
use crate::msg::{encode_camera_info, encode_image, CameraInfo, ImageFamily, RawImage};
use crate::shard::{Shard, ShardSpec};

/// Frames decoded and processed together (bounds memory: a batch of frames at a time).
const BATCH_FRAMES: usize = 32;

#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Build one dataset MCAP (depth, collision image, camera info, split, provenance) from logs.
    Build(BuildArgs),
    /// What a dataset holds: frames per split, sources, parameters, image size, value statistics.
    Info(InfoArgs),
    /// Combine the parts of a sharded build (`dataset build --shard I/N`), given in any order,
    /// into the file a build of all inputs on one machine writes, byte for byte.
    Merge(super::dataset_merge::MergeArgs),
}

#[derive(Debug, clap::Args)]
pub struct BuildArgs {
    /// Logs to read: MCAP files, ROS 1 .bag files, ROS 2 bag folders, or folders of them.
    #[arg(required = true, value_name = "LOGS")]
    pub inputs: Vec<PathBuf>,
    /// The dataset MCAP to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "DATASET.mcap")]
    pub output: PathBuf,
    /// Half the edge of the robot's axis-aligned cube, in metres (the paper uses 0.2).
    #[arg(long = "robot-radius", value_name = "M")]
    pub robot_radius_m: f32,
    /// exact or paper (see `dce collide --help`).
    #[arg(long, default_value = "exact", value_name = "METHOD")]
    pub method: crate::cli::MethodArg,
    /// Keep every Nth depth frame of each stream (1: all).
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub every: u64,
    /// Resize every frame (nearest neighbour) to paper (480x270), small (240x135) or WIDTHxHEIGHT.
    #[arg(long, value_name = "SIZE")]
    pub resize: Option<String>,
    /// Skip frames whose share of valid pixels is below this.
    #[arg(long = "min-valid", default_value_t = 0.1, value_name = "F")]
    pub min_valid: f64,
    /// Share of frames in the test split (by a hash of the source's SHA-256 and the frame's log time).
    #[arg(long = "test-fraction", default_value_t = 0.15, value_name = "F")]
    pub test_fraction: f64,
    /// Build only part I of N of the inputs (`I/N`), or the part a job array's task is given
    /// (`auto`: Slurm, AWS Batch, GCP Batch, Cloud Run; `auto/N` on Kubernetes Indexed Jobs).
    /// Parts combine with `dce dataset merge` into the file a build of all inputs writes.
    #[arg(long, value_name = "I/N|auto")]
    pub shard: Option<ShardSpec>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub read: ReadArgs,
}

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// The dataset MCAP.
    pub dataset: PathBuf,
    /// Print as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: &DatasetCommand, ctx: &Context) -> anyhow::Result<Outcome> {
    match cmd {
        DatasetCommand::Build(a) => build(a, ctx),
        DatasetCommand::Info(a) => info(a, ctx),
        DatasetCommand::Merge(a) => super::dataset_merge::run(a, ctx),
    }
}

/// What one source contributed.
#[derive(Debug, Clone, serde::Serialize)]
struct SourceSummary {
    path: PathBuf,
    size_bytes: u64,
    sha256: String,
    depth_topics: Vec<String>,
    frames_read: u64,
    frames_written: u64,
    first_log_time_ns: Option<u64>,
    last_log_time_ns: Option<u64>,
}

/// Ties the parts of a sharded build to one set of inputs: SHA-256 of their relative names,
/// one per line, in build order.
pub(super) fn inputs_fingerprint(names: &[String]) -> String {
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

fn build(args: &BuildArgs, ctx: &Context) -> anyhow::Result<Outcome> {
    let robot = RobotShape::cube(args.robot_radius_m)
        .map_err(|e| anyhow::anyhow!("--robot-radius: {e}"))?;
    let method = CollisionMethod::from(args.method);
    if args.every == 0 {
        anyhow::bail!("--every 0: need N >= 1");
    }
    if !(0.0..1.0).contains(&args.test_fraction) {
        anyhow::bail!("--test-fraction {}: need 0 <= f < 1", args.test_fraction);
    }
    if !(0.0..=1.0).contains(&args.min_valid) {
        anyhow::bail!("--min-valid {}: need 0 <= f <= 1", args.min_valid);
    }
    let resize = match &args.resize {
        Some(s) => {
            let (w, h) = Preset::parse(s)
                .map_err(|e| anyhow::anyhow!("--resize: {e}"))?
                .size();
            if w == 0 || h == 0 {
                anyhow::bail!("--resize {s}: width and height must be positive");
            }
            Some((w, h))
        }
        None => None,
    };
    let opts = args.read.to_options(ctx)?;
    let limits = opts.limits;
    let named = expand_paths_named(&args.inputs)?;
    let names: Vec<String> = named.iter().map(|(_, n)| n.clone()).collect();
    let shard: Option<Shard> = args.shard.map(|s| s.resolve()).transpose()?;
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
        if *s == args.output
            || s.canonicalize()
                .ok()
                .is_some_and(|c| args.output.canonicalize().ok().is_some_and(|o| o == c))
        {
            anyhow::bail!(
                "{}: the output would replace one of the inputs",
                args.output.display()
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
            .depth_streams(&opts)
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

    let mut w = LogWriter::create(&args.output, "ros2")?;
    let fam = ImageFamily::Ros2Cdr;
    let Channels {
        depth: depth_ch,
        collision: coll_ch,
        camera_info: info_ch,
        split: split_ch,
    } = add_channels(&mut w)?;

    let progress = ctx.progress(Some(total_frames), "dataset");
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
            .frames(&opts)
            .with_context(|| format!("reading {}", path.display()))?;
        loop {
            let mut batch = Vec::with_capacity(BATCH_FRAMES);
            for item in frames.by_ref() {
                match item.with_context(|| format!("reading {}", path.display()))? {
                    FrameItem::Frame(f) => {
                        src.frames_read += 1;
                        progress.inc(1);
                        let n = kept_per_topic.entry(f.topic.clone()).or_insert(0);
                        let keep = (*n).is_multiple_of(args.every);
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
                    if depth.valid_fraction() < args.min_valid {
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
                let split = split_of(&id, t, args.test_fraction);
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
                let c = &p.cam;
                let info = CameraInfo {
                    header: header.clone(),
                    height: p.height,
                    width: p.width,
                    distortion_model: "plumb_bob".to_string(),
                    d: vec![0.0; 5],
                    k: [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
                    r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    p: [
                        c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
                    ],
                    binning_x: 0,
                    binning_y: 0,
                };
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
    let inputs: Vec<String> = args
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
            ("every".to_string(), args.every.to_string()),
            ("resize".to_string(), args.resize.clone().unwrap_or_else(|| "none".to_string())),
            ("min_valid".to_string(), args.min_valid.to_string()),
            ("test_fraction".to_string(), args.test_fraction.to_string()),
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

    let seconds = started.elapsed().as_secs_f64();
    ctx.say(format!(
        "{}{} -> {}: {} frames ({} train, {} test) from {} sources in {:.2} s; skipped {} below --min-valid, {} unreadable, {} by --every",
        args.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "),
        shard.map(|s| format!(" (shard {s}: {} of {} sources)", summaries.len(), names.len())).unwrap_or_default(),
        args.output.display(),
        written,
        totals.train,
        totals.test,
        summaries.len(),
        seconds,
        totals.skipped_low_valid,
        totals.skipped_unreadable,
        totals.skipped_by_every
    ));
    if args.json {
        let out = serde_json::json!({
            "output": args.output, "shard": shard.map(|s| s.to_string()), "frames": written, "train": totals.train, "test": totals.test,
            "sources": summaries.iter().map(|(_, s)| s).collect::<Vec<_>>(), "skipped_low_valid": totals.skipped_low_valid,
            "skipped_unreadable": totals.skipped_unreadable, "skipped_by_every": totals.skipped_by_every,
            "seconds": seconds,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(if totals.skipped_unreadable > 0 {
        Outcome::LostData
    } else {
        Outcome::Success
    })
}

fn info(args: &InfoArgs, ctx: &Context) -> anyhow::Result<Outcome> {
    let path = &args.dataset;
    let meta = ds::read_metadata(path)?;
    let dataset = meta.get(ds::META_DATASET).ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no {} metadata record: not a dce dataset",
            path.display(),
            ds::META_DATASET
        )
    })?;
    let stats = meta.get(ds::META_STATS).ok_or_else(|| {
        anyhow::anyhow!("{}: no {} metadata record", path.display(), ds::META_STATS)
    })?;
    let collision = meta.get("dce.collision").cloned().unwrap_or_default();
    let hist = |key: &str| -> anyhow::Result<Histogram> {
        let text = get(stats, key, ds::META_STATS, path)?;
        Histogram::parse(text).ok_or_else(|| {
            anyhow::anyhow!(
                "{}: {} {key} {text:?}: expected 5 counts",
                path.display(),
                ds::META_STATS
            )
        })
    };
    let depth_hist = hist("depth_histogram")?;
    let collision_hist = hist("collision_histogram")?;
    let sources: Vec<&BTreeMap<String, String>> = meta
        .iter()
        .filter(|(k, _)| k.starts_with(ds::META_SOURCE_PREFIX))
        .map(|(_, v)| v)
        .collect();
    let num = |key: &str| -> anyhow::Result<u64> {
        let t = get(stats, key, ds::META_STATS, path)?;
        t.parse().map_err(|_| {
            anyhow::anyhow!(
                "{}: {} {key} {t:?}: not a count",
                path.display(),
                ds::META_STATS
            )
        })
    };
    let bands = |h: &Histogram| -> serde_json::Value {
        let shares = h.shares();
        serde_json::Value::Object(
            ds::BAND_NAMES
                .iter()
                .zip(h.0.iter())
                .zip(shares.iter())
                .map(|((n, c), s)| (n.to_string(), serde_json::json!({"pixels": c, "share": s})))
                .collect(),
        )
    };
    let valid_share = {
        let t = depth_hist.total().max(1) as f64;
        (depth_hist.0[1] + depth_hist.0[2] + depth_hist.0[3]) as f64 / t
    };
    let out = serde_json::json!({
        "dataset": path,
        "frames": num("frames")?,
        "frames_train": num("frames_train")?,
        "frames_test": num("frames_test")?,
        "image_size": get(dataset, "image_size", ds::META_DATASET, path)?,
        "valid_share": valid_share,
        "depth_bands": bands(&depth_hist),
        "collision_bands": bands(&collision_hist),
        "build": dataset,
        "collision": collision,
        "sources": sources,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(Outcome::Success);
    }
    let mut lines = vec![
        format!(
            "{}: dce dataset (dce {})",
            path.display(),
            dataset
                .get("dce_version")
                .map(|s| s.as_str())
                .unwrap_or("?")
        ),
        format!(
            "frames: {} ({} train, {} test), image size {}",
            num("frames")?,
            num("frames_train")?,
            num("frames_test")?,
            out["image_size"].as_str().unwrap_or("?")
        ),
        format!(
            "collision: robot radius {} m, method {}, range {}-{} m",
            collision
                .get("robot_radius_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
            collision.get("method").map(|s| s.as_str()).unwrap_or("?"),
            collision
                .get("min_range_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
            collision
                .get("max_range_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
        ),
        format!(
            "options: every {}, resize {}, min-valid {}, test fraction {}",
            dataset.get("every").map(|s| s.as_str()).unwrap_or("?"),
            dataset.get("resize").map(|s| s.as_str()).unwrap_or("?"),
            dataset.get("min_valid").map(|s| s.as_str()).unwrap_or("?"),
            dataset
                .get("test_fraction")
                .map(|s| s.as_str())
                .unwrap_or("?"),
        ),
        format!("valid share: {:.1} %", valid_share * 100.0),
    ];
    for (name, h) in [("depth", &depth_hist), ("collision", &collision_hist)] {
        let s = h.shares();
        lines.push(format!(
            "{name} bands: {}",
            ds::BAND_NAMES
                .iter()
                .zip(s.iter())
                .map(|(n, v)| format!("{n} {:.1} %", v * 100.0))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    lines.push(format!("sources ({}):", sources.len()));
    for s in &sources {
        lines.push(format!(
            "  {} ({} bytes, sha256 {}): {} frames written of {} read, topics {}",
            s.get("path").map(|s| s.as_str()).unwrap_or("?"),
            s.get("size_bytes").map(|s| s.as_str()).unwrap_or("?"),
            s.get("sha256").map(|s| s.as_str()).unwrap_or("?"),
            s.get("frames_written").map(|s| s.as_str()).unwrap_or("?"),
            s.get("frames_read").map(|s| s.as_str()).unwrap_or("?"),
            s.get("depth_topics").map(|s| s.as_str()).unwrap_or("?"),
        ));
    }
    let _ = ctx;
    println!("{}", lines.join("\n"));
    Ok(Outcome::Success)
}
