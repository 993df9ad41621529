//! What a log holds, as `dce info` prints it: its depth streams (topic, schema, encodings, size,
//! frames, log times, intrinsics and where they came from) and its other channels.

use std::fmt::Write as _;
use std::path::Path;

use super::{ChannelSummary, DepthStream};
use crate::Result;

/// A depth stream as `dce info --json` lists it (keys in [`crate::commands::info`]).
pub fn stream_json(s: &DepthStream) -> serde_json::Value {
    let i = s.intrinsics.as_ref();
    serde_json::json!({
        "topic": s.topic,
        "schema": s.schema,
        "message_encoding": s.message_encoding,
        "encoding": s.encoding.map(|e| e.ros_name()),
        "compression": s.compression,
        "width": s.width,
        "height": s.height,
        "frames": s.frames,
        "fx": i.map(|i| i.fx),
        "fy": i.map(|i| i.fy),
        "cx": i.map(|i| i.cx),
        "cy": i.map(|i| i.cy),
        "camera_info_topic": s.camera_info_topic,
        "camera_info_rule": s.camera_info_rule,
        "first_log_time_ns": s.first_log_time_ns,
        "last_log_time_ns": s.last_log_time_ns,
        "intrinsics_source": s.intrinsics_source,
    })
}

/// Nanoseconds as seconds with all nine decimals.
fn seconds(ns: Option<u64>) -> String {
    match ns {
        Some(ns) => format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000),
        None => "-".to_string(),
    }
}

fn table(rows: &[Vec<String>]) -> String {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for r in rows {
        let line: Vec<String> = r
            .iter()
            .enumerate()
            .map(|(c, s)| format!("{s:<w$}", w = widths[c]))
            .collect();
        out.push_str("  ");
        out.push_str(line.join("  ").trim_end());
        out.push('\n');
    }
    out
}

/// The depth streams and channels of the log at `path` (of MCAP profile `profile`) as the
/// text `dce info` prints.
pub fn text(
    path: &Path,
    profile: Result<String>,
    streams: &[DepthStream],
    channels: &[ChannelSummary],
) -> Result<String> {
    let mut out = String::new();
    let total: u64 = channels.iter().map(|c| c.messages).sum();
    let _ = writeln!(
        out,
        "{}: {} profile, {} channels, {} messages",
        path.display(),
        profile.map(|p| if p.is_empty() {
            "no".to_string()
        } else {
            format!("{p:?}")
        })?,
        channels.len(),
        total
    );
    let _ = writeln!(out, "depth streams:");
    for s in streams {
        let _ = writeln!(out, "  {}", s.topic);
        let compression = match &s.compression {
            Some(f) => format!(" compressed as {f:?},"),
            None => String::new(),
        };
        let _ = writeln!(
            out,
            "    {} ({}),{compression} {} {}x{}, {} frames, log time {} .. {} s",
            s.schema,
            s.message_encoding,
            s.encoding.map(|e| e.ros_name()).unwrap_or("not depth"),
            s.width,
            s.height,
            s.frames,
            seconds(s.first_log_time_ns),
            seconds(s.last_log_time_ns)
        );
        if let Some(i) = &s.intrinsics {
            let from = match (&s.camera_info_topic, &s.camera_info_rule) {
                (Some(t), Some(rule)) => format!("camera info {t} (paired by rule: {rule})"),
                (Some(t), None) => format!("camera info {t}"),
                (None, _) => s.intrinsics_source.clone(),
            };
            let _ = writeln!(
    out,
                "    intrinsics fx {:.3} fy {:.3} cx {:.3} cy {:.3} ({:.1} deg horizontal field of view), from {from}",
                i.fx,
                i.fy,
                i.cx,
                i.cy,
                i.hfov_deg()
            );
        }
    }
    let depth: Vec<&str> = streams.iter().map(|s| s.topic.as_str()).collect();
    let mut rows = vec![vec![
        "topic".to_string(),
        "schema".into(),
        "encoding".into(),
        "messages".into(),
    ]];
    for c in channels
        .iter()
        .filter(|c| !depth.contains(&c.topic.as_str()))
    {
        rows.push(vec![
            c.topic.clone(),
            c.schema.clone(),
            c.message_encoding.clone(),
            c.messages.to_string(),
        ]);
    }
    let _ = writeln!(out, "other channels:");
    if rows.len() > 1 {
        let _ = write!(out, "{}", table(&rows));
    } else {
        let _ = writeln!(out, "  none");
    }
    Ok(out)
}
