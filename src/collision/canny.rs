//! Canny edges of an 8-bit image, pixel for pixel as OpenCV's `cv::Canny(src, dst, low, high)`
//! with its defaults (3x3 Sobel with replicated borders, L1 gradient magnitude |dx| + |dy|,
//! non-maximum suppression in four directions, hysteresis over 8-neighbours).

use rayon::prelude::*;

/// Edge mask (`true` = edge) of the row-major `width` x `height` image `gray`, as OpenCV's
/// Canny with thresholds `low` and `high` (swapped if low > high; compared after flooring).
/// A magnitude must be > low to be a candidate and > high to seed an edge.
pub fn canny(gray: &[u8], width: usize, height: usize, low: f64, high: f64) -> Vec<bool> {
    let n = width * height;
    if n == 0 || gray.len() < n {
        return vec![false; n];
    }
    let (low, high) = if low > high { (high, low) } else { (low, high) };
    let (low, high) = (low.floor() as i32, high.floor() as i32);
    // Gradients with a one-pixel ring of zero magnitude around them, as OpenCV's buffers.
    let (dx, dy, mag) = sobel(gray, width, height);
    let stride = width + 2;
    let mag_at = |v: isize, u: isize| -> i32 {
        if v < 0 || u < 0 || v >= height as isize || u >= width as isize {
            0
        } else {
            mag[v as usize * width + u as usize]
        }
    };
    // 0: may be an edge, 1: is not, 2: is (a seed). Ringed with 1.
    let mut map = vec![1u8; stride * (height + 2)];
    map.par_chunks_mut(stride)
        .enumerate()
        .skip(1)
        .take(height)
        .for_each(|(mv, map_row)| {
            let v = mv - 1;
            for u in 0..width {
                let i = v * width + u;
                let m = mag[i];
                if m <= low {
                    continue;
                }
                let (xs, ys) = (dx[i], dy[i]);
                const SHIFT: i32 = 15;
                const TG22: i64 = (0.414_213_562_373_095_05 * (1 << SHIFT) as f64 + 0.5) as i64;
                let x = (xs as i64).abs();
                let y = ((ys as i64).abs()) << SHIFT;
                let tg22x = x * TG22;
                let (vi, ui) = (v as isize, u as isize);
                let is_max = if y < tg22x {
                    m > mag_at(vi, ui - 1) && m >= mag_at(vi, ui + 1)
                } else {
                    let tg67x = tg22x + (x << (SHIFT + 1));
                    if y > tg67x {
                        m > mag_at(vi - 1, ui) && m >= mag_at(vi + 1, ui)
                    } else {
                        let s: isize = if (xs ^ ys) < 0 { -1 } else { 1 };
                        m > mag_at(vi - 1, ui - s) && m > mag_at(vi + 1, ui + s)
                    }
                };
                if is_max {
                    map_row[u + 1] = if m > high { 2 } else { 0 };
                }
            }
        });
    // Hysteresis: grow the seeds through 8-connected candidates.
    let mut stack: Vec<usize> = (0..map.len()).filter(|&i| map[i] == 2).collect();
    while let Some(i) = stack.pop() {
        for j in [
            i - 1,
            i + 1,
            i - stride - 1,
            i - stride,
            i - stride + 1,
            i + stride - 1,
            i + stride,
            i + stride + 1,
        ] {
            if map[j] == 0 {
                map[j] = 2;
                stack.push(j);
            }
        }
    }
    let mut edges = Vec::with_capacity(n);
    for v in 0..height {
        edges.extend(
            map[(v + 1) * stride + 1..(v + 1) * stride + 1 + width]
                .iter()
                .map(|m| *m == 2),
        );
    }
    edges
}

/// 3x3 Sobel dx, dy (kernel [-1 0 1] x [1 2 1]) with replicated borders, and |dx| + |dy|.
fn sobel(gray: &[u8], width: usize, height: usize) -> (Vec<i16>, Vec<i16>, Vec<i32>) {
    let n = width * height;
    let mut dx = vec![0i16; n];
    let mut dy = vec![0i16; n];
    let mut mag = vec![0i32; n];
    dx.par_chunks_mut(width)
        .zip(dy.par_chunks_mut(width))
        .zip(mag.par_chunks_mut(width))
        .enumerate()
        .for_each(|(v, ((dx_row, dy_row), mag_row))| {
            let row = |v: usize| &gray[v * width..(v + 1) * width];
            let (up, mid, down) = (
                row(v.saturating_sub(1)),
                row(v),
                row((v + 1).min(height - 1)),
            );
            for u in 0..width {
                let (l, r) = (u.saturating_sub(1), (u + 1).min(width - 1));
                let px = |s: &[u8], i: usize| s[i] as i32;
                let gx = (px(up, r) - px(up, l))
                    + 2 * (px(mid, r) - px(mid, l))
                    + (px(down, r) - px(down, l));
                let gy = (px(down, l) + 2 * px(down, u) + px(down, r))
                    - (px(up, l) + 2 * px(up, u) + px(up, r));
                dx_row[u] = gx as i16;
                dy_row[u] = gy as i16;
                mag_row[u] = gx.abs() + gy.abs();
            }
        });
    (dx, dy, mag)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_vertical_step_gives_one_column_of_edges() {
        let (w, h) = (12, 8);
        let gray: Vec<u8> = (0..w * h)
            .map(|i| if i % w < 6 { 20 } else { 200 })
            .collect();
        let e = canny(&gray, w, h, 30.0, 50.0);
        for v in 0..h {
            let cols: Vec<usize> = (0..w).filter(|&u| e[v * w + u]).collect();
            // |dx| is equal at columns 5 and 6; the left one wins (m > left, m >= right).
            assert_eq!(cols, vec![5], "row {v}");
        }
    }

    #[test]
    fn flat_and_weak_images_have_no_edges() {
        let (w, h) = (10, 10);
        assert!(canny(&[100u8; 100], w, h, 30.0, 50.0).iter().all(|e| !e));
        // A step of 10 grey levels gives |dx| = 40: above low, below high, so no seed.
        let gray: Vec<u8> = (0..100)
            .map(|i| if i % 10 < 5 { 100 } else { 110 })
            .collect();
        assert!(canny(&gray, w, h, 30.0, 50.0).iter().all(|e| !e));
        assert!(canny(&gray, w, h, 30.0, 39.0).iter().any(|e| *e));
    }
}
