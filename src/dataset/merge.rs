//! Merging the parts of a sharded build (the library behind `dce dataset merge`; parts from
//! `dce dataset build --shard I/N`, one per task of a job array) into the file that
//! `dce dataset build` of all the inputs on one machine writes, byte for byte.
//!
//! A part holds exactly the records the whole build writes for its sources (their dataset
//! times come from each source's place k in the whole set of inputs), plus a
//! [`ds::META_PART`] record. Merging replays those records in the whole build's order (source by
//! source, each part read front to back, one chunk in memory at a time) through the same writer,
//! then writes the metadata the whole build writes: the sources' records as they are, the shared
//! collision and dataset records, and the stats summed over the parts.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::dataset::{self as ds, Histogram};
use crate::dataset::{add_channels, metadata_field as field, Channels, Totals};
use crate::log::LogWriter;
use crate::progress::Progress;
use crate::source::reader::McapReader;
use crate::source::records::Rec;

/// What a merge wrote.
#[derive(Debug, Clone)]
pub struct Merged {
    /// The parts, in the order given.
    pub parts: Vec<MergedPart>,
    /// Summed over the parts.
    pub totals: Totals,
    pub sources_total: usize,
    pub seconds: f64,
}

impl Merged {
    /// Frames written (train and test).
    pub fn written(&self) -> u64 {
        self.totals.train + self.totals.test
    }
}

/// One part of a merge.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MergedPart {
    pub path: PathBuf,
    /// `I/N`.
    pub shard: String,
    /// Sources in this part.
    pub sources: usize,
    pub frames: u64,
}

/// One part as its metadata describes it.
struct Part {
    path: PathBuf,
    index: u32,
    count: u32,
    sources_total: usize,
    sources: Vec<usize>,
    inputs_sha256: String,
    meta: BTreeMap<String, BTreeMap<String, String>>,
    totals: Totals,
    image_size: String,
}

fn count(
    m: &BTreeMap<String, String>,
    key: &str,
    record: &str,
    path: &Path,
) -> anyhow::Result<u64> {
    let t = field(m, key, record, path)?;
    t.parse().map_err(|_| {
        anyhow::anyhow!(
            "{}: metadata {record} {key} {t:?}: not a count",
            path.display()
        )
    })
}

impl Part {
    fn read(path: &Path) -> anyhow::Result<Part> {
        let meta = ds::read_metadata(path)?;
        let Some(part) = meta.get(ds::META_PART) else {
            anyhow::bail!(
                "{}: not a part of a sharded build (no {} metadata record; build parts with `dce dataset build --shard I/N`)",
                path.display(),
                ds::META_PART
            );
        };
        let shard_text = field(part, "shard", ds::META_PART, path)?;
        let shard: crate::shard::ShardSpec = shard_text
            .parse()
            .map_err(|e| anyhow::anyhow!("{}: {} shard: {e}", path.display(), ds::META_PART))?;
        let crate::shard::ShardSpec::Fixed(shard) = shard else {
            anyhow::bail!(
                "{}: {} shard {shard_text:?}: not I/N",
                path.display(),
                ds::META_PART
            );
        };
        let sources_total = count(part, "sources_total", ds::META_PART, path)? as usize;
        let sources_text = field(part, "sources", ds::META_PART, path)?;
        let sources = sources_text
            .split(',')
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<usize>().ok().filter(|&k| k < sources_total))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: {} sources {sources_text:?}: not places below {sources_total}",
                    path.display(),
                    ds::META_PART
                )
            })?;
        let stats = meta.get(ds::META_STATS).ok_or_else(|| {
            anyhow::anyhow!("{}: no {} metadata record", path.display(), ds::META_STATS)
        })?;
        let hist = |key: &str| -> anyhow::Result<Histogram> {
            let text = field(stats, key, ds::META_STATS, path)?;
            Histogram::parse(text).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: {} {key} {text:?}: expected 5 counts",
                    path.display(),
                    ds::META_STATS
                )
            })
        };
        let dataset = meta.get(ds::META_DATASET).ok_or_else(|| {
            anyhow::anyhow!(
                "{}: no {} metadata record",
                path.display(),
                ds::META_DATASET
            )
        })?;
        let image_size = field(dataset, "image_size", ds::META_DATASET, path)?.to_string();
        let totals = Totals {
            train: count(stats, "frames_train", ds::META_STATS, path)?,
            test: count(stats, "frames_test", ds::META_STATS, path)?,
            skipped_low_valid: count(stats, "skipped_low_valid", ds::META_STATS, path)?,
            skipped_unreadable: count(stats, "skipped_unreadable", ds::META_STATS, path)?,
            skipped_by_every: count(stats, "skipped_by_every", ds::META_STATS, path)?,
            depth_hist: hist("depth_histogram")?,
            collision_hist: hist("collision_histogram")?,
            ..Totals::default()
        };
        Ok(Part {
            path: path.to_path_buf(),
            index: shard.index,
            count: shard.count,
            sources_total,
            sources,
            inputs_sha256: field(part, "inputs_sha256", ds::META_PART, path)?.to_string(),
            totals,
            image_size,
            meta: meta.clone(),
        })
    }

    /// The records every part of one build shares: the collision record, and the dataset
    /// record but for its image size (a property of the frames each part got).
    fn options(&self) -> (Option<&BTreeMap<String, String>>, BTreeMap<String, String>) {
        let mut dataset = self.meta.get(ds::META_DATASET).cloned().unwrap_or_default();
        dataset.remove("image_size");
        (self.meta.get("dce.collision"), dataset)
    }
}

/// Checks that the parts are every shard of one build, each once.
fn check_parts(parts: &[Part]) -> anyhow::Result<()> {
    let first = &parts[0];
    let name = |p: &Part| p.path.display().to_string();
    for p in &parts[1..] {
        if p.count != first.count {
            anyhow::bail!(
                "{} is a shard of {} but {} a shard of {}: parts of different builds",
                name(first),
                first.count,
                name(p),
                p.count
            );
        }
        if p.inputs_sha256 != first.inputs_sha256 || p.sources_total != first.sources_total {
            anyhow::bail!(
                "{} and {} were built from different inputs ({} and {} sources, inputs sha256 {} and {})",
                name(first),
                name(p),
                first.sources_total,
                p.sources_total,
                first.inputs_sha256,
                p.inputs_sha256
            );
        }
        if p.options() != first.options() {
            let (c0, d0) = first.options();
            let (c1, d1) = p.options();
            let differ: Vec<String> = d0
                .iter()
                .filter(|(k, v)| d1.get(*k) != Some(v))
                .map(|(k, v)| {
                    format!(
                        "{k} {v:?} vs {:?}",
                        d1.get(k).map(|s| s.as_str()).unwrap_or("none")
                    )
                })
                .chain(
                    (c0 != c1)
                        .then(|| "the collision options (robot radius, method, range)".to_string()),
                )
                .collect();
            anyhow::bail!(
                "{} and {} were built with different options: {}",
                name(first),
                name(p),
                if differ.is_empty() {
                    "their dataset records differ".to_string()
                } else {
                    differ.join(", ")
                }
            );
        }
    }
    let mut by_index: BTreeMap<u32, Vec<&Part>> = BTreeMap::new();
    for p in parts {
        by_index.entry(p.index).or_default().push(p);
    }
    if let Some((i, dup)) = by_index.iter().find(|(_, v)| v.len() > 1) {
        anyhow::bail!(
            "shard {i}/{} given twice: {}",
            first.count,
            dup.iter()
                .map(|p| name(p))
                .collect::<Vec<_>>()
                .join(" and ")
        );
    }
    let missing: Vec<String> = (0..first.count)
        .filter(|i| !by_index.contains_key(i))
        .map(|i| format!("{i}/{}", first.count))
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "missing shard{} {} of the build of {} (given: {})",
            if missing.len() > 1 { "s" } else { "" },
            missing.join(", "),
            first.inputs_sha256,
            parts.iter().map(name).collect::<Vec<_>>().join(", ")
        );
    }
    let mut owner = vec![None::<&Part>; first.sources_total];
    for p in parts {
        for &k in &p.sources {
            if let Some(o) = owner[k] {
                anyhow::bail!("source {k} is in both {} and {}", name(o), name(p));
            }
            owner[k] = Some(p);
        }
    }
    Ok(())
}

/// A part read front to back: its messages, by topic, one chunk in memory at a time.
/// A message of a part: (channel, log time, publish time, data).
type PartMessage = (u16, u64, u64, Vec<u8>);

struct PartMessages {
    path: PathBuf,
    reader: McapReader,
    topics: BTreeMap<u16, String>,
    pending: VecDeque<PartMessage>,
    done: bool,
}

impl PartMessages {
    fn open(path: &Path) -> anyhow::Result<PartMessages> {
        Ok(PartMessages {
            path: path.to_path_buf(),
            reader: McapReader::new(path, false, false)?,
            topics: BTreeMap::new(),
            pending: VecDeque::new(),
            done: false,
        })
    }

    /// The next message (topic, log time, publish time, data) without taking it.
    fn peek(&mut self) -> anyhow::Result<Option<&PartMessage>> {
        while self.pending.is_empty() && !self.done {
            match self.reader.next_group() {
                None => self.done = true,
                Some(group) => {
                    for rec in group?.records {
                        match rec {
                            Rec::Channel { id, topic, .. } => {
                                self.topics.insert(id, topic);
                            }
                            Rec::Message {
                                channel_id,
                                log_time,
                                publish_time,
                                data,
                                ..
                            } => self
                                .pending
                                .push_back((channel_id, log_time, publish_time, data)),
                            _ => {}
                        }
                    }
                }
            }
        }
        Ok(self.pending.front())
    }

    fn topic(&self, channel: u16) -> anyhow::Result<&str> {
        self.topics
            .get(&channel)
            .map(|s| s.as_str())
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: a message on channel {channel}, which has no channel record",
                    self.path.display()
                )
            })
    }
}

/// Merges the parts at `paths` into `output`; `progress` counts the frames written.
pub fn merge(paths: &[PathBuf], output: &Path, progress: &dyn Progress) -> anyhow::Result<Merged> {
    let started = Instant::now();
    for p in paths {
        // URLs do not canonicalize: the same name is the same object.
        if p == output
            || p.canonicalize()
                .ok()
                .is_some_and(|c| output.canonicalize().ok().is_some_and(|o| o == c))
        {
            anyhow::bail!(
                "{}: the output would replace one of the parts",
                output.display()
            );
        }
    }
    let parts = paths
        .iter()
        .map(|p| Part::read(p))
        .collect::<anyhow::Result<Vec<Part>>>()?;
    check_parts(&parts)?;
    let sources_total = parts[0].sources_total;
    let mut owner = vec![0usize; sources_total];
    for (i, p) in parts.iter().enumerate() {
        for &k in &p.sources {
            owner[k] = i;
        }
    }

    let mut totals = Totals::default();
    let mut sizes: Vec<&str> = Vec::new();
    for p in &parts {
        let t = &p.totals;
        totals.train += t.train;
        totals.test += t.test;
        totals.skipped_low_valid += t.skipped_low_valid;
        totals.skipped_unreadable += t.skipped_unreadable;
        totals.skipped_by_every += t.skipped_by_every;
        totals.depth_hist.merge(&t.depth_hist);
        totals.collision_hist.merge(&t.collision_hist);
        if t.train + t.test > 0 && !sizes.contains(&p.image_size.as_str()) {
            sizes.push(&p.image_size);
        }
    }
    let written = totals.train + totals.test;
    if written == 0 {
        anyhow::bail!(
            "no frame in any part (all skipped: {} below --min-valid, {} unreadable)",
            totals.skipped_low_valid,
            totals.skipped_unreadable
        );
    }
    let image_size = match sizes.as_slice() {
        [one] => one.to_string(),
        _ => "mixed".to_string(),
    };

    let mut w = LogWriter::create(output, "ros2")?;
    let Channels {
        depth,
        collision,
        camera_info,
        split,
    } = add_channels(&mut w)?;
    let out_channel = |topic: &str| match topic {
        ds::DEPTH_TOPIC => Some(depth),
        ds::COLLISION_TOPIC => Some(collision),
        ds::CAMERA_INFO_TOPIC => Some(camera_info),
        ds::SPLIT_TOPIC => Some(split),
        _ => None,
    };
    let mut readers = parts
        .iter()
        .map(|p| PartMessages::open(&p.path))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let progress = progress.bar(Some(written), "merge");
    for k in 0..sources_total {
        let r = &mut readers[owner[k]];
        loop {
            let Some(&(channel, log_time, _, _)) = r.peek()? else {
                break;
            };
            let source = (log_time / ds::SOURCE_GAP_NS) as usize;
            if source != k {
                if source < k || !parts[owner[k]].sources.contains(&source) {
                    anyhow::bail!(
                        "{}: a message at dataset time {log_time} ns belongs to source {source}, which is not this part's next",
                        r.path.display()
                    );
                }
                break;
            }
            let topic = r.topic(channel)?.to_string();
            let Some(out) = out_channel(&topic) else {
                anyhow::bail!(
                    "{}: a message on {topic:?}, not a dataset topic",
                    r.path.display()
                );
            };
            let (_, log_time, publish_time, data) = r.pending.pop_front().expect("peeked");
            w.write(out, log_time, publish_time, &data)?;
            if out == split {
                progress.inc(1);
            }
        }
    }
    for r in &mut readers {
        if let Some(&(_, t, _, _)) = r.peek()? {
            anyhow::bail!(
                "{}: a message at dataset time {t} ns outside the part's sources",
                r.path.display()
            );
        }
    }
    progress.finish_and_clear();

    for k in 0..sources_total {
        let name = format!("{}{k}", ds::META_SOURCE_PREFIX);
        let record = parts[owner[k]].meta.get(&name).ok_or_else(|| {
            anyhow::anyhow!(
                "{}: no {name} metadata record",
                parts[owner[k]].path.display()
            )
        })?;
        w.write_metadata(&name, record)?;
    }
    let first = &parts[0];
    if let Some(c) = first.meta.get("dce.collision") {
        w.write_metadata("dce.collision", c)?;
    }
    let mut dataset = first
        .meta
        .get(ds::META_DATASET)
        .cloned()
        .unwrap_or_default();
    dataset.insert("image_size".to_string(), image_size);
    w.write_metadata(ds::META_DATASET, &dataset)?;
    w.write_metadata(ds::META_STATS, &totals.stats_record())?;
    w.finish()?;

    Ok(Merged {
        parts: parts
            .iter()
            .map(|p| MergedPart {
                path: p.path.clone(),
                shard: format!("{}/{}", p.index, p.count),
                sources: p.sources.len(),
                frames: p.totals.train + p.totals.test,
            })
            .collect(),
        totals,
        sources_total,
        seconds: started.elapsed().as_secs_f64(),
    })
}
