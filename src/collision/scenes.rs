//! Small analytic depth scenes for the collision tests and benchmarks: a ground plane, boxes,
//! spheres and thin poles in front of the camera, ray cast exactly. Not part of the public API.

use crate::{DepthImage, Intrinsics};

/// SplitMix64: a seed gives the same scene everywhere.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}

enum Shape {
    Box {
        lo: [f64; 3],
        hi: [f64; 3],
    },
    Sphere {
        c: [f64; 3],
        r: f64,
    },
    /// Vertical cylinder (along y) of radius r around (x, z), from y0 down to y1.
    Pole {
        x: f64,
        z: f64,
        r: f64,
        y0: f64,
        y1: f64,
    },
    /// The plane y = height (the camera looks along +z with y down).
    Ground {
        height: f64,
    },
}

impl Shape {
    fn hit(&self, d: [f64; 3]) -> Option<f64> {
        match *self {
            Shape::Ground { height } => (d[1] > 1e-9).then(|| height / d[1]),
            Shape::Box { lo, hi } => {
                let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                for k in 0..3 {
                    if d[k].abs() < 1e-12 {
                        if lo[k] > 0.0 || hi[k] < 0.0 {
                            return None;
                        }
                    } else {
                        let (a, b) = (lo[k] / d[k], hi[k] / d[k]);
                        t0 = t0.max(a.min(b));
                        t1 = t1.min(a.max(b));
                    }
                }
                (t0 <= t1 && t0 > 0.0).then_some(t0)
            }
            Shape::Sphere { c, r } => {
                let dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                let dc = d[0] * c[0] + d[1] * c[1] + d[2] * c[2];
                let cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
                let disc = dc * dc - dd * (cc - r * r);
                (disc >= 0.0)
                    .then(|| (dc - disc.sqrt()) / dd)
                    .filter(|t| *t > 0.0)
            }
            Shape::Pole { x, z, r, y0, y1 } => {
                let a = d[0] * d[0] + d[2] * d[2];
                let b = d[0] * x + d[2] * z;
                let disc = b * b - a * (x * x + z * z - r * r);
                if disc < 0.0 || a < 1e-12 {
                    return None;
                }
                let t = (b - disc.sqrt()) / a;
                (t > 0.0 && (y0..=y1).contains(&(t * d[1]))).then_some(t)
            }
        }
    }
}

/// A cluttered scene for `cam`: ground 1.2 m below the camera, `objects` boxes, spheres and
/// poles between 0.6 and 12 m, a dropout (invalid pixel) rate of `dropout`; rays that meet
/// nothing within 20 m have no return. Depth along the optical axis, canonical form for
/// min range 0.2 m and max range 10 m.
pub fn cluttered(cam: &Intrinsics, seed: u64, objects: usize, dropout: f64) -> DepthImage {
    let mut rng = Rng(seed);
    let mut shapes = vec![Shape::Ground { height: 1.2 }];
    for k in 0..objects {
        let z = rng.range(0.6, 12.0);
        let x = rng.range(-0.9, 0.9) * z;
        match k % 3 {
            0 => {
                let s = [
                    rng.range(0.1, 1.5),
                    rng.range(0.1, 2.0),
                    rng.range(0.1, 1.5),
                ];
                let y = rng.range(-1.0, 1.2);
                shapes.push(Shape::Box {
                    lo: [x - s[0], y - s[1], z],
                    hi: [x + s[0], y, z + s[2]],
                });
            }
            1 => shapes.push(Shape::Sphere {
                c: [x, rng.range(-0.5, 1.2), z],
                r: rng.range(0.1, 0.8),
            }),
            _ => shapes.push(Shape::Pole {
                x,
                z,
                r: rng.range(0.01, 0.1),
                y0: rng.range(-3.0, 0.5),
                y1: 1.2,
            }),
        }
    }
    let mut img = DepthImage::new(cam.width, cam.height);
    for v in 0..cam.height {
        for u in 0..cam.width {
            let d = [
                (u as f64 - cam.cx) / cam.fx,
                (v as f64 - cam.cy) / cam.fy,
                1.0,
            ];
            let t = shapes
                .iter()
                .filter_map(|s| s.hit(d))
                .fold(f64::INFINITY, f64::min);
            let px = &mut img.depth_m[(v * cam.width + u) as usize];
            *px = if rng.next_f64() < dropout {
                0.0
            } else if t > 20.0 {
                f32::INFINITY
            } else {
                DepthImage::canonical(t as f32, crate::RangeLimits::default())
            };
        }
    }
    img
}
