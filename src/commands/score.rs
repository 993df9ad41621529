//! `dce score DATA... [--models MODEL...] [--baselines fft,wavelet] [--latent-dims 32,64,128,256]`:
//! scores models and baselines on the test split of `dce collide` logs like the paper's tables
//! ([`crate::scoring`] has what is scored and how).
//!
//! Files (all optional, written atomically):
//! - `--json FILE`: [`ScoreReport`] (`frames`, `table1`, `table2`, each row with `method`,
//!   `latent`, `mse_255`, `mse_m2`, `mae_m`, `image_sse_unit`, `over_claim`, `over_claim_0_5m`,
//!   `mae_by_band_m`, ...).
//! - `--csv FILE`: one line per row, header `table,method,latent,model,...` (see [`CSV_HEADER`]).
//! - `--markdown FILE`: both tables next to the paper's numbers.
//! - `--plots DIR`: `table1_mse.png`, `table2_mse.png`, `table1_over_claim.png`,
//!   `table2_over_claim.png` (against latent size, log2 axis) and `frame_<N>.png` image grids.

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::baselines::Baseline;
use crate::collision::CollisionMethod;
use crate::log::ReadArgs;
use crate::model::Preset;
pub use crate::scoring::{csv, markdown, text_tables, ScoreReport, CSV_HEADER};
use crate::scoring::{write_plots, ScoreOptions};

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Logs from `dce collide` (MCAP files, bags, or folders of them).
    #[arg(required = true, value_name = "DATA")]
    pub data: Vec<PathBuf>,
    /// Model files to score (from `dce train` or `dce import-weights`): DCEs go into Table 2,
    /// VAEs into Table 1 and, through the collision-image function, Table 2.
    #[arg(long, value_name = "MODEL", num_args = 1..)]
    pub models: Vec<PathBuf>,
    /// Baselines to score at every latent size: fft, wavelet, or none.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "fft,wavelet",
        value_name = "LIST"
    )]
    pub baselines: Vec<String>,
    /// Latent sizes for the baselines (each keeps as many numbers as a latent of that size).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "32,64,128,256",
        value_name = "N,..."
    )]
    pub latent_dims: Vec<usize>,
    /// Collision-image function P for Table 2's P(x): exact (default) or paper.
    #[arg(long, default_value = "exact", value_name = "METHOD")]
    pub method: String,
    /// Score every frame, not only the test split.
    #[arg(long)]
    pub all: bool,
    /// Share of frames in the test split (as `dce train --test-fraction`) [default: 0.15].
    /// A dataset (`dce dataset build`) keeps the split it stores.
    #[arg(long, value_name = "F")]
    pub test_fraction: Option<f64>,
    /// Robot radius in metres for P(x) [default: the DCE model's, else 0.2].
    #[arg(long, value_name = "M")]
    pub robot_radius: Option<f32>,
    /// Score at this size (paper, small or WIDTHxHEIGHT; frames resized nearest) [default: the frames' own].
    #[arg(long, value_name = "SIZE")]
    pub size: Option<String>,
    /// Score at most this many frames (the first ones of the split, in file order).
    #[arg(long, value_name = "N")]
    pub max_frames: Option<u64>,
    /// Write both tables as Markdown, next to the paper's numbers.
    #[arg(long, value_name = "FILE")]
    pub markdown: Option<PathBuf>,
    /// Write one CSV line per table row.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Write the report as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write charts (MSE and over-claim against latent size) and image grids here.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// Image grids for this many frames (with --plots).
    #[arg(long, default_value_t = 3, value_name = "N")]
    pub grid_frames: usize,
    /// Latent size the image grids show [default: 64 if scored, else the smallest].
    #[arg(long, value_name = "N")]
    pub grid_latent: Option<usize>,
    #[command(flatten)]
    pub read: ReadArgs,
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let report = score(args, ctx)?;
    print!("{}", text_tables(&report));
    let lost = report.skipped_frames > 0;
    Ok(if lost {
        Outcome::LostData
    } else {
        Outcome::Success
    })
}

/// Scores as `run` does, writes the files asked for, and returns the report.
pub fn score(args: &Args, ctx: &Context) -> anyhow::Result<ScoreReport> {
    let mut baselines = Vec::new();
    for name in &args.baselines {
        if name.trim().is_empty() || name.trim() == "none" {
            continue;
        }
        baselines.push(name.parse::<Baseline>()?);
    }
    let opts = ScoreOptions {
        data: args.data.clone(),
        models: args.models.clone(),
        baselines,
        latent_dims: args.latent_dims.clone(),
        method: args.method.parse::<CollisionMethod>()?,
        all: args.all,
        test_fraction: args.test_fraction,
        robot_radius: args.robot_radius,
        size: match &args.size {
            Some(s) => Some(Preset::parse(s).map_err(anyhow::Error::msg)?.size()),
            None => None,
        },
        max_frames: args.max_frames,
        grid_frames: if args.plots.is_some() {
            args.grid_frames
        } else {
            0
        },
        grid_latent: args.grid_latent,
        read: ctx.read_options(&args.read)?,
        limits_given: ctx.limits,
        strict: ctx.strict,
    };
    let progress = ctx.progress(args.max_frames, "scoring");
    let scored = crate::scoring::score(&opts, &progress)?;
    let report = scored.report;
    let grids = scored.grids;
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)? + "\n";
        write_file(path, text.as_bytes())?;
    }
    if let Some(path) = &args.csv {
        write_file(path, csv(&report).as_bytes())?;
    }
    if let Some(path) = &args.markdown {
        write_file(path, markdown(&report).as_bytes())?;
    }
    if let Some(dir) = &args.plots {
        let written = write_plots(dir, &report, &grids)?;
        ctx.say(format!(
            "plots: {} files in {}",
            written.len(),
            dir.display()
        ));
    }
    ctx.say(format!(
        "scored {} {} frames of {} ({}x{}, P = {} collision image, r = {} m) in {:.1} s{}",
        report.frames,
        report.split,
        report.data.join(", "),
        report.size[0],
        report.size[1],
        report.collision_method,
        scored.radius_m,
        report.seconds,
        if report.skipped_frames > 0 {
            format!("; {} frames could not be read", report.skipped_frames)
        } else {
            String::new()
        }
    ));
    for reason in scored.skipped_reasons.iter().take(5) {
        ctx.say(format!("skipped: {reason}"));
    }
    Ok(report)
}

fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    crate::plot::write_atomically(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}
