//! Datasets to archive: many logs turned into one MCAP of (depth, collision, camera info) frames
//! with their train/test split and their provenance, readable without the people who made it.
//!
//! Layout of a dataset (ROS 2 CDR, zstd chunks, profile `ros2`):
//! - `/dce/depth`: `sensor_msgs/msg/Image` 32FC1 metres (invalid 0, no return NaN);
//! - `/dce/depth/collision`: its collision image (32FC1 metres, 0 where the depth is invalid).
//!   This is the stable collision topic: `<depth topic>/collision` is how `dce train` pairs a
//!   depth frame with its collision image, so the dataset trains as it is;
//! - `/dce/camera_info`: `sensor_msgs/msg/CameraInfo` of the (possibly resized) frame;
//! - `/dce/split`: one JSON message per frame at the same log time, see [`SplitRecord`].
//!
//! Log times: sources overlap in time, so frame times are re-based: source `k`'s frames lie at
//! `k * SOURCE_GAP_NS + (source log time - first log time of the source)`; the original log time
//! is in the split message. Metadata records: [`META_DATASET`], [`META_STATS`], one
//! `dce.dataset.source.<k>` per source, and `dce.collision` (as `dce collide` writes it).

use std::collections::BTreeMap;
use std::path::Path;

pub mod build;
pub mod info;
pub mod merge;

use crate::{Error, Result};

/// Topic of the depth images.
pub const DEPTH_TOPIC: &str = "/dce/depth";
/// Topic of the collision images (`<DEPTH_TOPIC>/collision`).
pub const COLLISION_TOPIC: &str = "/dce/depth/collision";
/// Topic of the camera info.
pub const CAMERA_INFO_TOPIC: &str = "/dce/camera_info";
/// Topic of the per-frame split messages.
pub const SPLIT_TOPIC: &str = "/dce/split";
/// Gap between the time bases of consecutive sources: 10^6 s.
pub const SOURCE_GAP_NS: u64 = 1_000_000_000_000_000;
/// Metadata record: what the dataset is and how it was built.
pub const META_DATASET: &str = "dce.dataset";
/// Metadata record: frame counts and value statistics.
pub const META_STATS: &str = "dce.dataset.stats";
/// Prefix of the per-source metadata records (`dce.dataset.source.0`, ...).
pub const META_SOURCE_PREFIX: &str = "dce.dataset.source.";
/// In a part of a sharded build only (`dce dataset build --shard I/N`): `shard` ("I/N"),
/// `sources_total` (inputs of the whole build), `sources` (the places k of this part's sources,
/// comma-separated) and `inputs_sha256` (of the whole build's relative input names), which
/// `dce dataset merge` checks before combining parts.
pub const META_PART: &str = "dce.dataset.part";

/// JSON schema of the split messages.
pub const SPLIT_SCHEMA: &str = r#"{"type":"object","properties":{"split":{"type":"string","enum":["train","test"]},"source":{"type":"integer","description":"index of the source log (metadata dce.dataset.source.<k>)"},"source_topic":{"type":"string"},"source_log_time_ns":{"type":"integer"}},"required":["split","source","source_log_time_ns"]}"#;

/// The message on [`SPLIT_TOPIC`] for each frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SplitRecord {
    /// `train` or `test`.
    pub split: String,
    /// Index of the source log.
    pub source: usize,
    /// The depth topic in the source log.
    pub source_topic: String,
    /// The frame's log time in the source log.
    pub source_log_time_ns: u64,
}

/// Upper edges of the distance bands of the histograms, in metres: 0-2, 2-5, 5-max, then free.
pub const BAND_EDGES_M: [f32; 2] = [2.0, 5.0];
/// Names of the histogram bins.
pub const BAND_NAMES: [&str; 5] = ["invalid", "0-2m", "2-5m", "5m-max", "free"];

/// Pixel counts by band: invalid, 0-2 m, 2-5 m, 5 m-max range, free (no return / at max range).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Histogram(pub [u64; 5]);

impl Histogram {
    /// Counts `values` (canonical: 0 invalid, +inf or >= `max_m` free).
    pub fn add(&mut self, values: &[f32], max_m: f32) {
        for &v in values {
            let bin = if v.is_nan() || v <= 0.0 {
                0
            } else if v >= max_m {
                4
            } else if v < BAND_EDGES_M[0] {
                1
            } else if v < BAND_EDGES_M[1] {
                2
            } else {
                3
            };
            self.0[bin] += 1;
        }
    }

    /// Adds another histogram.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.0.iter_mut().zip(other.0.iter()) {
            *a += b;
        }
    }

    /// All pixels counted.
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }

    /// The shares of each bin (0 when empty).
    pub fn shares(&self) -> [f64; 5] {
        let t = self.total().max(1) as f64;
        self.0.map(|n| n as f64 / t)
    }

    /// `a,b,c,d,e` for a metadata value.
    pub fn to_text(&self) -> String {
        self.0
            .iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join(",")
    }

    /// Parses [`Histogram::to_text`].
    pub fn parse(text: &str) -> Option<Histogram> {
        let parts: Vec<u64> = text
            .split(',')
            .map(|p| p.trim().parse().ok())
            .collect::<Option<_>>()?;
        let arr: [u64; 5] = parts.try_into().ok()?;
        Some(Histogram(arr))
    }
}

/// Every metadata record of an MCAP file (name -> map; a repeated name keeps the first), read
/// through the summary's metadata index without decoding messages.
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, BTreeMap<String, String>>> {
    use crate::log::{read_indexed_metadata, read_summary, IndexedMetadata};
    let mut f = crate::storage::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.len().map_err(|e| Error::io(path, e))?;
    let summary = read_summary(&mut f, len, path)?
        .map_err(|e| Error::log(path, format!("reading the summary: {e}")))?
        .ok_or_else(|| Error::log(path, "no summary section (not a finished dce dataset)"))?;
    let mut out = BTreeMap::new();
    for index in &summary.metadata_indexes {
        let what = match read_indexed_metadata(&mut f, index, len, path)? {
            IndexedMetadata::Record(m) => {
                out.entry(m.name).or_insert(m.metadata);
                continue;
            }
            IndexedMetadata::BadBounds => {
                format!("metadata index {:?}: bad offset/length", index.name)
            }
            IndexedMetadata::Truncated => format!(
                "metadata {:?} at byte {}: truncated",
                index.name, index.offset
            ),
            IndexedMetadata::NotMetadata => format!(
                "metadata {:?} at byte {}: not a metadata record",
                index.name, index.offset
            ),
        };
        return Err(Error::log(path, what));
    }
    Ok(out)
}

/// Whether `metadata` (from [`read_metadata`]) is that of a dataset built by `dce dataset build`.
pub fn is_dataset(metadata: &BTreeMap<String, BTreeMap<String, String>>) -> bool {
    metadata.contains_key(META_DATASET)
}

/// The stored split of every frame of a dataset: dataset log time -> `true` for test, read from
/// the [`SPLIT_TOPIC`] messages in one pass with bounded memory (a chunk at a time; the map
/// itself holds about 32 bytes per frame). A split message that is not a [`SplitRecord`] is an
/// error naming the file and the log time.
pub fn read_splits(path: &Path) -> Result<std::collections::HashMap<u64, bool>> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use std::io::Read;
    let file = crate::storage::open(path).map_err(|e| Error::io(path, e))?;
    let mut file = std::io::BufReader::new(file);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_validate_chunk_crcs(true),
    );
    let mut split_channels = std::collections::HashSet::new();
    let mut out = std::collections::HashMap::new();
    loop {
        let need = match reader.next_event() {
            None => break,
            Some(Err(e)) => {
                return Err(Error::log(path, format!("reading the split messages: {e}")))
            }
            Some(Ok(LinearReadEvent::ReadRequest(need))) => need,
            Some(Ok(LinearReadEvent::Record { data, opcode })) => {
                let record = mcap::parse_record(opcode, data)
                    .map_err(|e| Error::log(path, format!("reading the split messages: {e}")))?;
                match record {
                    mcap::records::Record::Channel(c) if c.topic == SPLIT_TOPIC => {
                        split_channels.insert(c.id);
                    }
                    mcap::records::Record::Message { header, data }
                        if split_channels.contains(&header.channel_id) =>
                    {
                        let rec: SplitRecord = serde_json::from_slice(&data).map_err(|e| {
                            Error::log(
                                path,
                                format!(
                                    "{SPLIT_TOPIC} at log time {} ns: not a split record: {e}",
                                    header.log_time
                                ),
                            )
                        })?;
                        let test = match rec.split.as_str() {
                            "test" => true,
                            "train" => false,
                            other => {
                                return Err(Error::log(
                                    path,
                                    format!(
                                        "{SPLIT_TOPIC} at log time {} ns: split {other:?}, expected train or test",
                                        header.log_time
                                    ),
                                ))
                            }
                        };
                        out.insert(header.log_time, test);
                    }
                    _ => {}
                }
                continue;
            }
        };
        let n = file
            .read(reader.insert(need))
            .map_err(|e| Error::io(path, e))?;
        reader.notify_read(n);
    }
    if split_channels.is_empty() {
        return Err(Error::log(
            path,
            format!("a dce dataset without a {SPLIT_TOPIC} channel"),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_bands_and_text() {
        let mut h = Histogram::default();
        h.add(
            &[
                0.0,
                1.0,
                1.99,
                2.0,
                4.9,
                5.0,
                9.9,
                10.0,
                f32::INFINITY,
                f32::NAN,
            ],
            10.0,
        );
        assert_eq!(h.0, [2, 2, 2, 2, 2]);
        assert_eq!(Histogram::parse(&h.to_text()), Some(h));
        assert_eq!(Histogram::parse("1,2"), None);
        assert!((h.shares()[0] - 0.2).abs() < 1e-12);
    }
}

/// What a build or a merge counted, for the [`META_STATS`] record.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Totals {
    pub train: u64,
    pub test: u64,
    pub skipped_low_valid: u64,
    pub skipped_unreadable: u64,
    pub skipped_by_every: u64,
    pub depth_hist: Histogram,
    pub collision_hist: Histogram,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub mixed_sizes: bool,
}

impl Totals {
    /// The `image_size` of the dataset record: WIDTHxHEIGHT, "mixed", or "0x0" with no frame.
    pub fn size_text(&self) -> String {
        if self.mixed_sizes {
            "mixed".to_string()
        } else {
            format!("{}x{}", self.width.unwrap_or(0), self.height.unwrap_or(0))
        }
    }

    /// The [`META_STATS`] record.
    pub fn stats_record(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("frames".to_string(), (self.train + self.test).to_string()),
            ("frames_train".to_string(), self.train.to_string()),
            ("frames_test".to_string(), self.test.to_string()),
            (
                "skipped_low_valid".to_string(),
                self.skipped_low_valid.to_string(),
            ),
            (
                "skipped_unreadable".to_string(),
                self.skipped_unreadable.to_string(),
            ),
            (
                "skipped_by_every".to_string(),
                self.skipped_by_every.to_string(),
            ),
            ("bands".to_string(), BAND_NAMES.join(",")),
            ("depth_histogram".to_string(), self.depth_hist.to_text()),
            (
                "collision_histogram".to_string(),
                self.collision_hist.to_text(),
            ),
        ])
    }
}

/// The dataset's four channels, added in this order by both build and merge (so that their ids
/// and schemas, and with them the bytes of the file, are the same).
pub struct Channels {
    pub depth: u16,
    pub collision: u16,
    pub camera_info: u16,
    pub split: u16,
}

pub fn add_channels(w: &mut crate::log::LogWriter) -> Result<Channels> {
    let fam = crate::msg::ImageFamily::Ros2Cdr;
    let depth = w.add_channel(
        DEPTH_TOPIC,
        fam,
        crate::msg::SchemaKind::Image,
        &BTreeMap::new(),
    )?;
    let collision = w.add_channel(
        COLLISION_TOPIC,
        fam,
        crate::msg::SchemaKind::Image,
        &BTreeMap::new(),
    )?;
    let camera_info = w.add_channel(
        CAMERA_INFO_TOPIC,
        fam,
        crate::msg::SchemaKind::CameraInfo,
        &BTreeMap::new(),
    )?;
    let split = w.add_channel_with_schema(
        SPLIT_TOPIC,
        "dce.Split",
        "jsonschema",
        SPLIT_SCHEMA.as_bytes(),
        "json",
        &BTreeMap::new(),
    )?;
    Ok(Channels {
        depth,
        collision,
        camera_info,
        split,
    })
}

/// `key` of the metadata record `record` of `path`, or an error naming all three.
pub fn metadata_field<'a>(
    m: &'a BTreeMap<String, String>,
    key: &str,
    record: &str,
    path: &Path,
) -> Result<&'a str> {
    m.get(key).map(|s| s.as_str()).ok_or_else(|| {
        Error::decode(format!(
            "{}: metadata {record} has no {key:?}",
            path.display()
        ))
    })
}
