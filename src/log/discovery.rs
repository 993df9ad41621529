//! Which image topics are depth streams, and which camera info belongs to each.
//!
//! **Depth streams.** An image channel (`sensor_msgs/msg/Image`, `sensor_msgs/Image`,
//! `foxglove.RawImage`) is a depth stream when its first decodable message has a depth pixel
//! encoding (`32FC1`, `16UC1`, `mono16`). Topics ending in `/collision` or `/collision_recon`
//! are dce's own outputs and are not depth streams (read them with `Log::image_frames`).
//! `--depth-topic T` (repeatable) reads exactly the named topics instead.
//!
//! Compressed image channels (`sensor_msgs/msg/CompressedImage`, `sensor_msgs/CompressedImage`,
//! `foxglove.CompressedImage`) are depth streams the same way, when their first messages decode
//! to depth (compressedDepth PNG or RVL, 16-bit PNG; see `msg::compressed_depth`).
//!
//! **Camera info pairing.** A camera info channel is one of `sensor_msgs/msg/CameraInfo`,
//! `sensor_msgs/CameraInfo`, `foxglove.CameraCalibration`, named freely. The namespace of a topic
//! is the topic without its last `/`-separated name (`/cam/depth/image_raw` -> `/cam/depth`).
//! Pairing looks at the image topic less a derived suffix (`/collision`, `/collision_recon`:
//! dce's outputs take their source's camera info) and an image_transport suffix
//! (`/compressedDepth`, `/compressed`: the camera info sits beside the base topic). The rules, in
//! order, the first that picks exactly one topic wins ([`PairingRule`], which `dce info` reports):
//! 1. `--camera-info TOPIC`: that topic, for every selected stream.
//! 2. sibling: a camera info in the image's namespace (the ROS convention:
//!    `/cam/depth/image_raw` + `/cam/depth/camera_info`).
//! 3. child: a camera info directly under the image topic (`/depth` + `/depth/calibration`, as
//!    Foxglove's SDK examples name them).
//! 4. common prefix: the camera info whose namespace shares the most leading names (at least
//!    one) with the image's (RealSense Viewer's `/device_0/sensor_0/Depth_0/image/data` +
//!    `/device_0/sensor_0/Depth_0/info/camera_info`, not Color_0's); on a tie, one whose namespace
//!    is the shared prefix itself (`/cam/camera_info` for `/cam/depth/image_raw`, not
//!    `/cam/color/camera_info`).
//! 5. frame id: the camera info whose header `frame_id` is the image's.
//! 6. only: the log's only camera info topic.
//!
//! Within a rule, a topic named exactly `camera_info`, then `calibration`, then ending in either,
//! beats other names; candidates still tied leave the rule undecided (the next rule may decide;
//! if none does, the error lists them and says to pass `--camera-info`). Only topics with a
//! usable message are candidates. Each frame takes the camera info nearest to it in log time,
//! scaled when the camera info's size differs from the image. `--intrinsics fx,fy,cx,cy` or
//! `--hfov DEG` win over any camera info.

use std::sync::Arc;

use super::scan::{CameraTrack, ImageMeta, Scan};
use super::{DepthStream, IntrinsicsOverride, ReadOptions};
use crate::camera::Intrinsics;
use crate::msg::{ImageChannel, ImageFamily, PixelEncoding};
use crate::{Error, Result};

/// Topic suffixes of dce's own image outputs, which discovery skips.
pub const DERIVED_IMAGE_SUFFIXES: [&str; 2] = ["/collision", "/collision_recon"];

/// Topic suffixes image_transport gives a compressed stream of a base topic.
pub const TRANSPORT_SUFFIXES: [&str; 2] = ["/compressedDepth", "/compressed"];

/// Where a stream's intrinsics come from.
#[derive(Debug, Clone)]
pub(crate) enum IntrinsicsPlan {
    Override(IntrinsicsOverride),
    CameraInfo {
        topic: String,
        rule: PairingRule,
        track: Arc<CameraTrack>,
    },
    Missing {
        reason: String,
    },
}

impl IntrinsicsPlan {
    /// The intrinsics of a `width` x `height` frame at log time `t_ns`.
    pub fn at(&self, t_ns: u64, width: u32, height: u32) -> Option<Intrinsics> {
        match self {
            IntrinsicsPlan::Override(IntrinsicsOverride::Pinhole { fx, fy, cx, cy }) => {
                Some(Intrinsics {
                    width,
                    height,
                    fx: *fx,
                    fy: *fy,
                    cx: *cx,
                    cy: *cy,
                })
            }
            IntrinsicsPlan::Override(IntrinsicsOverride::HfovDeg(deg)) => {
                Some(Intrinsics::from_hfov(width, height, *deg))
            }
            IntrinsicsPlan::Override(IntrinsicsOverride::FromLog)
            | IntrinsicsPlan::Missing { .. } => None,
            IntrinsicsPlan::CameraInfo { track, .. } => {
                let i = *track.nearest(t_ns)?;
                Some(if i.width == 0 || i.height == 0 {
                    Intrinsics { width, height, ..i }
                } else if i.width != width || i.height != height {
                    i.scaled_to(width, height)
                } else {
                    i
                })
            }
        }
    }

    pub fn source(&self) -> &'static str {
        match self {
            IntrinsicsPlan::Override(IntrinsicsOverride::Pinhole { .. }) => "--intrinsics",
            IntrinsicsPlan::Override(IntrinsicsOverride::HfovDeg(_)) => "--hfov",
            IntrinsicsPlan::CameraInfo { .. } => "camera_info",
            _ => "none",
        }
    }

    pub fn camera_info_topic(&self) -> Option<String> {
        match self {
            IntrinsicsPlan::CameraInfo { topic, .. } => Some(topic.clone()),
            _ => None,
        }
    }

    /// The rule that paired the camera info ([`PairingRule::as_str`]), if one did.
    pub fn camera_info_rule(&self) -> Option<PairingRule> {
        match self {
            IntrinsicsPlan::CameraInfo { rule, .. } => Some(*rule),
            _ => None,
        }
    }
}

/// An image topic to read frames from, with everything needed to decode them.
#[derive(Debug, Clone)]
pub(crate) struct StreamPlan {
    pub topic: String,
    pub channel_ids: Vec<u16>,
    pub family: ImageFamily,
    /// Compressed image messages (decoded by `msg::decode_depth_image`), not raw ones.
    pub compressed: bool,
    pub schema: String,
    pub message_encoding: String,
    pub meta: std::result::Result<ImageMeta, String>,
    pub frames: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    pub intrinsics: IntrinsicsPlan,
}

impl StreamPlan {
    /// What the stream's messages are, for `msg::decode_depth_image`.
    pub fn image_channel(&self) -> ImageChannel {
        ImageChannel {
            family: self.family,
            compressed: self.compressed,
        }
    }

    pub fn to_stream(&self) -> DepthStream {
        let (width, height, encoding, compression) = match &self.meta {
            Ok(m) => (
                m.width,
                m.height,
                PixelEncoding::from_ros(&m.encoding),
                m.compression.clone(),
            ),
            Err(_) => (0, 0, None, None),
        };
        DepthStream {
            topic: self.topic.clone(),
            schema: self.schema.clone(),
            message_encoding: self.message_encoding.clone(),
            family: self.family,
            encoding,
            compression,
            width,
            height,
            frames: self.frames,
            first_log_time_ns: self.first_ns,
            last_log_time_ns: self.last_ns,
            // No decodable image: no size to give intrinsics for.
            intrinsics: if width == 0 || height == 0 {
                None
            } else {
                self.intrinsics
                    .at(self.first_ns.unwrap_or(0), width, height)
            },
            intrinsics_source: self.intrinsics.source().to_string(),
            camera_info_topic: self.intrinsics.camera_info_topic(),
            camera_info_rule: self
                .intrinsics
                .camera_info_rule()
                .map(|r| r.as_str().to_string()),
        }
    }

    /// An error when the stream has no intrinsics, saying how to give them.
    pub fn require_intrinsics(&self, path: &std::path::Path) -> Result<()> {
        match &self.intrinsics {
            IntrinsicsPlan::Missing { reason } => Err(Error::log(
                path,
                format!(
                    "depth topic {} has no camera intrinsics: {reason}; pass --intrinsics fx,fy,cx,cy or --hfov DEG",
                    self.topic
                ),
            )),
            _ => Ok(()),
        }
    }
}

/// Which rule paired a depth stream with its camera info (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairingRule {
    /// `--camera-info TOPIC`.
    Explicit,
    Sibling,
    Child,
    CommonPrefix,
    FrameId,
    Only,
}

impl PairingRule {
    /// The name `dce info` prints.
    pub fn as_str(self) -> &'static str {
        match self {
            PairingRule::Explicit => "--camera-info",
            PairingRule::Sibling => "sibling",
            PairingRule::Child => "child",
            PairingRule::CommonPrefix => "common_prefix",
            PairingRule::FrameId => "frame_id",
            PairingRule::Only => "only",
        }
    }
}

/// A camera info topic of the log, the `frame_id` of its messages, and whether it has a usable
/// message (only those pair).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraCandidate<'a> {
    pub topic: &'a str,
    pub frame_id: Option<&'a str>,
    pub usable: bool,
}

/// What the pairing rules decided for one image topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Pairing<'a> {
    Paired {
        topic: &'a str,
        rule: PairingRule,
    },
    /// No rule picked exactly one topic; `rule` is the first that found several equally good.
    Ambiguous {
        rule: PairingRule,
        topics: Vec<&'a str>,
    },
    Unpaired,
}

/// The `/`-separated names of a topic.
fn names(topic: &str) -> Vec<&str> {
    topic.split('/').filter(|s| !s.is_empty()).collect()
}

/// The `/`-separated names of a topic's namespace (all but the last name).
fn namespace(topic: &str) -> Vec<&str> {
    let mut names = names(topic);
    names.pop();
    names
}

/// The topic whose camera info an image topic takes: less a derived suffix (dce's outputs have
/// their source's), then less an image_transport suffix (camera info sits beside the base topic).
fn pairing_topic(topic: &str) -> &str {
    let mut t = topic;
    if let Some(base) = DERIVED_IMAGE_SUFFIXES
        .iter()
        .find_map(|s| t.strip_suffix(s))
    {
        t = base;
    }
    if let Some(base) = TRANSPORT_SUFFIXES.iter().find_map(|s| t.strip_suffix(s)) {
        if !base.is_empty() {
            t = base;
        }
    }
    t
}

/// How conventional a camera info topic's last name is: lower is better.
fn name_rank(topic: &str) -> u8 {
    match names(topic).last().copied().unwrap_or("") {
        "camera_info" => 0,
        "calibration" => 1,
        n if n.ends_with("camera_info") => 2,
        n if n.ends_with("calibration") => 3,
        _ => 4,
    }
}

/// The candidates with the lowest `key`; `None` when there are none.
fn best_by<'a, K: Ord>(
    candidates: impl Iterator<Item = &'a str>,
    key: impl Fn(&str) -> K,
) -> Option<Vec<&'a str>> {
    let mut best: Option<(K, Vec<&'a str>)> = None;
    for c in candidates {
        let k = key(c);
        match &mut best {
            Some((bk, list)) if k == *bk => list.push(c),
            Some((bk, _)) if k > *bk => {}
            _ => best = Some((k, vec![c])),
        }
    }
    best.map(|(_, mut list)| {
        list.sort_unstable();
        list.dedup();
        list
    })
}

/// The camera info topic for `image_topic` (whose first message has header `frame_id`) among
/// `candidates`, by the rules of the module docs after `--camera-info`.
pub fn pair_camera_info<'a>(
    image_topic: &str,
    frame_id: Option<&str>,
    candidates: &[CameraCandidate<'a>],
) -> Pairing<'a> {
    let base = pairing_topic(image_topic);
    let (ns, own) = (namespace(base), names(base));
    let usable = || candidates.iter().filter(|c| c.usable);
    let topics = || usable().map(|c| c.topic);
    let mut first_tie: Option<(PairingRule, Vec<&'a str>)> = None;
    let mut decide = |rule: PairingRule, found: Option<Vec<&'a str>>| match found {
        Some(list) if list.len() == 1 => Some(Pairing::Paired {
            topic: list[0],
            rule,
        }),
        Some(list) => {
            first_tie.get_or_insert((rule, list));
            None
        }
        None => None,
    };
    let sibling = best_by(topics().filter(|c| namespace(c) == ns), name_rank);
    if let Some(p) = decide(PairingRule::Sibling, sibling) {
        return p;
    }
    let child = best_by(topics().filter(|c| namespace(c) == own), name_rank);
    if let Some(p) = decide(PairingRule::Child, child) {
        return p;
    }
    let shared = |c: &str| {
        namespace(c)
            .iter()
            .zip(&ns)
            .take_while(|(a, b)| a == b)
            .count()
    };
    let prefix = best_by(topics().filter(|c| shared(c) > 0), |c| {
        let k = shared(c);
        // Most shared names; then a namespace that is the shared prefix itself; then the name.
        (std::cmp::Reverse(k), namespace(c).len() != k, name_rank(c))
    });
    if let Some(p) = decide(PairingRule::CommonPrefix, prefix) {
        return p;
    }
    if let Some(frame) = frame_id.filter(|f| !f.is_empty()) {
        let same = best_by(
            usable()
                .filter(|c| c.frame_id == Some(frame))
                .map(|c| c.topic),
            |_| (),
        );
        if let Some(p) = decide(PairingRule::FrameId, same) {
            return p;
        }
    }
    // The log's only camera info topic, counting those without usable messages: with two, one
    // of them broken, which one the image wants is unknown.
    if let [only] = candidates {
        if only.usable {
            return Pairing::Paired {
                topic: only.topic,
                rule: PairingRule::Only,
            };
        }
    }
    match first_tie {
        Some((rule, topics)) => Pairing::Ambiguous { rule, topics },
        None => Pairing::Unpaired,
    }
}

/// The frame id of the first decodable image of a topic's channels.
fn image_frame_id<'a>(scan: &'a Scan, ids: &[u16]) -> Option<&'a str> {
    ids.iter().find_map(|id| match scan.image_meta.get(id) {
        Some(Ok(m)) => Some(m.frame_id.as_str()),
        _ => None,
    })
}

fn plan_intrinsics(
    scan: &Scan,
    topic: &str,
    ids: &[u16],
    over: IntrinsicsOverride,
    camera_info: Option<&str>,
) -> IntrinsicsPlan {
    if over != IntrinsicsOverride::FromLog {
        return IntrinsicsPlan::Override(over);
    }
    let list =
        |topics: &mut dyn Iterator<Item = &String>| topics.cloned().collect::<Vec<_>>().join(", ");
    if let Some(t) = camera_info {
        let reason = match scan.camera.get(t) {
            Some(track) if !track.runs.is_empty() => {
                return IntrinsicsPlan::CameraInfo {
                    topic: t.to_string(),
                    rule: PairingRule::Explicit,
                    track: Arc::new(track.clone()),
                }
            }
            Some(track) => match &track.first_problem {
                Some(p) if track.messages > 0 => {
                    format!("--camera-info {t} has no usable message ({p})")
                }
                _ => format!("--camera-info {t} has no messages"),
            },
            None if scan.camera.is_empty() => format!(
                "--camera-info {t} is not a camera info topic, and the log has none                  (sensor_msgs CameraInfo or foxglove.CameraCalibration)"
            ),
            None => format!(
                "--camera-info {t} is not a camera info topic of the log (camera info topics: {})",
                list(&mut scan.camera.keys())
            ),
        };
        return IntrinsicsPlan::Missing { reason };
    }
    let frame_id = image_frame_id(scan, ids);
    let mut candidates: Vec<CameraCandidate<'_>> = scan
        .camera
        .iter()
        .map(|(k, t)| CameraCandidate {
            topic: k.as_str(),
            frame_id: t.frame_id.as_deref(),
            usable: !t.runs.is_empty(),
        })
        .collect();
    let tie = match pair_camera_info(topic, frame_id, &candidates) {
        Pairing::Paired { topic: t, rule } => {
            return IntrinsicsPlan::CameraInfo {
                topic: t.to_string(),
                rule,
                track: Arc::new(scan.camera[t].clone()),
            };
        }
        Pairing::Ambiguous { rule, topics } => Some((rule, topics)),
        Pairing::Unpaired => None,
    };
    let reason = if let Some((rule, topics)) = tie {
        format!(
            "its camera info is ambiguous: {} pair equally well by the {} rule and no later rule decides;              pass --camera-info TOPIC",
            topics.join(", "),
            rule.as_str()
        )
    } else if scan.camera.is_empty() {
        "the log has no camera info (sensor_msgs CameraInfo or foxglove.CameraCalibration)"
            .to_string()
    } else {
        // Would a topic without usable messages have paired? Say what is wrong with it.
        candidates.iter_mut().for_each(|c| c.usable = true);
        match pair_camera_info(topic, frame_id, &candidates) {
            Pairing::Paired { topic: t, .. } => {
                let track = &scan.camera[t];
                match &track.first_problem {
                    Some(p) if track.messages > 0 => {
                        format!("its camera info {t} has no usable message ({p})")
                    }
                    _ => format!("its camera info topic {t} has no messages"),
                }
            }
            _ => format!(
                "no camera info pairs with it by topic name or frame id (camera info topics: {});                  pass --camera-info TOPIC",
                list(&mut scan.camera.keys())
            ),
        }
    };
    IntrinsicsPlan::Missing { reason }
}

/// Image topics of the log with their channel ids, in order of first appearance.
fn image_topics(scan: &Scan) -> Vec<(String, Vec<u16>, ImageChannel)> {
    let mut out: Vec<(String, Vec<u16>, ImageChannel)> = Vec::new();
    for id in &scan.channel_order {
        let ch = &scan.channels[id];
        let Some(family) = scan.image_channel(ch) else {
            continue;
        };
        match out.iter_mut().find(|(t, _, _)| *t == ch.topic) {
            Some((_, ids, _)) => ids.push(*id),
            None => out.push((ch.topic.clone(), vec![*id], family)),
        }
    }
    out
}

fn plan_for(
    scan: &Scan,
    topic: &str,
    ids: &[u16],
    image: ImageChannel,
    opts: &ReadOptions,
) -> StreamPlan {
    let first = &scan.channels[&ids[0]];
    let mut frames = 0;
    let (mut first_ns, mut last_ns) = (None::<u64>, None::<u64>);
    let mut meta = Err("the topic has no messages".to_string());
    for id in ids {
        if let Some(s) = scan.stats.get(id) {
            frames += s.messages;
            first_ns = match (first_ns, s.first_ns) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            last_ns = match (last_ns, s.last_ns) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
        }
        if meta.is_err() {
            if let Some(m) = scan.image_meta.get(id) {
                meta = m.clone();
            }
        }
    }
    StreamPlan {
        topic: topic.to_string(),
        channel_ids: ids.to_vec(),
        family: image.family,
        compressed: image.compressed,
        schema: scan.schema_name(first).to_string(),
        message_encoding: first.message_encoding.clone(),
        meta,
        frames,
        first_ns,
        last_ns,
        intrinsics: plan_intrinsics(
            scan,
            topic,
            ids,
            opts.intrinsics,
            opts.camera_info.as_deref(),
        ),
    }
}

fn describe_channels(scan: &Scan) -> String {
    if scan.channels.is_empty() {
        return "the log has no channels".to_string();
    }
    let list: Vec<String> = scan
        .channel_order
        .iter()
        .map(|id| {
            let c = &scan.channels[id];
            let schema = scan.schema_name(c);
            format!(
                "{} ({})",
                c.topic,
                if schema.is_empty() {
                    "no schema"
                } else {
                    schema
                }
            )
        })
        .collect();
    format!("its channels: {}", list.join(", "))
}

/// The depth streams `opts` selects (module docs), or a clear error.
pub(crate) fn depth_plans(
    path: &std::path::Path,
    scan: &Scan,
    opts: &ReadOptions,
) -> Result<Vec<StreamPlan>> {
    if !opts.depth_topics.is_empty() {
        return image_plans(path, scan, &opts.depth_topics, opts);
    }
    let mut out = Vec::new();
    for (topic, ids, family) in image_topics(scan) {
        if DERIVED_IMAGE_SUFFIXES.iter().any(|s| topic.ends_with(s)) {
            continue;
        }
        let plan = plan_for(scan, &topic, &ids, family, opts);
        if matches!(&plan.meta, Ok(m) if PixelEncoding::from_ros(&m.encoding).is_some()) {
            out.push(plan);
        }
    }
    if out.is_empty() {
        let images: Vec<String> = image_topics(scan)
            .iter()
            .map(|(t, ids, _)| {
                let m = ids.iter().find_map(|id| scan.image_meta.get(id));
                match m {
                    Some(Ok(m)) => format!("{t} (encoding {})", m.encoding),
                    Some(Err(e)) => format!("{t} (undecodable: {e})"),
                    None => format!("{t} (no messages)"),
                }
            })
            .collect();
        let what = if images.is_empty() {
            describe_channels(scan)
        } else {
            format!("its image topics: {}", images.join(", "))
        };
        return Err(Error::log(
            path,
            format!(
                "no depth stream: no image channel has a depth encoding (32FC1, 16UC1 or mono16); {what}; \
                 pass --depth-topic TOPIC to read a topic anyway"
            ),
        ));
    }
    Ok(out)
}

/// Plans for the named image topics (any pixel encoding: frames that are not depth are skipped).
pub(crate) fn image_plans(
    path: &std::path::Path,
    scan: &Scan,
    topics: &[String],
    opts: &ReadOptions,
) -> Result<Vec<StreamPlan>> {
    let all = image_topics(scan);
    let mut out = Vec::new();
    for t in topics {
        match all.iter().find(|(topic, _, _)| topic == t) {
            Some((topic, ids, family)) => out.push(plan_for(scan, topic, ids, *family, opts)),
            None => {
                let why = match scan.channels.values().find(|c| &c.topic == t) {
                    Some(c) => format!(
                        "topic {t} is not an image channel dce reads (schema {:?}, message encoding {:?})",
                        scan.schema_name(c),
                        c.message_encoding
                    ),
                    None => format!("there is no topic {t}"),
                };
                let images: Vec<&str> = all.iter().map(|(t, _, _)| t.as_str()).collect();
                return Err(Error::log(
                    path,
                    format!(
                        "{why}; the image topics are: {}",
                        if images.is_empty() {
                            "none".to_string()
                        } else {
                            images.join(", ")
                        }
                    ),
                ));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn named<'a>(topics: &[&'a str]) -> Vec<CameraCandidate<'a>> {
        topics
            .iter()
            .map(|t| CameraCandidate {
                topic: t,
                frame_id: None,
                usable: true,
            })
            .collect()
    }

    fn pair<'a>(image: &str, topics: &[&'a str]) -> Pairing<'a> {
        pair_camera_info(image, None, &named(topics))
    }

    fn paired(topic: &str, rule: PairingRule) -> Pairing<'_> {
        Pairing::Paired { topic, rule }
    }

    #[test]
    fn sibling_then_child_then_common_prefix() {
        use PairingRule::*;
        let c = [
            "/cam/camera_info",
            "/cam/depth/camera_info",
            "/cam/color/camera_info",
            "/other/camera_info",
        ];
        assert_eq!(
            pair("/cam/depth/image_raw", &c),
            paired("/cam/depth/camera_info", Sibling)
        );
        // An ancestor's camera info beats a cousin's with the same shared prefix.
        assert_eq!(
            pair(
                "/cam/depth/image_raw",
                &["/cam/camera_info", "/cam/color/camera_info"]
            ),
            paired("/cam/camera_info", CommonPrefix)
        );
        assert_eq!(
            pair("/cam/image", &["/cam/calibration", "/cam/camera_info"]),
            paired("/cam/camera_info", Sibling)
        );
        // Foxglove's layout: the calibration under the image topic.
        assert_eq!(
            pair("/depth", &["/depth/calibration", "/color/calibration"]),
            paired("/depth/calibration", Child)
        );
        // Root topics are siblings.
        assert_eq!(
            pair("depth", &["camera_info", "x/camera_info"]),
            paired("camera_info", Sibling)
        );
        // Derived and image_transport topics pair as their base topic does.
        assert_eq!(
            pair("/cam/depth/image_raw/collision", &c),
            paired("/cam/depth/camera_info", Sibling)
        );
        assert_eq!(
            pair("/cam/depth/image_raw/compressedDepth", &c),
            paired("/cam/depth/camera_info", Sibling)
        );
        assert_eq!(
            pair("/cam/depth/image_raw/compressedDepth/collision", &c),
            paired("/cam/depth/camera_info", Sibling)
        );
        // Whole names only: /cam2 shares nothing with /cam.
        assert_eq!(
            pair("/cam2/depth", &["/cam/camera_info", "/x/camera_info"]),
            Pairing::Unpaired
        );
    }

    #[test]
    fn realsense_depth_pairs_with_its_own_sensor_not_colour_or_infrared() {
        let c = [
            "/device_0/sensor_1/Color_0/info/camera_info",
            "/device_0/sensor_0/Infrared_1/info/camera_info",
            "/device_0/sensor_0/Depth_0/info/camera_info",
        ];
        assert_eq!(
            pair("/device_0/sensor_0/Depth_0/image/data", &c),
            paired(
                "/device_0/sensor_0/Depth_0/info/camera_info",
                PairingRule::CommonPrefix
            )
        );
    }

    #[test]
    fn frame_id_then_the_only_camera_info_then_ambiguity() {
        let mut c = named(&["/calib/front", "/calib/rear"]);
        c[0].frame_id = Some("front_optical");
        c[1].frame_id = Some("rear_optical");
        assert_eq!(
            pair_camera_info("/robot/depth", Some("rear_optical"), &c),
            paired("/calib/rear", PairingRule::FrameId)
        );
        assert_eq!(
            pair_camera_info("/robot/depth", Some("elsewhere"), &c),
            Pairing::Unpaired
        );
        assert_eq!(
            pair("/depth_raw", &["/sensors/params"]),
            paired("/sensors/params", PairingRule::Only)
        );
        // Two cousins tie on the shared prefix; no frame id decides.
        assert_eq!(
            pair(
                "/cam/depth/image_raw",
                &["/cam/ir/camera_info", "/cam/color/camera_info"]
            ),
            Pairing::Ambiguous {
                rule: PairingRule::CommonPrefix,
                topics: vec!["/cam/color/camera_info", "/cam/ir/camera_info"]
            }
        );
        // A frame id breaks the tie.
        let mut tied = named(&["/cam/ir/camera_info", "/cam/color/camera_info"]);
        tied[0].frame_id = Some("depth_optical");
        assert_eq!(
            pair_camera_info("/cam/depth/image_raw", Some("depth_optical"), &tied),
            paired("/cam/ir/camera_info", PairingRule::FrameId)
        );
    }

    #[test]
    fn topics_without_usable_messages_do_not_pair() {
        let mut c = named(&["/cam/depth/camera_info", "/elsewhere/camera_info"]);
        c[0].usable = false;
        // The sibling is broken, the other is not "the only one": no pairing.
        assert_eq!(
            pair_camera_info("/cam/depth/image_raw", None, &c),
            Pairing::Unpaired
        );
        let mut one = named(&["/x/camera_info"]);
        one[0].usable = false;
        assert_eq!(pair_camera_info("/d", None, &one), Pairing::Unpaired);
    }
}
