//! The paper's approximation, as in `aerial_gym/utils/collision_image_generator.py`:
//! 1. Canny 30/50 on the 8-bit image round(255 * clip(depth, 0, max) / max);
//! 2. each edge pixel moves to the valid pixel of smallest depth among itself and its 8
//!    cross-pattern neighbours at +-1 and +-2 px in u and v (the foreground side of the edge);
//! 3. every [`EDGE_STRIDE`]th edge pixel in raster order gets a cube of edge 2r at its point, and
//!    the cubes are ray cast into D_M (no hit: max range);
//! 4. D_offset = depth * (1 - r / range), range = depth * |ray| (no return: max range);
//! 5. the collision image is min(D_M, D_offset), capped at max range; 0 where the input is invalid.
//!
//! Where this departs from the authors' script, on purpose: their 8-bit image truncates instead
//! of rounding; their point cloud moves points nearer than 1 m to 10 m before placing cubes (so
//! near obstacles get no cube); values under min range become 0 in their output; frames with
//! fewer than 10 edges are dropped. Here the method is as REFERENCE.md section 1 states it.

use super::canny::canny;
use super::cast::{CubeTree, Rays};
use crate::{DepthImage, Intrinsics, PixelClass, RangeLimits};

/// Every `EDGE_STRIDE`th edge pixel gets a cube.
pub const EDGE_STRIDE: usize = 5;
const CANNY_LOW: f64 = 30.0;
const CANNY_HIGH: f64 = 50.0;

/// The pixels (row-major indices) that carry a cube in the paper's method: the snapped edge
/// pixels, every [`EDGE_STRIDE`]th in raster order, leaving out those with no valid pixel to
/// snap to. May repeat a pixel.
pub fn paper_cube_pixels(depth: &DepthImage, limits: RangeLimits) -> Vec<usize> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let max_m = limits.max_m;
    let gray: Vec<u8> = depth
        .depth_m
        .iter()
        .map(|d| {
            // Invalid is 0 and no return is +inf: clip sends them to 0 and 255.
            let c = if d.is_nan() { 0.0 } else { d.clamp(0.0, max_m) };
            (255.0 * c / max_m).round() as u8
        })
        .collect();
    let edges = canny(&gray, w, h, CANNY_LOW, CANNY_HIGH);
    let valid = |i: usize| DepthImage::class_of(depth.depth_m[i]) == PixelClass::Valid;
    edges
        .iter()
        .enumerate()
        .filter(|(_, e)| **e)
        .step_by(EDGE_STRIDE)
        .filter_map(|(i, _)| {
            let (u, v) = (i % w, i / w);
            let (u_lo1, u_hi1, u_lo2, u_hi2) = (
                u.saturating_sub(1),
                (u + 1).min(w - 1),
                u.saturating_sub(2),
                (u + 2).min(w - 1),
            );
            let (v_lo1, v_hi1, v_lo2, v_hi2) = (
                v.saturating_sub(1),
                (v + 1).min(h - 1),
                v.saturating_sub(2),
                (v + 2).min(h - 1),
            );
            let candidates = [
                (u, v),
                (u, v_lo1),
                (u, v_hi1),
                (u_lo1, v),
                (u_hi1, v),
                (u, v_lo2),
                (u, v_hi2),
                (u_lo2, v),
                (u_hi2, v),
            ];
            let mut pick: Option<(usize, f32)> = None;
            for (cu, cv) in candidates {
                let j = cv * w + cu;
                if valid(j) && pick.is_none_or(|(_, d)| depth.depth_m[j] < d) {
                    pick = Some((j, depth.depth_m[j]));
                }
            }
            pick.map(|(j, _)| j)
        })
        .collect()
}

pub(super) fn paper(
    depth: &DepthImage,
    cam: &Intrinsics,
    half_size_m: f32,
    limits: RangeLimits,
) -> Vec<f32> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let max_m = limits.max_m;
    let mut centres = vec![0.0f32; w * h];
    for i in paper_cube_pixels(depth, limits) {
        centres[i] = depth.depth_m[i];
    }
    let rays = Rays::new(w, h, cam.fx, cam.fy, cam.cx, cam.cy);
    let r = half_size_m;
    // D_offset first: the caster only looks for hits nearer than it, which gives min(D_M, D_offset).
    let mut out: Vec<f32> = Vec::with_capacity(w * h);
    for v in 0..h {
        let b = rays.b_f64[v];
        for u in 0..w {
            let z = depth.depth_m[v * w + u];
            out.push(match DepthImage::class_of(z) {
                PixelClass::Invalid => 0.0,
                PixelClass::NoReturn => max_m,
                PixelClass::Valid => {
                    let a = rays.a_f64[u];
                    let norm = (a * a + b * b + 1.0).sqrt();
                    ((z as f64 - half_size_m as f64 / norm) as f32).clamp(0.0, max_m)
                }
            });
        }
    }
    let tree = CubeTree::build(&centres, w, h, &rays, r, max_m);
    tree.cast(&rays, &mut out);
    out
}
