//! Model files: safetensors holding the weights under the authors' state-dict names, with dce's
//! metadata in the header (`dce.kind`, `dce.preset`, `dce.latent`, `dce.input_width`,
//! `dce.input_height`, `dce.robot_radius_m`, `dce.collision_method` (optional), `dce.min_range_m`, `dce.max_range_m`,
//! `dce.training_data`, `dce.version`). Training checkpoints are the same format with the
//! optimizer's tensors (`adam.*`) and `dce.checkpoint` (the training state as JSON) added, so a
//! checkpoint also loads as a model.
//!
//! Files are written to a temporary file in the target folder and renamed into place.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use sha2::{Digest, Sha256};

use super::{InputHoles, ModelKind, ModelMeta, Preset};
use crate::{Error, RangeLimits, Result};

/// Header key that marks a file as a dce model.
pub const FORMAT_KEY: &str = "dce.format";
/// Value of [`FORMAT_KEY`].
pub const FORMAT: &str = "dce-model-1";
/// Header key of the free-space margins of `dce calibrate` (JSON, [`super::Calibration`]).
pub const CALIBRATION_KEY: &str = "dce.calibration";
/// Header key of the training logs' SHA-256 (hex, comma-separated), written by `dce train`.
pub const TRAINING_LOGS_KEY: &str = "dce.training_logs";
/// Header key of the id of the model a fine-tuned model started from (`dce train --init`).
pub const INIT_MODEL_KEY: &str = "dce.init_model";
/// Header key of the synthetic training data a model saw (JSON, [`super::synth_data::SynthSpec`]).
pub const SYNTH_KEY: &str = "dce.synth";
/// Header key of an adapted model's provenance (`dce adapt`; JSON).
pub const ADAPT_KEY: &str = "dce.adapt";
/// Header key of what the network reads at invalid depth pixels (`fill` or `mark`).
pub const INPUT_HOLES_KEY: &str = "dce.input_holes";
/// Header key of the quantile a model's lower-quantile head was trained at (`dce train
/// --lower-quantile`), e.g. `0.05`.
pub const LOWER_QUANTILE_KEY: &str = "dce.lower_quantile";
/// Header key of where max range sits on the output sigmoid (`dce train --target-scale`);
/// written only when it is not 1.
pub const TARGET_SCALE_KEY: &str = "dce.target_scale";
/// Header key of a checkpoint's training state (JSON).
pub const CHECKPOINT_KEY: &str = "dce.checkpoint";

/// Biggest safetensors header accepted (the crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

fn model_err(path: &Path, reason: impl std::fmt::Display) -> Error {
    Error::Model(format!("{}: {reason}", path.display()))
}

impl ModelMeta {
    /// The metadata as safetensors header entries.
    pub fn to_header(&self) -> HashMap<String, String> {
        let mut m = HashMap::new();
        m.insert(FORMAT_KEY.into(), FORMAT.into());
        m.insert("dce.kind".into(), self.kind.name().into());
        m.insert("dce.preset".into(), self.preset.name());
        m.insert("dce.latent".into(), self.latent.to_string());
        m.insert("dce.input_width".into(), self.input_width.to_string());
        m.insert("dce.input_height".into(), self.input_height.to_string());
        m.insert(
            "dce.robot_radius_m".into(),
            self.robot_radius_m
                .map(|r| r.to_string())
                .unwrap_or_else(|| "none".into()),
        );
        if let Some(method) = &self.collision_method {
            m.insert("dce.collision_method".into(), method.clone());
        }
        m.insert("dce.min_range_m".into(), self.limits.min_m.to_string());
        m.insert("dce.max_range_m".into(), self.limits.max_m.to_string());
        m.insert("dce.training_data".into(), self.training_data.clone());
        m.insert("dce.version".into(), self.dce_version.clone());
        if let Some(b) = self.logvar_bound {
            m.insert("dce.logvar_bound".into(), b.to_string());
        }
        m.insert(INPUT_HOLES_KEY.into(), self.input_holes.name().into());
        if self.target_scale != 1.0 {
            m.insert(TARGET_SCALE_KEY.into(), self.target_scale.to_string());
        }
        if let Some(c) = &self.calibration {
            m.insert(
                CALIBRATION_KEY.into(),
                serde_json::to_string(c).unwrap_or_default(),
            );
        }
        m
    }

    /// Reads the metadata back; `path` is for messages.
    pub fn from_header(header: &HashMap<String, String>, path: &Path) -> Result<Self> {
        let get = |k: &str| {
            header.get(k).ok_or_else(|| {
                model_err(
                    path,
                    format!("the header has no {k} entry (was the file written by dce?)"),
                )
            })
        };
        if header.get(FORMAT_KEY).map(String::as_str) != Some(FORMAT) {
            return Err(model_err(
                path,
                format!(
                    "not a dce model file: the safetensors header has no {FORMAT_KEY} = {FORMAT} entry \
                     (PyTorch checkpoints go through `dce import-weights` first)"
                ),
            ));
        }
        let num = |k: &str| -> Result<f64> {
            let v = get(k)?;
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| model_err(path, format!("{k} = {v:?} is not a number")))
        };
        let int = |k: &str| -> Result<u32> {
            let v = get(k)?;
            v.parse::<u32>()
                .map_err(|_| model_err(path, format!("{k} = {v:?} is not a whole number")))
        };
        let kind = ModelKind::parse(get("dce.kind")?).ok_or_else(|| {
            model_err(
                path,
                format!("dce.kind = {:?}: expected dce or vae", header["dce.kind"]),
            )
        })?;
        let preset = Preset::parse(get("dce.preset")?).map_err(|e| model_err(path, e))?;
        let radius = match get("dce.robot_radius_m")?.as_str() {
            "none" => None,
            _ => Some(num("dce.robot_radius_m")? as f32),
        };
        let meta = ModelMeta {
            kind,
            preset,
            latent: int("dce.latent")? as usize,
            input_width: int("dce.input_width")?,
            input_height: int("dce.input_height")?,
            robot_radius_m: radius,
            // Optional: files written before dce recorded it, and imported weights, lack it.
            collision_method: header.get("dce.collision_method").cloned(),
            limits: RangeLimits {
                min_m: num("dce.min_range_m")? as f32,
                max_m: num("dce.max_range_m")? as f32,
            },
            training_data: get("dce.training_data")?.clone(),
            dce_version: get("dce.version")?.clone(),
            logvar_bound: match header.get("dce.logvar_bound") {
                None => None,
                Some(_) => Some(num("dce.logvar_bound")?),
            },
            input_holes: match header.get(INPUT_HOLES_KEY) {
                None => InputHoles::legacy(),
                Some(v) => InputHoles::parse(v).ok_or_else(|| {
                    model_err(
                        path,
                        format!("{INPUT_HOLES_KEY} = {v:?}: expected fill or mark"),
                    )
                })?,
            },
            target_scale: match header.get(TARGET_SCALE_KEY) {
                None => 1.0,
                Some(_) => {
                    let s = num(TARGET_SCALE_KEY)? as f32;
                    crate::model::network::check_target_scale(s).map_err(|e| model_err(path, e))?;
                    s
                }
            },
            calibration: match header.get(CALIBRATION_KEY) {
                None => None,
                Some(text) => {
                    let c: super::Calibration = serde_json::from_str(text).map_err(|e| {
                        model_err(path, format!("bad {CALIBRATION_KEY} entry: {e}"))
                    })?;
                    c.check().map_err(|e| {
                        model_err(path, format!("bad {CALIBRATION_KEY} entry: {e}"))
                    })?;
                    Some(c)
                }
            },
        };
        let (pw, ph) = meta.preset.size();
        if (pw, ph) != (meta.input_width, meta.input_height) {
            return Err(model_err(
                path,
                format!(
                    "preset {} is {pw}x{ph} but the header says input {}x{}",
                    meta.preset.name(),
                    meta.input_width,
                    meta.input_height
                ),
            ));
        }
        if !(meta.limits.max_m > meta.limits.min_m && meta.limits.min_m >= 0.0) {
            return Err(model_err(
                path,
                format!("range limits {:?} make no sense", meta.limits),
            ));
        }
        Ok(meta)
    }
}

/// Everything in a model or checkpoint file.
#[derive(Debug)]
pub struct ModelFile {
    pub path: PathBuf,
    pub meta: ModelMeta,
    /// Every tensor, on the CPU, by name.
    pub tensors: HashMap<String, Tensor>,
    /// The whole header (metadata entries), dce's and any others.
    pub header: HashMap<String, String>,
    /// A short hash of the file's bytes: the model id written with every latent.
    pub id: String,
}

impl ModelFile {
    /// The tensors of the network `arch` in state-dict order, then those of the
    /// lower-quantile head where the file has any of them (the network checks it has all).
    pub fn network_tensors(&self, arch: &super::Architecture) -> Result<Vec<(String, Tensor)>> {
        let mut out = arch
            .parameters()
            .into_iter()
            .map(|s| {
                self.tensors
                    .get(&s.name)
                    .map(|t| (s.name.clone(), t.clone()))
                    .ok_or_else(|| {
                        model_err(
                            &self.path,
                            format!(
                                "tensor {} is missing (the header says a {} model, preset {}, latent {})",
                                s.name,
                                self.meta.kind,
                                self.meta.preset.name(),
                                self.meta.latent
                            ),
                        )
                    })
            })
            .collect::<Result<Vec<_>>>()?;
        out.extend(
            arch.lower_head_parameters()
                .into_iter()
                .filter_map(|s| self.tensors.get(&s.name).map(|t| (s.name, t.clone()))),
        );
        Ok(out)
    }

    /// The quantile the lower-quantile head was trained at (`dce.lower_quantile`), if the file
    /// has a head.
    pub fn lower_quantile(&self) -> Option<f64> {
        self.header
            .get(LOWER_QUANTILE_KEY)
            .and_then(|v| v.parse::<f64>().ok())
    }

    /// Writes the network's weights (no optimizer state or counters) with `meta` and this
    /// file's provenance (`dce.training_logs`) to `path`, in `precision`: a file to ship.
    pub fn write_weights_only(
        &self,
        path: &Path,
        meta: &ModelMeta,
        precision: Precision,
    ) -> Result<()> {
        let tensors = self.network_tensors(&meta.architecture()?)?;
        let provenance: BTreeMap<String, String> = [
            TRAINING_LOGS_KEY,
            INIT_MODEL_KEY,
            SYNTH_KEY,
            ADAPT_KEY,
            LOWER_QUANTILE_KEY,
        ]
        .into_iter()
        .filter_map(|key| self.header.get_key_value(key))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
        write_as(path, meta, &tensors, &provenance, precision)
    }
}

/// The short id of a model file's bytes (first 12 hex digits of their SHA-256).
pub fn model_id(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// Reads a model or checkpoint file, checking that it is a safetensors file with dce metadata.
/// Tensor shapes are checked against the metadata by [`super::Network::new`].
pub fn read(path: &Path) -> Result<ModelFile> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut head = [0u8; 8];
    if len < 8 || file.read_exact(&mut head).is_err() {
        return Err(model_err(
            path,
            format!("not a model file: {len} bytes, too short for a safetensors header"),
        ));
    }
    let header_len = u64::from_le_bytes(head);
    if header_len > MAX_HEADER_BYTES || header_len + 8 > len {
        return Err(model_err(
            path,
            format!("not a model file: the first 8 bytes give a safetensors header of {header_len} bytes in a file of {len}"),
        ));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    bytes.extend_from_slice(&head);
    file.read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| model_err(path, format!("not a valid safetensors file: {e}")))?;
    let (_, metadata) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| model_err(path, format!("not a valid safetensors file: {e}")))?;
    let header = metadata.metadata().clone().unwrap_or_default();
    let meta = ModelMeta::from_header(&header, path)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            Dtype::F32 => DType::F32,
            Dtype::F16 => DType::F16,
            Dtype::BF16 => DType::BF16,
            Dtype::I64 => DType::I64,
            other => {
                return Err(model_err(
                    path,
                    format!("tensor {name} is {other:?}; dce files hold f32, f16 or bf16 (and i64 counters)"),
                ))
            }
        };
        // Half-precision files (shipped models) are computed in f32.
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)
            .and_then(|t| match dtype {
                DType::F16 | DType::BF16 => t.to_dtype(DType::F32),
                _ => Ok(t),
            })
            .map_err(|e| model_err(path, format!("tensor {name}: {e}")))?;
        tensors.insert(name, t);
    }
    Ok(ModelFile {
        path: path.to_path_buf(),
        meta,
        tensors,
        header,
        id: model_id(&bytes),
    })
}

/// The floating-point type a model file stores its weights in (counters stay i64).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    /// Half the size; read back into f32 for computing (the shipped models).
    F16,
}

impl Precision {
    /// [`Precision::F16`] when a `--f16` flag is set.
    pub fn f16_if(f16: bool) -> Self {
        if f16 {
            Precision::F16
        } else {
            Precision::F32
        }
    }
}

fn tensor_bytes(t: &Tensor, precision: Precision) -> Result<(Dtype, Vec<usize>, Vec<u8>)> {
    let shape = t.dims().to_vec();
    let flat = t.to_device(&Device::Cpu)?.flatten_all()?;
    match (t.dtype(), precision) {
        (DType::I64, _) => Ok((
            Dtype::I64,
            shape,
            flat.to_vec1::<i64>()?
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        )),
        (_, Precision::F16) => Ok((
            Dtype::F16,
            shape,
            flat.to_dtype(DType::F32)?
                .to_vec1::<f32>()?
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect(),
        )),
        (_, Precision::F32) => Ok((
            Dtype::F32,
            shape,
            flat.to_dtype(DType::F32)?
                .to_vec1::<f32>()?
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        )),
    }
}

/// Writes `tensors` with the metadata of `meta` plus `extra_header` entries, atomically.
pub fn write(
    path: &Path,
    meta: &ModelMeta,
    tensors: &[(String, Tensor)],
    extra_header: &BTreeMap<String, String>,
) -> Result<()> {
    write_as(path, meta, tensors, extra_header, Precision::F32)
}

/// [`write()`] with the weights stored in `precision`.
pub fn write_as(
    path: &Path,
    meta: &ModelMeta,
    tensors: &[(String, Tensor)],
    extra_header: &BTreeMap<String, String>,
    precision: Precision,
) -> Result<()> {
    let mut header = meta.to_header();
    for (k, v) in extra_header {
        header.insert(k.clone(), v.clone());
    }
    type Owned = (Dtype, Vec<usize>, Vec<u8>);
    let owned: Vec<(String, Owned)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), tensor_bytes(t, precision)?)))
        .collect::<Result<_>>()?;
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, (dt, shape, data))| {
            TensorView::new(*dt, shape.clone(), data)
                .map(|v| (n.clone(), v))
                .map_err(|e| model_err(path, format!("tensor {n}: {e}")))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::tensor::serialize(views, Some(header))
        .map_err(|e| model_err(path, format!("serialising: {e}")))?;
    write_atomically(path, &bytes)
}

/// Writes `bytes` to a temporary file beside `path` and renames it into place.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| Error::io(dir, e))?;
    tmp.write_all(bytes).map_err(|e| Error::io(path, e))?;
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}
