//! `dce demo [--out DIR] [--frames N] [--steps N]`: the whole method on built-in synthetic data,
//! in a few minutes on a laptop CPU: synth a log, collide it, train a small DCE and a small VAE
//! briefly, score them against the FFT and wavelet baselines, write plots and (with the `rerun`
//! feature) a rerun recording, and say where everything went.
//!
//! Each step runs the real subcommand (parsed from the same command line a user would type,
//! printed as it runs), so the demo is also a worked example of the CLI.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder for everything the demo writes (created; files in it are replaced).
    #[arg(long, default_value = "dce-demo", value_name = "DIR")]
    pub out: PathBuf,
    /// Synthetic frames to make (8 per scene); about 20 % of them are the test split that is scored.
    #[arg(long, default_value_t = 160)]
    pub frames: u64,
    /// Optimizer steps (batches of 8) to train each model for.
    #[arg(long, default_value_t = 120)]
    pub steps: u64,
    /// Latent size of the two models.
    #[arg(long, default_value_t = 64)]
    pub latent: usize,
    /// Network input size: the frames are made at this size (small = 240x135, or WIDTHxHEIGHT).
    #[arg(long, default_value = "small", value_name = "PRESET")]
    pub preset: String,
    /// Seed of the synthetic scenes and of training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Folder holding the shipped models (`dce-small-64.safetensors`, `vae-small-64.safetensors`),
    /// scored and recorded beside the one-minute ones [default: samples/ here, else the source
    /// tree's].
    #[arg(long, value_name = "DIR")]
    pub shipped: Option<PathBuf>,
}

/// The shipped models' file names in `samples/`.
pub const SHIPPED_DCE: &str = "dce-small-64.safetensors";
pub const SHIPPED_VAE: &str = "vae-small-64.safetensors";
/// The DCEs of the other latent sizes, scored too where the folder has them.
pub const SHIPPED_DCE_OTHERS: [&str; 3] = [
    "dce-small-32.safetensors",
    "dce-small-128.safetensors",
    "dce-small-256.safetensors",
];

/// The folder of the shipped models: `--shipped`, else `samples/` in the working folder, else
/// the source tree's (a binary built from it); `None` where neither holds them.
fn shipped_dir(given: Option<&PathBuf>) -> Option<PathBuf> {
    if let Some(d) = given {
        return Some(d.clone());
    }
    [
        PathBuf::from("samples"),
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/samples")),
    ]
    .into_iter()
    .find(|d| d.join(SHIPPED_DCE).exists() && d.join(SHIPPED_VAE).exists())
}

/// Steps the demo runs (the rerun recording is the last where dce has rerun).
const TOTAL: usize = if cfg!(feature = "rerun") { 7 } else { 6 };
/// Frames the rerun recording holds.
#[cfg(feature = "rerun")]
const RECORDED_FRAMES: u64 = 64;

/// Share of frames held out for scoring (train and score agree on it).
const TEST_FRACTION: f64 = 0.2;

/// Runs one dce command line (without the leading `dce`), as the user would type it: its first
/// word names the subcommand, the rest are parsed by that subcommand's arguments `A` and handed
/// to its handler `run`.
fn step<A: clap::Args + clap::FromArgMatches>(
    ctx: &Context,
    what: &str,
    words: &[String],
    run: impl Fn(&A, &Context) -> anyhow::Result<Outcome>,
) -> anyhow::Result<Outcome> {
    ctx.say(format!(
        "\n== {what}\n$ dce {}",
        words
            .iter()
            .map(|w| shell_word(w))
            .collect::<Vec<_>>()
            .join(" ")
    ));
    let command = A::augment_args(clap::Command::new("dce"));
    let args = command
        .try_get_matches_from(
            std::iter::once("dce").chain(words.iter().skip(1).map(|w| w.as_str())),
        )
        .and_then(|m| A::from_arg_matches(&m))
        .with_context(|| format!("the demo's own command line for {what}"))?;
    let started = Instant::now();
    let outcome = run(&args, ctx).with_context(|| format!("demo step: {what}"))?;
    ctx.say(format!("   ({:.1} s)", started.elapsed().as_secs_f64()));
    Ok(outcome)
}

fn shell_word(w: &str) -> String {
    if w.chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_./,=:".contains(c))
    {
        w.to_string()
    } else {
        format!("'{}'", w.replace('\'', "'\\''"))
    }
}

/// A command line from its words.
fn words(parts: &[&dyn std::fmt::Display]) -> Vec<String> {
    parts.iter().map(|p| p.to_string()).collect()
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    if args.frames < 8 {
        anyhow::bail!(
            "--frames {}: the demo needs at least 8 frames (one scene) to have a test split",
            args.frames
        );
    }
    if args.steps == 0 {
        anyhow::bail!("--steps 0: the models need at least one training step");
    }
    let preset = crate::model::Preset::parse(&args.preset).map_err(anyhow::Error::msg)?;
    let (w, h) = preset.size();
    let dir = &args.out;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let synth_log = dir.join("synth.mcap");
    let collided = dir.join("collided.mcap");
    let dce_model = dir.join(format!("dce-{}-{}.safetensors", preset.name(), args.latent));
    let vae_model = dir.join(format!("vae-{}-{}.safetensors", preset.name(), args.latent));
    let plots = dir.join("plots");
    let (json, markdown, csv) = (
        dir.join("score.json"),
        dir.join("score.md"),
        dir.join("score.csv"),
    );
    let mut lost = false;

    let outcome = step(
        ctx,
        &format!("1/{TOTAL} synthetic depth log (cluttered procedural scenes)"),
        &words(&[
            &"synth",
            &synth_log.display(),
            &"--frames",
            &args.frames,
            &"--width",
            &w,
            &"--height",
            &h,
            &"--seed",
            &args.seed,
            &"--noise",
        ]),
        super::synth::run,
    )?;
    lost |= outcome == Outcome::LostData;
    let outcome = step(
        ctx,
        &format!("2/{TOTAL} collision images (exact, robot radius 0.2 m)"),
        &words(&[
            &"collide",
            &synth_log.display(),
            &collided.display(),
            &"--robot-radius",
            &"0.2",
        ]),
        super::collide::run,
    )?;
    lost |= outcome == Outcome::LostData;
    for (kind, model) in [("dce", &dce_model), ("vae", &vae_model)] {
        let outcome = step(
            ctx,
            &format!(
                "{} train a small {} (latent {}, {} steps)",
                if kind == "dce" {
                    format!("3/{TOTAL}")
                } else {
                    format!("4/{TOTAL}")
                },
                kind.to_uppercase(),
                args.latent,
                args.steps
            ),
            &words(&[
                &"train",
                &collided.display(),
                &"--model",
                &kind,
                &"--latent",
                &args.latent,
                &"--preset",
                &preset.name(),
                &"--batch",
                &"8",
                &"--warmup-steps",
                &"20",
                &"--max-steps",
                &args.steps,
                &"--seed",
                &args.seed,
                &"--test-fraction",
                &TEST_FRACTION,
                &"--out",
                &model.display(),
            ]),
            super::train::run,
        )?;
        lost |= outcome == Outcome::LostData;
    }
    let outcome = step(
        ctx,
        &format!("5/{TOTAL} score like the paper's tables (test split), with plots"),
        &words(&[
            &"score",
            &collided.display(),
            &"--models",
            &dce_model.display(),
            &vae_model.display(),
            &"--latent-dims",
            &"32,64,128,256",
            &"--test-fraction",
            &TEST_FRACTION,
            &"--grid-latent",
            &args.latent,
            &"--json",
            &json.display(),
            &"--markdown",
            &markdown.display(),
            &"--csv",
            &csv.display(),
            &"--plots",
            &plots.display(),
        ]),
        super::score::run,
    )?;
    lost |= outcome == Outcome::LostData;
    // The shipped models (hours of training, calibrated margins) on the same test frames.
    let shipped = shipped_dir(args.shipped.as_ref());
    let (shipped_json, shipped_md, shipped_plots) = (
        dir.join("score-shipped.json"),
        dir.join("score-shipped.md"),
        dir.join("plots-shipped"),
    );
    match &shipped {
        Some(d) => {
            let mut command = words(&[
                &"score",
                &collided.display(),
                &"--models",
                &d.join(SHIPPED_DCE).display(),
                &d.join(SHIPPED_VAE).display(),
            ]);
            // The DCEs of the other latent sizes where the folder has them (an older samples
            // folder has not).
            command.extend(
                SHIPPED_DCE_OTHERS
                    .iter()
                    .map(|f| d.join(f))
                    .filter(|p| p.exists())
                    .map(|p| p.display().to_string()),
            );
            command.extend(words(&[
                &"--latent-dims",
                &"32,64,128,256",
                &"--test-fraction",
                &TEST_FRACTION,
                &"--grid-latent",
                &64,
                &"--json",
                &shipped_json.display(),
                &"--markdown",
                &shipped_md.display(),
                &"--plots",
                &shipped_plots.display(),
            ]));
            let outcome = step(
                ctx,
                &format!("6/{TOTAL} score the shipped models ({}) on the same test split", d.display()),
                &command,
                super::score::run,
            )?;
            lost |= outcome == Outcome::LostData;
        }
        None => ctx.say(format!(
            "\n== 6/{TOTAL} shipped models: not found (looked in samples/ and {}/samples; give --shipped DIR)",
            env!("CARGO_MANIFEST_DIR")
        )),
    }
    #[cfg(feature = "rerun")]
    let recording = {
        let rrd = dir.join("demo.rrd");
        // The recording shows the shipped models where they are there: a DCE that sees obstacles.
        let (dce_shown, vae_shown, latent) = match &shipped {
            Some(d) => (d.join(SHIPPED_DCE), d.join(SHIPPED_VAE), 64),
            None => (dce_model.clone(), vae_model.clone(), args.latent),
        };
        let outcome = step(
            ctx,
            &format!("7/{TOTAL} rerun recording of the first {RECORDED_FRAMES} frames (open with: rerun {})", rrd.display()),
            &words(&[
                &"view",
                &collided.display(),
                &"--model",
                &dce_shown.display(),
                &"--vae",
                &vae_shown.display(),
                &"--latent",
                &latent,
                &"--max-frames",
                &RECORDED_FRAMES,
                &"--save",
                &rrd.display(),
            ]),
            super::view::run,
        )?;
        lost |= outcome == Outcome::LostData;
        rrd
    };

    let mut written = vec![
        (synth_log.clone(), "synthetic depth log (ROS 2 Image + CameraInfo)"),
        (collided.clone(), "the same log with <topic>/collision images"),
        (dce_model.clone(), "the DCE (depth -> collision image); try: dce encode collided.mcap out.mcap --model ..."),
        (vae_model.clone(), "the vanilla VAE (depth -> depth)"),
        (json.clone(), "scores as JSON"),
        (markdown.clone(), "both tables next to the paper's numbers"),
        (csv.clone(), "scores as CSV"),
        (plots.clone(), "MSE and over-claim charts, image grids (frame_*.png)"),
        (shipped_json.clone(), "scores of the shipped models (samples/), raw and with margins"),
        (shipped_md.clone(), "the same as tables"),
        (shipped_plots.clone(), "the shipped models' charts and image grids"),
    ];
    #[cfg(feature = "rerun")]
    written.push((
        recording,
        "rerun recording: depth, truth, reconstructions, error maps, latents, scores",
    ));
    written.retain(|(p, _)| p.exists());
    ctx.say(format!(
        "\ndemo finished in {:.0} s; everything is in {}:",
        started.elapsed().as_secs_f64(),
        dir.display()
    ));
    let width = written
        .iter()
        .map(|(p, _)| p.display().to_string().len())
        .max()
        .unwrap_or(0);
    for (path, what) in &written {
        println!("  {:<width$}  {}", path.display().to_string(), what);
    }
    println!(
        "The demo's own models trained for only {} steps: they show training, not the method; the \
         shipped models (score-shipped.md) show what a few CPU-hours on 11k yard frames and 200k+ fresh synthetic ones give (samples/README.md).",
        args.steps
    );
    Ok(Outcome::lost_if(lost))
}
