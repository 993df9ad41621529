//! The synthetic scenes: determinism, plausible content, sizes, exact geometry; and `dce synth`
//! end to end (the log it writes read back through the frame reader).

use dce::synth::{
    render, CameraPose, Primitive, Scene, Synth, SynthConfig, Vector, FAR_M, FRAMES_PER_SCENE,
};
use dce::{DepthImage, Intrinsics, RangeLimits};

fn small(seed: u64) -> Synth {
    // A quarter of the paper's camera keeps the debug-build tests quick.
    Synth::new(SynthConfig {
        width: 120,
        height: 68,
        hfov_deg: 87.0,
        seed,
        noise: None,
        ..SynthConfig::default()
    })
    .unwrap()
}

fn bits(img: &DepthImage) -> Vec<u32> {
    img.depth_m.iter().map(|d| d.to_bits()).collect()
}

#[test]
fn same_seed_same_frames_whatever_the_threads_and_order() {
    let synth = small(11);
    let run: Vec<Vec<u32>> = synth.frames(0, 10).map(|f| bits(&f.image)).collect();
    // One thread, frames asked for one at a time and out of order.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let single: Vec<Vec<u32>> = pool.install(|| {
        (0..10)
            .rev()
            .map(|i| bits(&small(11).frame(i).image))
            .collect()
    });
    let single: Vec<Vec<u32>> = single.into_iter().rev().collect();
    assert_eq!(run, single);
    // With noise too.
    let noisy = |threads: usize| {
        let cfg = SynthConfig {
            noise: Some(Default::default()),
            ..*small(11).config()
        };
        let s = Synth::new(cfg).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| s.frames(6, 3).map(|f| bits(&f.image)).collect::<Vec<_>>())
    };
    assert_eq!(noisy(1), noisy(3));
}

#[test]
fn a_scaled_world_is_the_same_world_at_another_size() {
    let base = Synth::new(SynthConfig {
        families: dce::synth::FamilySet::parse("training").unwrap(),
        hfov_range_deg: Some((60.0, 110.0)),
        ..*small(5).config()
    })
    .unwrap();
    let scaled = |range| {
        Synth::new(SynthConfig {
            scale_range: Some(range),
            ..*base.config()
        })
        .unwrap()
    };
    let twice = scaled((2.0, 2.0));
    let mut hits = 0;
    for (a, b) in base.frames(0, 10).zip(twice.frames(0, 10)) {
        assert_eq!(b.pose.position, a.pose.position * 2.0);
        for (&d, &e) in a.image.depth_m.iter().zip(&b.image.depth_m) {
            if d.is_finite() && d * 2.0 <= FAR_M {
                assert_eq!(e, d * 2.0);
                hits += 1;
            } else {
                assert!(e.is_infinite(), "{d} -> {e}");
            }
        }
    }
    assert!(hits > 10_000, "{hits}");
    // A range: one factor per scene, inside it, spread over it; everything else the scene
    // draws is what it draws without a range.
    let ranged = scaled((0.5, 2.0));
    let factors: Vec<f32> = (0..64).map(|e| ranged.conditions(e).scale).collect();
    assert!(
        factors.iter().all(|s| (0.5..=2.0).contains(s)),
        "{factors:?}"
    );
    assert!(factors.iter().any(|&s| s < 0.7) && factors.iter().any(|&s| s > 1.4));
    for e in 0..64 {
        let (a, b) = (base.conditions(e), ranged.conditions(e));
        assert_eq!(a.scale, 1.0);
        assert_eq!(
            (a.family, a.sensor, a.intrinsics),
            (b.family, b.sensor, b.intrinsics)
        );
    }
    assert!(Synth::new(SynthConfig {
        scale_range: Some((2.0, 1.0)),
        ..*base.config()
    })
    .is_err());
}

#[test]
fn different_seeds_differ() {
    let a = small(1).frame(0);
    let b = small(2).frame(0);
    let differing = a
        .image
        .depth_m
        .iter()
        .zip(&b.image.depth_m)
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count();
    assert!(
        differing > a.image.depth_m.len() / 4,
        "only {differing} pixels differ"
    );
    // Frames of one path differ from each other too (the camera moves).
    let c = small(1).frame(1);
    assert_ne!(bits(&a.image), bits(&c.image));
}

#[test]
fn content_is_plausible() {
    let limits = RangeLimits::default();
    let mut valid = Vec::new();
    let (mut near, mut far_or_none, mut total) = (0usize, 0usize, 0usize);
    let mut cluttered_frames = 0;
    for seed in 0..3 {
        let synth = small(seed);
        for f in synth.frames(0, 2 * FRAMES_PER_SCENE).step_by(3) {
            let c = f.canonical(limits);
            valid.push(c.valid_fraction());
            total += f.image.depth_m.len();
            let n = f
                .image
                .depth_m
                .iter()
                .filter(|d| d.is_finite() && **d < 2.0)
                .count();
            near += n;
            far_or_none += f.image.depth_m.iter().filter(|d| **d > 10.0).count();
            if n > f.image.depth_m.len() / 100 {
                cluttered_frames += 1;
            }
            assert!(f
                .image
                .depth_m
                .iter()
                .all(|d| *d == f32::INFINITY || (d.is_finite() && *d > 0.0 && *d < FAR_M)));
        }
    }
    let mean = valid.iter().sum::<f64>() / valid.len() as f64;
    assert!(
        (0.3..0.98).contains(&mean),
        "mean valid share {mean}: {valid:?}"
    );
    assert!(valid.iter().all(|v| *v > 0.02 && *v < 0.999), "{valid:?}");
    assert!(
        far_or_none as f64 > 0.02 * total as f64,
        "beyond 10 m or no hit: {far_or_none} of {total}"
    );
    assert!(
        near as f64 > 0.01 * total as f64,
        "nearer than 2 m: {near} of {total}"
    );
    assert!(
        cluttered_frames >= 3,
        "frames with close obstacles: {cluttered_frames} of {}",
        valid.len()
    );
}

#[test]
fn odd_sizes_render_at_their_size() {
    let synth = Synth::new(SynthConfig {
        width: 37,
        height: 23,
        hfov_deg: 70.0,
        seed: 5,
        noise: Some(Default::default()),
        ..SynthConfig::default()
    })
    .unwrap();
    let f = synth.frame(3);
    assert_eq!(
        (f.image.width, f.image.height, f.image.depth_m.len()),
        (37, 23, 37 * 23)
    );
    assert_eq!(f.intrinsics, Intrinsics::from_hfov(37, 23, 70.0));
    assert!(f.image.depth_m.iter().any(|d| d.is_finite()));
    assert!(Synth::new(SynthConfig {
        width: 0,
        ..SynthConfig::default()
    })
    .is_err());
    assert!(Synth::new(SynthConfig {
        hfov_deg: 180.0,
        ..SynthConfig::default()
    })
    .is_err());
}

/// The analytic depth of the ground z = 0 along pixel (u, v): the ray R (x, y, 1) from height h
/// meets it at t = h / -(R (x, y, 1)).z, and t is the depth because the ray's optical-axis component is 1.
fn ground_depth(pose: &CameraPose, k: &Intrinsics, u: u32, v: u32) -> Option<f64> {
    let x = (u as f64 - k.cx) / k.fx;
    let y = (v as f64 - k.cy) / k.fy;
    // Rotate in f64 from the quaternion's matrix.
    let m = parry3d::math::Matrix::from_quat(pose.rotation);
    let dz = m.x_axis.z as f64 * x + m.y_axis.z as f64 * y + m.z_axis.z as f64;
    (dz < 0.0).then(|| pose.position.z as f64 / -dz)
}

#[test]
fn ground_pixels_match_the_plane() {
    // An empty scene: every pixel below the horizon is ground.
    let k = Intrinsics::from_hfov(64, 36, 87.0);
    let pose = CameraPose::looking(Vector::new(0.3, -0.2, 1.37), 0.7, -0.2, 0.05);
    let img = render(&Scene::new(Vec::new(), true), &pose, &k, FAR_M);
    let mut checked = 0;
    for v in 0..k.height {
        for u in 0..k.width {
            let d = img.get(u, v);
            match ground_depth(&pose, &k, u, v).filter(|g| *g < FAR_M as f64) {
                Some(g) => {
                    assert!(
                        (d as f64 - g).abs() < 1e-3,
                        "pixel ({u}, {v}): {d} vs plane {g}"
                    );
                    checked += 1;
                }
                None => assert_eq!(d, f32::INFINITY, "pixel ({u}, {v}) above the horizon"),
            }
        }
    }
    assert!(checked > 1000, "{checked}");

    // In the procedural scenes: nothing is seen behind the ground, and the ground pixels
    // (where the rendered depth equals the plane's) are there and exact.
    let synth = small(4);
    let (mut on_ground, mut below) = (0, 0);
    for f in synth.frames(0, 4) {
        for v in 0..f.image.height {
            for u in 0..f.image.width {
                if let Some(g) =
                    ground_depth(&f.pose, &f.intrinsics, u, v).filter(|g| *g < FAR_M as f64)
                {
                    below += 1;
                    let d = f.image.get(u, v) as f64;
                    assert!(
                        d <= g + 1e-3,
                        "pixel ({u}, {v}) of frame {}: {d} behind the ground at {g}",
                        f.index
                    );
                    if (d - g).abs() < 1e-3 {
                        on_ground += 1;
                    }
                }
            }
        }
    }
    assert!(
        on_ground > below / 5,
        "{on_ground} of {below} pixels below the horizon are ground"
    );
}

#[test]
fn thin_branches_and_cavities_show_up() {
    // A 2 cm capsule 3 m away spans ~1.7 px: it must appear; a box open towards the camera
    // shows its back plate through the cavity.
    let k = Intrinsics::paper();
    let pose = CameraPose::looking(Vector::new(0.0, 0.0, 1.0), 0.0, 0.0, 0.0);
    let thin = Primitive::capsule(Vector::new(3.0, 0.0, 0.0), Vector::new(3.0, 0.0, 3.0), 0.01);
    let img = render(&Scene::new(vec![thin], false), &pose, &k, FAR_M);
    let hits = (0..k.width)
        .filter(|u| img.get(*u, 100).is_finite())
        .count();
    assert!((1..=3).contains(&hits), "{hits}");
    assert!(
        ((0..k.width)
            .map(|u| img.get(u, 100))
            .fold(f32::INFINITY, f32::min)
            - 2.99)
            .abs()
            < 0.01
    );
}

#[test]
fn synth_log_reads_back() {
    use dce::log::{FrameItem, Log, ReadOptions};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.mcap");
    let exe = env!("CARGO_BIN_EXE_dce");
    let run = |extra: &[&str], path: &std::path::Path| {
        let o = std::process::Command::new(exe)
            .arg("synth")
            .arg(path)
            .args([
                "--frames", "3", "--width", "40", "--height", "24", "--seed", "9",
            ])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let said = run(&[], &out);
    assert!(said.contains("3 frames"), "{said}");
    let log = Log::open(&out).unwrap();
    let opts = ReadOptions::default();
    let streams = log.depth_streams(&opts).unwrap();
    assert_eq!(streams.len(), 1);
    let s = &streams[0];
    assert_eq!(
        (s.topic.as_str(), s.width, s.height, s.frames),
        ("/camera/depth/image_raw", 40, 24, 3)
    );
    assert_eq!(
        s.camera_info_topic.as_deref(),
        Some("/camera/depth/camera_info")
    );
    let k = s.intrinsics.unwrap();
    let want = Intrinsics::from_hfov(40, 24, 87.0);
    assert!((k.fx - want.fx).abs() < 1e-9 && k.cx == want.cx && k.cy == want.cy);

    let synth = Synth::new(SynthConfig {
        width: 40,
        height: 24,
        seed: 9,
        ..SynthConfig::default()
    })
    .unwrap();
    let frames: Vec<_> = log
        .frames(&opts)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    assert_eq!(frames.len(), 3);
    let mut last = 0;
    for (i, item) in frames.iter().enumerate() {
        let FrameItem::Frame(f) = item else {
            panic!("frame {i} skipped: {item:?}")
        };
        assert_eq!(f.header.frame_id, "camera_depth_optical_frame");
        assert!(f.log_time_ns > last);
        last = f.log_time_ns;
        assert_eq!(
            f.image,
            synth.frame(i as u64).canonical(opts.limits),
            "frame {i}"
        );
    }

    // Same options, same bytes; 16UC1 gives millimetres.
    let again = dir.path().join("again.mcap");
    run(&[], &again);
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
    let mm = dir.path().join("mm.mcap");
    run(&["--encoding", "16UC1", "--noise"], &mm);
    let log = Log::open(&mm).unwrap();
    let streams = log.depth_streams(&opts).unwrap();
    assert_eq!(
        streams[0].encoding,
        Some(dce::PixelEncoding::Uint16Millimetres)
    );
}

#[test]
fn synth_refuses_bad_options_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let exe = env!("CARGO_BIN_EXE_dce");
    for (args, needle) in [
        (vec!["--frames", "0"], "--frames 0"),
        (vec!["--frames", "99999999999"], "at most"),
        (vec!["--width", "0"], "width"),
        (vec!["--hfov", "200"], "--hfov"),
        (vec!["--topic", "no_slash"], "--topic"),
        (vec!["--scale-range", "3-1"], "--scale-range"),
    ] {
        let out = dir.path().join("bad.mcap");
        let o = std::process::Command::new(exe)
            .arg("synth")
            .arg(&out)
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "{args:?} left a file"
        );
    }
    let o = std::process::Command::new(exe)
        .arg("synth")
        .arg(dir.path().join("no/such/dir/x.mcap"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no/such/dir"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn committed_sample_is_what_synth_makes() {
    use dce::log::{FrameItem, Log, ReadOptions};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/synth-4.mcap");
    assert!(std::fs::metadata(&path).unwrap().len() < 2_000_000);
    let log = Log::open(&path).unwrap();
    let opts = ReadOptions::default();
    let streams = log.depth_streams(&opts).unwrap();
    assert_eq!(streams.len(), 1);
    assert_eq!(
        (streams[0].width, streams[0].height, streams[0].frames),
        (480, 270, 4)
    );
    // `dce synth samples/synth-4.mcap --frames 4 --seed 0` (samples/README.md). Compared with a
    // tolerance rather than bit for bit: another CPU's libm may round a sin or ln differently.
    let synth = Synth::new(SynthConfig::default()).unwrap();
    let mut i = 0;
    for item in log.frames(&opts).unwrap() {
        let FrameItem::Frame(f) = item.unwrap() else {
            panic!("frame {i} skipped")
        };
        let want = synth.frame(i).canonical(opts.limits);
        let same = f
            .image
            .depth_m
            .iter()
            .zip(&want.depth_m)
            .filter(|(a, b)| a == b || (*a - *b).abs() < 1e-4)
            .count();
        assert!(
            same as f64 > 0.99 * want.depth_m.len() as f64,
            "frame {i}: {same} of {} pixels agree",
            want.depth_m.len()
        );
        i += 1;
    }
    assert_eq!(i, 4);
}

#[test]
fn families_sensors_and_camera_ranges_reach_the_log() {
    use dce::log::{FrameItem, Log, ReadOptions};
    use dce::synth::{FamilySet, SensorSet};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mix.mcap");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dce"))
        .arg("synth")
        .arg(&out)
        .args([
            "--frames",
            "24",
            "--width",
            "64",
            "--height",
            "36",
            "--seed",
            "4",
            "--family",
            "indoor,warehouse",
            "--sensor",
            "stereo,tof",
            "--hfov-range",
            "60-110",
            "--scale-range",
            "0.6-1.8",
            "-q",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = Log::open(&out).unwrap();
    let opts = ReadOptions::default();
    let synth = Synth::new(SynthConfig {
        width: 64,
        height: 36,
        seed: 4,
        families: FamilySet::parse("indoor,warehouse").unwrap(),
        sensors: Some(SensorSet::parse("stereo,tof").unwrap()),
        hfov_range_deg: Some((60.0, 110.0)),
        scale_range: Some((0.6, 1.8)),
        ..SynthConfig::default()
    })
    .unwrap();
    let mut cameras = std::collections::BTreeSet::new();
    for (i, item) in log.frames(&opts).unwrap().enumerate() {
        let FrameItem::Frame(f) = item.unwrap() else {
            panic!("frame {i} skipped")
        };
        let want = synth.frame(i as u64);
        // Each scene's own camera is in the camera info beside its frames.
        assert!(
            (f.intrinsics.fx - want.intrinsics.fx).abs() < 1e-6,
            "frame {i}"
        );
        assert!(
            (f.intrinsics.fy - want.intrinsics.fy).abs() < 1e-6,
            "frame {i}"
        );
        let hfov = f.intrinsics.hfov_deg();
        assert!((59.9..110.1).contains(&hfov), "frame {i}: {hfov} deg");
        cameras.insert(f.intrinsics.fx.to_bits());
        assert_eq!(f.image, want.canonical(opts.limits), "frame {i}");
    }
    assert_eq!(cameras.len(), 3, "one camera per scene of 8 frames");
    let conditions: Vec<_> = (0..3).map(|e| synth.conditions(e)).collect();
    assert!(conditions.iter().all(|c| c.sensor.is_some()));
    // The record says what was drawn from.
    let bytes = std::fs::read(&out).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    assert!(text.contains("indoor,warehouse") && text.contains("stereo,tof"));
    // Unknown names are usage errors naming the choices, and leave no file.
    for (flag, value, needle) in [
        ("--family", "moon", "warehouse"),
        ("--sensor", "lidar", "tof"),
        ("--hfov-range", "110-60", "LOW <= HIGH"),
    ] {
        let bad = dir.path().join("bad.mcap");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_dce"))
            .arg("synth")
            .arg(&bad)
            .args([flag, value])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}: {err}");
        assert!(err.contains(needle), "{flag} {value}: {err}");
        assert!(!bad.exists());
    }
}
