//! Metrics on hand-made images whose answers are worked out by hand.

use dce::metrics::{ErrorSums, DISTANCE_BANDS, OVER_CLAIM_MARGIN_M};

const ONE_GREY_LEVEL_M: f32 = 10.0 / 255.0;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * b.abs().max(1.0)
}

#[test]
fn hand_made_image() {
    // Pixel 3 is invalid in the truth and must not count, however wrong its prediction.
    let truth = [1.0, 3.0, 8.0, 0.0, 4.0];
    let prediction = [1.5, 2.0, 8.0, 9.0, 4.04];
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&prediction, &truth).unwrap();
    let s = sums.summary();
    assert_eq!(s.images, 1);
    assert_eq!(s.valid_pixels, 4);
    // Errors 0.5, -1, 0, 0.04: squares sum to 1.2516.
    assert!(close(s.mse_m2.unwrap(), 1.2516 / 4.0));
    assert!(close(s.mse_255.unwrap(), 1.2516 / 4.0 * 25.5 * 25.5));
    assert!(close(s.mae_m.unwrap(), 1.54 / 4.0));
    assert!(close(s.image_sse_unit.unwrap(), 1.2516 / 100.0));
    // Only 1.5 against 1.0 is more than 5 cm too far; 4.04 against 4.0 is within the margin.
    assert!(close(s.over_claim.unwrap(), 0.25));
    assert!(close(s.band_mae_m("0-2").unwrap(), 0.5));
    assert!(close(s.band_mae_m("2-5").unwrap(), 0.52));
    assert!(close(s.band_mae_m("5-10").unwrap(), 0.0));
    assert_eq!(s.band_pixels["2-5"], 2);
}

#[test]
fn one_grey_level_of_error_is_mse_one_on_the_paper_scale() {
    let truth = vec![5.0f32; 64];
    let prediction: Vec<f32> = truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if i % 2 == 0 {
                t + ONE_GREY_LEVEL_M
            } else {
                t - ONE_GREY_LEVEL_M
            }
        })
        .collect();
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&prediction, &truth).unwrap();
    let s = sums.summary();
    assert!((s.mse_255.unwrap() - 1.0).abs() < 1e-5, "{:?}", s.mse_255);
    // 3.9 cm is under the 5 cm margin both ways: no over-claims.
    assert_eq!(s.over_claim, Some(0.0));
    // With a 20 m max range the same metres are half as many grey levels: a quarter of the MSE.
    let mut wide = ErrorSums::new(20.0);
    wide.add_image(&prediction, &truth).unwrap();
    assert!((wide.summary().mse_255.unwrap() - 0.25).abs() < 1e-5);
}

#[test]
fn over_claims_start_past_the_margin() {
    let truth = [3.0f32, 3.0, 3.0];
    let prediction = [
        3.0 + OVER_CLAIM_MARGIN_M * 0.9,
        3.0 + OVER_CLAIM_MARGIN_M * 1.1,
        1.0,
    ];
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&prediction, &truth).unwrap();
    // Only the second is too far; claiming less free space (the third) is never an over-claim.
    assert!(close(sums.summary().over_claim.unwrap(), 1.0 / 3.0));
}

#[test]
fn pooled_over_pixels_but_image_sse_averaged_over_images() {
    // Image A: 1 valid pixel off by 1 m. Image B: 3 valid pixels exact.
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&[2.0, 0.0], &[1.0, 0.0]).unwrap();
    sums.add_image(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]).unwrap();
    let s = sums.summary();
    assert_eq!((s.images, s.valid_pixels), (2, 4));
    assert!(close(s.mse_m2.unwrap(), 0.25));
    // (0.01 + 0) / 2 images.
    assert!(close(s.image_sse_unit.unwrap(), 0.005));
    assert!(close(s.over_claim.unwrap(), 0.25));
}

#[test]
fn merging_equals_adding_everything_to_one() {
    let frames: Vec<(Vec<f32>, Vec<f32>)> = (0..6)
        .map(|k| {
            let truth: Vec<f32> = (0..50)
                .map(|i| {
                    if (i + k) % 7 == 0 {
                        0.0
                    } else {
                        0.3 + ((i * 13 + k * 5) % 97) as f32 * 0.1
                    }
                })
                .collect();
            let pred: Vec<f32> = truth
                .iter()
                .enumerate()
                .map(|(i, t)| t + ((i as f32 + k as f32) * 0.7).sin() * 0.4)
                .collect();
            (pred, truth)
        })
        .collect();
    let mut all = ErrorSums::new(10.0);
    for (p, t) in &frames {
        all.add_image(p, t).unwrap();
    }
    let mut a = ErrorSums::new(10.0);
    let mut b = ErrorSums::new(10.0);
    for (i, (p, t)) in frames.iter().enumerate() {
        if i < 2 {
            a.add_image(p, t).unwrap()
        } else {
            b.add_image(p, t).unwrap()
        }
    }
    a.merge(&b).unwrap();
    let (x, y) = (a.summary(), all.summary());
    assert_eq!(x.valid_pixels, y.valid_pixels);
    assert!(close(x.mse_255.unwrap(), y.mse_255.unwrap()));
    assert!(close(x.over_claim.unwrap(), y.over_claim.unwrap()));
    for band in DISTANCE_BANDS {
        assert_eq!(
            x.band_mae_m(band.name).is_some(),
            y.band_mae_m(band.name).is_some()
        );
        if let (Some(p), Some(q)) = (x.band_mae_m(band.name), y.band_mae_m(band.name)) {
            assert!(close(p, q));
        }
        let bias = |s: &dce::metrics::ErrorSummary| s.bias_by_band_m[band.name];
        assert_eq!(bias(&x).is_some(), bias(&y).is_some());
        if let (Some(p), Some(q)) = (bias(&x), bias(&y)) {
            assert!(close(p, q));
        }
    }
    assert!(a.merge(&ErrorSums::new(20.0)).is_err());
}

#[test]
fn bias_by_band_keeps_the_sign_that_mae_loses() {
    let mut sums = ErrorSums::new(10.0);
    // Near pixels (truth 1 m) claimed 0.5 m too far and 0.1 m too near: bias +0.2, MAE 0.3;
    // far pixels (truth 8 m) claimed 2 m too near: bias -2, MAE 2.
    sums.add_image(&[1.5, 0.9, 6.0, 6.0], &[1.0, 1.0, 8.0, 8.0])
        .unwrap();
    let s = sums.summary();
    assert!(close(s.bias_by_band_m["0-2"].unwrap(), 0.2));
    assert!(close(s.band_mae_m("0-2").unwrap(), 0.3));
    assert!(close(s.bias_by_band_m["5-10"].unwrap(), -2.0));
    assert!(close(s.band_mae_m("5-10").unwrap(), 2.0));
    assert!(s.bias_by_band_m["2-5"].is_none());
    // Sums written before the field existed read as no bias.
    let mut old = serde_json::to_value(&sums).unwrap();
    old.as_object_mut().unwrap().remove("band_sum_error_m");
    let back: ErrorSums = serde_json::from_value(old).unwrap();
    assert_eq!(back.band_sum_error_m, [0.0; 3]);
}

#[test]
fn no_return_predictions_read_as_max_range_and_nan_as_zero() {
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&[f32::INFINITY, f32::NAN], &[10.0, 2.0])
        .unwrap();
    let s = sums.summary();
    assert!(close(s.mae_m.unwrap(), 1.0));
    assert_eq!(s.over_claim, Some(0.0));
}

#[test]
fn mismatched_sizes_are_an_error() {
    let mut sums = ErrorSums::new(10.0);
    let err = sums.add_image(&[1.0, 2.0], &[1.0]).unwrap_err().to_string();
    assert!(err.contains("2 pixels"), "{err}");
}

#[test]
fn summary_serialises_bands_as_an_object() {
    let mut sums = ErrorSums::new(10.0);
    sums.add_image(&[1.0], &[1.0]).unwrap();
    let json = serde_json::to_value(sums.summary()).unwrap();
    assert_eq!(json["mae_by_band_m"]["0-2"], 0.0);
    assert!(json["mae_by_band_m"]["2-5"].is_null());
}
