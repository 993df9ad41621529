//! Depth frames out of the record stream: decoding, per-frame problems, ordering.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use super::discovery::StreamPlan;
use super::{DepthFrame, FrameItem};
use crate::depth::{DepthImage, RangeLimits};
use crate::msg::PixelEncoding;
use crate::source::reader::{Group, RecordStream};
use crate::source::records::Rec;
use crate::{msg, Error, Result};

/// A message on a selected topic, not decoded yet.
pub(crate) struct PendingFrame<'a> {
    pub plan: &'a StreamPlan,
    pub index: u64,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub sequence: u32,
    pub data: &'a [u8],
}

/// Decodes one frame; problems with the frame itself become [`FrameItem::Skipped`].
pub(crate) fn decode(p: &PendingFrame<'_>, limits: RangeLimits) -> FrameItem {
    let skipped = |reason: String| FrameItem::Skipped {
        topic: p.plan.topic.clone(),
        log_time_ns: p.log_time_ns,
        reason,
    };
    let raw = match msg::decode_depth_image(p.plan.image_channel(), p.data) {
        Ok(r) => r,
        Err(e) => return skipped(format!("the image message does not decode: {e}")),
    };
    let Some(encoding) = PixelEncoding::from_ros(&raw.encoding) else {
        return skipped(format!(
            "pixel encoding {:?} is not a depth encoding dce reads (32FC1, 16UC1, mono16)",
            raw.encoding
        ));
    };
    let image = match DepthImage::from_pixels(
        &raw.data,
        raw.width,
        raw.height,
        raw.step,
        encoding,
        raw.is_bigendian,
        limits,
    ) {
        Ok(i) => i,
        Err(e) => {
            return skipped(format!(
                "{}x{} {} image: {e}",
                raw.width, raw.height, raw.encoding
            ))
        }
    };
    let Some(intrinsics) = p.plan.intrinsics.at(p.log_time_ns, raw.width, raw.height) else {
        return skipped("no camera intrinsics for this frame".to_string());
    };
    FrameItem::Frame(Box::new(DepthFrame {
        topic: p.plan.topic.clone(),
        index: p.index,
        log_time_ns: p.log_time_ns,
        publish_time_ns: p.publish_time_ns,
        sequence: p.sequence,
        family: p.plan.family,
        header: raw.header,
        encoding,
        image,
        intrinsics,
    }))
}

/// With `--strict`, a skipped frame is an error naming file, topic and log time.
pub(crate) fn strictly(item: FrameItem, strict: bool, path: &std::path::Path) -> Result<FrameItem> {
    match item {
        FrameItem::Skipped {
            topic,
            log_time_ns,
            reason,
        } if strict => Err(Error::Message {
            path: path.to_path_buf(),
            topic,
            log_time_ns,
            reason: format!("{reason} (--strict turns skipped frames into errors)"),
        }),
        other => Ok(other),
    }
}

/// Decodes the frames of one group that are on `plans`' channels, in log-time order (stable),
/// numbering each by its ordinal on its topic in file order (`counters`, advanced).
pub(crate) fn frames_of_group(
    group: &Group,
    plans: &HashMap<u16, Arc<StreamPlan>>,
    counters: &mut HashMap<String, u64>,
    limits: RangeLimits,
) -> Vec<FrameItem> {
    let mut pending = Vec::new();
    for rec in &group.records {
        if let Rec::Message {
            channel_id,
            sequence,
            log_time,
            publish_time,
            data,
        } = rec
        {
            if let Some(plan) = plans.get(channel_id) {
                let c = counters.entry(plan.topic.clone()).or_insert(0);
                pending.push(PendingFrame {
                    plan,
                    index: *c,
                    log_time_ns: *log_time,
                    publish_time_ns: *publish_time,
                    sequence: *sequence,
                    data,
                });
                *c += 1;
            }
        }
    }
    pending.sort_by_key(|p| p.log_time_ns);
    if pending.len() > 1 {
        pending.par_iter().map(|p| decode(p, limits)).collect()
    } else {
        pending.iter().map(|p| decode(p, limits)).collect()
    }
}

/// The stream of [`FrameItem`]s that `Log::frames` and `Log::image_frames` return: one chunk in
/// memory at a time, frames of a chunk decoded in parallel, yielded in log-time order within
/// the chunk (chunks in file order: log-time order for any log recorded live).
pub struct FrameIter {
    pub(crate) path: PathBuf,
    pub(crate) stream: RecordStream,
    pub(crate) plans: HashMap<u16, Arc<StreamPlan>>,
    pub(crate) counters: HashMap<String, u64>,
    pub(crate) queue: VecDeque<FrameItem>,
    pub(crate) limits: RangeLimits,
    pub(crate) strict: bool,
    pub(crate) lost_sink: Arc<Mutex<Vec<String>>>,
    pub(crate) done: bool,
}

impl FrameIter {
    fn flush_lost(&mut self) {
        let lost = self.stream.take_lost();
        if !lost.is_empty() {
            if let Ok(mut sink) = self.lost_sink.lock() {
                for l in lost {
                    if !sink.contains(&l) {
                        sink.push(l);
                    }
                }
            }
        }
    }
}

impl Iterator for FrameIter {
    type Item = Result<FrameItem>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(item) = self.queue.pop_front() {
                let r = strictly(item, self.strict, &self.path);
                if r.is_err() {
                    self.done = true;
                    self.queue.clear();
                }
                return Some(r);
            }
            if self.done {
                return None;
            }
            if super::interrupt::requested() {
                self.done = true;
                return Some(Err(Error::Interrupted));
            }
            match self.stream.next_group() {
                None => {
                    self.done = true;
                    self.flush_lost();
                }
                Some(Err(e)) => {
                    self.done = true;
                    self.flush_lost();
                    return Some(Err(e));
                }
                Some(Ok(group)) => {
                    let items =
                        frames_of_group(&group, &self.plans, &mut self.counters, self.limits);
                    self.queue.extend(items);
                    self.flush_lost();
                }
            }
        }
    }
}
