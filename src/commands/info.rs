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
use crate::log::describe::{stream_json, text};
use crate::log::Log;
use crate::log::ReadArgs;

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

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let opts = ctx.read_options(&args.read)?;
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
        print!("{}", text(&args.log, log.profile(), &streams, &channels)?);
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
