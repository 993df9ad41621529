//! Exact ray casting of many axis-aligned cubes whose centres sit on the pixels of a depth
//! image, from the camera at the origin.
//!
//! The cubes are grouped by where their centres project: a quadtree over the image whose leaves
//! are blocks of [`LEAF`] x [`LEAF`] pixels and whose nodes hold the 3D bounding box of the cubes
//! below them. Rays are cast in packets of [`TILE_W`] x [`TILE_H`] neighbouring pixels: a packet
//! walks the tree nearest box first and skips every node that no ray of the packet can enter
//! before the first hit it already has. Because neighbouring rays see nearly the same cubes, and a
//! depth image puts nearly all its cubes behind the few nearest ones, a packet looks at a few
//! hundred boxes instead of every cube: the result is still the exact first hit.
//!
//! The camera looks down +z and ray (a, b, 1) reaches depth t at (t a, t b, t), so a box's slab
//! entries are its x and y bounds times 1/a and 1/b, and its z bounds themselves. The rays of a
//! packet column share a, those of a row share b: a box's x slabs are one 8-lane vector for the
//! packet's 8 columns, its y and z slabs one 4-lane vector for its 4 rows, and each row's entry
//! and exit a max and a min of the two (AVX where the build has it, else the same in plain code,
//! bit for bit). Per box that is about a third of the instructions of one slab test per ray.

use rayon::prelude::*;

/// Leaf blocks are `LEAF` x `LEAF` pixels.
pub(crate) const LEAF: usize = 4;
/// Ray packets are `TILE_W` x `TILE_H` pixels (a row is one 8-lane vector). Measured on synthetic
/// frames: 8x4 and 4x4 need about 0.6x the time of 16x8 (narrower packets order their boxes
/// better for every ray), and 4-pixel leaves beat 2-pixel ones (fewer nodes).
pub(crate) const TILE_W: usize = 8;
pub(crate) const TILE_H: usize = 4;

/// x0, x1, y0, y1, z0, z1 of a box (already grown by the cube half-size).
type Bounds = [f32; 6];

const EMPTY: Bounds = [
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::NEG_INFINITY,
];

#[inline(always)]
fn mn(a: f32, b: f32) -> f32 {
    // Not f32::min: no NaN reaches here, and this compiles to one vminps.
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn mx(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

fn union(a: &Bounds, b: &Bounds) -> Bounds {
    [
        mn(a[0], b[0]),
        mx(a[1], b[1]),
        mn(a[2], b[2]),
        mx(a[3], b[3]),
        mn(a[4], b[4]),
        mx(a[5], b[5]),
    ]
}

fn is_empty(b: &Bounds) -> bool {
    b[0] > b[1]
}

/// Unit-z ray directions of a pixel grid: a per column, b per row, and their reciprocals.
pub(crate) struct Rays {
    pub a_f64: Vec<f64>,
    pub b_f64: Vec<f64>,
    inv_a: Vec<f32>,
    inv_b: Vec<f32>,
}

impl Rays {
    pub fn new(width: usize, height: usize, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        let a_f64: Vec<f64> = (0..width).map(|u| (u as f64 - cx) / fx).collect();
        let b_f64: Vec<f64> = (0..height).map(|v| (v as f64 - cy) / fy).collect();
        // A ray with a = 0 (the column through cx) would give 0 * inf = NaN against a box edge at
        // x = 0; a tiny nonzero a gives the same slab up to 1e-30 m.
        let inv = |d: &f64| (1.0 / if d.abs() < 1e-30 { 1e-30 } else { *d }) as f32;
        let inv_a = a_f64.iter().map(inv).collect();
        let inv_b = b_f64.iter().map(inv).collect();
        Rays {
            a_f64,
            b_f64,
            inv_a,
            inv_b,
        }
    }
}

/// Cubes of one half-size centred on the back-projections of pixels, in a quadtree.
pub(crate) struct CubeTree {
    /// Cubes of leaf `i` are `cubes[leaf_start[i]..leaf_start[i + 1]]`.
    leaf_start: Vec<u32>,
    cubes: Vec<Bounds>,
    /// `levels[0]` are the leaves (blocks of LEAF x LEAF pixels); the last level has one node.
    levels: Vec<Level>,
}

struct Level {
    width: usize,
    height: usize,
    bounds: Vec<Bounds>,
}

impl CubeTree {
    /// Cubes of half-size `half_size_m` centred on every pixel whose `centre_depth_m` is finite
    /// and > 0 (the point depth * (a, b, 1)); cubes that start beyond `beyond_m` are left out,
    /// since no caller looks past it.
    pub fn build(
        centre_depth_m: &[f32],
        width: usize,
        height: usize,
        rays: &Rays,
        half_size_m: f32,
        beyond_m: f32,
    ) -> Self {
        let leaf_px = LEAF;
        let leaves_w = width.div_ceil(leaf_px);
        let leaves_h = height.div_ceil(leaf_px);
        // One block row of leaves per task: each yields its cubes and per-leaf counts.
        let rows: Vec<(Vec<Bounds>, Vec<u32>, Vec<Bounds>)> = (0..leaves_h)
            .into_par_iter()
            .map(|ly| {
                let mut cubes = Vec::new();
                let mut counts = Vec::with_capacity(leaves_w);
                let mut boxes = Vec::with_capacity(leaves_w);
                for lx in 0..leaves_w {
                    let before = cubes.len();
                    let mut bounds = EMPTY;
                    for v in ly * leaf_px..((ly + 1) * leaf_px).min(height) {
                        let u0 = lx * leaf_px;
                        let row = &centre_depth_m
                            [v * width + u0..v * width + ((lx + 1) * leaf_px).min(width)];
                        for (du, &z) in row.iter().enumerate() {
                            let u = u0 + du;
                            if !(z > 0.0 && z.is_finite()) || z - half_size_m >= beyond_m {
                                continue;
                            }
                            // In f64, rounded outwards: the f32 cube always holds the true one,
                            // so rounding can only take free space away (by an ulp), never add it.
                            let (zd, r) = (z as f64, half_size_m as f64);
                            let (x, y) = (zd * rays.a_f64[u], zd * rays.b_f64[v]);
                            let lo = |c: f64| ((c - r) as f32).next_down();
                            let hi = |c: f64| ((c + r) as f32).next_up();
                            let c = [lo(x), hi(x), lo(y), hi(y), lo(zd), hi(zd)];
                            bounds = union(&bounds, &c);
                            cubes.push(c);
                        }
                    }
                    counts.push((cubes.len() - before) as u32);
                    boxes.push(bounds);
                }
                (cubes, counts, boxes)
            })
            .collect();
        let total: usize = rows.iter().map(|r| r.0.len()).sum();
        let mut cubes = Vec::with_capacity(total);
        let mut leaf_start = Vec::with_capacity(leaves_w * leaves_h + 1);
        let mut leaf_bounds = Vec::with_capacity(leaves_w * leaves_h);
        leaf_start.push(0u32);
        for (c, counts, boxes) in rows {
            cubes.extend_from_slice(&c);
            for n in counts {
                let last = *leaf_start.last().unwrap_or(&0);
                leaf_start.push(last + n);
            }
            leaf_bounds.extend_from_slice(&boxes);
        }
        let mut levels = vec![Level {
            width: leaves_w,
            height: leaves_h,
            bounds: leaf_bounds,
        }];
        while let Some(below) = levels.last().filter(|l| l.width > 1 || l.height > 1) {
            let (w, h) = (below.width.div_ceil(2), below.height.div_ceil(2));
            let mut bounds = vec![EMPTY; w * h];
            for y in 0..below.height {
                for x in 0..below.width {
                    let up = &mut bounds[(y / 2) * w + x / 2];
                    *up = union(up, &below.bounds[y * below.width + x]);
                }
            }
            levels.push(Level {
                width: w,
                height: h,
                bounds,
            });
        }
        CubeTree {
            leaf_start,
            cubes,
            levels,
        }
    }

    /// Number of cubes in the tree.
    #[allow(dead_code)]
    pub fn len(&self) -> usize {
        self.cubes.len()
    }

    /// Lowers each `best_m[pixel]` to the depth at which the pixel's ray first enters a cube,
    /// where that is nearer. A pixel whose best is 0 is never touched (use it for pixels
    /// that need no ray). `best_m` is row-major `width` x `height`, as the rays.
    pub fn cast(&self, rays: &Rays, best_m: &mut [f32]) {
        self.cast_on(rays, best_m, avx_lanes(crate::kernels::Isa::current()))
    }

    /// [`CubeTree::cast`] on AVX lanes or not; `avx` must come from [`avx_lanes`].
    fn cast_on(&self, rays: &Rays, best_m: &mut [f32], avx: bool) {
        let width = rays.a_f64.len();
        if width == 0 {
            return;
        }
        best_m
            .par_chunks_mut(width * TILE_H)
            .enumerate()
            .for_each_init(
                || Vec::with_capacity(256),
                |stack, (tile_row, rows)| {
                    let v0 = tile_row * TILE_H;
                    let n_rows = rows.len() / width;
                    for u0 in (0..width).step_by(TILE_W) {
                        let n_cols = (width - u0).min(TILE_W);
                        // Lanes outside the image start at 0 so that nothing ever improves them.
                        let mut p = Packet {
                            inv_a: [1.0; TILE_W],
                            inv_b: [1.0; TILE_H],
                            best: [[0.0; TILE_W]; TILE_H],
                        };
                        p.inv_a[..n_cols].copy_from_slice(&rays.inv_a[u0..u0 + n_cols]);
                        p.inv_b[..n_rows].copy_from_slice(&rays.inv_b[v0..v0 + n_rows]);
                        for r in 0..n_rows {
                            p.best[r][..n_cols]
                                .copy_from_slice(&rows[r * width + u0..r * width + u0 + n_cols]);
                        }
                        if avx {
                            // SAFETY: avx is true only where the CPU has AVX.
                            #[cfg(target_arch = "x86_64")]
                            unsafe {
                                self.cast_packet_avx(&mut p, stack)
                            }
                        } else {
                            self.cast_packet_portable(&mut p, stack);
                        }
                        for r in 0..n_rows {
                            rows[r * width + u0..r * width + u0 + n_cols]
                                .copy_from_slice(&p.best[r][..n_cols]);
                        }
                    }
                },
            );
    }

    /// The packet's traversal on the portable lanes.
    fn cast_packet_portable(&self, p: &mut Packet, stack: &mut Vec<(u32, u32, f32)>) {
        self.cast_packet::<Portable>(p, stack)
    }

    /// The packet's traversal on AVX lanes, chosen at run time (the binaries are built for a
    /// baseline without AVX): the lanes' methods are inlined here, where AVX is enabled.
    ///
    /// # Safety
    /// The CPU has AVX.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn cast_packet_avx(&self, p: &mut Packet, stack: &mut Vec<(u32, u32, f32)>) {
        self.cast_packet::<Avx>(p, stack)
    }

    #[inline(always)]
    fn cast_packet<L: Lanes>(&self, p: &mut Packet, stack: &mut Vec<(u32, u32, f32)>) {
        let top = self.levels.len() - 1;
        let mut worst = L::worst(p);
        if worst <= 0.0 {
            return;
        }
        stack.clear();
        for (i, b) in self.levels[top].bounds.iter().enumerate() {
            if let Some(t) = L::first_entry(p, b) {
                stack.push((top as u32, i as u32, t));
            }
        }
        while let Some((level, node, entry)) = stack.pop() {
            // Best only shrinks: a node no ray could enter before its best then cannot now.
            if entry >= worst {
                continue;
            }
            let level = level as usize;
            let node = node as usize;
            if level == 0 {
                let cubes =
                    &self.cubes[self.leaf_start[node] as usize..self.leaf_start[node + 1] as usize];
                for c in cubes {
                    L::lower_to_entry(p, c);
                }
                worst = L::worst(p);
                if worst <= 0.0 {
                    return;
                }
                continue;
            }
            let below = &self.levels[level - 1];
            let here_w = self.levels[level].width;
            let (x, y) = (node % here_w, node / here_w);
            let mut children: [(u32, f32); 4] = [(0, 0.0); 4];
            let mut n = 0;
            for cy in 2 * y..(2 * y + 2).min(below.height) {
                for cx in 2 * x..(2 * x + 2).min(below.width) {
                    let child = cy * below.width + cx;
                    let b = &below.bounds[child];
                    if is_empty(b) {
                        continue;
                    }
                    if let Some(t) = L::first_entry(p, b) {
                        children[n] = (child as u32, t);
                        n += 1;
                    }
                }
            }
            // Farthest first on the stack, so the nearest is walked first.
            let children = &mut children[..n];
            children.sort_unstable_by(|p, q| q.1.total_cmp(&p.1));
            for &(child, t) in children.iter() {
                stack.push(((level - 1) as u32, child, t));
            }
        }
    }
}

/// A packet of `TILE_W` x `TILE_H` rays: 1/a per column, 1/b per row, and per ray the nearest
/// hit so far. The rays of a column share their x slab of a box and those of a row their y
/// slab, so a box costs `TILE_W + TILE_H` slab computations, not one per ray.
struct Packet {
    inv_a: [f32; TILE_W],
    inv_b: [f32; TILE_H],
    best: [[f32; TILE_W]; TILE_H],
}

impl Packet {
    #[inline(always)]
    fn worst(&self) -> f32 {
        self.best.iter().flatten().fold(0.0f32, |a, b| mx(a, *b))
    }

    /// Per column the entry and exit depth of the x slab.
    #[inline(always)]
    fn x_slabs(&self, b: &Bounds, x_in: &mut [f32; TILE_W], x_out: &mut [f32; TILE_W]) {
        for c in 0..TILE_W {
            let x1 = b[0] * self.inv_a[c];
            let x2 = b[1] * self.inv_a[c];
            x_in[c] = mn(x1, x2);
            x_out[c] = mx(x1, x2);
        }
    }

    /// Per row the entry and exit depth of the y slab combined with the z slab (t >= 0).
    #[inline(always)]
    fn yz_slab(&self, b: &Bounds, r: usize) -> (f32, f32) {
        let y1 = b[2] * self.inv_b[r];
        let y2 = b[3] * self.inv_b[r];
        (mx(mn(y1, y2), mx(b[4], 0.0)), mn(mx(y1, y2), b[5]))
    }

    /// The smallest entry depth into the box over the rays whose best it would lower; None if none.
    #[inline(always)]
    fn first_entry(&self, b: &Bounds) -> Option<f32> {
        let mut x_in = [0.0f32; TILE_W];
        let mut x_out = [0.0f32; TILE_W];
        self.x_slabs(b, &mut x_in, &mut x_out);
        let mut first = [f32::INFINITY; TILE_W];
        for r in 0..TILE_H {
            let (yz_in, yz_out) = self.yz_slab(b, r);
            let best = &self.best[r];
            for c in 0..TILE_W {
                let t_in = mx(x_in[c], yz_in);
                let t_out = mn(x_out[c], yz_out);
                let t = if t_in <= t_out && t_in < best[c] {
                    t_in
                } else {
                    f32::INFINITY
                };
                first[c] = mn(first[c], t);
            }
        }
        let t = first.iter().fold(f32::INFINITY, |a, b| mn(a, *b));
        (t < f32::INFINITY).then_some(t)
    }

    /// Lowers each ray's best to its entry depth into the box where it enters nearer.
    #[inline(always)]
    fn lower_to_entry(&mut self, b: &Bounds) {
        let mut x_in = [0.0f32; TILE_W];
        let mut x_out = [0.0f32; TILE_W];
        self.x_slabs(b, &mut x_in, &mut x_out);
        for r in 0..TILE_H {
            let (yz_in, yz_out) = self.yz_slab(b, r);
            let best = &mut self.best[r];
            for c in 0..TILE_W {
                let t_in = mx(x_in[c], yz_in);
                let t_out = mn(x_out[c], yz_out);
                best[c] = mn(best[c], if t_in <= t_out { t_in } else { f32::INFINITY });
            }
        }
    }
}

/// The same two tests in AVX, a row of the packet per 8-lane vector: `_mm256_min_ps(a, b)` is
/// `a < b ? a : b` and `_mm256_max_ps(a, b)` is `a > b ? a : b`, as `mn` and `mx`, so the
/// results are bit for bit those of the portable code. Each is `unsafe`: the CPU must have AVX.
/// They are inlined into [`CubeTree::cast_packet_avx`], which enables it.
#[cfg(target_arch = "x86_64")]
impl Packet {
    /// The x slabs of the packet's 8 columns (entry, exit), and per row the y slab combined
    /// with the z slab, clipped to t >= 0 (entries, exits).
    #[inline(always)]
    unsafe fn slabs_avx(
        &self,
        b: &Bounds,
    ) -> (
        std::arch::x86_64::__m256,
        std::arch::x86_64::__m256,
        [f32; TILE_H],
        [f32; TILE_H],
    ) {
        use std::arch::x86_64::*;
        const _: () = assert!(TILE_W == 8 && TILE_H == 4);
        // SAFETY: the CPU has AVX (this function's contract); loads and stores are of whole
        // [f32; 8] and [f32; 4] arrays.
        unsafe {
            let inv_a = _mm256_loadu_ps(self.inv_a.as_ptr());
            let x1 = _mm256_mul_ps(_mm256_set1_ps(b[0]), inv_a);
            let x2 = _mm256_mul_ps(_mm256_set1_ps(b[1]), inv_a);
            let inv_b = _mm_loadu_ps(self.inv_b.as_ptr());
            let y1 = _mm_mul_ps(_mm_set1_ps(b[2]), inv_b);
            let y2 = _mm_mul_ps(_mm_set1_ps(b[3]), inv_b);
            let z_in = _mm_max_ps(_mm_set1_ps(b[4]), _mm_setzero_ps());
            let mut yz_in = [0.0f32; TILE_H];
            let mut yz_out = [0.0f32; TILE_H];
            _mm_storeu_ps(yz_in.as_mut_ptr(), _mm_max_ps(_mm_min_ps(y1, y2), z_in));
            _mm_storeu_ps(
                yz_out.as_mut_ptr(),
                _mm_min_ps(_mm_max_ps(y1, y2), _mm_set1_ps(b[5])),
            );
            (_mm256_min_ps(x1, x2), _mm256_max_ps(x1, x2), yz_in, yz_out)
        }
    }

    #[inline(always)]
    unsafe fn worst_avx(&self) -> f32 {
        use std::arch::x86_64::*;
        // SAFETY: as in slabs_avx.
        unsafe {
            let mut m = _mm256_loadu_ps(self.best[0].as_ptr());
            for r in 1..TILE_H {
                m = _mm256_max_ps(m, _mm256_loadu_ps(self.best[r].as_ptr()));
            }
            let m = _mm_max_ps(_mm256_castps256_ps128(m), _mm256_extractf128_ps::<1>(m));
            let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_max_ss(m, _mm_shuffle_ps::<1>(m, m));
            // Lanes are >= 0, as the portable fold from 0.
            _mm_cvtss_f32(m).max(0.0)
        }
    }

    #[inline(always)]
    unsafe fn first_entry_avx(&self, b: &Bounds) -> Option<f32> {
        use std::arch::x86_64::*;
        // SAFETY: the CPU has AVX (this function's contract).
        let (x_in, x_out, yz_in, yz_out) = unsafe { self.slabs_avx(b) };
        // SAFETY: as in slabs_avx.
        unsafe {
            let inf = _mm256_set1_ps(f32::INFINITY);
            let mut first = inf;
            for r in 0..TILE_H {
                let t_in = _mm256_max_ps(x_in, _mm256_set1_ps(yz_in[r]));
                let t_out = _mm256_min_ps(x_out, _mm256_set1_ps(yz_out[r]));
                let best = _mm256_loadu_ps(self.best[r].as_ptr());
                let hit = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_LE_OQ>(t_in, t_out),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(t_in, best),
                );
                first = _mm256_min_ps(first, _mm256_blendv_ps(inf, t_in, hit));
            }
            let m = _mm_min_ps(
                _mm256_castps256_ps128(first),
                _mm256_extractf128_ps::<1>(first),
            );
            let m = _mm_min_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_min_ss(m, _mm_shuffle_ps::<1>(m, m));
            let t = _mm_cvtss_f32(m);
            (t < f32::INFINITY).then_some(t)
        }
    }

    #[inline(always)]
    unsafe fn lower_to_entry_avx(&mut self, b: &Bounds) {
        use std::arch::x86_64::*;
        // SAFETY: the CPU has AVX (this function's contract).
        let (x_in, x_out, yz_in, yz_out) = unsafe { self.slabs_avx(b) };
        // SAFETY: as in slabs_avx.
        unsafe {
            let inf = _mm256_set1_ps(f32::INFINITY);
            for r in 0..TILE_H {
                let t_in = _mm256_max_ps(x_in, _mm256_set1_ps(yz_in[r]));
                let t_out = _mm256_min_ps(x_out, _mm256_set1_ps(yz_out[r]));
                let hit = _mm256_cmp_ps::<_CMP_LE_OQ>(t_in, t_out);
                let best = _mm256_loadu_ps(self.best[r].as_ptr());
                let lowered = _mm256_min_ps(best, _mm256_blendv_ps(inf, t_in, hit));
                _mm256_storeu_ps(self.best[r].as_mut_ptr(), lowered);
            }
        }
    }
}

/// Whether the ray packets run on AVX lanes under the kernels' instruction set `isa`: any path
/// but the portable one, where the CPU has AVX (the AVX-512 and AVX2 paths imply it).
fn avx_lanes(isa: crate::kernels::Isa) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        isa != crate::kernels::Isa::Portable && std::arch::is_x86_feature_detected!("avx")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        false
    }
}

/// A packet's three tests on some lanes: [`Portable`] or [`Avx`], the same results bit for bit.
trait Lanes {
    fn worst(p: &Packet) -> f32;
    fn first_entry(p: &Packet, b: &Bounds) -> Option<f32>;
    fn lower_to_entry(p: &mut Packet, b: &Bounds);
}

struct Portable;

impl Lanes for Portable {
    #[inline(always)]
    fn worst(p: &Packet) -> f32 {
        p.worst()
    }
    #[inline(always)]
    fn first_entry(p: &Packet, b: &Bounds) -> Option<f32> {
        p.first_entry(b)
    }
    #[inline(always)]
    fn lower_to_entry(p: &mut Packet, b: &Bounds) {
        p.lower_to_entry(b)
    }
}

/// Only ever run inside [`CubeTree::cast_packet_avx`] (AVX enabled, the CPU checked).
#[cfg(target_arch = "x86_64")]
struct Avx;

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx {
    #[inline(always)]
    fn worst(p: &Packet) -> f32 {
        // SAFETY: see the type: this runs only where the CPU has AVX.
        unsafe { p.worst_avx() }
    }
    #[inline(always)]
    fn first_entry(p: &Packet, b: &Bounds) -> Option<f32> {
        // SAFETY: as in worst.
        unsafe { p.first_entry_avx(b) }
    }
    #[inline(always)]
    fn lower_to_entry(p: &mut Packet, b: &Bounds) {
        // SAFETY: as in worst.
        unsafe { p.lower_to_entry_avx(b) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::Isa;

    #[test]
    fn avx_and_portable_packets_agree_bit_for_bit() {
        let (w, h) = (37, 22);
        let rays = Rays::new(w, h, 30.0, 30.0, 18.0, 11.0);
        let mut seed = 5u64;
        let depth: Vec<f32> = (0..w * h)
            .map(|_| {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                match (seed >> 33) % 7 {
                    0 => 0.0,
                    1 => f32::NAN,
                    v => 0.5 + v as f32 * 0.7 + ((seed >> 20) % 100) as f32 * 0.01,
                }
            })
            .collect();
        let tree = CubeTree::build(&depth, w, h, &rays, 0.2, 10.0);
        assert!(tree.len() > 0);
        let start: Vec<f32> = depth
            .iter()
            .map(|&d| if d > 0.0 { 10.0 } else { 0.0 })
            .collect();
        let mut portable = start.clone();
        tree.cast_on(&rays, &mut portable, false);
        assert!(
            portable.iter().zip(&start).any(|(p, s)| p < s),
            "some ray hits"
        );
        let avx = avx_lanes(Isa::best());
        #[cfg(target_arch = "x86_64")]
        assert_eq!(avx, std::arch::is_x86_feature_detected!("avx"));
        assert!(
            !avx_lanes(Isa::Portable),
            "the portable path never takes AVX lanes"
        );
        if avx {
            let mut fast = start.clone();
            tree.cast_on(&rays, &mut fast, true);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fast), bits(&portable));
        }
    }
}
