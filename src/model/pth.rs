//! PyTorch checkpoints of this network (`.pth` state dicts, read with `candle_core::pickle`).
//!
//! The authors' checkpoints come from `nn.DataParallel`, so every name carries a `module.`
//! prefix; it is stripped. A state dict nested under `state_dict` / `model_state_dict` is found
//! too. The latent size is read from `encoder.dense1.weight` (2L x 512), the input size from
//! `img_decoder.dense1.weight` (128 h w x 512) where no preset is given.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};

use super::{Architecture, Network, Preset};
use crate::{Error, Result};

/// A state dict brought in from PyTorch, checked against the network.
#[derive(Debug)]
pub struct Imported {
    pub preset: Preset,
    pub latent: usize,
    pub network: Network,
    /// Names in the file that are not part of the network (left out).
    pub ignored: Vec<String>,
    /// SHA-256 of the .pth file, hex.
    pub sha256: String,
}

fn pth_err(path: &Path, reason: impl std::fmt::Display) -> Error {
    Error::Model(format!("{}: {reason}", path.display()))
}

fn strip_prefixes(name: &str) -> &str {
    let mut n = name;
    while let Some(rest) = n.strip_prefix("module.") {
        n = rest;
    }
    n
}

/// Reads the tensors of a `.pth` state dict, names stripped of `module.`.
pub fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let read = |key: Option<&str>| {
        candle_core::pickle::read_all_with_key(path, key).map_err(|e| {
            pth_err(path, format!("not a PyTorch checkpoint that candle can read (a zip file from torch.save): {e}"))
        })
    };
    let mut tensors = read(None)?;
    let has_net = |t: &[(String, Tensor)]| {
        t.iter()
            .any(|(n, _)| strip_prefixes(n) == "encoder.conv0.weight")
    };
    if !has_net(&tensors) {
        for key in ["state_dict", "model_state_dict", "model"] {
            if let Ok(t) = candle_core::pickle::read_all_with_key(path, Some(key)) {
                if has_net(&t) {
                    tensors = t;
                    break;
                }
            }
        }
    }
    if !has_net(&tensors) {
        let mut names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
        names.sort();
        names.truncate(8);
        return Err(pth_err(
            path,
            format!("no tensor encoder.conv0.weight (with or without module.): not a checkpoint of this network; it holds {names:?}"),
        ));
    }
    Ok(tensors
        .into_iter()
        .map(|(n, t)| (strip_prefixes(&n).to_string(), t))
        .collect())
}

fn shape_of<'a>(tensors: &'a [(String, Tensor)], name: &str, path: &Path) -> Result<&'a [usize]> {
    tensors
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, t)| t.dims())
        .ok_or_else(|| pth_err(path, format!("tensor {name} is missing")))
}

/// Reads a `.pth` checkpoint of this network. `preset`: the input size it was trained at;
/// `None` infers `paper` or `small` from the decoder's first layer.
pub fn import(path: &Path, preset: Option<Preset>) -> Result<Imported> {
    let bytes_sha = {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut h = Sha256::new();
        std::io::copy(&mut f, &mut h).map_err(|e| Error::io(path, e))?;
        h.finalize()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    };
    let tensors = read_state_dict(path)?;
    let d1 = shape_of(&tensors, "encoder.dense1.weight", path)?;
    let latent = match d1 {
        [two_l, 512] if two_l % 2 == 0 && *two_l > 0 => two_l / 2,
        other => {
            return Err(pth_err(
                path,
                format!("encoder.dense1.weight has shape {other:?}, expected [2 x latent, 512]"),
            ))
        }
    };
    let preset = match preset {
        Some(p) => p,
        None => {
            let grid = shape_of(&tensors, "img_decoder.dense1.weight", path)?
                .first()
                .copied()
                .unwrap_or(0);
            let fits = |p: Preset| {
                let (w, h) = p.size();
                Architecture::derive(h as usize, w as usize, latent)
                    .map(|a| a.decoder.dense1.out_features == grid)
                    .unwrap_or(false)
            };
            [Preset::Paper, Preset::Small].into_iter().find(|p| fits(*p)).ok_or_else(|| {
                pth_err(path, format!("img_decoder.dense1.weight has {grid} outputs: neither the paper nor the small preset; say --preset WIDTHxHEIGHT"))
            })?
        }
    };
    let (w, h) = preset.size();
    let arch = Architecture::derive(h as usize, w as usize, latent)?;
    let wanted: std::collections::HashSet<String> =
        arch.parameters().into_iter().map(|p| p.name).collect();
    let mut params = Vec::new();
    let mut ignored = Vec::new();
    for (name, t) in tensors {
        if wanted.contains(&name) {
            let t = t
                .to_dtype(DType::F32)?
                .to_device(&Device::Cpu)?
                .contiguous()?;
            params.push((name, t));
        } else {
            ignored.push(name);
        }
    }
    ignored.sort();
    let network = Network::new(arch, params).map_err(|e| {
        pth_err(
            path,
            format!("{e} (preset {}, latent {latent})", preset.name()),
        )
    })?;
    Ok(Imported {
        preset,
        latent,
        network,
        ignored,
        sha256: bytes_sha,
    })
}
