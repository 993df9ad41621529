//! dce's integration tests, one binary: linking a test binary against the whole dependency tree
//! (rerun, candle) costs seconds and hundreds of megabytes each, so every suite is a module here.
//! `log_interrupt` stays its own binary: the interrupt flag it raises is per process.

#[path = "fixtures/model/support.rs"]
mod support;

mod log_support;

mod bag_fixtures;

mod adapt;
mod bad_input;
mod bag;
mod bag_recover;
mod baselines;
mod calibrate;
mod collide;
mod collision;
mod convert;
mod dataset;
mod dataset_shard;
mod encode;
mod encoder;
mod fuzz_corpus;
mod info;
mod interrupt;
mod kernels;
mod log_bags;
mod log_read;
mod metrics;
mod model;
mod msg;
mod readme;
mod recorded;
mod remote;
mod rewrite;
mod score;
mod synth;
mod train;
mod view;
