//! im2col / col2im with per-axis stride and padding, over whole rows of the output grid, and a
//! checked single-threaded SGEMM on top of the `gemm` crate (the one candle uses).
//!
//! A convolution is described from the image side ([`Patch`]): an image of `c x h x w`, a
//! `kh x kw` kernel moved with stride `(sh, sw)` over the image padded by `(ph, pw)` before,
//! visiting an `oh x ow` grid. Positions outside the image read as zero, so the padding after
//! the image is implied by the grid size (asymmetric padding needs no copy).
//! The column matrix has `k = c*kh*kw` rows, ordered (channel, ky, kx) like PyTorch's weights,
//! and one column per grid position.

use super::isa::Isa;

/// Geometry of a convolution seen from the image side (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Patch {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Patch {
    /// Rows of the column matrix.
    pub fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Grid positions (columns of the column matrix).
    pub fn grid(&self) -> usize {
        self.oh * self.ow
    }
    pub fn image_len(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Grid columns `[lo, hi)` whose tap `kx` lands inside the image.
    fn x_range(&self, kx: usize) -> (usize, usize) {
        Self::range(self.w, self.sw, self.pw, kx, self.ow)
    }

    pub(crate) fn range(
        len: usize,
        stride: usize,
        pad: usize,
        k: usize,
        out: usize,
    ) -> (usize, usize) {
        let lo = if pad > k {
            (pad - k).div_ceil(stride)
        } else {
            0
        };
        let hi = if len + pad > k {
            (len + pad - k).div_ceil(stride)
        } else {
            0
        };
        let hi = hi.min(out);
        (lo.min(hi), hi)
    }

    /// Image row of grid row `oy` at tap `ky`, if inside.
    #[inline]
    fn image_row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.sh + ky)
            .checked_sub(self.ph)
            .filter(|&iy| iy < self.h)
    }
}

/// Columns of grid rows `[r0, r1)` of `img` (`c*h*w`) into `cols` (`k x (r1-r0)*ow`, row-major).
pub(crate) fn im2col(p: &Patch, img: &[f32], r0: usize, r1: usize, cols: &mut [f32]) {
    im2col_rs(p, img, r0, r1, cols, (r1 - r0) * p.ow)
}

/// [`im2col`] into a wider matrix: row `l` of the columns starts at `cols[l * rs]` (`rs` at
/// least the tile's width), so that several images' columns sit side by side.
pub(crate) fn im2col_rs(p: &Patch, img: &[f32], r0: usize, r1: usize, cols: &mut [f32], rs: usize) {
    let t = (r1 - r0) * p.ow;
    assert!(
        img.len() >= p.image_len()
            && rs >= t
            && (p.k() == 0 || cols.len() >= (p.k() - 1) * rs + t)
            && r1 <= p.oh
    );
    for c in 0..p.c {
        let plane = &img[c * p.h * p.w..(c + 1) * p.h * p.w];
        for ky in 0..p.kh {
            for kx in 0..p.kw {
                let row = (c * p.kh + ky) * p.kw + kx;
                let dst = &mut cols[row * rs..row * rs + t];
                let (xlo, xhi) = p.x_range(kx);
                for oy in r0..r1 {
                    let d = &mut dst[(oy - r0) * p.ow..(oy - r0 + 1) * p.ow];
                    let Some(iy) = p.image_row(oy, ky) else {
                        d.fill(0.0);
                        continue;
                    };
                    let src = &plane[iy * p.w..(iy + 1) * p.w];
                    d[..xlo].fill(0.0);
                    d[xhi..].fill(0.0);
                    if xlo == xhi {
                        continue;
                    }
                    let ix0 = xlo * p.sw + kx - p.pw;
                    let (d, src) = (&mut d[xlo..xhi], &src[ix0..]);
                    match p.sw {
                        1 => d.copy_from_slice(&src[..d.len()]),
                        2 => gather::<2>(d, src),
                        4 => gather::<4>(d, src),
                        _ => {
                            for (o, s) in d.iter_mut().zip(src.iter().step_by(p.sw)) {
                                *o = *s;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `dst[j] = src[j * S]`: with the stride known at compile time the loop vectorises (wide loads
/// and shuffles), where `step_by` copies one element at a time.
#[inline(always)]
fn gather<const S: usize>(dst: &mut [f32], src: &[f32]) {
    let full = (src.len() / S).min(dst.len());
    let (head, tail) = dst.split_at_mut(full);
    for (o, c) in head.iter_mut().zip(src.chunks_exact(S)) {
        *o = c[0];
    }
    for (j, o) in tail.iter_mut().enumerate() {
        *o = src[(full + j) * S];
    }
}

/// `dst[j * S] += src[j]`. The lanes in between get `+ 0.0` so that every chunk is loaded and
/// stored whole and the loop vectorises; that only turns a -0.0 there into +0.0.
#[inline(always)]
fn scatter_add<const S: usize>(dst: &mut [f32], src: &[f32]) {
    let full = (dst.len() / S).min(src.len());
    for (c, v) in dst.chunks_exact_mut(S).zip(&src[..full]) {
        c[0] += *v;
        for o in &mut c[1..] {
            *o += 0.0;
        }
    }
    for (j, v) in src[full..].iter().enumerate() {
        dst[(full + j) * S] += *v;
    }
}

/// Adds the columns of grid rows `[r0, r1)` (`cols`, rows `c0*kh*kw ..` of the full matrix,
/// i.e. channels `[c0, c0 + channels)`) into `img`, which holds just those channels.
pub(crate) fn col2im_add(
    p: &Patch,
    cols: &[f32],
    r0: usize,
    r1: usize,
    c0: usize,
    channels: usize,
    img: &mut [f32],
) {
    col2im_add_rs(p, cols, (r1 - r0) * p.ow, r0, r1, c0, channels, img)
}

/// [`col2im_add`] from a wider matrix whose rows start every `rs` floats (see [`im2col_rs`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn col2im_add_rs(
    p: &Patch,
    cols: &[f32],
    rs: usize,
    r0: usize,
    r1: usize,
    c0: usize,
    channels: usize,
    img: &mut [f32],
) {
    let t = (r1 - r0) * p.ow;
    let plane_len = p.h * p.w;
    let rows = channels * p.kh * p.kw;
    assert!(
        img.len() >= channels * plane_len
            && rs >= t
            && (rows == 0 || cols.len() >= (rows - 1) * rs + t)
            && r1 <= p.oh
            && c0 + channels <= p.c
    );
    for c in 0..channels {
        let plane = &mut img[c * plane_len..(c + 1) * plane_len];
        for ky in 0..p.kh {
            for kx in 0..p.kw {
                let row = (c * p.kh + ky) * p.kw + kx;
                let src = &cols[row * rs..row * rs + t];
                let (xlo, xhi) = p.x_range(kx);
                if xlo == xhi {
                    continue;
                }
                for oy in r0..r1 {
                    let Some(iy) = p.image_row(oy, ky) else {
                        continue;
                    };
                    let s = &src[(oy - r0) * p.ow + xlo..(oy - r0) * p.ow + xhi];
                    let d = &mut plane[iy * p.w..(iy + 1) * p.w];
                    let ix0 = xlo * p.sw + kx - p.pw;
                    let d = &mut d[ix0..];
                    match p.sw {
                        1 => {
                            for (o, v) in d[..s.len()].iter_mut().zip(s) {
                                *o += *v;
                            }
                        }
                        2 => scatter_add::<2>(d, s),
                        4 => scatter_add::<4>(d, s),
                        _ => {
                            for (o, v) in d.iter_mut().step_by(p.sw).zip(s) {
                                *o += *v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A matrix view: element (i, j) at `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl Mat<'_> {
    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst (m x n) = [dst +] a (m x k) * b (k x n)`, single-threaded (callers parallelise over
/// images and tiles) on `isa`'s kernels ([`gemm_raw`]), which this CPU must support. `dst` is
/// row-major with row stride `dst_rs`. Bounds are checked.
#[allow(clippy::too_many_arguments)] // BLAS's sgemm shape: sizes, operands and strides
pub(crate) fn sgemm(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: Mat,
    b: Mat,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        (m - 1) * dst_rs + n <= dst.len() && n <= dst_rs,
        "sgemm: destination too small"
    );
    assert!(a.covers(m, k) && b.covers(k, n), "sgemm: operand too small");
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    // A safe function cannot trust its caller's isa: an unsupported one runs the portable path.
    let isa = if isa.supported() { isa } else { Isa::Portable };
    // SAFETY: the asserts above keep every element the kernel touches inside the slices,
    // `dst` is borrowed mutably so it does not alias `a` or `b`, and isa is supported.
    unsafe {
        gemm_raw(
            isa,
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_rs,
            accumulate,
            (a.data.as_ptr(), a.rs, a.cs),
            (b.data.as_ptr(), b.rs, b.cs),
        )
    }
}

/// `dst (m x n, row stride dst_rs, columns contiguous) = [dst +] A * B`, where each operand is
/// `(pointer, row stride, column stride)`; single-threaded, m, n, k > 0.
///
/// B with contiguous columns (an im2col tile, a grid) goes to `isa`'s kernel in
/// [`super::micro`] where it has one and the shape suits it, everything else to the `gemm`
/// crate.
///
/// # Safety
/// `isa` is supported by this CPU; every element the strides name lies inside its allocation;
/// dst does not overlap a or b.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_raw(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: (*const f32, usize, usize),
    b: (*const f32, usize, usize),
) {
    // SAFETY: the caller's contract, and isa is this CPU's (the caller's too).
    if b.2 == 1
        && super::micro::suits(n, k)
        && unsafe {
            super::micro::sgemm_b_rows(
                isa,
                m,
                n,
                k,
                dst,
                dst_rs,
                accumulate,
                a.0,
                super::micro::Strided(a.1),
                a.2,
                b.0,
                super::micro::Strided(b.1),
            )
        }
    {
        return;
    }
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            a.0,
            a.2 as isize,
            a.1 as isize,
            b.0,
            b.2 as isize,
            b.1 as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}
