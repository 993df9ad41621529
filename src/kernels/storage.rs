//! Reading a custom op's CPU operands: the one place that unwraps candle's storage, shared by
//! the convolution, linear and element-wise ops.

use candle_core::{bail, CpuStorage, Layout, Result};

/// The f32 contents of a contiguous CPU operand; `what` names it in the error.
pub(super) fn slice_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: f32 storage expected")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what}: contiguous tensor expected")
    };
    Ok(&v[a..b])
}
