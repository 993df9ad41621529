//! Collision images: per pixel, the depth a robot can travel along the pixel's ray before it
//! touches anything the depth image saw (REFERENCE.md section 1).
//!
//! - [`CollisionMethod::Exact`] (the default): the obstacle points are the back-projections of
//!   all valid pixels; a pixel's value is the smallest depth t at which the robot, centred on the
//!   ray point t * (a, b, 1), touches one of them. For a cube robot of half-size r that is the
//!   ray's first entry into the union of axis-aligned cubes of half-size r around every obstacle
//!   point. Computed exactly (to float rounding, always on the side of less free space) by a
//!   packet ray caster over a quadtree of the cubes (`cast`).
//! - [`CollisionMethod::Paper`]: the approximation of the authors' `aerial_gym` code: Canny edges
//!   of the 8-bit depth, cubes at every 5th edge point, ray cast, and the depth shortened by r
//!   along each ray (`paper`).
//!
//! Both give metres along the optical axis, capped at max range, and 0 where the input pixel is
//! invalid. Pixels with no return are free out to max range unless a cube around another
//! point blocks their ray. This module knows nothing about logs.

mod canny;
pub(crate) mod cast;
mod paper;
#[doc(hidden)]
pub mod scenes;

pub use canny::canny;
pub use paper::{paper_cube_pixels, EDGE_STRIDE};

use crate::{CollisionImage, DepthImage, Error, Intrinsics, PixelClass, RangeLimits, Result};

/// The robot's shape, in the camera frame (axis aligned).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum RobotShape {
    /// An axis-aligned cube of edge `2 * half_size_m`.
    Cube { half_size_m: f32 },
}

impl RobotShape {
    /// A cube of the given half-size (the `--robot-radius`), which must be finite and >= 0.
    pub fn cube(half_size_m: f32) -> Result<Self> {
        if !(half_size_m.is_finite() && half_size_m >= 0.0) {
            return Err(Error::usage(format!(
                "robot radius {half_size_m} m: need a finite number >= 0"
            )));
        }
        Ok(RobotShape::Cube { half_size_m })
    }

    /// The half-size in metres (a bad value counts as 0).
    pub fn half_size_m(&self) -> f32 {
        match *self {
            RobotShape::Cube { half_size_m } if half_size_m.is_finite() && half_size_m > 0.0 => {
                half_size_m
            }
            RobotShape::Cube { .. } => 0.0,
        }
    }
}

/// How collision images are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CollisionMethod {
    /// The exact definition: first entry into the union of cubes around every valid pixel.
    #[default]
    Exact,
    /// The authors' approximation (Canny edges, every 5th as a cube, offset image).
    Paper,
}

impl CollisionMethod {
    pub fn as_str(self) -> &'static str {
        match self {
            CollisionMethod::Exact => "exact",
            CollisionMethod::Paper => "paper",
        }
    }
}

impl std::fmt::Display for CollisionMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for CollisionMethod {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "exact" => Ok(CollisionMethod::Exact),
            "paper" => Ok(CollisionMethod::Paper),
            _ => Err(Error::usage(format!(
                "collision method {s:?}: expected exact or paper"
            ))),
        }
    }
}

/// The intrinsics for an image of `depth`'s size (scaled where the camera was given for
/// another resolution).
fn camera_for(depth: &DepthImage, cam: &Intrinsics) -> Intrinsics {
    if cam.width == depth.width && cam.height == depth.height {
        *cam
    } else {
        cam.scaled_to(depth.width, depth.height)
    }
}

/// The collision image of `depth` for `robot`, seen through `cam` (scaled to the image's size
/// if it describes another resolution). Metres along the optical axis, in `[0, max range]`;
/// 0 where the input pixel is invalid.
pub fn collision_image(
    depth: &DepthImage,
    cam: &Intrinsics,
    robot: &RobotShape,
    method: CollisionMethod,
    limits: RangeLimits,
) -> CollisionImage {
    let cam = camera_for(depth, cam);
    let depth_m = match method {
        CollisionMethod::Exact => exact(depth, &cam, robot.half_size_m(), limits),
        CollisionMethod::Paper => paper::paper(depth, &cam, robot.half_size_m(), limits),
    };
    CollisionImage {
        width: depth.width,
        height: depth.height,
        depth_m,
    }
}

fn exact(depth: &DepthImage, cam: &Intrinsics, half_size_m: f32, limits: RangeLimits) -> Vec<f32> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let max_m = limits.max_m;
    let r = half_size_m;
    let rays = cast::Rays::new(w, h, cam.fx, cam.fy, cam.cx, cam.cy);
    // Start every ray at the entry into the cube around its own point (the ray runs through
    // that point, so it enters where |t - z| * max(1, |a|, |b|) = r): an exact hit that lets
    // the caster skip everything behind it.
    let mut best: Vec<f32> = Vec::with_capacity(w * h);
    for v in 0..h {
        let b = rays.b_f64[v].abs();
        for u in 0..w {
            let z = depth.depth_m[v * w + u];
            best.push(match DepthImage::class_of(z) {
                PixelClass::Invalid => 0.0,
                PixelClass::NoReturn => max_m,
                PixelClass::Valid => {
                    let own = z as f64 - r as f64 / rays.a_f64[u].abs().max(b).max(1.0);
                    (own as f32).next_down().clamp(0.0, max_m)
                }
            });
        }
    }
    let tree = cast::CubeTree::build(&depth.depth_m, w, h, &rays, r, max_m);
    tree.cast(&rays, &mut best);
    best
}

/// The exact definition computed the slow, obvious way: every pixel's ray against every
/// obstacle cube, in f64. The reference the fast method is tested against; O(pixels^2),
/// for small images only.
#[doc(hidden)]
pub fn brute_force(
    depth: &DepthImage,
    cam: &Intrinsics,
    half_size_m: f64,
    limits: RangeLimits,
) -> Vec<f32> {
    let all: Vec<usize> = (0..depth.depth_m.len()).collect();
    brute_force_at(depth, cam, half_size_m, limits, &all)
}

/// [`brute_force`] for the given pixels (row-major indices) only.
#[doc(hidden)]
pub fn brute_force_at(
    depth: &DepthImage,
    cam: &Intrinsics,
    half_size_m: f64,
    limits: RangeLimits,
    pixels: &[usize],
) -> Vec<f32> {
    let cam = camera_for(depth, cam);
    let (w, h) = (depth.width as usize, depth.height as usize);
    let ray = |u: usize, v: usize| ((u as f64 - cam.cx) / cam.fx, (v as f64 - cam.cy) / cam.fy);
    let mut points = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let z = depth.depth_m[v * w + u];
            if DepthImage::class_of(z) == PixelClass::Valid {
                let (a, b) = ray(u, v);
                let z = z as f64;
                points.push([z * a, z * b, z]);
            }
        }
    }
    let r = half_size_m;
    let max_m = limits.max_m as f64;
    let mut out = Vec::with_capacity(pixels.len());
    for &i in pixels {
        let (u, v) = (i % w.max(1), i / w.max(1));
        {
            if v >= h || DepthImage::class_of(depth.depth_m[i]) == PixelClass::Invalid {
                out.push(0.0);
                continue;
            }
            let (a, b) = ray(u, v);
            let mut best = max_m;
            for p in &points {
                // Slab test of the ray t * (a, b, 1), t >= 0, against the cube around p.
                let (mut t_in, mut t_out) = (p[2] - r, p[2] + r);
                for (d, c) in [(a, p[0]), (b, p[1])] {
                    if d == 0.0 {
                        if (c - r) > 0.0 || (c + r) < 0.0 {
                            t_in = f64::INFINITY;
                        }
                    } else {
                        let (t1, t2) = ((c - r) / d, (c + r) / d);
                        t_in = t_in.max(t1.min(t2));
                        t_out = t_out.min(t1.max(t2));
                    }
                }
                let t_in = t_in.max(0.0);
                // Touching counts: allow the rounding of the divisions (a ray through its own
                // point at r = 0 has t_in and t_out equal up to an ulp).
                if t_in <= t_out + 1e-9 * t_out.abs().max(1.0) && t_in < best {
                    best = t_in;
                }
            }
            out.push(best as f32);
        }
    }
    out
}

/// The `dce.collision` metadata record: how a log's collision images were made (robot, method,
/// range limits), as the key-value pairs `dce collide` and `dce dataset build` record.
pub fn metadata_record(
    robot: &RobotShape,
    method: CollisionMethod,
    limits: crate::RangeLimits,
) -> std::collections::BTreeMap<String, String> {
    let RobotShape::Cube { half_size_m } = robot;
    std::collections::BTreeMap::from([
        ("robot_shape".to_string(), "cube".to_string()),
        ("robot_radius_m".to_string(), half_size_m.to_string()),
        ("method".to_string(), method.as_str().to_string()),
        ("min_range_m".to_string(), limits.min_m.to_string()),
        ("max_range_m".to_string(), limits.max_m.to_string()),
        (
            "units".to_string(),
            "metres along the optical axis, 0 where the depth is invalid".to_string(),
        ),
        ("dce_version".to_string(), crate::VERSION.to_string()),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(w: u32, h: u32, f: impl Fn(u32, u32) -> f32) -> DepthImage {
        let mut d = DepthImage::new(w, h);
        for v in 0..h {
            for u in 0..w {
                d.depth_m[(v * w + u) as usize] = f(u, v);
            }
        }
        d
    }

    #[test]
    fn exact_matches_brute_force_on_a_small_step() {
        let cam = Intrinsics::from_hfov(40, 30, 87.0);
        let d = scene(40, 30, |u, v| {
            if u < 17 {
                1.5
            } else if v < 5 {
                f32::INFINITY
            } else if u == 30 {
                0.0
            } else {
                4.0 + 0.05 * v as f32
            }
        });
        let limits = RangeLimits::default();
        let fast = collision_image(
            &d,
            &cam,
            &RobotShape::Cube { half_size_m: 0.2 },
            CollisionMethod::Exact,
            limits,
        );
        let slow = brute_force(&d, &cam, 0.2, limits);
        for (i, (f, s)) in fast.depth_m.iter().zip(&slow).enumerate() {
            assert!(
                *f <= s + 1e-5 && *f >= s - 1e-3,
                "pixel {i}: fast {f} reference {s}"
            );
        }
    }

    #[test]
    fn method_names_round_trip() {
        for m in [CollisionMethod::Exact, CollisionMethod::Paper] {
            assert_eq!(m.as_str().parse::<CollisionMethod>().unwrap(), m);
        }
        assert!("warp".parse::<CollisionMethod>().is_err());
        assert!(RobotShape::cube(-0.1).is_err());
        assert!(RobotShape::cube(f32::NAN).is_err());
        assert_eq!(RobotShape::cube(0.25).unwrap().half_size_m(), 0.25);
    }
}
