//! dce: depth-camera logs to collision images, datasets and tiny latent codes.
//!
//! Data flows one way: log -> decoded depth frames -> collision / model -> encoded records -> log.
//! - [`msg`] decodes and encodes messages (CDR, ROS 1, protobuf, JSON): the only place that knows wire formats.
//! - [`log`] streams depth frames out of MCAP logs and bags and rewrites logs with new channels.
//! - [`camera`], [`depth`], [`collision`], [`synth`], [`model`], [`kernels`], [`baselines`], [`metrics`]
//!   are the math and know nothing about logs.
//! - [`commands`] holds one module per subcommand, the story of each; [`cli`] parses the command
//!   line and runs them. What the commands share with other callers is library code: [`batch`],
//!   [`benchmark`], [`dataset`], [`scoring`], ...
//!
//! To encode depth frames from your own code, start at [`Encoder`] (`examples/encode_log.rs`
//! runs it over a log).

pub mod audit;
pub mod bag;
pub mod baselines;
pub mod batch;
pub mod bench_util;
pub mod benchmark;
pub mod camera;
pub mod cli;
pub mod collision;
pub mod commands;
pub mod dataset;
pub mod depth;
pub mod encoder;
pub mod error;
/// Entry points of the fuzz targets (`fuzz/`) and of the corpus replay test.
pub mod fuzzing;
pub mod kernels;
pub mod log;
pub mod metrics;
pub mod model;
pub mod msg;
pub mod plot;
pub mod progress;
pub mod scoring;
pub mod shard;
pub mod source;
/// Local paths and object storage URLs: where inputs are read and outputs written.
pub mod storage;
pub mod synth;
#[cfg(feature = "rerun")]
pub mod view;

pub use camera::Intrinsics;
pub use depth::{CollisionImage, DepthImage, PixelClass, PixelEncoding, RangeLimits};
pub use encoder::{Encoder, Latent};
pub use error::{Error, Result};

/// The dce version, written into every file dce makes.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
