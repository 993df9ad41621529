//! Fast CPU kernels for candle: convolutions with per-axis stride, padding and output padding,
//! forward and backward, and a multi-threaded Adam.
//!
//! CONTRACT (the model builds on these; the kernels helper implements them, first as plain
//! candle ops, then as fast custom ops with the same results):
//! - `pub struct ConvGeom { pub stride: (usize, usize), pub padding: (usize, usize), pub output_padding: (usize, usize) }`
//!   (heights first: (h, w)).
//! - `pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> candle_core::Result<Tensor>`
//!   x: (N, C, H, W), w: (O, C, KH, KW), b: (O).
//! - `pub fn conv_transpose2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> candle_core::Result<Tensor>`
//!   w: (C_in, C_out, KH, KW) as in PyTorch.
//! - `pub struct Adam` with `new(vars: Vec<(String, candle_core::Var)>, AdamConfig { lr, beta1, beta2, eps, weight_decay })`,
//!   `step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()>`, and
//!   `state_tensors(&self) -> Vec<(String, Tensor)>` / `load_state(&mut self, map)` so checkpoints
//!   hold the moments and the step count.
