//! The reading options every command that reads logs flattens into its arguments.

use super::{IntrinsicsOverride, ReadOptions};
use crate::RangeLimits;

/// Which depth streams to read and how to find their intrinsics.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ReadArgs {
    /// Read this image topic as a depth stream (repeatable); default: every depth stream found.
    #[arg(long = "depth-topic", value_name = "TOPIC")]
    pub depth_topics: Vec<String>,
    /// Camera intrinsics in pixels, instead of the log's camera info.
    #[arg(long, value_name = "FX,FY,CX,CY", conflicts_with = "hfov")]
    pub intrinsics: Option<String>,
    /// Take the camera intrinsics of every selected depth stream from this camera info topic
    /// (sensor_msgs CameraInfo or foxglove.CameraCalibration), instead of pairing by topic name
    /// and frame id.
    #[arg(long = "camera-info", value_name = "TOPIC", conflicts_with_all = ["intrinsics", "hfov"])]
    pub camera_info: Option<String>,
    /// Horizontal field of view in degrees (square pixels, principal point at the image centre),
    /// instead of the log's camera info.
    #[arg(long, value_name = "DEG")]
    pub hfov: Option<f64>,
}

impl ReadArgs {
    /// The [`ReadOptions`] these arguments and the global options (`--min-range/--max-range`,
    /// `--strict`, `--recover`) give.
    pub fn to_options(
        &self,
        limits: RangeLimits,
        strict: bool,
        recover: bool,
    ) -> anyhow::Result<ReadOptions> {
        let intrinsics = match (&self.intrinsics, self.hfov) {
            (Some(text), _) => {
                let i = crate::camera::Intrinsics::parse_fx_fy_cx_cy(text, 1, 1)?;
                IntrinsicsOverride::Pinhole {
                    fx: i.fx,
                    fy: i.fy,
                    cx: i.cx,
                    cy: i.cy,
                }
            }
            (None, Some(deg)) => {
                if !(deg > 0.0 && deg < 180.0) {
                    anyhow::bail!("--hfov {deg}: expected degrees between 0 and 180");
                }
                IntrinsicsOverride::HfovDeg(deg)
            }
            (None, None) => IntrinsicsOverride::FromLog,
        };
        Ok(ReadOptions {
            limits,
            depth_topics: self.depth_topics.clone(),
            intrinsics,
            camera_info: self.camera_info.clone(),
            recover,
            strict,
        })
    }
}
