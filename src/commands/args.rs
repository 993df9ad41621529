//! Argument types several commands share (clap): rerun streaming, the model kind, the input
//! hole handling and the collision method, each as clap sees a library type (the reading
//! options, `ReadArgs`, live beside what they resolve to, in `crate::log`).

use clap::Args;

use crate::model::calibration::{Allocation, Inflate, Margins, Promise, DEFAULT_BAND_EDGES_M};

/// `--rerun-save FILE.rrd` / `--rerun-connect [URL]`: stream what a command computes to the
/// rerun viewer as it goes, with the entities and timelines of `dce view` (`dce::view`).
#[derive(Debug, Clone, Default, Args)]
pub struct RerunArgs {
    /// Also stream to this .rrd file as the command goes (written atomically when it ends;
    /// needs dce built with the `rerun` feature, the default).
    #[arg(
        long = "rerun-save",
        value_name = "FILE.rrd",
        conflicts_with = "rerun_connect"
    )]
    pub rerun_save: Option<std::path::PathBuf>,
    /// Also stream to a running rerun viewer over gRPC
    /// [default URL: rerun+http://127.0.0.1:9876/proxy].
    #[arg(
        long = "rerun-connect",
        value_name = "URL",
        num_args = 0..=1,
        default_missing_value = ""
    )]
    pub rerun_connect: Option<String>,
}

impl RerunArgs {
    /// Whether a sink was asked for.
    pub fn wanted(&self) -> bool {
        self.rerun_save.is_some() || self.rerun_connect.is_some()
    }

    /// An error when a sink was asked for but this build has no rerun support.
    pub fn check_available(&self) -> Result<(), String> {
        if self.wanted() && !cfg!(feature = "rerun") {
            return Err(
                "--rerun-save/--rerun-connect: this dce was built without rerun support \
                 (cargo feature `rerun`, on by default); rebuild without --no-default-features"
                    .to_string(),
            );
        }
        Ok(())
    }

    /// The recorder that the workers of a rewrite (`dce collide`, `dce encode`) of `input` share,
    /// `None` when no sink was asked for; a `--rerun-save` onto `input` is refused.
    #[cfg(feature = "rerun")]
    pub fn recorder_beside(
        &self,
        input: &std::path::Path,
        blueprint: rerun::blueprint::Blueprint,
        limits: crate::RangeLimits,
    ) -> crate::Result<Option<crate::view::SharedRecorder>> {
        self.sink_avoiding(&[input.to_path_buf()], "the input log")?
            .map(|sink| crate::view::SharedRecorder::new(&sink, blueprint, limits))
            .transpose()
    }

    /// The sink asked for (`None`: neither option), refusing a `--rerun-save` that names one of
    /// `inputs` (`what` they are, for the error: "the input log", "training data").
    #[cfg(feature = "rerun")]
    pub fn sink_avoiding(
        &self,
        inputs: &[std::path::PathBuf],
        what: &str,
    ) -> crate::Result<Option<crate::view::Sink>> {
        use crate::view::{same_file, Sink};
        Ok(match (&self.rerun_save, &self.rerun_connect) {
            (Some(p), _) => {
                if let Some(d) = inputs.iter().find(|d| same_file(p, d)) {
                    return Err(crate::Error::usage(format!(
                        "--rerun-save {}: that is {what} ({}); dce never overwrites its input",
                        p.display(),
                        d.display()
                    )));
                }
                Some(Sink::Save(p.clone()))
            }
            (None, Some(url)) => Some(Sink::Connect((!url.is_empty()).then(|| url.clone()))),
            (None, None) => None,
        })
    }
}

/// The model to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    /// Depth in, collision image out (the paper's DCE).
    Dce,
    /// Depth in, depth out (the vanilla VAE baseline).
    Vae,
}

impl From<KindArg> for crate::model::ModelKind {
    fn from(k: KindArg) -> Self {
        match k {
            KindArg::Dce => crate::model::ModelKind::Dce,
            KindArg::Vae => crate::model::ModelKind::Vae,
        }
    }
}

/// `--input-holes`, as clap sees [`crate::model::InputHoles`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InputHolesArg {
    Fill,
    Mark,
}

impl From<InputHolesArg> for crate::model::InputHoles {
    fn from(a: InputHolesArg) -> Self {
        match a {
            InputHolesArg::Fill => crate::model::InputHoles::Fill,
            InputHolesArg::Mark => crate::model::InputHoles::Mark,
        }
    }
}

/// `--method`, as clap sees [`crate::collision::CollisionMethod`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    Exact,
    Paper,
}

impl From<MethodArg> for crate::collision::CollisionMethod {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Exact => crate::collision::CollisionMethod::Exact,
            MethodArg::Paper => crate::collision::CollisionMethod::Paper,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::RerunArgs;

    #[test]
    fn rerun_flags_are_an_error_only_without_the_feature() {
        let none = RerunArgs::default();
        assert!(none.check_available().is_ok());
        let save = RerunArgs {
            rerun_save: Some("x.rrd".into()),
            rerun_connect: None,
        };
        let connect = RerunArgs {
            rerun_save: None,
            rerun_connect: Some(String::new()),
        };
        for args in [save, connect] {
            assert!(args.wanted());
            let result = args.check_available();
            #[cfg(feature = "rerun")]
            assert_eq!(result, Ok(()));
            #[cfg(not(feature = "rerun"))]
            {
                let e = result.unwrap_err();
                assert!(
                    e.contains("without rerun support") && e.contains("`rerun`"),
                    "{e}"
                );
            }
        }
    }
}

/// How `dce calibrate` and `dce adapt` turn calibration frames into margins: the bands, the
/// inflation, the promise's tolerance and allocation, and the rule (all but alpha, whose
/// default differs between the two).
#[derive(Debug, Clone, Args)]
pub struct MarginArgs {
    /// Lower edges of the bands of predicted distance, metres, from 0.
    #[arg(long, value_delimiter = ',', value_name = "M,M,...")]
    pub bands: Option<Vec<f32>>,
    /// Spread each predicted obstacle over this many pixels of the model's input around it
    /// before the margins (a square minimum filter), or `auto`: try 0, 1, 2, 4, 8 and 16 and
    /// keep the one whose calibrated output has the lowest MSE (margins from the even frames,
    /// scored on the odd ones).
    #[arg(long, default_value = "auto", value_name = "PX|auto", value_parser = str::parse::<Inflate>)]
    pub inflate: Inflate,
    /// The promise is about claims more than this many metres above the truth (the
    /// over-claim dce scores and audits count).
    #[arg(long, default_value_t = 0.05, value_name = "M")]
    pub tolerance: f32,
    /// How alpha is shared among the bands of predicted distance: `global` (at most alpha of a
    /// frame's pixels over-claim, by conformal risk control over frames; each band's share
    /// chosen for the least squared error, so far, heavy-tailed bands take more of it and near
    /// ones less) or `per-band` (every band at most alpha of its pixels).
    #[arg(long, default_value = "global", value_name = "HOW", value_parser = str::parse::<Allocation>)]
    pub allocate: Allocation,
    /// What the margins are taken from: `band` (one margin per band of the mean), `lower`
    /// (the lower-quantile head's image less a margin per band), `scaled` (the mean less a
    /// margin that scales with the head's gap to it), or `auto`: every rule the model can use
    /// (band alone without a head), the lowest MSE on the odd frames kept.
    #[arg(long, default_value = "auto", value_name = "RULE", value_parser = str::parse::<Margins>)]
    pub margins: Margins,
}

impl MarginArgs {
    /// The promise these options make at `alpha`.
    pub fn promise(&self, alpha: f64) -> Promise {
        Promise {
            alpha,
            tolerance_m: self.tolerance,
            allocation: self.allocate,
        }
    }

    /// The band edges asked for, or dce's default.
    pub fn band_edges_m(&self) -> Vec<f32> {
        self.bands
            .clone()
            .unwrap_or_else(|| DEFAULT_BAND_EDGES_M.to_vec())
    }
}
