//! Collision images against a brute-force reference and their defining properties, and the
//! paper method's Canny against OpenCV (fixtures made by tests/fixtures/collision/make_fixtures.py).

use std::path::PathBuf;

use dce::collision::{
    brute_force, brute_force_at, canny, collision_image, paper_cube_pixels, scenes,
    CollisionMethod, RobotShape,
};
use dce::{DepthImage, Intrinsics, RangeLimits};

const LIMITS: RangeLimits = RangeLimits {
    min_m: 0.2,
    max_m: 10.0,
};

fn exact(d: &DepthImage, cam: &Intrinsics, r: f32) -> Vec<f32> {
    collision_image(
        d,
        cam,
        &RobotShape::Cube { half_size_m: r },
        CollisionMethod::Exact,
        LIMITS,
    )
    .depth_m
}

fn image(w: u32, h: u32, mut f: impl FnMut(u32, u32) -> f32) -> DepthImage {
    let mut d = DepthImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            d.depth_m[(v * w + u) as usize] = f(u, v);
        }
    }
    d
}

/// A small deterministic generator for test scenes.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }
}

/// Asserts fast <= reference (never more free space, up to float rounding) and fast >= reference - 1 mm.
fn assert_matches_reference(what: &str, d: &DepthImage, cam: &Intrinsics, r: f32) {
    let fast = exact(d, cam, r);
    let slow = brute_force(d, cam, r as f64, LIMITS);
    let mut worst_more = 0.0f32;
    let mut worst_less = 0.0f32;
    for (f, s) in fast.iter().zip(&slow) {
        worst_more = worst_more.max(f - s);
        worst_less = worst_less.max(s - f);
    }
    assert!(
        worst_more <= 1e-5,
        "{what}, r = {r}: up to {worst_more} m more free space than the reference"
    );
    assert!(
        worst_less <= 1e-3,
        "{what}, r = {r}: up to {worst_less} m less free space than the reference"
    );
}

fn small_camera(w: u32, h: u32) -> Intrinsics {
    Intrinsics::paper().scaled_to(w, h)
}

#[test]
fn exact_matches_brute_force_on_cluttered_scenes() {
    let cam = small_camera(96, 54);
    for seed in 0..3 {
        let d = scenes::cluttered(&cam, seed, 30, 0.02);
        for r in [0.05, 0.2, 0.6] {
            assert_matches_reference(&format!("cluttered scene {seed}"), &d, &cam, r);
        }
    }
}

#[test]
fn exact_matches_brute_force_on_planes_steps_and_blobs() {
    let cam = small_camera(80, 45);
    let scenes: Vec<(&str, DepthImage)> = vec![
        ("wall at 3 m", image(80, 45, |_, _| 3.0)),
        (
            "wall at 0.3 m (cubes around the camera)",
            image(80, 45, |_, _| 0.3),
        ),
        (
            "ground",
            image(80, 45, |_, v| {
                let b = (v as f64 - cam.cy) / cam.fy;
                if b > 0.0 {
                    DepthImage::canonical((1.0 / b) as f32, LIMITS)
                } else {
                    f32::INFINITY
                }
            }),
        ),
        ("slanted wall", image(80, 45, |u, _| 1.0 + 0.08 * u as f32)),
        (
            "step",
            image(80, 45, |u, v| if u > 30 && v > 10 { 1.2 } else { 6.0 }),
        ),
        ("steps", image(80, 45, |u, _| 0.5 + (u / 10) as f32 * 1.1)),
        ("random blobs", {
            let mut rng = Lcg(5);
            let blocks: Vec<f32> = (0..16 * 9)
                .map(|_| {
                    let x = rng.next();
                    if x < 0.1 {
                        f32::INFINITY
                    } else if x < 0.15 {
                        0.0
                    } else {
                        0.3 + 9.0 * rng.next()
                    }
                })
                .collect();
            image(80, 45, |u, v| blocks[(v / 5 * 16 + u / 5) as usize])
        }),
        ("per-pixel noise", {
            let mut rng = Lcg(9);
            image(80, 45, |_, _| {
                let x = rng.next();
                if x < 0.2 {
                    f32::INFINITY
                } else if x < 0.3 {
                    0.0
                } else {
                    0.2 + 9.8 * rng.next()
                }
            })
        }),
    ];
    for (what, d) in &scenes {
        for r in [0.0, 0.1, 0.2, 1.0] {
            assert_matches_reference(what, d, &cam, r);
        }
    }
}

#[test]
fn exact_works_for_any_size_and_intrinsics() {
    let mut rng = Lcg(11);
    for (w, h) in [(1, 1), (1, 7), (9, 1), (17, 13), (33, 40)] {
        // Principal point off-centre (even outside the image), fx != fy.
        let cam = Intrinsics {
            width: w,
            height: h,
            fx: 11.0 + w as f64,
            fy: 7.5 + h as f64,
            cx: w as f64 * 0.8,
            cy: -2.0,
        };
        let d = image(w, h, |_, _| {
            let x = rng.next();
            if x < 0.1 {
                f32::INFINITY
            } else if x < 0.15 {
                0.0
            } else {
                0.2 + 5.0 * rng.next()
            }
        });
        for r in [0.0, 0.2, 0.7] {
            assert_matches_reference(&format!("{w}x{h}"), &d, &cam, r);
        }
    }
    // Intrinsics given for another resolution are scaled to the image.
    let d = scenes::cluttered(&small_camera(48, 27), 3, 20, 0.0);
    let full = Intrinsics::paper();
    assert_eq!(exact(&d, &full, 0.2), exact(&d, &small_camera(48, 27), 0.2));
}

#[test]
fn exact_on_full_frames_stays_within_its_bounds() {
    // Full-size frames are too big for the brute force; check the bounds that hold anyway.
    let cam = Intrinsics::paper();
    let d = scenes::cluttered(&cam, 42, 40, 0.01);
    let r = 0.2f32;
    let out = exact(&d, &cam, r);
    for v in 0..cam.height {
        for u in 0..cam.width {
            let i = (v * cam.width + u) as usize;
            let z = d.depth_m[i];
            let c = out[i];
            assert!((0.0..=LIMITS.max_m).contains(&c), "pixel {i}: {c}");
            if z == 0.0 {
                assert_eq!(c, 0.0);
            } else if z.is_finite() {
                let a = ((u as f64 - cam.cx) / cam.fx).abs();
                let b = ((v as f64 - cam.cy) / cam.fy).abs();
                let own = (z as f64 - r as f64 / a.max(b).max(1.0)).max(0.0);
                assert!(
                    c as f64 <= own + 1e-5,
                    "pixel {i}: {c} beyond its own cube's entry {own}"
                );
            }
        }
    }
}

#[test]
fn exact_matches_brute_force_on_sampled_pixels_of_full_frames() {
    let cam = Intrinsics::paper();
    let d = scenes::cluttered(&cam, 42, 40, 0.01);
    // Every 397th pixel: spread over all rows and columns (397 is prime to 480).
    let pixels: Vec<usize> = (0..d.depth_m.len()).step_by(397).collect();
    let fast = exact(&d, &cam, 0.2);
    let slow = brute_force_at(&d, &cam, 0.2, LIMITS, &pixels);
    for (&i, s) in pixels.iter().zip(&slow) {
        assert!(
            fast[i] <= s + 1e-5 && fast[i] >= s - 1e-3,
            "pixel {i}: fast {} reference {s}",
            fast[i]
        );
    }
}

#[test]
fn exact_matches_brute_force_on_synth_frames() {
    let limits = LIMITS;
    // Small synth frames in full, and sampled pixels of a full-size one.
    let small = dce::synth::Synth::new(dce::synth::SynthConfig {
        width: 96,
        height: 54,
        seed: 3,
        ..Default::default()
    })
    .unwrap();
    for i in [0u64, 9, 23] {
        let f = small.frame(i);
        let d = f.canonical(limits);
        for r in [0.1, 0.2] {
            assert_matches_reference(&format!("synth frame {i}"), &d, &f.intrinsics, r);
        }
    }
    let full = dce::synth::Synth::new(dce::synth::SynthConfig::default()).unwrap();
    let f = full.frame(14);
    let d = f.canonical(limits);
    let pixels: Vec<usize> = (0..d.depth_m.len()).step_by(397).collect();
    let fast = exact(&d, &f.intrinsics, 0.2);
    let slow = brute_force_at(&d, &f.intrinsics, 0.2, limits, &pixels);
    for (&i, s) in pixels.iter().zip(&slow) {
        assert!(
            fast[i] <= s + 1e-5 && fast[i] >= s - 1e-3,
            "pixel {i}: fast {} reference {s}",
            fast[i]
        );
    }
}

#[test]
fn zero_radius_reproduces_the_depth() {
    let cam = small_camera(96, 54);
    let d = scenes::cluttered(&cam, 7, 30, 0.05);
    let out = exact(&d, &cam, 0.0);
    for (z, c) in d.depth_m.iter().zip(&out) {
        match DepthImage::class_of(*z) {
            dce::PixelClass::Valid => assert!((z - c).abs() < 1e-4, "{z} -> {c}"),
            dce::PixelClass::NoReturn => assert_eq!(*c, LIMITS.max_m),
            dce::PixelClass::Invalid => assert_eq!(*c, 0.0),
        }
    }
}

#[test]
fn value_never_exceeds_the_entry_into_the_own_cube() {
    let cam = small_camera(120, 68);
    for seed in 0..3 {
        let d = scenes::cluttered(&cam, 20 + seed, 30, 0.02);
        for r in [0.1f32, 0.3] {
            let out = exact(&d, &cam, r);
            for (i, (z, c)) in d.depth_m.iter().zip(&out).enumerate() {
                if DepthImage::class_of(*z) == dce::PixelClass::Valid {
                    let (u, v) = ((i % 120) as f64, (i / 120) as f64);
                    let m = ((u - cam.cx) / cam.fx)
                        .abs()
                        .max(((v - cam.cy) / cam.fy).abs())
                        .max(1.0);
                    let own = (*z as f64 - r as f64 / m).max(0.0);
                    assert!(*c as f64 <= own + 1e-5, "pixel {i}: {c} > {own}");
                }
            }
        }
    }
}

#[test]
fn a_larger_robot_never_gets_more_free_space() {
    let cam = small_camera(120, 68);
    let d = scenes::cluttered(&cam, 31, 30, 0.02);
    let radii = [0.0f32, 0.05, 0.1, 0.2, 0.4, 0.8];
    let outs: Vec<Vec<f32>> = radii.iter().map(|r| exact(&d, &cam, *r)).collect();
    for k in 1..radii.len() {
        for (i, (small, large)) in outs[k - 1].iter().zip(&outs[k]).enumerate() {
            assert!(
                large <= small,
                "pixel {i}: r {} gives {large}, r {} gives {small}",
                radii[k],
                radii[k - 1]
            );
        }
    }
    let paper: Vec<Vec<f32>> = radii
        .iter()
        .map(|r| {
            collision_image(
                &d,
                &cam,
                &RobotShape::Cube { half_size_m: *r },
                CollisionMethod::Paper,
                LIMITS,
            )
            .depth_m
        })
        .collect();
    for k in 1..radii.len() {
        assert!(
            paper[k].iter().zip(&paper[k - 1]).all(|(l, s)| l <= s),
            "paper method, r {}",
            radii[k]
        );
    }
}

#[test]
fn empty_scene_is_free_to_max_range_and_invalid_is_zero() {
    let cam = small_camera(64, 36);
    let empty = image(64, 36, |_, _| f32::INFINITY);
    let holes = image(
        64,
        36,
        |u, v| if (u + v) % 5 == 0 { 0.0 } else { f32::INFINITY },
    );
    for method in [CollisionMethod::Exact, CollisionMethod::Paper] {
        let robot = RobotShape::Cube { half_size_m: 0.2 };
        assert!(
            collision_image(&empty, &cam, &robot, method, LIMITS)
                .depth_m
                .iter()
                .all(|c| *c == 10.0),
            "{method}"
        );
        let out = collision_image(&holes, &cam, &robot, method, LIMITS).depth_m;
        for (z, c) in holes.depth_m.iter().zip(&out) {
            assert_eq!(*c, if *z == 0.0 { 0.0 } else { 10.0 }, "{method}");
        }
    }
    // All invalid: all 0.
    let none = DepthImage::new(20, 10);
    let out = exact(&none, &small_camera(20, 10), 0.2);
    assert!(out.iter().all(|c| *c == 0.0));
}

#[test]
fn a_wall_gives_depth_minus_r_and_a_near_obstacle_shadows_its_surroundings() {
    let cam = small_camera(96, 54);
    let wall = image(96, 54, |_, _| 4.0);
    assert!(exact(&wall, &cam, 0.25)
        .iter()
        .all(|c| (c - 3.75).abs() < 1e-4));
    // A single point at 1 m in the sky: its cube (0.8..1.2 m, +-0.2 m) blocks every ray through
    // its near face at 0.8 m, and rays far off it stay free.
    let (pu, pv) = (48u32, 27u32);
    let point = image(96, 54, |u, v| {
        if (u, v) == (pu, pv) {
            1.0
        } else {
            f32::INFINITY
        }
    });
    let out = exact(&point, &cam, 0.2);
    let at = |u: u32, v: u32| out[(v * 96 + u) as usize];
    assert!((at(pu, pv) - 0.8).abs() < 1e-4);
    // 0.2 m at 0.8 m is 0.25 of the focal length (50.6 px at this size): 12 px off still blocked.
    assert!((at(pu + 12, pv) - 0.8).abs() < 1e-4, "{}", at(pu + 12, pv));
    assert!((at(pu, pv - 12) - 0.8).abs() < 1e-4);
    assert_eq!(at(pu + 14, pv), 10.0);
    assert_eq!(at(0, 0), 10.0);
}

// ---------------------------------------------------------------- the paper method

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/collision")
}

/// Reads a binary PGM (P5, maxval 255, single whitespace after the header).
fn read_pgm(name: &str) -> (usize, usize, Vec<u8>) {
    let bytes = std::fs::read(fixtures().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let mut fields = Vec::new();
    let mut pos = 0;
    while fields.len() < 4 {
        while bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        fields.push(String::from_utf8(bytes[start..pos].to_vec()).unwrap());
    }
    assert_eq!(fields[0], "P5");
    let (w, h): (usize, usize) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
    let data = bytes[pos + 1..].to_vec();
    assert_eq!(data.len(), w * h, "{name}");
    (w, h, data)
}

#[test]
fn canny_matches_opencv_on_images_with_known_edges() {
    let names = [
        "step_vertical",
        "step_horizontal",
        "step_diagonal",
        "step_antidiagonal",
        "square",
        "circle",
        "weak_strong",
        "ramp",
        "blobs",
        "noise",
        "border",
        "depth_scene",
    ];
    for name in names {
        let (w, h, gray) = read_pgm(&format!("{name}.pgm"));
        let (_, _, want) = read_pgm(&format!("{name}.canny.pgm"));
        let got = canny(&gray, w, h, 30.0, 50.0);
        let diff: Vec<(usize, usize)> = (0..w * h)
            .filter(|&i| got[i] != (want[i] > 0))
            .map(|i| (i % w, i / w))
            .collect();
        assert!(
            diff.is_empty(),
            "{name}: {} pixels differ from OpenCV, first (u, v) {:?}",
            diff.len(),
            &diff[..diff.len().min(8)]
        );
        // The fixtures do have edges where they should (a test of the test).
        if name.starts_with("step") || name == "square" || name == "circle" {
            assert!(want.iter().any(|e| *e > 0), "{name}");
        }
    }
}

fn depth_scene() -> (DepthImage, Intrinsics) {
    let bytes = std::fs::read(fixtures().join("depth_scene.f32")).unwrap();
    let depth_m: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(depth_m.len(), 96 * 54);
    (
        DepthImage {
            width: 96,
            height: 54,
            depth_m,
        },
        small_camera(96, 54),
    )
}

#[test]
fn paper_cubes_sit_where_the_reference_script_puts_them() {
    let (d, _) = depth_scene();
    let want: Vec<usize> = std::fs::read_to_string(fixtures().join("depth_scene.cubes.txt"))
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert!(want.len() > 20);
    assert_eq!(paper_cube_pixels(&d, LIMITS), want);
}

/// The paper method the slow way: every ray against every cube in f64, then the offset image.
fn paper_reference(d: &DepthImage, cam: &Intrinsics, r: f64) -> Vec<f32> {
    let w = d.width as usize;
    let cubes: Vec<[f64; 3]> = paper_cube_pixels(d, LIMITS)
        .into_iter()
        .map(|i| {
            let z = d.depth_m[i] as f64;
            [
                z * ((i % w) as f64 - cam.cx) / cam.fx,
                z * ((i / w) as f64 - cam.cy) / cam.fy,
                z,
            ]
        })
        .collect();
    (0..d.depth_m.len())
        .map(|i| {
            let z = d.depth_m[i];
            if z == 0.0 {
                return 0.0;
            }
            let (a, b) = (
                ((i % w) as f64 - cam.cx) / cam.fx,
                ((i / w) as f64 - cam.cy) / cam.fy,
            );
            let offset = if z.is_finite() {
                z as f64 - r / (a * a + b * b + 1.0).sqrt()
            } else {
                10.0
            };
            let mut best = offset.min(10.0);
            for c in &cubes {
                let (mut t0, mut t1) = (c[2] - r, c[2] + r);
                for (dir, x) in [(a, c[0]), (b, c[1])] {
                    let (p, q) = ((x - r) / dir, (x + r) / dir);
                    t0 = t0.max(p.min(q));
                    t1 = t1.min(p.max(q));
                }
                let t0 = t0.max(0.0);
                if t0 <= t1 {
                    best = best.min(t0);
                }
            }
            best.max(0.0) as f32
        })
        .collect()
}

#[test]
fn paper_method_matches_its_slow_reference() {
    let (d, cam) = depth_scene();
    for r in [0.1, 0.2, 0.5] {
        let fast = collision_image(
            &d,
            &cam,
            &RobotShape::Cube { half_size_m: r },
            CollisionMethod::Paper,
            LIMITS,
        )
        .depth_m;
        let slow = paper_reference(&d, &cam, r as f64);
        for (i, (f, s)) in fast.iter().zip(&slow).enumerate() {
            assert!(
                *f <= s + 2e-5 && *f >= s - 1e-3,
                "r {r}, pixel {i}: fast {f} reference {s}"
            );
        }
    }
    let cam2 = small_camera(120, 68);
    let d2 = scenes::cluttered(&cam2, 77, 30, 0.02);
    let fast = collision_image(
        &d2,
        &cam2,
        &RobotShape::Cube { half_size_m: 0.2 },
        CollisionMethod::Paper,
        LIMITS,
    )
    .depth_m;
    let slow = paper_reference(&d2, &cam2, 0.2);
    for (i, (f, s)) in fast.iter().zip(&slow).enumerate() {
        assert!(
            *f <= s + 2e-5 && *f >= s - 1e-3,
            "cluttered, pixel {i}: fast {f} reference {s}"
        );
    }
}

#[test]
fn paper_method_claims_more_free_space_than_exact_on_clutter() {
    // REFERENCE.md: the approximation claims >= 5 cm more free space on a share of the pixels.
    let cam = small_camera(240, 135);
    let d = scenes::cluttered(&cam, 5, 40, 0.0);
    let robot = RobotShape::Cube { half_size_m: 0.2 };
    let e = collision_image(&d, &cam, &robot, CollisionMethod::Exact, LIMITS).depth_m;
    let p = collision_image(&d, &cam, &robot, CollisionMethod::Paper, LIMITS).depth_m;
    let valid = d
        .depth_m
        .iter()
        .filter(|z| z.is_finite() && **z > 0.0)
        .count();
    let more = e.iter().zip(&p).filter(|(e, p)| **p > **e + 0.05).count();
    let less = e.iter().zip(&p).filter(|(e, p)| **p < **e - 1e-4).count();
    assert!(
        more * 20 > valid,
        "paper claims >= 5 cm more on {more} of {valid} valid pixels"
    );
    // Exact is the tightest bound among cube unions that include the paper's cubes' points.
    assert_eq!(
        less, 0,
        "paper gave less free space than exact on {less} pixels"
    );
}
