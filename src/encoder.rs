//! The collision encoder as a library: what a ROS 2 node, a planner or a training pipeline
//! links instead of running `dce encode`.
//!
//! An [`Encoder`] wraps a DCE model file (from `dce train`, `dce calibrate` or the shipped
//! `samples/dce-small-64.safetensors`). Per depth frame it gives the [`Latent`] (the model's
//! 32 or 64 numbers), the collision image decoded from it, the conservative image (the decoded
//! one less the model's calibrated free-space margins) and, from the frame alone, the exact
//! collision image to check either against. All images are [`CollisionImage`]s in metres at
//! the frame's size: the free distance along each pixel's ray, capped at the model's max range,
//! 0 where the input pixel was invalid.
//!
//! ```
//! use dce::encoder::Encoder;
//! use dce::log::{Log, ReadOptions};
//!
//! # fn main() -> dce::Result<()> {
//! let root = env!("CARGO_MANIFEST_DIR");
//! let encoder = Encoder::load(format!("{root}/samples/dce-small-64.safetensors"))?;
//! let log = Log::open(format!("{root}/samples/synth-4.mcap").as_ref())?;
//! let read = ReadOptions {
//!     limits: encoder.range_limits(),
//!     ..ReadOptions::default()
//! };
//! for item in log.frames(&read)? {
//!     let dce::log::FrameItem::Frame(frame) = item? else { continue };
//!     let latent = encoder.encode(&frame.image)?;
//!     assert_eq!(latent.mean.len(), encoder.latent_size());
//!     let (w, h) = (frame.image.width, frame.image.height);
//!     let free = encoder.conservative(&latent, w, h)?;
//!     let truth = encoder.exact_collision(&frame.image, &frame.intrinsics)?;
//!     assert_eq!(free.depth_m.len(), truth.depth_m.len());
//! }
//! # Ok(())
//! # }
//! ```
//!
//! Memory is one frame's images and the network's weights (about 17 MB in f32 for the small
//! preset); nothing grows with the length of a log. An `Encoder` is `Send + Sync`: share it
//! between threads behind an `Arc`.

use std::path::Path;

use crate::collision::{self, CollisionMethod, RobotShape};
use crate::model::{resize_nearest, Calibration, Model, ModelKind};
use crate::{CollisionImage, DepthImage, Error, Intrinsics, RangeLimits, Result};

/// A DCE model ready to encode depth frames and decode collision images.
#[derive(Debug)]
pub struct Encoder {
    model: Model,
    robot: RobotShape,
}

/// One frame's latent code: the encoder's posterior mean (what the decoder reads) and
/// log-variance (its uncertainty per dimension), tagged with the model that made it.
#[derive(Debug, Clone, PartialEq)]
pub struct Latent {
    pub mean: Vec<f32>,
    pub log_variance: Vec<f32>,
    /// The first 12 hex digits of the model file's SHA-256 (as `dce encode` writes with every
    /// latent): a latent only decodes with the model that made it.
    pub model_id: String,
}

impl Encoder {
    /// Loads a DCE model file. Errors name the file: not a dce model, a VAE (depth out, not
    /// collision images), weights that do not fit the metadata.
    pub fn load(path: impl AsRef<Path>) -> Result<Encoder> {
        let path = path.as_ref();
        Self::from_model(Model::load(path)?)
            .map_err(|e| Error::Model(format!("{}: {e}", path.display())))
    }

    /// An encoder from a model already loaded (e.g. on a GPU with [`Model::load_on`]).
    pub fn from_model(model: Model) -> Result<Encoder> {
        model.require_kind(ModelKind::Dce, "an Encoder")?;
        // Collision images of the training data were made for this robot; the exact images
        // to check against must be made for the same one.
        let robot = RobotShape::cube(model.meta().robot_radius_m.unwrap_or(0.0))?;
        Ok(Encoder { model, robot })
    }

    /// The model underneath (metadata, raw batch calls).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The id every [`Latent`] of this encoder carries.
    pub fn model_id(&self) -> &str {
        self.model.id()
    }

    /// Numbers per latent (32 or 64 for the shipped models).
    pub fn latent_size(&self) -> usize {
        self.model.meta().latent
    }

    /// The depth limits the model was trained with: read logs with these (depths beyond
    /// `max_m` are free out to `max_m`).
    pub fn range_limits(&self) -> RangeLimits {
        self.model.meta().limits
    }

    /// The robot the collision images are for (a cube of the training data's half-size).
    pub fn robot(&self) -> RobotShape {
        self.robot
    }

    /// The calibrated margins behind [`Encoder::conservative`], if the model has them; their
    /// `alpha` is the promised share of pixels that still over-claim by more than 5 cm on data
    /// like the calibration logs.
    pub fn calibration(&self) -> Option<&Calibration> {
        self.model.meta().calibration.as_ref()
    }

    /// Encodes one depth frame (any size: resized to the model's input, nearest).
    pub fn encode(&self, depth: &DepthImage) -> Result<Latent> {
        let (mut means, mut logvars) = self.model.encode(std::slice::from_ref(depth))?;
        Ok(Latent {
            mean: means.pop().unwrap_or_default(),
            log_variance: logvars.pop().unwrap_or_default(),
            model_id: self.model_id().to_string(),
        })
    }

    /// The collision image a latent stands for, at `width x height` (the frame's size; the
    /// model's input size gives the network's output as it is). Every pixel has a value:
    /// `dce encode` also writes 0 where the frame's own depth pixel was invalid.
    pub fn decode(&self, latent: &Latent, width: u32, height: u32) -> Result<CollisionImage> {
        let at_input = self.decode_at_input(latent)?;
        Ok(self.resized(&at_input, width, height))
    }

    /// The decoded collision image less the model's free-space margins (the same image
    /// `dce encode --conservative` writes): what a planner can trust at the calibration's
    /// alpha. An error when the model was never calibrated (`dce calibrate`).
    pub fn conservative(&self, latent: &Latent, width: u32, height: u32) -> Result<CollisionImage> {
        let calibration = self.calibration().ok_or_else(|| {
            Error::usage(format!(
                "model {} has no free-space margins: run `dce calibrate` on logs it never trained on first",
                self.model_id()
            ))
        })?;
        self.check_latent(latent)?;
        let decoded = self
            .model
            .decode_with_lower(std::slice::from_ref(&latent.mean))?
            .pop()
            .unwrap_or_default();
        let (w, _) = self.model.input_size();
        let conservative = calibration.conservative(
            &decoded.reconstruction_m,
            decoded.lower_m.as_deref(),
            w as usize,
        )?;
        Ok(self.resized(&conservative, width, height))
    }

    /// The exact collision image of a depth frame for this encoder's robot and range limits:
    /// the truth the decoded and conservative images approximate, computed from the frame
    /// itself (no labels). `intrinsics` must describe the frame's size.
    pub fn exact_collision(
        &self,
        depth: &DepthImage,
        intrinsics: &Intrinsics,
    ) -> Result<CollisionImage> {
        if (intrinsics.width, intrinsics.height) != (depth.width, depth.height) {
            return Err(Error::usage(format!(
                "intrinsics for {}x{} given with a {}x{} depth image",
                intrinsics.width, intrinsics.height, depth.width, depth.height
            )));
        }
        Ok(collision::collision_image(
            depth,
            intrinsics,
            &self.robot,
            CollisionMethod::Exact,
            self.range_limits(),
        ))
    }

    fn check_latent(&self, latent: &Latent) -> Result<()> {
        if latent.model_id != self.model_id() {
            return Err(Error::usage(format!(
                "a latent of model {} given to model {}: latents only decode with the model that made them",
                latent.model_id,
                self.model_id()
            )));
        }
        Ok(())
    }

    fn decode_at_input(&self, latent: &Latent) -> Result<Vec<f32>> {
        self.check_latent(latent)?;
        let mut out = self.model.decode(std::slice::from_ref(&latent.mean))?;
        Ok(out.pop().unwrap_or_default())
    }

    fn resized(&self, at_input: &[f32], width: u32, height: u32) -> CollisionImage {
        CollisionImage {
            width,
            height,
            depth_m: resize_nearest(at_input, self.model.input_size(), (width, height)),
        }
    }
}
