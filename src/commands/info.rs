//! `dce info LOG [--json]`: the depth streams of a log (topic, schema, message encoding, pixel
//! encoding, size, frame count, first and last log time, intrinsics and where they came from),
//! then the other channels with their message counts.
//!
//! The `--json` output is stable; its keys:
//!
//! ```text
//! {
//!   "depth_streams": [{
//!     "topic": str, "schema": str, "message_encoding": str,
//!     "encoding": "32FC1" | "16UC1" | "mono16" | null,   (null: the first message is not depth)
//!     "compression": str | null,  (a compressed stream's format, e.g. "16UC1; compressedDepth png")
//!     "width": int, "height": int, "frames": int,
//!     "fx": float, "fy": float, "cx": float, "cy": float, (for width x height; null: none)
//!     "camera_info_topic": str | null,
//!     "camera_info_rule": "--camera-info" | "sibling" | "child" | "common_prefix" | "frame_id"
//!                         | "only" | null,   (which rule paired camera_info_topic)
//!     "first_log_time_ns": int | null, "last_log_time_ns": int | null,
//!     "intrinsics_source": "camera_info" | "--intrinsics" | "--hfov"
//!   }],
//!   "channels": [{"topic": str, "schema": str, "message_encoding": str, "messages": int}]
//! }
//! ```
//!
//! `channels` lists every channel of the log, depth streams included, in order of appearance.
//! A log with no depth stream, or a depth stream without intrinsics (no camera info
//! pairs with it, see `log::discovery`, and none of `--camera-info`, `--intrinsics`, `--hfov`),
//! is an error that says how to fix it.

use std::path::PathBuf;

use super::{Context, Outcome};
use crate::log::{DepthStream, Log, ReadArgs};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// An MCAP log, a ROS 1 .bag or a ROS 2 bag folder.
    pub log: PathBuf,
    /// Print the stable JSON form (see `dce info --help` in the README) instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub read: ReadArgs,
}

fn stream_json(s: &DepthStream) -> serde_json::Value {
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

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let opts = args.read.to_options(ctx)?;
    let log = Log::open(&args.log)?;
    for w in log.warnings() {
        ctx.say(format!("warning: {}: {w}", args.log.display()));
    }
    let streams = log.depth_streams(&opts)?;
    log.check_intrinsics(&opts)?;
    let channels = log.channels()?;
    let lost = log.lost();

    if args.json {
        let v = serde_json::json!({
            "depth_streams": streams.iter().map(stream_json).collect::<Vec<_>>(),
            "channels": channels,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let total: u64 = channels.iter().map(|c| c.messages).sum();
        println!(
            "{}: {} profile, {} channels, {} messages",
            args.log.display(),
            log.profile().map(|p| if p.is_empty() {
                "no".to_string()
            } else {
                format!("{p:?}")
            })?,
            channels.len(),
            total
        );
        println!("depth streams:");
        for s in &streams {
            println!("  {}", s.topic);
            let compression = match &s.compression {
                Some(f) => format!(" compressed as {f:?},"),
                None => String::new(),
            };
            println!(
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
                println!(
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
        println!("other channels:");
        if rows.len() > 1 {
            print!("{}", table(&rows));
        } else {
            println!("  none");
        }
    }
    if !lost.is_empty() {
        ctx.say(format!(
            "--recover went past damage in {}:",
            args.log.display()
        ));
        for l in &lost {
            ctx.say(format!("  lost: {l}"));
        }
        return Ok(Outcome::LostData);
    }
    Ok(Outcome::Success)
}
