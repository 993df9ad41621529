//! The network: shapes per preset, parity with the authors' PyTorch network, model files.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use crate::support::*;
use candle_core::{DType, Device, Tensor};
use dce::model::{io, network, Architecture, Model, ModelKind, ModelMeta, Network, Preset};
use dce::{DepthImage, RangeLimits};

fn npz(name: &str) -> HashMap<String, Tensor> {
    Tensor::read_npz(fixture(name))
        .unwrap()
        .into_iter()
        .collect()
}

fn meta(kind: ModelKind, preset: Preset, latent: usize) -> ModelMeta {
    let (w, h) = preset.size();
    ModelMeta {
        kind,
        preset,
        latent,
        input_width: w,
        input_height: h,
        robot_radius_m: Some(0.2),
        collision_method: None,
        limits: RangeLimits::default(),
        training_data: "test".into(),
        dce_version: dce::VERSION.into(),
        logvar_bound: None,
        calibration: None,
        // The paper's rule: the PyTorch references read -1 at holes.
        input_holes: dce::model::InputHoles::Mark,
        target_scale: 1.0,
    }
}

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol * 1f32.max(b.abs())
}

/// Latents and reconstructions of the formula images match PyTorch's within `tol`.
fn check_parity(model: &Model, expected: &HashMap<String, Tensor>, tol: f32) {
    let (w, h) = model.input_size();
    let images: Vec<DepthImage> = (0..2).map(|i| formula_depth(w, h, i)).collect();
    // Both as one batch and one image at a time: a batch smaller than the thread pool runs
    // each residual block's two branches side by side (`Network::encode`).
    let batched = model.encode_reconstruct(&images).unwrap();
    let alone = images
        .iter()
        .flat_map(|im| model.encode_reconstruct(std::slice::from_ref(im)).unwrap());
    let encoded: Vec<_> = batched
        .into_iter()
        .enumerate()
        .chain(alone.enumerate())
        .collect();
    let mean = expected["mean"].to_vec2::<f32>().unwrap();
    let logvar = expected["logvar"].to_vec2::<f32>().unwrap();
    let index = expected["recon_index"].to_vec1::<i64>().unwrap();
    let recon = expected["recon"].to_vec2::<f32>().unwrap();
    let sums = expected["recon_sum"].to_vec1::<f64>().unwrap();
    let max_m = model.meta().limits.max_m;
    for &(i, ref e) in &encoded {
        for (j, (a, b)) in e.mean.iter().zip(&mean[i]).enumerate() {
            assert!(
                close(*a, *b, tol),
                "image {i} mean[{j}]: candle {a}, PyTorch {b}"
            );
        }
        for (j, (a, b)) in e.log_variance.iter().zip(&logvar[i]).enumerate() {
            assert!(
                close(*a, *b, tol),
                "image {i} log_variance[{j}]: candle {a}, PyTorch {b}"
            );
        }
        assert_eq!(e.reconstruction_m.len(), (w * h) as usize);
        for (k, &px) in index.iter().enumerate() {
            let a = e.reconstruction_m[px as usize] / max_m;
            let b = recon[i][k];
            assert!(
                (a - b).abs() <= tol,
                "image {i} pixel {px}: candle {a}, PyTorch {b}"
            );
        }
        let sum: f64 = e.reconstruction_m.iter().map(|m| (*m / max_m) as f64).sum();
        assert!(
            (sum - sums[i]).abs() <= tol as f64 * sums[i],
            "image {i} sum: candle {sum}, PyTorch {}",
            sums[i]
        );
    }
}

#[test]
fn paper_preset_matches_pytorch_reference_within_1e4() {
    let arch = Architecture::derive(270, 480, 64).unwrap();
    let net = Network::new(arch.clone(), formula_params(&arch, false)).unwrap();
    let model = Model::from_network(
        meta(ModelKind::Dce, Preset::Paper, 64),
        net,
        Device::Cpu,
        "formula".into(),
    );
    check_parity(&model, &npz("paper_parity.npz"), 1e-4);
}

/// The same network on the GPU (a `--features cuda` build on a machine with one: `.ci/gpu-check`).
/// The tolerance is looser than on the CPU: cuBLAS and candle's CUDA convolutions sum in other
/// orders.
#[cfg(feature = "cuda")]
#[test]
fn paper_preset_on_cuda_matches_pytorch_reference_within_1e3() {
    let dev = Device::new_cuda(0).expect("a CUDA device (this test runs in cuda builds only)");
    let arch = Architecture::derive(270, 480, 64).unwrap();
    let params = formula_params(&arch, false)
        .into_iter()
        .map(|(n, t)| (n, t.to_device(&dev).unwrap()))
        .collect();
    let net = Network::new(arch.clone(), params).unwrap();
    let model = Model::from_network(
        meta(ModelKind::Dce, Preset::Paper, 64),
        net,
        dev,
        "formula".into(),
    );
    check_parity(&model, &npz("paper_parity.npz"), 1e-3);
}

fn gunzip_fixture(name: &str, dir: &std::path::Path) -> std::path::PathBuf {
    let mut bytes = Vec::new();
    flate2::read::GzDecoder::new(std::fs::File::open(fixture(name)).unwrap())
        .read_to_end(&mut bytes)
        .unwrap();
    let out = dir.join(name.trim_end_matches(".gz"));
    std::fs::write(&out, bytes).unwrap();
    out
}

#[test]
fn a_real_pytorch_checkpoint_imports_and_matches() {
    let dir = tempfile::tempdir().unwrap();
    let pth = gunzip_fixture("tiny.pth.gz", dir.path());
    let out = dir.path().join("tiny.safetensors");
    let (code, _, err) = dce(&[
        "import-weights",
        pth.to_str().unwrap(),
        out.to_str().unwrap(),
        "--preset",
        "64x48",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let model = Model::load(&out).unwrap();
    assert_eq!(model.meta().latent, 8, "latent size read from the shapes");
    assert_eq!(model.meta().kind, ModelKind::Dce);
    assert_eq!(model.input_size(), (64, 48));
    assert!(model.meta().training_data.starts_with("imported:"));
    // `module.` was stripped and every tensor is the one PyTorch saved.
    let arch = model.meta().architecture().unwrap();
    let want: HashMap<String, Tensor> = formula_params(&arch, true).into_iter().collect();
    for (name, t) in model.network().params() {
        let diff = (&t - &want[&name])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0, "{name}");
    }
    check_parity(&model, &npz("tiny_parity.npz"), 1e-4);

    // Without --preset the decoder's size fits neither named preset: a clear error.
    let (code, _, err) = dce(&[
        "import-weights",
        pth.to_str().unwrap(),
        dir.path().join("x.safetensors").to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("neither the paper nor the small preset"),
        "{err}"
    );
    // The wrong size: the mismatching tensor is named.
    let (code, _, err) = dce(&[
        "import-weights",
        pth.to_str().unwrap(),
        dir.path().join("y.safetensors").to_str().unwrap(),
        "--preset",
        "small",
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("img_decoder.dense1.weight") || err.contains("encoder.dense0.weight"),
        "{err}"
    );
    assert!(!dir.path().join("y.safetensors").exists());
}

#[test]
fn shapes_for_each_preset() {
    for (w, h, latent) in [(480u32, 270u32, 32usize), (240, 135, 64), (101, 77, 16)] {
        let arch = Architecture::derive(h as usize, w as usize, latent).unwrap();
        let net = Network::new(
            arch.clone(),
            Network::init_params(&arch, 1, &Device::Cpu).unwrap(),
        )
        .unwrap();
        let images: Vec<Vec<f32>> = (0..2)
            .map(|i| {
                network::input_values(&formula_depth(w, h, i), 10.0, network::InputHoles::Fill)
            })
            .collect();
        let x = network::batch_tensor(&images, h as usize, w as usize, &Device::Cpu).unwrap();
        let (mean, logvar) = net.encode(&x).unwrap();
        assert_eq!(mean.dims(), &[2, latent]);
        assert_eq!(logvar.dims(), &[2, latent]);
        let logits = net.decode(&mean).unwrap();
        assert_eq!(logits.dims(), &[2, 1, h as usize, w as usize], "{w}x{h}");
        let out = arch.decoder_output();
        assert!(out.0 >= h as usize && out.1 >= w as usize);
    }
}

#[test]
fn loss_is_the_masked_sum_plus_weighted_kl() {
    let arch = Architecture::derive(48, 64, 4).unwrap();
    let net = Network::new(
        arch.clone(),
        Network::init_params(&arch, 2, &Device::Cpu).unwrap(),
    )
    .unwrap();
    let depth = formula_depth(64, 48, 0);
    let x = network::batch_tensor(
        &[network::input_values(
            &depth,
            10.0,
            network::InputHoles::Fill,
        )],
        48,
        64,
        &Device::Cpu,
    )
    .unwrap();
    let mut target = network::target_values(&depth, 10.0, 1.0);
    for t in target.iter_mut().step_by(3) {
        *t = 0.0; // ignored by the loss
    }
    let t = network::batch_tensor(std::slice::from_ref(&target), 48, 64, &Device::Cpu).unwrap();
    let loss = net
        .loss(
            &x,
            &t,
            None,
            dce::model::network::LossWeights::symmetric(3.0),
        )
        .unwrap();
    let (mean, logvar) = net.encode(&x).unwrap();
    let probs = candle_nn::ops::sigmoid(&net.decode(&mean).unwrap())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let rec: f64 = probs
        .iter()
        .zip(&target)
        .filter(|(_, t)| **t > 0.0)
        .map(|(p, t)| ((p - t) as f64).powi(2))
        .sum();
    let (m, lv) = (
        mean.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        logvar.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    let kl: f64 = m
        .iter()
        .zip(&lv)
        .map(|(m, lv)| -0.5 * (1.0 + *lv as f64 - (*m as f64).powi(2) - (*lv as f64).exp()))
        .sum();
    let total = rec + kl * 3.0 * 4.0 / (48.0 * 64.0);
    let got = loss.total.to_scalar::<f32>().unwrap() as f64;
    assert!(
        (got - total).abs() < 1e-3 * total.abs().max(1.0),
        "{got} vs {total}"
    );
    assert!(
        (loss.reconstruction.to_scalar::<f32>().unwrap() as f64 - rec).abs() < 1e-3 * rec.max(1.0)
    );
}

#[test]
fn save_and_load_give_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let preset = Preset::Custom {
        width: 80,
        height: 60,
    };
    let arch = Architecture::derive(60, 80, 16).unwrap();
    let params = Network::init_params(&arch, 5, &Device::Cpu).unwrap();
    let net = Network::new(arch, params.clone()).unwrap();
    let m = meta(ModelKind::Vae, preset, 16);
    let path = dir.path().join("m.safetensors");
    io::write(&path, &m, &params, &BTreeMap::new()).unwrap();
    assert!(temp_leftovers(dir.path()).is_empty());
    let loaded = Model::load(&path).unwrap();
    assert_eq!(loaded.meta(), &m);
    assert_eq!(loaded.id().len(), 12);
    let images: Vec<DepthImage> = (0..3).map(|i| formula_depth(80, 60, i)).collect();
    let before = Model::from_network(m.clone(), net, Device::Cpu, "x".into())
        .encode_reconstruct(&images)
        .unwrap();
    let after = loaded.encode_reconstruct(&images).unwrap();
    assert_eq!(before, after, "bit-identical after a round trip");
    // A frame of another size is resized to the input first.
    let big = formula_depth(160, 120, 0).resized_nearest(160, 120);
    assert_eq!(loaded.reconstruct(&[big]).unwrap()[0].len(), 80 * 60);
    let back = dce::model::resize_nearest(&after[0].reconstruction_m, (80, 60), (160, 120));
    assert_eq!(back.len(), 160 * 120);
    assert_eq!(back[0], after[0].reconstruction_m[0]);
    assert!(loaded
        .require_kind(ModelKind::Dce, "dce score")
        .unwrap_err()
        .to_string()
        .contains("needs a dce model"));
}

#[test]
fn the_input_hole_rule_travels_with_the_model_and_acts_only_at_holes() {
    let dir = tempfile::tempdir().unwrap();
    let preset = Preset::Custom {
        width: 80,
        height: 60,
    };
    let arch = Architecture::derive(60, 80, 16).unwrap();
    let params = Network::init_params(&arch, 5, &Device::Cpu).unwrap();
    let mut models = Vec::new();
    for rule in [network::InputHoles::Fill, network::InputHoles::Mark] {
        let m = ModelMeta {
            input_holes: rule,
            ..meta(ModelKind::Dce, preset, 16)
        };
        let path = dir.path().join(format!("{rule}.safetensors"));
        io::write(&path, &m, &params, &BTreeMap::new()).unwrap();
        let loaded = Model::load(&path).unwrap();
        assert_eq!(loaded.meta().input_holes, rule);
        models.push(loaded);
    }
    let mut whole = formula_depth(80, 60, 1);
    for d in &mut whole.depth_m {
        if *d <= 0.0 {
            *d = 5.0;
        }
    }
    let mut holed = whole.clone();
    for v in 20..35 {
        for u in 30..50 {
            holed.depth_m[v * 80 + u] = 0.0;
        }
    }
    let latents = |img: &DepthImage| -> Vec<Vec<f32>> {
        models
            .iter()
            .map(|m| m.encode(std::slice::from_ref(img)).unwrap().0[0].clone())
            .collect()
    };
    let (w, h) = (latents(&whole), latents(&holed));
    assert_eq!(w[0], w[1], "no holes: both rules read the same input");
    assert_ne!(h[0], h[1], "holes: fill and mark read different inputs");

    // Files written before the rule was recorded read as the paper's rule; a bad value is a
    // clear error naming the file.
    let path = std::path::Path::new("old.safetensors");
    let mut header = meta(ModelKind::Dce, preset, 16).to_header();
    header.remove(io::INPUT_HOLES_KEY);
    let old = ModelMeta::from_header(&header, path).unwrap();
    assert_eq!(old.input_holes, network::InputHoles::Mark);
    header.insert(io::INPUT_HOLES_KEY.into(), "inpaint".into());
    let e = ModelMeta::from_header(&header, path)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("old.safetensors") && e.contains("inpaint"),
        "{e}"
    );
}

#[test]
fn bad_and_mismatched_model_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let err = |path: &std::path::Path| Model::load(path).unwrap_err().to_string();

    std::fs::write(
        p("garbage.safetensors"),
        b"\x89MCAP0\r\nthis is not a model",
    )
    .unwrap();
    let e = err(&p("garbage.safetensors"));
    assert!(
        e.contains("garbage.safetensors") && e.contains("not a model file"),
        "{e}"
    );
    std::fs::write(p("short"), b"abc").unwrap();
    assert!(err(&p("short")).contains("too short"));
    assert!(err(&p("missing.safetensors")).contains("missing.safetensors"));

    // A safetensors file without dce's metadata.
    let t = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(
        &HashMap::from([("w".to_string(), t)]),
        p("plain.safetensors"),
    )
    .unwrap();
    let e = err(&p("plain.safetensors"));
    assert!(
        e.contains("not a dce model file") && e.contains("import-weights"),
        "{e}"
    );

    // Metadata that says latent 32 over tensors of latent 16.
    let arch = Architecture::derive(60, 80, 16).unwrap();
    let params = Network::init_params(&arch, 5, &Device::Cpu).unwrap();
    io::write(
        &p("liar.safetensors"),
        &meta(
            ModelKind::Dce,
            Preset::Custom {
                width: 80,
                height: 60,
            },
            32,
        ),
        &params,
        &BTreeMap::new(),
    )
    .unwrap();
    let e = err(&p("liar.safetensors"));
    assert!(
        e.contains("liar.safetensors")
            && e.contains("encoder.dense1.weight")
            && e.contains("[32, 512]"),
        "{e}"
    );

    // A size the header contradicts.
    let mut m = meta(ModelKind::Dce, Preset::Small, 16);
    m.input_width = 80;
    io::write(&p("size.safetensors"), &m, &params, &BTreeMap::new()).unwrap();
    let e = err(&p("size.safetensors"));
    assert!(e.contains("preset small is 240x135"), "{e}");

    // A PyTorch checkpoint handed straight to a command that wants a model file.
    let pth = dir.path().join("tiny.pth");
    let mut bytes = Vec::new();
    flate2::read::GzDecoder::new(std::fs::File::open(fixture("tiny.pth.gz")).unwrap())
        .read_to_end(&mut bytes)
        .unwrap();
    std::fs::write(&pth, bytes).unwrap();
    let e = err(&pth);
    assert!(
        e.contains("tiny.pth") && e.contains("not a model file"),
        "{e}"
    );

    // import-weights on something that is not a checkpoint.
    let (code, _, stderr) = dce(&[
        "import-weights",
        p("plain.safetensors").to_str().unwrap(),
        p("o.safetensors").to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(
        stderr.contains("plain.safetensors") && stderr.contains("not a PyTorch checkpoint"),
        "{stderr}"
    );
}
