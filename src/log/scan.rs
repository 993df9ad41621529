//! One pass over a log that indexes what discovery, frame reading and chunk-level access need:
//! channels and schemas, per-channel message counts and time ranges, the first decodable image
//! of every image channel, every camera info's intrinsics (as runs of equal values over log
//! time), and the chunks (or pseudo-chunks) with their per-channel message counts.
//!
//! Memory is one chunk plus a few bytes per chunk and per change of camera intrinsics.

use std::collections::BTreeMap;

use crate::camera::Intrinsics;
use crate::msg::{self, ImageChannel, ImageFamily};
use crate::source::reader::{Group, GroupKind, RecordStream, MESSAGES_PER_PSEUDO_CHUNK};
use crate::source::records::Rec;
use crate::{Error, Result};

/// A schema record.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SchemaRec {
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// A channel record, with its schema's name and encoding resolved.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ChannelInfo {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// Messages of one channel.
#[derive(Debug, Clone, Default)]
pub(crate) struct ChannelStats {
    pub messages: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
}

/// Size and encoding of the first decodable image of a channel.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ImageMeta {
    pub width: u32,
    pub height: u32,
    /// The pixel encoding (of the decoded pixels, for a compressed image).
    pub encoding: String,
    /// The header's frame id, for pairing with camera info by frame.
    pub frame_id: String,
    /// The `format` of a compressed image (e.g. `"16UC1; compressedDepth png"`); `None` for raw.
    pub compression: Option<String>,
}

/// Consecutive camera info messages with the same intrinsics (width/height as the camera info
/// says; 0 when it does not say).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Run {
    pub first_ns: u64,
    pub last_ns: u64,
    pub intrinsics: Intrinsics,
}

/// The camera info messages of one topic.
#[derive(Debug, Clone, Default)]
pub(crate) struct CameraTrack {
    pub runs: Vec<Run>,
    pub messages: u64,
    pub unusable: u64,
    pub first_problem: Option<String>,
    /// The frame id of the first usable message, for pairing by frame.
    pub frame_id: Option<String>,
}

impl CameraTrack {
    /// The intrinsics of the camera info nearest to `t_ns` in log time (the earlier on a tie).
    pub fn nearest(&self, t_ns: u64) -> Option<&Intrinsics> {
        let i = self.runs.partition_point(|r| r.first_ns <= t_ns);
        let before = i.checked_sub(1).map(|j| &self.runs[j]);
        let after = self.runs.get(i);
        match (before, after) {
            (Some(b), _) if b.last_ns >= t_ns => Some(&b.intrinsics),
            (Some(b), Some(a)) => {
                if t_ns - b.last_ns <= a.first_ns - t_ns {
                    Some(&b.intrinsics)
                } else {
                    Some(&a.intrinsics)
                }
            }
            (Some(b), None) => Some(&b.intrinsics),
            (None, Some(a)) => Some(&a.intrinsics),
            (None, None) => None,
        }
    }
}

/// Where a chunk-level unit of the log lies.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum SegmentLoc {
    /// An MCAP chunk record at this byte offset, the `index`-th chunk of the file.
    Chunk { offset: u64, index: usize },
    /// `count` messages outside chunks, the first at this byte offset.
    McapMessages { offset: u64, count: u32 },
    /// `count` messages of a bag, after the first `skip`.
    SourceMessages { skip: u64, count: u32 },
}

/// A chunk or pseudo-chunk with its message count per channel.
#[derive(Debug, Clone)]
pub(crate) struct Segment {
    pub loc: SegmentLoc,
    pub counts: Vec<(u16, u32)>,
}

/// What one pass over a log found.
#[derive(Debug, Clone, Default)]
pub(crate) struct Scan {
    pub profile: String,
    pub library: String,
    pub schemas: BTreeMap<u16, SchemaRec>,
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Channel ids in the order their records appear.
    pub channel_order: Vec<u16>,
    pub stats: BTreeMap<u16, ChannelStats>,
    /// For image channels: the first decodable image, or why none decoded.
    pub image_meta: BTreeMap<u16, std::result::Result<ImageMeta, String>>,
    /// Camera info tracks by topic.
    pub camera: BTreeMap<String, CameraTrack>,
    pub segments: Vec<Segment>,
    /// What `--recover` went past.
    pub lost: Vec<String>,
    pub max_schema_id: u16,
    pub max_channel_id: u16,
}

impl Scan {
    /// What an image channel carries, when its schema is an image (raw or compressed) dce reads.
    pub fn image_channel(&self, channel: &ChannelInfo) -> Option<ImageChannel> {
        let schema = self.schemas.get(&channel.schema_id)?;
        msg::image_channel(&schema.name, &channel.message_encoding)
    }

    /// The schema name of a channel ("" when it has none).
    pub fn schema_name(&self, channel: &ChannelInfo) -> &str {
        self.schemas
            .get(&channel.schema_id)
            .map(|s| s.name.as_str())
            .unwrap_or("")
    }

    /// Message ordinals by topic before each segment: `prefix[k]` messages of `topic` come
    /// before segment `k`.
    pub fn topic_prefix(&self, topic: &str) -> Vec<u64> {
        let ids: Vec<u16> = self
            .channels
            .values()
            .filter(|c| c.topic == topic)
            .map(|c| c.id)
            .collect();
        let mut out = Vec::with_capacity(self.segments.len() + 1);
        let mut total = 0u64;
        out.push(0);
        for s in &self.segments {
            total += s
                .counts
                .iter()
                .filter(|(c, _)| ids.contains(c))
                .map(|(_, n)| *n as u64)
                .sum::<u64>();
            out.push(total);
        }
        out
    }
}

/// Image messages tried per channel to find its size and encoding.
const IMAGE_PEEK_TRIES: u32 = 4;

struct Builder {
    scan: Scan,
    is_source: bool,
    open_run: bool,
    peek_tries: BTreeMap<u16, u32>,
    unknown_channel_messages: BTreeMap<u16, u64>,
    image_channel: BTreeMap<u16, Option<ImageChannel>>,
    camera_family: BTreeMap<u16, Option<ImageFamily>>,
}

/// Reads the whole stream and indexes it.
pub(crate) fn build(
    path: &std::path::Path,
    mut stream: RecordStream,
    is_source: bool,
    recover: bool,
) -> Result<Scan> {
    let mut b = Builder {
        scan: Scan::default(),
        is_source,
        open_run: false,
        peek_tries: BTreeMap::new(),
        unknown_channel_messages: BTreeMap::new(),
        image_channel: BTreeMap::new(),
        camera_family: BTreeMap::new(),
    };
    while let Some(group) = stream.next_group() {
        let group = group?;
        b.group(path, group, recover)?;
        if super::interrupt::requested() {
            return Err(Error::Interrupted);
        }
    }
    let mut scan = b.scan;
    scan.lost.extend(stream.take_lost());
    for (ch, n) in b.unknown_channel_messages {
        scan.lost.push(format!(
            "{n} messages on channel id {ch}, which no channel record defines"
        ));
    }
    for track in scan.camera.values_mut() {
        track.runs.sort_by_key(|r| r.first_ns);
    }
    Ok(scan)
}

impl Builder {
    fn group(&mut self, path: &std::path::Path, group: Group, recover: bool) -> Result<()> {
        match &group.kind {
            GroupKind::Chunk { offset, index, .. } => {
                self.scan.segments.push(Segment {
                    loc: SegmentLoc::Chunk {
                        offset: *offset,
                        index: *index,
                    },
                    counts: Vec::new(),
                });
                self.open_run = false;
            }
            GroupKind::TopLevel { offset } => {
                if group
                    .records
                    .iter()
                    .any(|r| matches!(r, Rec::Message { .. }))
                {
                    let full = match self.scan.segments.last() {
                        Some(Segment {
                            loc: SegmentLoc::McapMessages { count, .. },
                            ..
                        })
                        | Some(Segment {
                            loc: SegmentLoc::SourceMessages { count, .. },
                            ..
                        }) => *count >= MESSAGES_PER_PSEUDO_CHUNK,
                        _ => true,
                    };
                    if !self.open_run || full {
                        let loc = if self.is_source {
                            SegmentLoc::SourceMessages {
                                skip: *offset,
                                count: 0,
                            }
                        } else {
                            SegmentLoc::McapMessages {
                                offset: *offset,
                                count: 0,
                            }
                        };
                        self.scan.segments.push(Segment {
                            loc,
                            counts: Vec::new(),
                        });
                        self.open_run = true;
                    }
                    if let Some(Segment {
                        loc:
                            SegmentLoc::McapMessages { count, .. }
                            | SegmentLoc::SourceMessages { count, .. },
                        ..
                    }) = self.scan.segments.last_mut()
                    {
                        *count += 1;
                    }
                }
            }
        }
        for rec in group.records {
            self.record(path, rec, recover)?;
        }
        Ok(())
    }

    fn record(&mut self, path: &std::path::Path, rec: Rec, recover: bool) -> Result<()> {
        let scan = &mut self.scan;
        match rec {
            Rec::Header { profile, library } => {
                scan.profile = profile;
                scan.library = library;
            }
            Rec::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                let s = SchemaRec {
                    name,
                    encoding,
                    data,
                };
                match scan.schemas.get(&id) {
                    Some(old) if *old != s => {
                        let what = format!(
                            "schema id {id} is defined twice with different content ({:?} and {:?})",
                            old.name, s.name
                        );
                        if !recover {
                            return Err(Error::log(path, what));
                        }
                        scan.lost.push(format!("{what}: kept the first"));
                    }
                    Some(_) => {}
                    None => {
                        if id == 0 {
                            let what =
                                "a schema record has id 0, which MCAP reserves for no schema"
                                    .to_string();
                            if !recover {
                                return Err(Error::log(path, what));
                            }
                            scan.lost.push(format!("{what}: dropped it"));
                            return Ok(());
                        }
                        scan.max_schema_id = scan.max_schema_id.max(id);
                        scan.schemas.insert(id, s);
                    }
                }
            }
            Rec::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                let c = ChannelInfo {
                    id,
                    schema_id,
                    topic,
                    message_encoding,
                    metadata,
                };
                match scan.channels.get(&id) {
                    Some(old) if *old != c => {
                        let what = format!(
                            "channel id {id} is defined twice with different content (topics {:?} and {:?})",
                            old.topic, c.topic
                        );
                        if !recover {
                            return Err(Error::log(path, what));
                        }
                        scan.lost.push(format!("{what}: kept the first"));
                    }
                    Some(_) => {}
                    None => {
                        if schema_id != 0 && !scan.schemas.contains_key(&schema_id) {
                            let what = format!(
                                "channel {:?} (id {id}) refers to schema id {schema_id}, which no schema record before it defines",
                                c.topic
                            );
                            if !recover {
                                return Err(Error::log(path, what));
                            }
                            scan.lost
                                .push(format!("{what}: dropped the channel and its messages"));
                            return Ok(());
                        }
                        scan.max_channel_id = scan.max_channel_id.max(id);
                        let image = scan
                            .schemas
                            .get(&schema_id)
                            .and_then(|s| msg::image_channel(&s.name, &c.message_encoding));
                        let camera = scan
                            .schemas
                            .get(&schema_id)
                            .and_then(|s| msg::camera_info_family(&s.name, &c.message_encoding));
                        self.image_channel.insert(id, image);
                        self.camera_family.insert(id, camera);
                        if camera.is_some() {
                            scan.camera.entry(c.topic.clone()).or_default();
                        }
                        scan.channel_order.push(id);
                        scan.stats.insert(id, ChannelStats::default());
                        scan.channels.insert(id, c);
                    }
                }
            }
            Rec::Message {
                channel_id,
                log_time,
                data,
                ..
            } => {
                let Some(channel) = scan.channels.get(&channel_id) else {
                    if !recover {
                        return Err(Error::log(
                            path,
                            format!("a message at log time {log_time} ns is on channel id {channel_id}, which no channel record before it defines"),
                        ));
                    }
                    *self.unknown_channel_messages.entry(channel_id).or_default() += 1;
                    return Ok(());
                };
                let st = scan.stats.entry(channel_id).or_default();
                st.messages += 1;
                st.first_ns = Some(st.first_ns.map_or(log_time, |t| t.min(log_time)));
                st.last_ns = Some(st.last_ns.map_or(log_time, |t| t.max(log_time)));
                if let Some(seg) = scan.segments.last_mut() {
                    match seg.counts.iter_mut().find(|(c, _)| *c == channel_id) {
                        Some((_, n)) => *n += 1,
                        None => seg.counts.push((channel_id, 1)),
                    }
                }
                if let Some(Some(image)) = self.image_channel.get(&channel_id) {
                    let tries = self.peek_tries.entry(channel_id).or_default();
                    let have = matches!(scan.image_meta.get(&channel_id), Some(Ok(_)));
                    if !have && *tries < IMAGE_PEEK_TRIES {
                        *tries += 1;
                        scan.image_meta
                            .insert(channel_id, peek_image(*image, &data));
                    }
                }
                if let Some(Some(family)) = self.camera_family.get(&channel_id) {
                    let topic = channel.topic.clone();
                    let track = scan.camera.entry(topic).or_default();
                    track.messages += 1;
                    match msg::decode_camera_info(*family, &data)
                        .map_err(|e| e.to_string())
                        .and_then(|info| intrinsics_of(&info).map(|i| (i, info.header.frame_id)))
                    {
                        Ok((intr, frame_id)) => match track.runs.last_mut() {
                            Some(r) if r.intrinsics == intr && log_time >= r.last_ns => {
                                r.last_ns = log_time
                            }
                            _ => {
                                if track.frame_id.is_none() {
                                    track.frame_id = Some(frame_id);
                                }
                                track.runs.push(Run {
                                    first_ns: log_time,
                                    last_ns: log_time,
                                    intrinsics: intr,
                                })
                            }
                        },
                        Err(reason) => {
                            track.unusable += 1;
                            if track.first_problem.is_none() {
                                track.first_problem =
                                    Some(format!("at log time {log_time} ns: {reason}"));
                            }
                        }
                    }
                }
            }
            Rec::Attachment { .. } | Rec::Metadata { .. } | Rec::Private { .. } => {}
        }
        Ok(())
    }
}

/// Size, encoding and frame of one image message (a compressed one's pixels decoded, which
/// also checks they decode), or why it does not decode.
fn peek_image(image: ImageChannel, data: &[u8]) -> std::result::Result<ImageMeta, String> {
    let decoded = if image.compressed {
        msg::decode_compressed_image(image.family, data).and_then(|message| {
            let raw = msg::compressed_depth::decompress(image.family, &message)?;
            Ok((raw, Some(message.format)))
        })
    } else {
        msg::decode_image(image.family, data).map(|raw| (raw, None))
    };
    let (raw, compression) = decoded.map_err(|e| e.to_string())?;
    Ok(ImageMeta {
        width: raw.width,
        height: raw.height,
        encoding: raw.encoding,
        frame_id: raw.header.frame_id,
        compression,
    })
}

/// Camera intrinsics from camera info: fx = K[0], fy = K[4], cx = K[2], cy = K[5].
pub(crate) fn intrinsics_of(info: &msg::CameraInfo) -> std::result::Result<Intrinsics, String> {
    let k = &info.k;
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    if !(fx > 0.0
        && fy > 0.0
        && fx.is_finite()
        && fy.is_finite()
        && cx.is_finite()
        && cy.is_finite())
    {
        return Err(format!(
            "camera matrix K has fx = {fx}, fy = {fy}, cx = {cx}, cy = {cy}: not a calibrated pinhole camera"
        ));
    }
    Ok(Intrinsics {
        width: info.width,
        height: info.height,
        fx,
        fy,
        cx,
        cy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(a: u64, b: u64, fx: f64) -> Run {
        Run {
            first_ns: a,
            last_ns: b,
            intrinsics: Intrinsics {
                width: 4,
                height: 4,
                fx,
                fy: fx,
                cx: 2.0,
                cy: 2.0,
            },
        }
    }

    #[test]
    fn nearest_camera_info_by_log_time() {
        let track = CameraTrack {
            runs: vec![run(10, 20, 1.0), run(30, 40, 2.0)],
            ..Default::default()
        };
        assert_eq!(track.nearest(0).unwrap().fx, 1.0);
        assert_eq!(track.nearest(15).unwrap().fx, 1.0);
        assert_eq!(track.nearest(24).unwrap().fx, 1.0);
        assert_eq!(
            track.nearest(25).unwrap().fx,
            1.0,
            "a tie goes to the earlier"
        );
        assert_eq!(track.nearest(26).unwrap().fx, 2.0);
        assert_eq!(track.nearest(1000).unwrap().fx, 2.0);
        assert!(CameraTrack::default().nearest(5).is_none());
    }

    #[test]
    fn intrinsics_come_from_k() {
        let mut info = msg::CameraInfo {
            width: 640,
            height: 480,
            ..Default::default()
        };
        info.k = [500.0, 0.0, 320.5, 0.0, 501.0, 240.5, 0.0, 0.0, 1.0];
        let i = intrinsics_of(&info).unwrap();
        assert_eq!(
            (i.fx, i.fy, i.cx, i.cy, i.width, i.height),
            (500.0, 501.0, 320.5, 240.5, 640, 480)
        );
        info.k = [0.0; 9];
        assert!(intrinsics_of(&info)
            .unwrap_err()
            .contains("not a calibrated"));
    }
}
