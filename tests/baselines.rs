//! The FFT and wavelet baselines against numpy and PyWavelets: reference values made by
//! tests/fixtures/baselines/make_fixtures.py (committed with its outputs, so no Python here).

use std::path::PathBuf;

use dce::baselines::{
    baseline_input, fft::FftCompressor, wavelet::WaveletCompressor, Baseline, Compressor,
};
use dce::DepthImage;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/baselines")
}

struct Scene {
    name: String,
    width: usize,
    height: usize,
    stride: usize,
    input_m: Vec<f32>,
    results: Vec<serde_json::Value>,
}

fn scenes() -> Vec<Scene> {
    let text = std::fs::read_to_string(fixture_dir().join("reference.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let (width, height) = (
                s["width"].as_u64().unwrap() as usize,
                s["height"].as_u64().unwrap() as usize,
            );
            let bytes = std::fs::read(fixture_dir().join(s["file"].as_str().unwrap())).unwrap();
            assert_eq!(bytes.len(), width * height * 2);
            let input_m = bytes
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 / 1000.0)
                .collect();
            Scene {
                name: s["name"].as_str().unwrap().to_string(),
                width,
                height,
                stride: s["stride"].as_u64().unwrap() as usize,
                input_m,
                results: s["results"].as_array().unwrap().clone(),
            }
        })
        .collect()
}

fn mse(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64
}

/// Relative L2 distance between two pixel sets.
fn relative_l2(got: &[f64], want: &[f64]) -> f64 {
    let diff: f64 = got.iter().zip(want).map(|(g, w)| (g - w).powi(2)).sum();
    let norm: f64 = want.iter().map(|w| w * w).sum();
    (diff / norm).sqrt()
}

fn check(baseline: Baseline) {
    let method = baseline.name();
    let mut checked = 0;
    for scene in scenes() {
        let latents: Vec<usize> = scene
            .results
            .iter()
            .filter(|r| r["method"] == method)
            .map(|r| r["latent"].as_u64().unwrap() as usize)
            .collect();
        let compressor = Compressor::new(baseline, scene.width, scene.height).unwrap();
        let outputs = compressor.compress_many(&scene.input_m, &latents).unwrap();
        for (latent, out) in latents.iter().zip(&outputs) {
            let r = scene
                .results
                .iter()
                .find(|r| r["method"] == method && r["latent"] == *latent as u64)
                .unwrap();
            assert_eq!(out.len(), scene.width * scene.height);
            let want_mse = r["mse_m2"].as_f64().unwrap();
            let got_mse = mse(out, &scene.input_m);
            assert!(
                (got_mse - want_mse).abs() <= 0.005 * want_mse,
                "{} {method} n={latent}: MSE {got_mse} vs numpy/pywt {want_mse}",
                scene.name
            );
            let want_sum = r["sum_m"].as_f64().unwrap();
            let got_sum: f64 = out.iter().map(|x| *x as f64).sum();
            assert!(
                (got_sum - want_sum).abs() <= 0.005 * want_sum.abs(),
                "{} {method} n={latent}: sum {got_sum} vs {want_sum}",
                scene.name
            );
            let want_pixels: Vec<f64> = r["sub_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let got_pixels: Vec<f64> = (0..scene.height)
                .step_by(scene.stride)
                .flat_map(|v| (0..scene.width).step_by(scene.stride).map(move |u| (v, u)))
                .map(|(v, u)| out[v * scene.width + u] as f64)
                .collect();
            assert_eq!(got_pixels.len(), want_pixels.len());
            let rel = relative_l2(&got_pixels, &want_pixels);
            assert!(
                rel <= 0.005,
                "{} {method} n={latent}: pixels differ by {:.4} % (L2)",
                scene.name,
                rel * 100.0
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 8, "fixture cases for {method}");
}

#[test]
fn fft_agrees_with_numpy() {
    check(Baseline::Fft);
}

#[test]
fn wavelet_agrees_with_pywavelets() {
    check(Baseline::Wavelet);
}

#[test]
fn wavelet_depth_is_pywt_full_depth() {
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("reference.json")).unwrap(),
    )
    .unwrap();
    for s in json["scenes"].as_array().unwrap() {
        let c = WaveletCompressor::new(
            s["width"].as_u64().unwrap() as usize,
            s["height"].as_u64().unwrap() as usize,
        )
        .unwrap();
        for r in s["results"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["method"] == "wavelet")
        {
            assert_eq!(c.levels() as u64, r["wavelet_level"].as_u64().unwrap());
        }
    }
}

#[test]
fn more_coefficients_never_hurt() {
    let scene = &scenes()[1];
    for baseline in Baseline::ALL {
        let c = Compressor::new(baseline, scene.width, scene.height).unwrap();
        let outs = c
            .compress_many(&scene.input_m, &[16, 32, 64, 128, 256, 1024])
            .unwrap();
        let errors: Vec<f64> = outs.iter().map(|o| mse(o, &scene.input_m)).collect();
        assert!(
            errors.windows(2).all(|w| w[1] <= w[0] + 1e-9),
            "{baseline}: {errors:?}"
        );
    }
}

#[test]
fn compress_many_equals_one_at_a_time() {
    let scene = &scenes()[0];
    let fft = FftCompressor::new(scene.width, scene.height).unwrap();
    let many = fft.compress_many(&scene.input_m, &[64, 32]).unwrap();
    assert_eq!(many[1], fft.compress(&scene.input_m, 32).unwrap());
    let wavelet = WaveletCompressor::new(scene.width, scene.height).unwrap();
    let many = wavelet.compress_many(&scene.input_m, &[64, 32]).unwrap();
    assert_eq!(many[1], wavelet.compress(&scene.input_m, 32).unwrap());
}

#[test]
fn baseline_input_from_a_depth_image() {
    // The fixture scenes are preprocessed already; a canonical DepthImage gets there the same way.
    let scene = &scenes()[0];
    let canonical: Vec<f32> = scene
        .input_m
        .iter()
        .map(|&d| if d >= 10.0 { f32::INFINITY } else { d })
        .collect();
    let image = DepthImage {
        width: scene.width as u32,
        height: scene.height as u32,
        depth_m: canonical,
    };
    assert_eq!(baseline_input(&image, 10.0), scene.input_m);
}

#[test]
fn rejects_images_of_another_size() {
    let c = Compressor::new(Baseline::Wavelet, 48, 27).unwrap();
    let err = c.compress(&[1.0; 100], 32).unwrap_err().to_string();
    assert!(err.contains("48x27"), "{err}");
}
