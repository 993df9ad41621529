//! `dce encode IN OUT.mcap --model MODEL [--depth-topic T] [--no-recon]`: the latent code (and
//! the reconstruction) of every depth frame, added to a copy of the log.
//!
//! For each depth frame on `T`: `<T>/latent` (mean and log-variance, the source header and the
//! model id) and, unless `--no-recon`, `<T>/collision_recon` for a DCE (`<T>/depth_recon` for a
//! VAE): 32FC1 metres at the frame's size (the network's output resized back, nearest).
//! Everything else is copied record for record ([`crate::log::rewrite`]).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::log::ReadArgs;
use crate::log::{rewrite, Derived, Input, InputKind, Log};
use crate::model::{resize_nearest, Model};
use crate::RangeLimits;

/// The channel suffix of a calibrated DCE's conservative reconstruction.
pub const CONSERVATIVE_SUFFIX: &str = "collision_conservative";
/// The channel suffix of `--audit`'s per-frame records.
pub const AUDIT_SUFFIX: &str = "audit";

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The log to read (MCAP or bag).
    pub input: PathBuf,
    /// The MCAP file to write (replaced atomically if it exists).
    pub output: PathBuf,
    /// The model file (from `dce train` or `dce import-weights`).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub model: PathBuf,
    /// Write only the latents, no reconstruction images.
    #[arg(long)]
    pub no_recon: bool,
    /// Also write `<T>/collision_conservative`: the DCE's reconstruction less the free-space
    /// margins stored by `dce calibrate` (over-claims at most its alpha per distance band).
    #[arg(long, conflicts_with = "no_recon")]
    pub conservative: bool,
    /// Check every frame against its exact collision image (computed from the frame itself, no
    /// labels needed): the over-claim of the reconstruction (and with --conservative of the
    /// conservative image) per frame on `<T>/audit` (dce.CollisionAudit, JSON), in the summary and
    /// --json, and a warning naming the bands when the model's promised rate does not hold here.
    #[arg(long, conflicts_with = "no_recon")]
    pub audit: bool,
    /// With --conservative: follow the stream's shift with an online margin (adaptive conformal
    /// inference): after each frame the margin offset moves by RATE metres times its audited
    /// over-claim minus alpha, so the long-run rate stays near alpha. Frames are then taken one
    /// at a time, as a robot would. Implies --audit.
    #[arg(long, value_name = "RATE_M", requires = "conservative", num_args = 0..=1, default_missing_value = "3")]
    pub adaptive: Option<f64>,
    /// Encode on the CPU even when dce was built with CUDA and a GPU is there.
    #[arg(long)]
    pub cpu: bool,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub batch: super::batch::BatchArgs,
    /// The `dce.batch` record of this output (batch mode sets it).
    #[arg(skip)]
    pub batch_record: Option<BTreeMap<String, String>>,
    #[command(flatten)]
    pub rerun: super::args::RerunArgs,
}

/// What an encode run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EncodeSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub model: PathBuf,
    pub model_id: String,
    pub kind: crate::model::ModelKind,
    pub latent: usize,
    pub frames: u64,
    pub messages_added: u64,
    pub skipped: u64,
    pub seconds: f64,
    pub ms_per_frame: f64,
    pub lost: Vec<String>,
    /// With --audit: the log's over-claim against the exact collision images, and the verdict.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub audit: Option<crate::audit::LogAudit>,
    /// With --adaptive: the online margin at the end of the log.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub online_margin: Option<crate::audit::OnlineMargin>,
}

/// One log, or with a folder (prefix) as input every log under it ([`super::batch`]).
pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    // What the input is, decided here once and passed down: nothing below asks again.
    let input = Input::resolve(&args.input);
    if !matches!(&input, Ok(i) if i.kind() == InputKind::Folder) {
        super::batch::check_single(&args.batch)?;
        let (outcome, value) = run_resolved(args, input, ctx)?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&value)?);
        }
        return Ok(outcome);
    }
    let model_sha =
        crate::model::data::content_id_hex(&crate::model::data::content_id(&args.model)?);
    let mut options = format!(
        "model_sha256={model_sha} no_recon={} conservative={} read={:?} limits={:?} strict={} recover={}",
        args.no_recon, args.conservative, args.read, ctx.limits, ctx.strict, ctx.recover
    );
    // Only when asked, so outputs made before these options existed are still found.
    if args.audit || args.adaptive.is_some() {
        options.push_str(&format!(
            " audit={} adaptive={:?}",
            args.audit, args.adaptive
        ));
    }
    let batch = super::batch::Batch {
        command: "encode",
        input: &args.input,
        output: &args.output,
        args: &args.batch,
        json: args.json,
        options,
        keep: &|_| true,
    };
    super::batch::run(batch, ctx, &|job, record| {
        let mut a = args.clone();
        a.input = job.input.clone();
        a.output = job.output.clone();
        a.batch_record = Some(record);
        run_resolved(&a, Input::resolve(&job.input), ctx)
    })
}

/// One log, or the error of an input that is not there: a local one is refused by the check
/// of the output against it, with the io error it always gave, before the model is read.
fn run_resolved(
    args: &Args,
    input: crate::Result<Input>,
    ctx: &Context,
) -> anyhow::Result<(Outcome, serde_json::Value)> {
    match input {
        Ok(input) => run_file(args, &input, ctx),
        Err(e) => {
            rewrite::check_not_input(&args.input, &args.output)?;
            Err(anyhow::Error::new(e).context(encoding(args)))
        }
    }
}

/// What an error of the rewrite (or of opening its input) happened in.
fn encoding(args: &Args) -> String {
    format!(
        "encoding {} to {}",
        args.input.display(),
        args.output.display()
    )
}

/// One log, `input` resolved from `args.input`.
pub fn run_file(
    args: &Args,
    input: &Input,
    ctx: &Context,
) -> anyhow::Result<(Outcome, serde_json::Value)> {
    let started = Instant::now();
    let output = rewrite::Output::new(input.location(), &args.output)?;
    let device = crate::model::pick_device(args.cpu);
    let model = Model::load_on(&args.model, &device)?;
    let meta = model.meta().clone();
    // The network was trained with its own range limits: read the log with those, unless the
    // user asked for others on purpose (then the preprocessing would not match).
    if ctx.limits != RangeLimits::default() && ctx.limits != meta.limits {
        anyhow::bail!(
            "--min-range/--max-range {}/{} differ from the model's {}/{} ({}); leave them out to use the model's",
            ctx.limits.min_m,
            ctx.limits.max_m,
            meta.limits.min_m,
            meta.limits.max_m,
            args.model.display()
        );
    }
    let mut opts = ctx.read_options(&args.read)?;
    opts.limits = meta.limits;
    // A DCE's reconstruction beside collision images made for another robot or range would
    // invite a wrong comparison: say so (the latents themselves do not depend on them).
    if meta.kind == crate::model::ModelKind::Dce {
        if let Some(record) = crate::log::summary_metadata(input, "dce.collision")? {
            let value = |k: &str| record.get(k).and_then(|v| v.parse::<f32>().ok());
            for (what, key, model_value) in [
                ("robot radius", "robot_radius_m", meta.robot_radius_m),
                ("min range", "min_range_m", Some(meta.limits.min_m)),
                ("max range", "max_range_m", Some(meta.limits.max_m)),
            ] {
                if let (Some(m), Some(d)) = (model_value, value(key)) {
                    if (m - d).abs() > 1e-6 {
                        ctx.say(format!(
                            "note: {}'s collision images were made with {what} {d} m, the model {} was trained with {m} m: \
                             its {} is for the model's robot, not the log's",
                            args.input.display(),
                            args.model.display(),
                            meta.kind.reconstruction_suffix()
                        ));
                    }
                }
            }
        }
    }
    let calibration = match (args.conservative, &meta.calibration) {
        (false, _) => None,
        (true, Some(c)) => Some(c.clone()),
        (true, None) => anyhow::bail!(
            "--conservative: {} has no free-space margins; make them with `dce calibrate {} CALIBRATION_LOGS -o CALIBRATED.safetensors`",
            args.model.display(),
            args.model.display()
        ),
    };
    let audit_on = args.audit || args.adaptive.is_some();
    if let Some(rate) = args.adaptive {
        if !(rate.is_finite() && rate > 0.0) {
            anyhow::bail!("--adaptive {rate}: the rate must be a positive number of metres");
        }
    }
    if audit_on && meta.kind != crate::model::ModelKind::Dce {
        anyhow::bail!(
            "--audit: {} is a {}; the audit checks a DCE's collision reconstruction against the exact collision image",
            args.model.display(),
            meta.kind
        );
    }
    let robot = crate::collision::RobotShape::cube(meta.robot_radius_m.unwrap_or(0.2))?;
    let band_edges: Vec<f32> = match &calibration {
        Some(c) => c.band_edges_m.clone(),
        None => crate::audit::DEFAULT_BAND_EDGES_M.to_vec(),
    };
    // (log time, topic, audit) of every frame, in whatever order the workers finish.
    let audits: std::sync::Mutex<Vec<(u64, String, crate::audit::FrameAudit)>> =
        std::sync::Mutex::new(Vec::new());
    // The online margin: read by a frame, updated from its audit (`pending`) before the next
    // frame is transformed (batches of one frame).
    let online = match (args.adaptive, &calibration) {
        (Some(rate), Some(c)) => Some(std::sync::Mutex::new(crate::audit::OnlineMargin::new(
            c.alpha,
            rate,
            c.margins_m.iter().fold(0.0f32, |a, m| a.max(*m)) as f64,
            meta.limits.max_m as f64,
        ))),
        _ => None,
    };
    let pending: std::sync::Mutex<Vec<(u64, String, f64)>> = std::sync::Mutex::new(Vec::new());
    let recon_suffix = meta.kind.reconstruction_suffix().to_string();
    let model_id = model.id().to_string();
    let with_recon = !args.no_recon;
    args.rerun.check_available().map_err(anyhow::Error::msg)?;
    // Opened once, here (where the rewrite opened it before, so the errors come in the same
    // order): the rerun blueprint's topics and the rewrite share its index.
    let log = Log::open_input(input).with_context(|| encoding(args))?;
    // The reconstruction's entity under `T/camera` and what it is scored against, as in `dce view`.
    #[cfg(feature = "rerun")]
    let (view_layer, view_truth) = crate::view::reconstruction_layer(meta.kind);
    #[cfg(feature = "rerun")]
    let recorder = match args.rerun.wanted() {
        true => {
            let topics = crate::view::depth_topics(&log, &opts)?;
            let mut layers: Vec<String> = if with_recon {
                vec![view_layer.to_string()]
            } else {
                Vec::new()
            };
            if calibration.is_some() {
                layers.push(crate::view::CONSERVATIVE_LAYER.to_string());
            }
            args.rerun.recorder_beside(
                &args.input,
                crate::view::blueprint(&topics, &layers, &[meta.kind.name().to_string()]),
                meta.limits,
            )?
        }
        false => None,
    };
    let transform = |frame: &crate::log::DepthFrame| -> crate::Result<Vec<Derived>> {
        let mut out = Vec::with_capacity(2);
        if with_recon {
            // The audit's truth needs only the depth: it is made beside the network's pass.
            let (e, truth) = rayon::join(
                || model.encode_one(&frame.image),
                || {
                    audit_on.then(|| {
                        crate::collision::collision_image(
                            &frame.image,
                            &frame.intrinsics,
                            &robot,
                            crate::collision::CollisionMethod::Exact,
                            meta.limits,
                        )
                    })
                },
            );
            let e = e?;
            out.push(Derived::Latent {
                suffix: "latent".into(),
                model_id: model_id.clone(),
                mean: e.mean,
                log_variance: e.log_variance,
            });
            let metres = resize_nearest(
                &e.reconstruction_m,
                model.input_size(),
                (frame.image.width, frame.image.height),
            );
            let offset = online
                .as_ref()
                .and_then(|o| o.lock().ok().map(|o| o.clone()));
            let conservative = match calibration.as_ref() {
                Some(c) => {
                    let fixed = resize_nearest(
                        &c.conservative(
                            &e.reconstruction_m,
                            e.lower_m.as_deref(),
                            model.input_size().0 as usize,
                        )?,
                        model.input_size(),
                        (frame.image.width, frame.image.height),
                    );
                    Some(match &offset {
                        Some(o) => o.apply(&fixed, &metres),
                        None => fixed,
                    })
                }
                None => None,
            };
            if let Some(truth) = truth {
                let audit = crate::audit::FrameAudit {
                    reconstruction: crate::audit::OverClaim::of(
                        &metres,
                        &truth.depth_m,
                        &band_edges,
                    ),
                    conservative: conservative
                        .as_ref()
                        .map(|c| crate::audit::OverClaim::of(c, &truth.depth_m, &band_edges)),
                };
                let mut fields = serde_json::Map::new();
                fields.insert("model_id".into(), model_id.clone().into());
                fields.insert("robot_radius_m".into(), robot.half_size_m().into());
                fields.insert("band_edges_m".into(), serde_json::json!(band_edges));
                fields.insert(
                    "alpha".into(),
                    serde_json::json!(calibration.as_ref().map(|c| c.alpha)),
                );
                fields.insert(
                    "reconstruction".into(),
                    serde_json::json!(audit.reconstruction),
                );
                fields.insert("conservative".into(), serde_json::json!(audit.conservative));
                if let Some(o) = &offset {
                    fields.insert("margin_offset_m".into(), o.offset_m.into());
                }
                if let (Some(_), Some(c)) = (&offset, &audit.conservative) {
                    if let Ok(mut p) = pending.lock() {
                        p.push((frame.log_time_ns, frame.topic.clone(), c.over_5cm));
                    }
                }
                out.push(Derived::Record {
                    suffix: AUDIT_SUFFIX.into(),
                    kind: crate::msg::SchemaKind::Audit,
                    fields,
                });
                if let Ok(mut all) = audits.lock() {
                    all.push((frame.log_time_ns, frame.topic.clone(), audit));
                }
            }
            out.push(Derived::Image {
                suffix: recon_suffix.clone(),
                metres,
            });
            if let Some(c) = conservative {
                out.push(Derived::Image {
                    suffix: CONSERVATIVE_SUFFIX.into(),
                    metres: c,
                });
            }
        } else {
            let (mut m, mut lv) = model.encode(std::slice::from_ref(&frame.image))?;
            let (Some(mean), Some(log_variance)) = (m.pop(), lv.pop()) else {
                return Err(crate::Error::Model("the encoder returned no latent".into()));
            };
            out.push(Derived::Latent {
                suffix: "latent".into(),
                model_id: model_id.clone(),
                mean,
                log_variance,
            });
        }
        #[cfg(feature = "rerun")]
        if let Some(rec) = &recorder {
            let mut view = crate::view::FrameView {
                topic: &frame.topic,
                index: frame.index,
                log_time_ns: frame.log_time_ns,
                intrinsics: &frame.intrinsics,
                depth: &frame.image,
                collision: None,
                layers: Vec::new(),
                latents: Vec::new(),
            };
            for d in &out {
                match d {
                    Derived::Image { metres, suffix } => view.layers.push(crate::view::Layer {
                        name: if suffix == CONSERVATIVE_SUFFIX {
                            crate::view::CONSERVATIVE_LAYER.to_string()
                        } else {
                            view_layer.to_string()
                        },
                        metres,
                        truth: view_truth,
                    }),
                    Derived::Latent { mean, .. } => {
                        view.latents.push((meta.kind.name().to_string(), mean))
                    }
                    // The audit is in the log and the summary, not an image to show.
                    Derived::Record { .. } => {}
                }
            }
            rec.log_frame(&view)?;
        }
        Ok(out)
    };
    let mut record = BTreeMap::new();
    record.insert("model".to_string(), args.model.display().to_string());
    record.insert("model_id".to_string(), model_id.clone());
    record.insert("kind".to_string(), meta.kind.name().to_string());
    record.insert("preset".to_string(), meta.preset.name());
    record.insert("latent".to_string(), meta.latent.to_string());
    record.insert("training_data".to_string(), meta.training_data.clone());
    let recon = with_recon.then(|| recon_suffix.clone());
    record.insert("reconstruction".to_string(), recon.unwrap_or("none".into()));
    if let Some(c) = &calibration {
        record.insert(
            "conservative".to_string(),
            format!("{CONSERVATIVE_SUFFIX} (alpha {})", c.alpha),
        );
    }
    if audit_on {
        record.insert(
            "audit".to_string(),
            format!("{AUDIT_SUFFIX} (dce.CollisionAudit)"),
        );
    }
    if let Some(rate) = args.adaptive {
        record.insert("adaptive_rate_m".to_string(), rate.to_string());
    }
    record.insert("dce_version".to_string(), crate::VERSION.to_string());
    let mut metadata = vec![("dce.encode".to_string(), record)];
    if let Some(record) = &args.batch_record {
        metadata.push((super::batch::META_BATCH.to_string(), record.clone()));
    }
    let progress = ctx.progress(None, "encoding");
    let after_batch = || {
        let (Some(online), Ok(mut p)) = (&online, pending.lock()) else {
            return;
        };
        p.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
        if let Ok(mut o) = online.lock() {
            for (_, _, rate) in p.drain(..) {
                o.update(rate);
            }
        }
    };
    let summary = rewrite::rewrite_in_batches(
        &log,
        &output,
        &opts,
        &metadata,
        &transform,
        // The online margin follows every frame; fixed margins leave frames in parallel batches.
        rewrite::Batches {
            frames: if online.is_some() {
                1
            } else {
                rewrite::BATCH_FRAMES
            },
            after: &after_batch,
        },
        &progress,
    )
    .with_context(|| encoding(args))?;
    progress.finish_and_clear();
    #[cfg(feature = "rerun")]
    if let Some(rec) = recorder {
        if let Some(p) = rec.finish().context("finishing the rerun recording")? {
            ctx.say(format!("rerun recording saved to {}", p.display()));
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let audit = audit_on.then(|| {
        let mut all = audits.into_inner().unwrap_or_default();
        all.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
        let frames: Vec<_> = all.into_iter().map(|(_, _, a)| a).collect();
        crate::audit::LogAudit::of_bands(
            &frames,
            calibration.as_ref().map(|c| c.alpha),
            calibration.as_ref().and_then(|c| c.band_alpha.as_deref()),
            &band_edges,
        )
    });
    let online = online.and_then(|o| o.into_inner().ok());
    let out = EncodeSummary {
        input: args.input.clone(),
        output: args.output.clone(),
        model: args.model.clone(),
        model_id,
        kind: meta.kind,
        latent: meta.latent,
        frames: summary.frames,
        messages_added: summary.messages_added,
        skipped: summary.skipped.len() as u64,
        seconds,
        ms_per_frame: if summary.frames > 0 {
            seconds * 1e3 / summary.frames as f64
        } else {
            0.0
        },
        lost: summary.lost.clone(),
        audit,
        online_margin: online.clone(),
    };
    ctx.say(format!(
        "{} -> {}: {} frames encoded with {} model {} (latent {}, {}), {} messages added, {:.1} s ({:.1} ms/frame)",
        args.input.display(),
        args.output.display(),
        out.frames,
        meta.kind,
        out.model_id,
        meta.latent,
        if with_recon { format!("with {recon_suffix}") } else { "no reconstruction".into() },
        out.messages_added,
        seconds,
        out.ms_per_frame
    ));
    if let Some(a) = &out.audit {
        say_audit(ctx, args, a);
    }
    if let Some(o) = &out.online_margin {
        ctx.say(format!(
            "online margin: {} updates at {} m per unit of over-claim; the margins end {:+.2} m from the calibrated ones",
            o.updates, o.rate_m, o.offset_m
        ));
    }
    for (topic, t, reason) in summary.skipped.iter().take(5) {
        ctx.say(format!("skipped: {topic} at {t} ns: {reason}"));
    }
    for lost in &summary.lost {
        ctx.say(format!("lost: {lost}"));
    }
    let value = serde_json::to_value(&out)?;
    Ok((
        if summary.skipped.is_empty() && summary.lost.is_empty() {
            Outcome::Success
        } else {
            Outcome::LostData
        },
        value,
    ))
}

/// The audit in words: the rates reached and, when a calibrated model's promise does not hold
/// on this log, which bands and what to run.
fn say_audit(ctx: &Context, args: &Args, a: &crate::audit::LogAudit) {
    let report = a.report(&args.input, &args.model);
    for line in report.lines {
        ctx.say(line);
    }
    if let Some(w) = report.warning {
        ctx.warn(w);
    }
}
