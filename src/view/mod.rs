//! Streaming comparisons to the rerun viewer: depth, collision images, reconstructions, signed
//! error maps, latents and per-frame scores, per depth stream and frame.
//!
//! [`Recorder`] owns one rerun recording and one sink ([`Sink`]: an `.rrd` file written
//! atomically, a running viewer over gRPC, or a viewer it spawns). Any command can stream with
//! it: `dce view` does; `collide --rerun-save` can call [`Recorder::log_frame`] with just the
//! depth and its collision image.
//!
//! Entities, for a depth topic `T` (its parts become entity path parts):
//! - `T`: `ViewCoordinates` RDF (static): the camera's optical frame (x right, y down, z forward).
//! - `T/points`: `Points3D`, the depth back-projected through the intrinsics, every
//!   [`Recorder::point_stride`]-th pixel in u and v, coloured by depth.
//! - `T/camera`: `Pinhole` (focal length, principal point, resolution). The images sit under it
//!   so that in a 3D view they appear in the camera's frustum, lined up with `T/points`:
//!   `T/camera/depth` (`DepthImage`, metres, no return at max range, invalid 0),
//!   `T/camera/collision` (the truth), and one `DepthImage` per reconstruction layer
//!   (`dce`, `vae/recon`, `vae/collision`, `fft`, `fft/collision`, `wavelet`, `wavelet/collision`).
//! - `T/camera/error/<layer>`: `Image` (RGB), reconstruction minus truth on a blue-white-red map
//!   from -[`ERROR_LIMIT_M`] to +[`ERROR_LIMIT_M`] (red: claims more free space than there is;
//!   dark grey: not scored).
//! - `T/latent/<model>`: `BarChart` of a model's latent mean.
//! - `T/metrics/<layer>/{mse_255,mae_m,over_claim}`: `Scalars` per frame ([`crate::metrics`]).
//!
//! Timelines: `message_log_time` (a timestamp, the MCAP log time in ns, the name rerun's own MCAP
//! importer uses) and `frame` (the frame's index in its stream). The SDK's own `log_time` is left
//! alone. A blueprint ([`blueprint`]) lays the images out side by side like the paper's figures.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rerun::blueprint::{
    BarChartView, Blueprint, ContainerLike, Grid, Horizontal, Spatial2DView, Spatial3DView, Tabs,
    TimeSeriesView, Vertical,
};
use rerun::{EntityPath, RecordingStream};

use crate::metrics::{ErrorSummary, ErrorSums};
use crate::plot::colormap::{viridis, Scale};
use crate::{DepthImage, Error, Intrinsics, PixelClass, RangeLimits, Result};

pub mod compare;
pub mod train;

/// The entity (under `T/camera`) of a model's reconstruction, and what it is compared with: a
/// DCE's against the collision image, a VAE's against the depth.
pub fn reconstruction_layer(kind: crate::model::ModelKind) -> (&'static str, Truth) {
    match kind {
        crate::model::ModelKind::Dce => ("dce", Truth::Collision),
        crate::model::ModelKind::Vae => ("vae/recon", Truth::Depth),
    }
}

/// The entity (under `T/camera`) of a calibrated DCE's reconstruction less its margins.
pub const CONSERVATIVE_LAYER: &str = "dce/conservative";
/// The rerun application id of every dce recording.
pub const APPLICATION_ID: &str = "dce";
/// The timeline of MCAP log times (timestamps, ns since the epoch).
pub const TIMELINE_LOG_TIME: &str = "message_log_time";
/// The timeline of frame indices within a stream.
pub const TIMELINE_FRAME: &str = "frame";
/// Signed errors beyond this many metres get the end colours of the error maps.
pub const ERROR_LIMIT_M: f32 = 2.0;
/// The default gRPC address of a viewer (`rerun` listens there).
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

/// Where a recording goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sink {
    /// An `.rrd` file, written to a temporary file in its folder and renamed on [`Recorder::finish`].
    Save(PathBuf),
    /// A running viewer (gRPC url; `None`: [`DEFAULT_CONNECT_URL`]).
    Connect(Option<String>),
    /// Start the viewer (`rerun` on `PATH`) and stream to it.
    Spawn,
}

/// What a reconstruction layer is compared against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Truth {
    /// The input depth (no return at max range, invalid pixels not scored): Table 1.
    Depth,
    /// The collision image: Table 2.
    Collision,
}

/// One reconstruction shown for a frame: `name` is its entity under `T/camera` (e.g. `dce`,
/// `vae/recon`, `fft/collision`), `metres` row-major at the frame's size.
#[derive(Debug, Clone)]
pub struct Layer<'a> {
    pub name: String,
    pub metres: &'a [f32],
    pub truth: Truth,
}

/// Everything shown for one depth frame.
#[derive(Debug, Clone)]
pub struct FrameView<'a> {
    pub topic: &'a str,
    /// Index of the frame in its stream (the `frame` timeline).
    pub index: u64,
    /// MCAP log time (the `message_log_time` timeline).
    pub log_time_ns: u64,
    pub intrinsics: &'a Intrinsics,
    pub depth: &'a DepthImage,
    /// The collision image (truth), metres at the frame's size, 0 where invalid.
    pub collision: Option<&'a [f32]>,
    pub layers: Vec<Layer<'a>>,
    /// (model name, latent mean), shown as bar charts under `T/latent/<name>`.
    pub latents: Vec<(String, &'a [f32])>,
}

/// The entity path of a depth topic: its `/`-separated parts (empty ones dropped).
pub fn topic_path(topic: &str) -> EntityPath {
    EntityPath::new(
        topic
            .split('/')
            .filter(|p| !p.is_empty())
            .map(rerun::EntityPathPart::from)
            .collect(),
    )
}

/// `T/<rel>` for a relative path of `/`-separated parts.
pub fn child_path(topic: &str, rel: &str) -> EntityPath {
    let mut parts: Vec<rerun::EntityPathPart> = topic_path(topic).iter().cloned().collect();
    parts.extend(
        rel.split('/')
            .filter(|p| !p.is_empty())
            .map(rerun::EntityPathPart::from),
    );
    EntityPath::new(parts)
}

/// The depth topics of `log` that `opts` selects: the blueprint's columns of a command that
/// streams as it rewrites the log. The command's open log, so the rewrite that follows reuses
/// its index rather than reopening and scanning the file again.
pub fn depth_topics(
    log: &crate::log::Log,
    opts: &crate::log::ReadOptions,
) -> crate::Result<Vec<String>> {
    Ok(log
        .depth_streams(opts)?
        .into_iter()
        .map(|s| s.topic)
        .collect())
}

/// A blueprint for `topics`, each showing `layers` (names under `T/camera`, as in [`Layer`]):
/// per topic a grid of 2D views (depth, collision, each layer, then each error map), a 3D
/// view of the point cloud with the camera, the latents and the score time series.
pub fn blueprint(topics: &[String], layers: &[String], latents: &[String]) -> Blueprint {
    let tabs: Vec<ContainerLike> = topics
        .iter()
        .map(|t| topic_tab(t, layers, latents))
        .collect();
    Blueprint::new(Tabs::new(tabs)).with_auto_views(false)
}

/// The entity under which `dce train` logs its loss curves (`train/loss/{total,reconstruction,kl}`,
/// `train/learning_rate`, `train/grad_norm`, `train/test_loss/{total,reconstruction,kl}`,
/// `train/active_latent_dims`).
pub const TRAIN_ROOT: &str = "train";
/// The "topic" of `dce train`'s sample reconstructions: `train/sample/camera/...` like a depth
/// topic of `dce view`.
pub const TRAIN_SAMPLE_TOPIC: &str = "train/sample";
/// The timeline of optimizer steps (`dce train`).
pub const TIMELINE_STEP: &str = "step";

/// The blueprint of `dce train`: the loss curves, and a tab with the sample's images (`layer`:
/// `dce` or `vae/recon`).
pub fn train_blueprint(layer: &str, latent: &str) -> Blueprint {
    let curves: ContainerLike = Vertical::new([
        ContainerLike::from(
            TimeSeriesView::new("training loss").with_origin(child_path(TRAIN_ROOT, "loss")),
        ),
        TimeSeriesView::new("test loss (every evaluation)")
            .with_origin(child_path(TRAIN_ROOT, "test_loss"))
            .into(),
        TimeSeriesView::new("learning rate")
            .with_origin(child_path(TRAIN_ROOT, "learning_rate"))
            .into(),
    ])
    .with_name("loss")
    .into();
    let sample = topic_tab(
        TRAIN_SAMPLE_TOPIC,
        &[layer.to_string()],
        &[latent.to_string()],
    );
    Blueprint::new(Tabs::new([curves, sample])).with_auto_views(false)
}

/// One topic's tab of [`blueprint`]: on the left a tab per model or baseline (the layers
/// grouped by their first path part: `dce` and `dce/conservative`, `vae/recon` and
/// `vae/collision`, ...), each a two-column grid of the truth beside the reconstruction and its
/// error, large enough to read; on the right the 3D view, the latents and the scores.
fn topic_tab(topic: &str, layers: &[String], latents: &[String]) -> ContainerLike {
    {
        let image = |rel: &str, title: &str| -> ContainerLike {
            let path = child_path(topic, &format!("camera/{rel}"));
            Spatial2DView::new(title)
                .with_origin(child_path(topic, "camera"))
                .with_contents([path.to_string()])
                .into()
        };
        let mut groups: Vec<(&str, Vec<&String>)> = Vec::new();
        for l in layers {
            let group = l.split('/').next().unwrap_or(l);
            match groups.iter_mut().find(|(g, _)| *g == group) {
                Some((_, members)) => members.push(l),
                None => groups.push((group, vec![l])),
            }
        }
        let mut tabs: Vec<ContainerLike> = Vec::new();
        if groups.is_empty() {
            tabs.push(
                Grid::new([image("depth", "depth"), image("collision", "collision")])
                    .with_grid_columns(2)
                    .with_name("images")
                    .into(),
            );
        }
        for (group, members) in groups {
            let mut images = vec![image("depth", "depth"), image("collision", "collision")];
            for l in members {
                images.push(image(l, l));
                images.push(image(&format!("error/{l}"), &format!("error {l}")));
            }
            tabs.push(
                Grid::new(images)
                    .with_grid_columns(2)
                    .with_name(group)
                    .into(),
            );
        }
        let grid: ContainerLike = Tabs::new(tabs).into();
        let space: ContainerLike = Spatial3DView::new("3D")
            .with_origin(topic_path(topic))
            .with_contents([format!("{}/**", topic_path(topic))])
            .into();
        let mut side: Vec<ContainerLike> = vec![space];
        for name in latents {
            side.push(
                BarChartView::new(format!("latent {name}"))
                    .with_origin(child_path(topic, &format!("latent/{name}")))
                    .into(),
            );
        }
        side.push(
            TimeSeriesView::new("scores")
                .with_origin(child_path(topic, "metrics"))
                .into(),
        );
        let right: ContainerLike = Vertical::new(side).into();
        Horizontal::new([grid, right])
            .with_column_shares([3.0, 1.0])
            .with_name(topic.to_string())
            .into()
    }
}

/// Signed error `prediction - truth` as RGB on the diverging map; pixels whose truth is not a
/// scored value (0, non-finite) draw in the "invalid" grey.
pub fn error_rgb(prediction_m: &[f32], truth_m: &[f32], limit_m: f32) -> Vec<u8> {
    let scale = Scale::Error { limit_m };
    let mut rgb = Vec::with_capacity(truth_m.len() * 3);
    for (i, &t) in truth_m.iter().enumerate() {
        let p = prediction_m.get(i).copied().unwrap_or(f32::NAN);
        let e = if t.is_finite() && t > 0.0 && p.is_finite() {
            p - t
        } else {
            f32::NAN
        };
        let c = scale.colour(e);
        rgb.extend_from_slice(&[c.0, c.1, c.2]);
    }
    rgb
}

/// A depth image as shown and scored: no return at max range, invalid 0, metres.
pub fn depth_for_display(depth: &DepthImage, limits: RangeLimits) -> Vec<f32> {
    crate::baselines::baseline_input(depth, limits.max_m)
}

/// The valid pixels of `depth` back-projected to the camera frame (x right, y down, z forward),
/// every `stride`-th pixel in u and v, with a viridis colour by depth.
pub fn point_cloud(
    depth: &DepthImage,
    cam: &Intrinsics,
    stride: u32,
    max_m: f32,
) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let cam = if cam.width == depth.width && cam.height == depth.height {
        *cam
    } else {
        cam.scaled_to(depth.width, depth.height)
    };
    let stride = stride.max(1);
    let mut points = Vec::new();
    let mut colours = Vec::new();
    for v in (0..depth.height).step_by(stride as usize) {
        for u in (0..depth.width).step_by(stride as usize) {
            let z = depth.get(u, v);
            if DepthImage::class_of(z) != PixelClass::Valid {
                continue;
            }
            let x = ((u as f64 - cam.cx) / cam.fx * z as f64) as f32;
            let y = ((v as f64 - cam.cy) / cam.fy * z as f64) as f32;
            points.push([x, y, z]);
            let c = viridis(z / max_m);
            colours.push([c.0, c.1, c.2]);
        }
    }
    (points, colours)
}

fn viewer_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::usage(format!("rerun: {what}: {e}"))
}

/// One rerun recording with its sink. Log frames with [`Recorder::log_frame`] (or the
/// `log_*` pieces), then call [`Recorder::finish`]: only then does a saved `.rrd` appear.
pub struct Recorder {
    rec: RecordingStream,
    /// (temporary file, final path) for [`Sink::Save`].
    pending: Option<(tempfile::TempPath, PathBuf)>,
    /// The intrinsics last logged as the Pinhole of each topic.
    cameras: HashMap<String, Intrinsics>,
    /// Topics whose static entities (view coordinates) are logged.
    roots: std::collections::HashSet<String>,
    limits: RangeLimits,
    /// Every this many pixels in u and v one point of the cloud (default 4).
    pub point_stride: u32,
}

impl Recorder {
    /// Opens the sink and sends `blueprint` (if any) first. Errors say what to do: a `--spawn`
    /// without the viewer installed says how to install it.
    pub fn new(sink: &Sink, blueprint: Option<Blueprint>, limits: RangeLimits) -> Result<Recorder> {
        let mut builder = rerun::RecordingStreamBuilder::new(APPLICATION_ID);
        if let Some(b) = blueprint {
            builder = builder.with_blueprint(b);
        }
        let (rec, pending) = match sink {
            Sink::Save(path) => {
                let dir = match path.parent() {
                    Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
                    _ => PathBuf::from("."),
                };
                let temp = tempfile::Builder::new()
                    .prefix(".dce-view-")
                    .suffix(".rrd.tmp")
                    .tempfile_in(&dir)
                    .map_err(|e| Error::io(&dir, e))?
                    .into_temp_path();
                let rec = builder
                    .save(temp.to_path_buf())
                    .map_err(|e| viewer_error(&format!("saving to {}", path.display()), e))?;
                (rec, Some((temp, path.clone())))
            }
            Sink::Connect(url) => {
                let url = url
                    .clone()
                    .unwrap_or_else(|| DEFAULT_CONNECT_URL.to_string());
                let rec = builder
                    .connect_grpc_opts(url.clone())
                    .map_err(|e| viewer_error(&format!("connecting to {url}"), e))?;
                (rec, None)
            }
            Sink::Spawn => {
                let rec = builder.spawn().map_err(|e| {
                    Error::usage(format!(
                        "--spawn: could not start the rerun viewer; install the matching viewer with \
                         `pip install rerun-sdk==0.36.3` (it puts `rerun` on PATH), or use --save FILE.rrd \
                         and open it later. rerun says: {e}"
                    ))
                })?;
                (rec, None)
            }
        };
        Ok(Recorder {
            rec,
            pending,
            cameras: HashMap::new(),
            roots: Default::default(),
            limits,
            point_stride: 4,
        })
    }

    /// The underlying rerun stream, for logging anything else.
    pub fn stream(&self) -> &RecordingStream {
        &self.rec
    }

    /// Sets both timelines for what is logged next.
    pub fn set_time(&self, index: u64, log_time_ns: u64) {
        self.rec.set_time_sequence(TIMELINE_FRAME, index as i64);
        // Log times past i64::MAX ns (year 2262) cannot be timestamps: clamp rather than fail.
        let ns = i64::try_from(log_time_ns).unwrap_or(i64::MAX);
        self.rec
            .set_timestamp_nanos_since_epoch(TIMELINE_LOG_TIME, ns);
    }

    fn log(&self, path: EntityPath, what: &impl rerun::AsComponents) -> Result<()> {
        let shown = path.to_string();
        self.rec
            .log(path, what)
            .map_err(|e| viewer_error(&format!("logging {shown}"), e))
    }

    /// The camera of `topic`: view coordinates once, the Pinhole whenever the intrinsics change.
    pub fn log_camera(&mut self, topic: &str, cam: &Intrinsics) -> Result<()> {
        if self.roots.insert(topic.to_string()) {
            self.rec
                .log_static(topic_path(topic), &rerun::ViewCoordinates::RDF())
                .map_err(|e| viewer_error(&format!("logging {topic}"), e))?;
        }
        if self.cameras.get(topic) == Some(cam) {
            return Ok(());
        }
        let pinhole = rerun::Pinhole::from_focal_length_and_resolution(
            [cam.fx as f32, cam.fy as f32],
            [cam.width as f32, cam.height as f32],
        )
        .with_principal_point([cam.cx as f32, cam.cy as f32]);
        self.log(child_path(topic, "camera"), &pinhole)?;
        self.cameras.insert(topic.to_string(), *cam);
        Ok(())
    }

    /// A `DepthImage` in metres (meter = 1) at `T/camera/<name>`.
    pub fn log_depth_image(
        &self,
        topic: &str,
        name: &str,
        width: u32,
        height: u32,
        metres: &[f32],
    ) -> Result<()> {
        check_size(topic, name, width, height, metres.len())?;
        let bytes: Vec<u8> = metres.iter().flat_map(|v| v.to_le_bytes()).collect();
        let image = rerun::DepthImage::from_data_type_and_bytes(
            bytes,
            [width, height],
            rerun::ChannelDatatype::F32,
        )
        .with_meter(1.0)
        .with_colormap(rerun::components::Colormap::Viridis)
        .with_depth_range([0.0, self.limits.max_m as f64]);
        self.log(child_path(topic, &format!("camera/{name}")), &image)
    }

    /// The signed error map of `prediction` against `truth` at `T/camera/error/<name>`.
    pub fn log_error_map(
        &self,
        topic: &str,
        name: &str,
        width: u32,
        height: u32,
        prediction: &[f32],
        truth: &[f32],
    ) -> Result<()> {
        check_size(topic, name, width, height, truth.len())?;
        let rgb = error_rgb(prediction, truth, ERROR_LIMIT_M);
        self.log(
            child_path(topic, &format!("camera/error/{name}")),
            &rerun::Image::from_rgb24(rgb, [width, height]),
        )
    }

    /// The point cloud of `depth` at `T/points`.
    pub fn log_points(&self, topic: &str, depth: &DepthImage, cam: &Intrinsics) -> Result<()> {
        let (points, colours) = point_cloud(depth, cam, self.point_stride, self.limits.max_m);
        let colours: Vec<rerun::Color> = colours
            .into_iter()
            .map(|[r, g, b]| rerun::Color::from_rgb(r, g, b))
            .collect();
        self.log(
            child_path(topic, "points"),
            &rerun::Points3D::new(points)
                .with_colors(colours)
                .with_radii([0.02f32]),
        )
    }

    /// A latent mean as a bar chart at `T/latent/<name>`.
    pub fn log_latent(&self, topic: &str, name: &str, mean: &[f32]) -> Result<()> {
        self.log(
            child_path(topic, &format!("latent/{name}")),
            &rerun::BarChart::new(mean.to_vec()),
        )
    }

    /// One frame's scores at `T/metrics/<name>/{mse_255,mae_m,over_claim}` (nothing where no
    /// pixel was scored).
    pub fn log_scores(&self, topic: &str, name: &str, summary: &ErrorSummary) -> Result<()> {
        for (metric, value) in [
            ("mse_255", summary.mse_255),
            ("mae_m", summary.mae_m),
            ("over_claim", summary.over_claim),
        ] {
            if let Some(v) = value {
                self.log(
                    child_path(topic, &format!("metrics/{name}/{metric}")),
                    &rerun::Scalars::single(v),
                )?;
            }
        }
        Ok(())
    }

    /// Sets the `step` timeline (`dce train`) for what is logged next.
    pub fn set_step(&self, step: u64) {
        self.rec
            .set_time_sequence(TIMELINE_STEP, i64::try_from(step).unwrap_or(i64::MAX));
    }

    /// One scalar at `path` (e.g. `train/loss/total`), at the times set.
    pub fn log_scalar(&self, path: &str, value: f64) -> Result<()> {
        self.log(topic_path(path), &rerun::Scalars::single(value))
    }

    /// Everything of one frame (see the module docs); returns each layer's scores against its
    /// truth (layers against the collision image are not scored when there is none).
    pub fn log_frame(&mut self, f: &FrameView) -> Result<Vec<(String, ErrorSummary)>> {
        self.set_time(f.index, f.log_time_ns);
        self.log_frame_at_set_time(f)
    }

    /// [`Recorder::log_frame`] at the times already set (its `index` and `log_time_ns` are not
    /// used): `dce train` logs its sample at the `step` it was made.
    pub fn log_frame_at_set_time(&mut self, f: &FrameView) -> Result<Vec<(String, ErrorSummary)>> {
        let (w, h) = (f.depth.width, f.depth.height);
        self.log_camera(f.topic, f.intrinsics)?;
        let depth_truth = depth_for_display(f.depth, self.limits);
        self.log_depth_image(f.topic, "depth", w, h, &depth_truth)?;
        self.log_points(f.topic, f.depth, f.intrinsics)?;
        if let Some(c) = f.collision {
            self.log_depth_image(f.topic, "collision", w, h, c)?;
        }
        let mut scores = Vec::new();
        for layer in &f.layers {
            self.log_depth_image(f.topic, &layer.name, w, h, layer.metres)?;
            let truth = match layer.truth {
                Truth::Depth => Some(depth_truth.as_slice()),
                Truth::Collision => f.collision,
            };
            let Some(truth) = truth else { continue };
            self.log_error_map(f.topic, &layer.name, w, h, layer.metres, truth)?;
            let mut sums = ErrorSums::new(self.limits.max_m);
            sums.add_image(layer.metres, truth)?;
            let summary = sums.summary();
            self.log_scores(f.topic, &layer.name, &summary)?;
            scores.push((layer.name.clone(), summary));
        }
        for (name, mean) in &f.latents {
            self.log_latent(f.topic, name, mean)?;
        }
        Ok(scores)
    }

    /// Flushes everything and, for [`Sink::Save`], renames the finished `.rrd` into place.
    /// Dropping a recorder unfinished leaves no file.
    pub fn finish(self) -> Result<Option<PathBuf>> {
        let Recorder { rec, pending, .. } = self;
        rec.flush_blocking()
            .map_err(|e| viewer_error("flushing the recording", e))?;
        // Dropping the last handle closes the sink: the file sink writes its footer and joins.
        drop(rec);
        match pending {
            Some((temp, path)) => {
                #[cfg(unix)]
                {
                    use std::os::unix::fs::PermissionsExt;
                    // tempfile creates 0600; a saved recording is an ordinary file.
                    std::fs::set_permissions(&temp, std::fs::Permissions::from_mode(0o644))
                        .map_err(|e| Error::io(&path, e))?;
                }
                temp.persist(&path).map_err(|e| Error::io(&path, e.error))?;
                Ok(Some(path))
            }
            None => Ok(None),
        }
    }
}

/// A [`Recorder`] that the parallel workers of a rewrite (`dce collide`, `dce encode`) share.
/// The timelines are per thread in rerun, so each frame sets its times and logs under the lock.
pub struct SharedRecorder(std::sync::Mutex<Recorder>);

impl SharedRecorder {
    /// A recorder to `sink`, with `blueprint`.
    pub fn new(sink: &Sink, blueprint: Blueprint, limits: RangeLimits) -> Result<SharedRecorder> {
        let rec = Recorder::new(sink, Some(blueprint), limits)?;
        Ok(SharedRecorder(std::sync::Mutex::new(rec)))
    }

    /// [`Recorder::log_frame`] under the lock.
    pub fn log_frame(&self, f: &FrameView) -> Result<()> {
        let mut rec = self
            .0
            .lock()
            .map_err(|_| Error::usage("rerun: a thread failed while logging"))?;
        rec.log_frame(f)?;
        Ok(())
    }

    /// [`Recorder::finish`].
    pub fn finish(self) -> Result<Option<PathBuf>> {
        self.0
            .into_inner()
            .map_err(|_| Error::usage("rerun: a thread failed while logging"))?
            .finish()
    }
}

fn check_size(topic: &str, name: &str, width: u32, height: u32, len: usize) -> Result<()> {
    if width as usize * height as usize != len {
        return Err(Error::usage(format!(
            "{topic}/{name}: {len} pixels for a {width}x{height} image"
        )));
    }
    Ok(())
}

/// Whether two paths name the same existing file (a `--save` must never replace its input).
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_parts_become_entity_parts() {
        assert_eq!(
            topic_path("/camera/depth/image_raw").to_string(),
            "/camera/depth/image_raw"
        );
        assert_eq!(
            child_path("/cam/depth", "camera/vae/recon").to_string(),
            "/cam/depth/camera/vae/recon"
        );
    }

    #[test]
    fn error_map_colours_sign_and_unscored() {
        let rgb = error_rgb(&[3.0, 1.0, 2.0, 5.0], &[1.0, 3.0, 2.0, 0.0], 2.0);
        assert_eq!(&rgb[0..3], &[0xb2, 0x18, 0x2b]); // +2 m: red, claims free space
        assert_eq!(&rgb[3..6], &[0x21, 0x66, 0xac]); // -2 m: blue
        assert_eq!(&rgb[6..9], &[0xf7, 0xf7, 0xf7]); // exact: white
        assert_eq!(&rgb[9..12], &[40, 40, 40]); // truth invalid: not scored
    }

    #[test]
    fn point_cloud_back_projects_valid_pixels() {
        let cam = Intrinsics {
            width: 2,
            height: 2,
            fx: 1.0,
            fy: 2.0,
            cx: 0.0,
            cy: 0.0,
        };
        let depth = DepthImage {
            width: 2,
            height: 2,
            depth_m: vec![1.0, 2.0, f32::INFINITY, 0.0],
        };
        let (p, c) = point_cloud(&depth, &cam, 1, 10.0);
        assert_eq!(p, vec![[0.0, 0.0, 1.0], [2.0, 0.0, 2.0]]);
        assert_eq!(c.len(), 2);
    }
}
