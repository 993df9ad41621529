//! Which image topics are depth streams, and which camera info belongs to each.
//!
//! **Depth streams.** An image channel (`sensor_msgs/msg/Image`, `sensor_msgs/Image`,
//! `foxglove.RawImage`) is a depth stream when its first decodable message has a depth pixel
//! encoding (`32FC1`, `16UC1`, `mono16`). Topics ending in `/collision` or `/collision_recon`
//! are dce's own outputs and are not depth streams (read them with `Log::image_frames`).
//! `--depth-topic T` (repeatable) reads exactly the named topics instead.
//!
//! **Camera info pairing (the longest common prefix rule).** The namespace of a topic is the
//! topic without its last `/`-separated name: `/cam/depth/image_raw` -> `/cam/depth`,
//! `/cam/depth/camera_info` -> `/cam/depth`, `/cam/camera_info` -> `/cam`. A camera info channel
//! (`sensor_msgs/msg/CameraInfo`, `sensor_msgs/CameraInfo`, `foxglove.CameraCalibration`, usually
//! on `<ns>/camera_info` or `<ns>/calibration`) belongs to a depth topic when its namespace is a
//! whole-name prefix of the depth topic's namespace; among those the one with the longest
//! namespace wins (then a topic ending in `camera_info`, then `calibration`, then the first by
//! name). So `/cam/depth/image_raw` pairs with `/cam/depth/camera_info` if there is one, else
//! with `/cam/camera_info`, never with `/cam/color/camera_info`. Each frame takes the camera
//! info nearest to it in log time, scaled when the camera info's size differs from the image.
//! `--intrinsics fx,fy,cx,cy` or `--hfov DEG` win over any camera info.

use std::sync::Arc;

use super::scan::{CameraTrack, ImageMeta, Scan};
use super::{DepthStream, IntrinsicsOverride, ReadOptions};
use crate::camera::Intrinsics;
use crate::depth::PixelEncoding;
use crate::msg::ImageFamily;
use crate::{Error, Result};

/// Topic suffixes of dce's own image outputs, which discovery skips.
pub const DERIVED_IMAGE_SUFFIXES: [&str; 2] = ["/collision", "/collision_recon"];

/// Where a stream's intrinsics come from.
#[derive(Debug, Clone)]
pub(crate) enum IntrinsicsPlan {
    Override(IntrinsicsOverride),
    CameraInfo {
        topic: String,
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
}

/// An image topic to read frames from, with everything needed to decode them.
#[derive(Debug, Clone)]
pub(crate) struct StreamPlan {
    pub topic: String,
    pub channel_ids: Vec<u16>,
    pub family: ImageFamily,
    pub schema: String,
    pub message_encoding: String,
    pub meta: std::result::Result<ImageMeta, String>,
    pub frames: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    pub intrinsics: IntrinsicsPlan,
}

impl StreamPlan {
    pub fn to_stream(&self) -> DepthStream {
        let (width, height, encoding) = match &self.meta {
            Ok(m) => (m.width, m.height, PixelEncoding::from_ros(&m.encoding)),
            Err(_) => (0, 0, None),
        };
        DepthStream {
            topic: self.topic.clone(),
            schema: self.schema.clone(),
            message_encoding: self.message_encoding.clone(),
            family: self.family,
            encoding,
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

/// The `/`-separated names of a topic's namespace (all but the last name).
fn namespace(topic: &str) -> Vec<&str> {
    let mut names: Vec<&str> = topic.split('/').filter(|s| !s.is_empty()).collect();
    names.pop();
    names
}

/// The camera info topic for `depth_topic` by the longest common prefix rule (module docs), among
/// `candidates`; `None` when no candidate's namespace is a prefix of the depth topic's.
pub fn pair_camera_info<'a>(
    depth_topic: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<&'a str> {
    let ns = namespace(depth_topic);
    let rank = |t: &str| {
        if t.ends_with("camera_info") {
            0
        } else if t.ends_with("calibration") {
            1
        } else {
            2
        }
    };
    candidates
        .into_iter()
        .filter(|c| {
            let cns = namespace(c);
            cns.len() <= ns.len() && cns[..] == ns[..cns.len()]
        })
        .min_by(|a, b| {
            namespace(b)
                .len()
                .cmp(&namespace(a).len())
                .then(rank(a).cmp(&rank(b)))
                .then(a.cmp(b))
        })
}

fn plan_intrinsics(scan: &Scan, topic: &str, over: IntrinsicsOverride) -> IntrinsicsPlan {
    if over != IntrinsicsOverride::FromLog {
        return IntrinsicsPlan::Override(over);
    }
    let usable = scan
        .camera
        .iter()
        .filter(|(_, t)| !t.runs.is_empty())
        .map(|(k, _)| k.as_str());
    if let Some(t) = pair_camera_info(topic, usable) {
        return IntrinsicsPlan::CameraInfo {
            topic: t.to_string(),
            track: Arc::new(scan.camera[t].clone()),
        };
    }
    let any = scan.camera.keys().map(String::as_str);
    let reason = match pair_camera_info(topic, any) {
        Some(t) => {
            let track = &scan.camera[t];
            match &track.first_problem {
                Some(p) if track.messages > 0 => {
                    format!("its camera info {t} has no usable message ({p})")
                }
                _ => format!("its camera info topic {t} has no messages"),
            }
        }
        None if scan.camera.is_empty() => {
            "the log has no camera info (sensor_msgs CameraInfo or foxglove.CameraCalibration)"
                .to_string()
        }
        None => format!(
            "no camera info on its namespace (camera info topics: {})",
            scan.camera.keys().cloned().collect::<Vec<_>>().join(", ")
        ),
    };
    IntrinsicsPlan::Missing { reason }
}

/// Image topics of the log with their channel ids, in order of first appearance.
fn image_topics(scan: &Scan) -> Vec<(String, Vec<u16>, ImageFamily)> {
    let mut out: Vec<(String, Vec<u16>, ImageFamily)> = Vec::new();
    for id in &scan.channel_order {
        let ch = &scan.channels[id];
        let Some(family) = scan.image_family(ch) else {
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
    family: ImageFamily,
    over: IntrinsicsOverride,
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
        family,
        schema: scan.schema_name(first).to_string(),
        message_encoding: first.message_encoding.clone(),
        meta,
        frames,
        first_ns,
        last_ns,
        intrinsics: plan_intrinsics(scan, topic, over),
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
        let plan = plan_for(scan, &topic, &ids, family, opts.intrinsics);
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
            Some((topic, ids, family)) => {
                out.push(plan_for(scan, topic, ids, *family, opts.intrinsics))
            }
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

    #[test]
    fn camera_info_pairs_by_longest_namespace_prefix() {
        let c = [
            "/cam/camera_info",
            "/cam/depth/camera_info",
            "/cam/color/camera_info",
            "/other/camera_info",
        ];
        assert_eq!(
            pair_camera_info("/cam/depth/image_raw", c),
            Some("/cam/depth/camera_info")
        );
        assert_eq!(
            pair_camera_info(
                "/cam/depth/image_raw",
                ["/cam/camera_info", "/cam/color/camera_info"]
            ),
            Some("/cam/camera_info")
        );
        assert_eq!(
            pair_camera_info("/cam/image", ["/cam/calibration", "/cam/camera_info"]),
            Some("/cam/camera_info")
        );
        assert_eq!(
            pair_camera_info("/cam/image", ["/cam/calibration"]),
            Some("/cam/calibration")
        );
        assert_eq!(
            pair_camera_info("/cam/depth/image_raw", ["/cam/color/camera_info"]),
            None
        );
        // A topic at the root pairs with a root camera info; derived topics find their source's.
        assert_eq!(
            pair_camera_info("depth", ["camera_info"]),
            Some("camera_info")
        );
        assert_eq!(
            pair_camera_info("/cam/depth/image_raw/collision", c),
            Some("/cam/depth/camera_info")
        );
        // Whole names only: /cam2 is not inside /cam.
        assert_eq!(pair_camera_info("/cam2/depth", ["/cam/camera_info"]), None);
    }
}
