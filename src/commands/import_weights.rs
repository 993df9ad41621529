//! `dce import-weights MODEL.pth OUT.safetensors [--model dce|vae] [--preset paper|small]`:
//! a PyTorch checkpoint of this network (such as the authors' published weights) as a dce model.
//!
//! The state dict is read with candle's pickle reader, `module.` prefixes (DataParallel) are
//! stripped, the latent size comes from the shapes, and every tensor is checked against the
//! network before anything is written. See [`crate::model::pth`].

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::model::{io, pth, ModelKind, ModelMeta, Preset};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The PyTorch checkpoint (a state dict saved with torch.save).
    pub input: PathBuf,
    /// The dce model file to write.
    pub output: PathBuf,
    /// What the weights were trained for: dce (depth -> collision image) or vae (depth -> depth).
    #[arg(long = "model", value_enum, default_value = "dce")]
    pub kind: super::args::KindArg,
    /// Input size the weights were trained at: paper, small or WIDTHxHEIGHT [default: inferred
    /// from the decoder's first layer, paper or small].
    #[arg(long, value_name = "PRESET")]
    pub preset: Option<String>,
    /// Robot radius in metres of the collision images the weights were trained on
    /// [default: 0.2, the paper's, for a DCE].
    #[arg(long, value_name = "M")]
    pub robot_radius: Option<f32>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// What an import wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImportSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub kind: ModelKind,
    pub preset: String,
    pub latent: usize,
    pub parameters: usize,
    pub ignored: Vec<String>,
    pub pth_sha256: String,
    pub model_id: String,
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let preset = args
        .preset
        .as_deref()
        .map(Preset::parse)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let imported = pth::import(&args.input, preset)
        .with_context(|| format!("importing {}", args.input.display()))?;
    let kind = ModelKind::from(args.kind);
    let (w, h) = imported.preset.size();
    let meta = ModelMeta {
        kind,
        preset: imported.preset,
        latent: imported.latent,
        input_width: w,
        input_height: h,
        robot_radius_m: match kind {
            ModelKind::Dce => Some(args.robot_radius.unwrap_or(0.2)),
            ModelKind::Vae => args.robot_radius,
        },
        collision_method: None,
        limits: ctx.limits,
        training_data: format!("imported:{}", imported.sha256),
        dce_version: crate::VERSION.to_string(),
        logvar_bound: None,
        calibration: None,
        // The paper's preprocessing, which a PyTorch checkpoint of its network was trained with.
        input_holes: crate::model::InputHoles::Mark,
        target_scale: 1.0,
    };
    let params = imported.network.params();
    io::write(&args.output, &meta, &params, &BTreeMap::new())?;
    let model_id = io::model_id(
        &std::fs::read(&args.output)
            .with_context(|| format!("reading back {}", args.output.display()))?,
    );
    let summary = ImportSummary {
        input: args.input.clone(),
        output: args.output.clone(),
        kind,
        preset: imported.preset.name(),
        latent: imported.latent,
        parameters: imported.network.arch().parameter_count(),
        ignored: imported.ignored.clone(),
        pth_sha256: imported.sha256.clone(),
        model_id,
    };
    ctx.say(format!(
        "{} -> {}: {} model, preset {} ({w}x{h}), latent {}, {} parameters, id {}",
        args.input.display(),
        args.output.display(),
        kind,
        summary.preset,
        summary.latent,
        summary.parameters,
        summary.model_id
    ));
    if !summary.ignored.is_empty() {
        ctx.say(format!(
            "left out (not part of the network): {}",
            summary.ignored.join(", ")
        ));
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(Outcome::Success)
}
