//! The fast convolution kernels and Adam against candle's own ops and against PyTorch
//! (fixtures made by tests/fixtures/kernels/make_fixtures.py, committed).

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use dce::kernels::{self, reference, Adam, AdamConfig, ConvGeom};

type R<T> = candle_core::Result<T>;

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/kernels")
        .join(name);
    Tensor::read_npz(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .collect()
}

/// Largest difference relative to the largest magnitude of `want`, or absolute where every
/// value is below 1: the inputs are of order 1 and a sum's rounding error scales with its terms,
/// not with a result that cancels to near 0 (a one-channel bias gradient, the sum of a few
/// hundred random numbers, failed a relative 1e-4 in ~1 % of runs).
fn rel_err(got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shapes differ");
    let g = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let w = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = w.iter().fold(1f32, |m, v| m.max(v.abs()));
    g.iter()
        .zip(&w)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

fn assert_close(got: &Tensor, want: &Tensor, what: &str) {
    let e = rel_err(got, want);
    assert!(e <= 1e-4, "{what}: relative error {e:e}");
}

/// Output and the gradients of sum(y * gy) with respect to x, w and b.
struct Run {
    y: Tensor,
    dx: Tensor,
    dw: Tensor,
    db: Tensor,
}

fn run(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    gy: Option<&Tensor>,
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> R<Tensor>,
) -> (Run, Tensor) {
    let (xv, wv, bv) = (
        Var::from_tensor(x).unwrap(),
        Var::from_tensor(w).unwrap(),
        Var::from_tensor(b).unwrap(),
    );
    let y = f(xv.as_tensor(), wv.as_tensor(), bv.as_tensor()).unwrap();
    let gy = match gy {
        Some(g) => g.clone(),
        None => Tensor::randn(0f32, 1f32, y.shape(), &Device::Cpu).unwrap(),
    };
    let grads = (&y * &gy).unwrap().sum_all().unwrap().backward().unwrap();
    let get = |v: &Var| grads.get(v.as_tensor()).expect("gradient missing").clone();
    (
        Run {
            dx: get(&xv),
            dw: get(&wv),
            db: get(&bv),
            y: y.detach(),
        },
        gy,
    )
}

fn compare(got: &Run, want: &Run, what: &str) {
    assert_close(&got.y, &want.y, &format!("{what} output"));
    assert_close(&got.dx, &want.dx, &format!("{what} input gradient"));
    assert_close(&got.dw, &want.dw, &format!("{what} weight gradient"));
    assert_close(&got.db, &want.db, &format!("{what} bias gradient"));
}

fn geom_of(f: &HashMap<String, Tensor>, name: &str) -> Vec<usize> {
    f[&format!("{name}.geom")]
        .to_dtype(DType::I64)
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|v| v as usize)
        .collect()
}

fn torch_run(f: &HashMap<String, Tensor>, name: &str) -> Run {
    let t = |k: &str| f[&format!("{name}.{k}")].clone();
    Run {
        y: t("y"),
        dx: t("dx"),
        dw: t("dw"),
        db: t("db"),
    }
}

#[test]
fn conv2d_matches_pytorch() {
    let f = fixture("conv.npz");
    let names = [
        "conv_a", "conv_b", "conv_c", "conv_d", "conv_e", "conv_f", "conv_g",
    ];
    for name in names {
        let t = |k: &str| f[&format!("{name}.{k}")].clone();
        let g = geom_of(&f, name);
        let (stride, pad) = ((g[0], g[1]), [(g[2], g[3]), (g[4], g[5])]);
        let want = torch_run(&f, name);
        let (fast, _) = run(&t("x"), &t("w"), &t("b"), Some(&t("gy")), |x, w, b| {
            kernels::conv2d_padded(x, w, Some(b), stride, pad)
        });
        compare(&fast, &want, &format!("{name} fast"));
        // The candle reference takes symmetric padding only; pad explicitly otherwise.
        let (refr, _) = run(&t("x"), &t("w"), &t("b"), Some(&t("gy")), |x, w, b| {
            let x = x
                .pad_with_zeros(2, pad[0].0, pad[0].1)?
                .pad_with_zeros(3, pad[1].0, pad[1].1)?;
            reference::conv2d(&x, w, Some(b), ConvGeom::new(stride, (0, 0)))
        });
        compare(&refr, &want, &format!("{name} candle reference"));
        if pad[0].0 == pad[0].1 && pad[1].0 == pad[1].1 {
            let geom = ConvGeom::new(stride, (pad[0].0, pad[1].0));
            let (contract, _) = run(&t("x"), &t("w"), &t("b"), Some(&t("gy")), |x, w, b| {
                kernels::conv2d(x, w, Some(b), geom)
            });
            compare(&contract, &want, &format!("{name} conv2d"));
        }
    }
}

#[test]
fn conv_transpose2d_matches_pytorch() {
    let f = fixture("conv.npz");
    for name in [
        "deconv_a", "deconv_b", "deconv_c", "deconv_d", "deconv_e", "deconv_f",
    ] {
        let t = |k: &str| f[&format!("{name}.{k}")].clone();
        let g = geom_of(&f, name);
        let geom = ConvGeom::new((g[0], g[1]), (g[2], g[3])).with_output_padding((g[4], g[5]));
        let want = torch_run(&f, name);
        let (fast, _) = run(&t("x"), &t("w"), &t("b"), Some(&t("gy")), |x, w, b| {
            kernels::conv_transpose2d(x, w, Some(b), geom)
        });
        compare(&fast, &want, &format!("{name} fast"));
        let (refr, _) = run(&t("x"), &t("w"), &t("b"), Some(&t("gy")), |x, w, b| {
            reference::conv_transpose2d(x, w, Some(b), geom)
        });
        compare(&refr, &want, &format!("{name} candle reference"));
    }
}

/// A small deterministic generator for the random shapes.
struct Lcg(u64);
impl Lcg {
    fn below(&mut self, n: usize) -> usize {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 33) % n as u64) as usize
    }
    fn pick<T: Copy>(&mut self, v: &[T]) -> T {
        v[self.below(v.len())]
    }
}

fn randn(shape: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1f32, shape, &Device::Cpu).unwrap()
}

#[test]
fn conv2d_matches_candle_on_random_shapes() {
    let mut rng = Lcg(2);
    let mut cases = 0;
    while cases < 40 {
        let (n, c, o) = (1 + rng.below(3), 1 + rng.below(5), 1 + rng.below(6));
        let (h, w) = (3 + rng.below(22), 3 + rng.below(22));
        let (kh, kw) = (1 + rng.below(6), 1 + rng.below(6));
        let stride = (rng.pick(&[1, 2, 4]), rng.pick(&[1, 2, 4]));
        let padding = (rng.below(kh), rng.below(kw));
        if h + 2 * padding.0 < kh || w + 2 * padding.1 < kw {
            continue;
        }
        cases += 1;
        let geom = ConvGeom::new(stride, padding);
        let (x, wt, b) = (randn(&[n, c, h, w]), randn(&[o, c, kh, kw]), randn(&[o]));
        let what = format!("conv2d n{n} c{c} {h}x{w} o{o} k{kh}x{kw} {geom:?}");
        let (fast, gy) = run(&x, &wt, &b, None, |x, w, b| {
            kernels::conv2d(x, w, Some(b), geom)
        });
        let (want, _) = run(&x, &wt, &b, Some(&gy), |x, w, b| {
            reference::conv2d(x, w, Some(b), geom)
        });
        compare(&fast, &want, &what);
    }
}

#[test]
fn conv_transpose2d_matches_candle_on_random_shapes() {
    let mut rng = Lcg(3);
    let mut cases = 0;
    while cases < 40 {
        let (n, ci, co) = (1 + rng.below(3), 1 + rng.below(5), 1 + rng.below(5));
        let (h, w) = (1 + rng.below(12), 1 + rng.below(12));
        let (kh, kw) = (1 + rng.below(6), 1 + rng.below(6));
        let stride = (rng.pick(&[1, 2, 4]), rng.pick(&[1, 2, 4]));
        let padding = (rng.below(kh), rng.below(kw));
        let output_padding = (rng.below(stride.0), rng.below(stride.1));
        let geom = ConvGeom::new(stride, padding).with_output_padding(output_padding);
        if geom.conv_transpose2d_out((h, w), (kh, kw)).is_err() {
            continue;
        }
        cases += 1;
        let (x, wt, b) = (
            randn(&[n, ci, h, w]),
            randn(&[ci, co, kh, kw]),
            randn(&[co]),
        );
        let what = format!("conv_transpose2d n{n} ci{ci} {h}x{w} co{co} k{kh}x{kw} {geom:?}");
        let (fast, gy) = run(&x, &wt, &b, None, |x, w, b| {
            kernels::conv_transpose2d(x, w, Some(b), geom)
        });
        let (want, _) = run(&x, &wt, &b, Some(&gy), |x, w, b| {
            reference::conv_transpose2d(x, w, Some(b), geom)
        });
        compare(&fast, &want, &what);
    }
}

#[test]
fn convolutions_without_bias_match_with_zero_bias() {
    let (x, w) = (randn(&[2, 3, 9, 10]), randn(&[4, 3, 3, 3]));
    let zero = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
    let g = ConvGeom::square(2, 1);
    let a = kernels::conv2d(&x, &w, None, g).unwrap();
    let b = kernels::conv2d(&x, &w, Some(&zero), g).unwrap();
    assert_close(&a, &b, "conv2d without bias");
    let wt = randn(&[3, 4, 4, 4]);
    let a = kernels::conv_transpose2d(&x, &wt, None, g).unwrap();
    let b = kernels::conv_transpose2d(
        &x,
        &wt,
        Some(&Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap()),
        g,
    )
    .unwrap();
    assert_close(&a, &b, "conv_transpose2d without bias");
}

#[test]
fn network_input_gets_no_gradient() {
    // The input is a plain tensor (not a variable, not computed from one): nothing needs its
    // gradient, so none is computed, while the weights still get theirs.
    let x = randn(&[2, 1, 20, 30]);
    let w = Var::from_tensor(&randn(&[4, 1, 5, 5])).unwrap();
    let b = Var::from_tensor(&randn(&[4])).unwrap();
    let y = kernels::conv2d(
        &x,
        w.as_tensor(),
        Some(b.as_tensor()),
        ConvGeom::square(2, 2),
    )
    .unwrap();
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    assert!(grads.get(&x).is_none(), "the network input got a gradient");
    assert!(grads.get(w.as_tensor()).is_some() && grads.get(b.as_tensor()).is_some());
}

#[test]
fn bad_shapes_are_errors() {
    let x = randn(&[1, 3, 8, 8]);
    let err = kernels::conv2d(&x, &randn(&[2, 4, 3, 3]), None, ConvGeom::square(1, 1)).unwrap_err();
    assert!(err.to_string().contains("channels"), "{err}");
    let err =
        kernels::conv2d(&x, &randn(&[2, 3, 11, 11]), None, ConvGeom::square(1, 1)).unwrap_err();
    assert!(err.to_string().contains("does not fit"), "{err}");
    let err = kernels::conv2d(
        &x,
        &randn(&[2, 3, 3, 3]),
        None,
        ConvGeom::square(1, 1).with_output_padding((1, 0)),
    )
    .unwrap_err();
    assert!(err.to_string().contains("output padding"), "{err}");
    let err = kernels::conv_transpose2d(
        &x,
        &randn(&[3, 2, 3, 3]),
        None,
        ConvGeom::square(2, 0).with_output_padding((2, 0)),
    )
    .unwrap_err();
    assert!(err.to_string().contains("smaller than the stride"), "{err}");
    let err = kernels::conv2d(
        &x,
        &randn(&[2, 3, 3, 3]),
        Some(&randn(&[3])),
        ConvGeom::square(1, 1),
    )
    .unwrap_err();
    assert!(err.to_string().contains("bias"), "{err}");
}

fn adam_run(f: &HashMap<String, Tensor>, tag: &str, wd: f64) -> Vec<Vec<f32>> {
    let vars: Vec<(String, Var)> = ["p1", "p2"]
        .iter()
        .map(|p| {
            (
                p.to_string(),
                Var::from_tensor(&f[&format!("{tag}.{p}.init")]).unwrap(),
            )
        })
        .collect();
    let cfg = AdamConfig {
        lr: 1e-2,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: wd,
    };
    let mut opt = Adam::new(vars.clone(), cfg).unwrap();
    let mut out = Vec::new();
    for step in 0..3 {
        let mut grads = GradStore::default();
        for (name, v) in &vars {
            grads.insert(
                v.as_tensor(),
                f[&format!("{tag}.{name}.grad{step}")].clone(),
            );
        }
        opt.step(&grads).unwrap();
        for (name, v) in &vars {
            let want = &f[&format!("{tag}.{name}.after{step}")];
            let got = v.as_tensor();
            let d = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                d <= 1e-6,
                "adam {tag} step {step} {name}: differs from torch.optim.Adam by {d:e}"
            );
            out.push(got.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        }
    }
    out
}

#[test]
fn adam_matches_torch() {
    let f = fixture("adam.npz");
    adam_run(&f, "plain", 0.0);
    adam_run(&f, "decay", 0.1);
}

#[test]
fn adam_first_step_by_hand() {
    // Step 1: m = (1-b1) g, v = (1-b2) g^2, so the update is lr * g / (|g| + eps') = lr * sign(g)
    // up to eps: each parameter moves by almost exactly lr against its gradient.
    let theta = Var::from_vec(vec![1.0f32, -2.0, 0.5, 3.0], 4, &Device::Cpu).unwrap();
    let g = Tensor::from_vec(vec![0.5f32, -0.25, 2.0, 0.0], 4, &Device::Cpu).unwrap();
    let mut opt = Adam::new(
        vec![("t".into(), theta.clone())],
        AdamConfig {
            lr: 0.1,
            ..Default::default()
        },
    )
    .unwrap();
    let mut grads = GradStore::default();
    grads.insert(theta.as_tensor(), g);
    opt.step(&grads).unwrap();
    let got = theta.as_tensor().to_vec1::<f32>().unwrap();
    let want = [0.9f32, -1.9, 0.4, 3.0];
    for (a, b) in got.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    assert_eq!(opt.step_count(), 1);
}

#[test]
fn gradient_norm_covers_every_parameter_with_a_gradient() {
    // sqrt(3^2 + 4^2 + 12^2) = 13 over two parameters, one a transposed (strided) view; the
    // third has no gradient and counts for nothing.
    let dev = Device::Cpu;
    let a = Var::from_vec(vec![0f32; 2], 2, &dev).unwrap();
    let b = Var::from_vec(vec![0f32; 4], (2, 2), &dev).unwrap();
    let c = Var::from_vec(vec![0f32; 1], 1, &dev).unwrap();
    let opt = Adam::new(
        vec![
            ("a".into(), a.clone()),
            ("b".into(), b.clone()),
            ("c".into(), c),
        ],
        AdamConfig::default(),
    )
    .unwrap();
    let mut grads = GradStore::default();
    grads.insert(
        a.as_tensor(),
        Tensor::from_vec(vec![3f32, 0.0], 2, &dev).unwrap(),
    );
    let gb = Tensor::from_vec(vec![0f32, 4.0, -12.0, 0.0], (2, 2), &dev).unwrap();
    grads.insert(b.as_tensor(), gb.t().unwrap());
    assert_eq!(opt.grad_norm(&grads).unwrap(), 13.0);
}

#[test]
fn adam_state_round_trip_resumes_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.safetensors");
    let make = || {
        vec![
            (
                "a".to_string(),
                Var::from_vec(
                    (0..300)
                        .map(|i| (i as f32 * 0.37).sin())
                        .collect::<Vec<_>>(),
                    (20, 15),
                    &Device::Cpu,
                )
                .unwrap(),
            ),
            (
                "b".to_string(),
                Var::from_vec(
                    (0..40000)
                        .map(|i| (i as f32 * 0.11).cos())
                        .collect::<Vec<_>>(),
                    40000,
                    &Device::Cpu,
                )
                .unwrap(),
            ),
        ]
    };
    let grad = |vars: &[(String, Var)], step: usize| {
        let mut g = GradStore::default();
        for (i, (_, v)) in vars.iter().enumerate() {
            let n = v.elem_count();
            let vals: Vec<f32> = (0..n)
                .map(|j| ((j * 7 + step * 13 + i) as f32 * 0.013).sin())
                .collect();
            g.insert(
                v.as_tensor(),
                Tensor::from_vec(vals, v.shape(), &Device::Cpu).unwrap(),
            );
        }
        g
    };
    let cfg = AdamConfig {
        lr: 1e-3,
        weight_decay: 0.01,
        ..Default::default()
    };
    let first = make();
    let mut opt = Adam::new(first.clone(), cfg).unwrap();
    for step in 0..2 {
        opt.step(&grad(&first, step)).unwrap();
    }
    let state: HashMap<String, Tensor> = opt.state_tensors().unwrap().into_iter().collect();
    candle_core::safetensors::save(&state, &path).unwrap();

    // A fresh optimizer over a copy of the parameters, restored from the file.
    let second: Vec<(String, Var)> = first
        .iter()
        .map(|(n, v)| {
            (
                n.clone(),
                Var::from_tensor(&v.as_tensor().copy().unwrap()).unwrap(),
            )
        })
        .collect();
    let mut resumed = Adam::new(second.clone(), cfg).unwrap();
    resumed
        .load_state(&candle_core::safetensors::load(&path, &Device::Cpu).unwrap())
        .unwrap();
    assert_eq!(resumed.step_count(), 2);
    opt.step(&grad(&first, 2)).unwrap();
    resumed.step(&grad(&second, 2)).unwrap();
    for ((_, a), (_, b)) in first.iter().zip(&second) {
        let (a, b) = (
            a.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            b.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "resumed step differs"
        );
    }
}

#[test]
fn adam_state_errors_are_clear() {
    let v = Var::zeros((3, 2), DType::F32, &Device::Cpu).unwrap();
    let mut opt = Adam::new(vec![("w".into(), v)], AdamConfig::default()).unwrap();
    let mut state: HashMap<String, Tensor> = opt.state_tensors().unwrap().into_iter().collect();
    state.insert(
        "adam.m.w".into(),
        Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    let err = opt.load_state(&state).unwrap_err().to_string();
    assert!(err.contains("adam.m.w") && err.contains("shape"), "{err}");
    state.remove("adam.step");
    let err = opt.load_state(&state).unwrap_err().to_string();
    assert!(err.contains("adam.step"), "{err}");
    assert!(Adam::new(
        vec![],
        AdamConfig {
            beta1: 1.0,
            ..Default::default()
        }
    )
    .is_err());
}

/// Output and input gradients of `f` against `g` (candle's ops), for sum(y * gy).
fn compare_elementwise(
    inputs: &[Tensor],
    f: impl Fn(&[Tensor]) -> R<Tensor>,
    g: impl Fn(&[Tensor]) -> R<Tensor>,
    what: &str,
) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let (y1, y2) = (f(&ts).unwrap(), g(&ts).unwrap());
    assert_close(&y1, &y2, &format!("{what} output"));
    let gy = randn(y1.dims());
    let g1 = (&y1 * &gy).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (&y2 * &gy).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, t) in ts.iter().enumerate() {
        match (g1.get(t), g2.get(t)) {
            (Some(a), Some(b)) => assert_close(a, b, &format!("{what} gradient {i}")),
            (None, None) => {}
            (a, b) => panic!(
                "{what} gradient {i}: present {} vs {}",
                a.is_some(),
                b.is_some()
            ),
        }
    }
}

#[test]
fn elementwise_ops_match_candle() {
    let shape = [3, 5, 17, 23];
    let (a, b) = (randn(&shape), randn(&shape));
    compare_elementwise(
        std::slice::from_ref(&a),
        |t| kernels::elu(&t[0], 1.0),
        |t| t[0].elu(1.0),
        "elu",
    );
    compare_elementwise(
        std::slice::from_ref(&a),
        |t| kernels::elu(&t[0], 0.5),
        |t| t[0].elu(0.5),
        "elu alpha 0.5",
    );
    compare_elementwise(
        std::slice::from_ref(&a),
        |t| kernels::relu(&t[0]),
        |t| t[0].relu(),
        "relu",
    );
    compare_elementwise(
        &[a.clone(), b.clone()],
        |t| kernels::add_elu(&t[0], &t[1], 1.0),
        |t| (&t[0] + &t[1])?.elu(1.0),
        "add_elu",
    );
    // The target of the loss: zeros and negatives are masked out.
    let target = (Tensor::rand(0f32, 1f32, &shape, &Device::Cpu).unwrap() - 0.3).unwrap();
    compare_elementwise(
        std::slice::from_ref(&a),
        |t| kernels::sigmoid_masked_sse(&t[0], &target),
        |t| {
            let mask = target.gt(0.0)?.to_dtype(DType::F32)?;
            ((candle_nn::ops::sigmoid(&t[0])? - &target)? * mask)?
                .sqr()?
                .sum((1, 2, 3))
        },
        "sigmoid_masked_sse",
    );
    // The asymmetric loss: errors that claim more than the target count 4 times.
    compare_elementwise(
        std::slice::from_ref(&a),
        |t| kernels::sigmoid_masked_weighted_sse(&t[0], &target, 4.0),
        |t| {
            let mask = target.gt(0.0)?.to_dtype(DType::F32)?;
            let err = ((candle_nn::ops::sigmoid(&t[0])? - &target)? * mask)?;
            let over = err.gt(0.0)?.to_dtype(DType::F32)?.detach();
            let weight = ((over * 3.0)? + 1.0)?;
            (err.sqr()? * weight)?.sum((1, 2, 3))
        },
        "sigmoid_masked_weighted_sse",
    );
    assert!(kernels::add_elu(&a, &randn(&[3, 5, 17, 22]), 1.0).is_err());
    assert!(kernels::sigmoid_masked_sse(&a, &randn(&[3, 5, 17, 22])).is_err());
    assert!(kernels::sigmoid_masked_weighted_sse(&a, &target, 0.0).is_err());
}

#[test]
fn fused_activations_match_the_convolution_then_the_activation() {
    use kernels::Activation;
    // A conv2d with unequal padding and stride 2, then ELU (the encoder's conv0_1).
    let (x, w, b) = (randn(&[2, 3, 13, 18]), randn(&[4, 3, 3, 3]), randn(&[4]));
    let pad = [(2, 1), (0, 2)];
    for (act, name) in [
        (Activation::Elu(1.0), "elu"),
        (Activation::Relu, "relu"),
        (Activation::None, "none"),
    ] {
        let (got, gy) = run(&x, &w, &b, None, |x, w, b| {
            kernels::conv2d_padded_act(x, w, Some(b), (2, 2), pad, act)
        });
        let (want, _) = run(&x, &w, &b, Some(&gy), |x, w, b| {
            let y = kernels::conv2d_padded(x, w, Some(b), (2, 2), pad)?;
            match act {
                Activation::Elu(a) => y.elu(a),
                Activation::Relu => y.relu(),
                Activation::None => Ok(y),
            }
        });
        compare(&got, &want, &format!("conv2d + {name}"));
    }
    // A transposed convolution with output padding, then ReLU (the decoder's deconv layers).
    let (x, w, b) = (randn(&[2, 4, 7, 9]), randn(&[4, 3, 5, 5]), randn(&[3]));
    let g = ConvGeom::square(2, 2).with_output_padding((0, 1));
    for (act, name) in [(Activation::Relu, "relu"), (Activation::Elu(0.5), "elu")] {
        let (got, gy) = run(&x, &w, &b, None, |x, w, b| {
            kernels::conv_transpose2d_act(x, w, Some(b), g, act)
        });
        let (want, _) = run(&x, &w, &b, Some(&gy), |x, w, b| {
            let y = reference::conv_transpose2d(x, w, Some(b), g)?;
            match act {
                Activation::Elu(a) => y.elu(a),
                Activation::Relu => y.relu(),
                Activation::None => Ok(y),
            }
        });
        compare(&got, &want, &format!("conv_transpose2d + {name}"));
    }
}

/// Runs `dce completions bash` (a command that does no work of its own) with `DCE_KERNELS`.
fn dce_with_kernels(value: &str) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(["completions", "bash"])
        .env(kernels::ISA_ENV, value)
        .output()
        .unwrap()
}

#[test]
fn dce_kernels_names_a_path_or_the_command_stops_with_a_clear_error() {
    let o = dce_with_kernels("sse9");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("DCE_KERNELS=\"sse9\" is not a kernel path")
            && err.contains("portable, avx2, avx512, neon"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    for isa in kernels::Isa::ALL {
        let o = dce_with_kernels(isa.name());
        let err = String::from_utf8_lossy(&o.stderr);
        if isa.supported() {
            assert!(o.status.success(), "{isa}: {err}");
        } else {
            assert_eq!(o.status.code(), Some(1), "{isa}: {err}");
            assert!(
                err.contains(&format!(
                    "DCE_KERNELS={isa} asks for a kernel path this CPU does not have"
                )) && err.contains("portable"),
                "{isa}: {err}"
            );
        }
    }
}

/// Grids of a few positions run several images per GEMM in the gradients (the layers at the
/// end of the encoder and the start of the decoder): batches that make several such groups,
/// the last one short, against candle's ops.
#[test]
fn small_grids_batched_per_gemm_match_candle() {
    for (n, c, o, hw) in [
        (16, 16, 24, (5, 5)),
        (37, 8, 20, (4, 7)),
        (5, 33, 9, (9, 15)),
    ] {
        let geom = ConvGeom::new((2, 2), (1, 1));
        let (x, wt, b) = (
            randn(&[n, c, hw.0, hw.1]),
            randn(&[o, c, 3, 3]),
            randn(&[o]),
        );
        let what = format!("conv2d n{n} c{c} {hw:?} o{o}");
        let (fast, gy) = run(&x, &wt, &b, None, |x, w, b| {
            kernels::conv2d(x, w, Some(b), geom)
        });
        let (want, _) = run(&x, &wt, &b, Some(&gy), |x, w, b| {
            reference::conv2d(x, w, Some(b), geom)
        });
        compare(&fast, &want, &what);

        let geom = ConvGeom::new((1, 1), (1, 1));
        let (x, wt, b) = (
            randn(&[n, o, hw.0, hw.1]),
            randn(&[o, c, 3, 3]),
            randn(&[c]),
        );
        let what = format!("conv_transpose2d n{n} ci{o} {hw:?} co{c}");
        let (fast, gy) = run(&x, &wt, &b, None, |x, w, b| {
            kernels::conv_transpose2d(x, w, Some(b), geom)
        });
        let (want, _) = run(&x, &wt, &b, Some(&gy), |x, w, b| {
            reference::conv_transpose2d(x, w, Some(b), geom)
        });
        compare(&fast, &want, &what);
    }
}

/// A `dce bench` of a tiny network, whole-network figures only, as JSON; `spin` sets candle's
/// spin limit in its environment.
fn tiny_bench(spin: Option<&str>) -> serde_json::Value {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_dce"));
    cmd.args([
        "bench",
        "--preset",
        "64x48",
        "--latent",
        "8",
        "--batch",
        "2",
        "--steps",
        "1",
        "--runs",
        "1",
        "--no-layers",
        "--no-torch",
        "--json",
        "-q",
    ]);
    if let Some(v) = spin {
        cmd.env(dce::kernels::CANDLE_SPIN_VAR, v);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `dce bench` states the work of a step and the share of this CPU's measured peak it reaches.
#[test]
fn bench_reports_flops_and_the_share_of_the_measured_peak() {
    let r = tiny_bench(None);
    let arch = dce::model::Architecture::derive(48, 64, 8).unwrap();
    let macs = arch.forward_macs();
    assert_eq!(r["flops"]["encode"].as_u64(), Some(2 * macs.encoder));
    assert_eq!(
        r["flops"]["train_per_image"].as_u64(),
        Some(macs.train_flops_per_image())
    );
    let images_per_s = r["dce"]["train_images_per_s"].as_f64().unwrap();
    let gflops = r["dce_gflops"]["train"].as_f64().unwrap();
    let expected = macs.train_flops_per_image() as f64 * images_per_s / 1e9;
    assert!((gflops - expected).abs() <= 1e-9 * expected.max(1.0), "{r}");
    let peak = &r["peak"];
    assert_eq!(peak["threads"], r["threads"]);
    let p = peak["gflops"].as_f64().unwrap();
    // A real network step cannot beat a loop of nothing but FMAs.
    assert!(p > 0.0 && gflops < p, "{r}");
    // dce keeps candle's elementwise workers from spinning unless the user asks otherwise.
    let want = std::env::var(dce::kernels::CANDLE_SPIN_VAR).unwrap_or_else(|_| "0".into());
    assert_eq!(r["candle_spin_limit"], want.as_str(), "{r}");
    let r = tiny_bench(Some("1000"));
    assert_eq!(r["candle_spin_limit"], "1000", "{r}");
}
