//! Adam (PyTorch `torch.optim.Adam` semantics, L2 weight decay added to the gradient) with its
//! state exposed as tensors, so a checkpoint holds the moments and the step count and a resumed
//! run continues bit for bit. On the CPU the update runs in place over the parameter buffers,
//! in parallel chunks; elsewhere it falls back to tensor ops.

use std::collections::HashMap;
use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, DType, Layout, Result, Tensor, Var};
use rayon::prelude::*;

/// Adam hyper-parameters; the defaults are PyTorch's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// L2 penalty added to the gradient (`torch.optim.Adam`'s `weight_decay`, not AdamW's).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

enum Moments {
    /// f32 parameters on the CPU: updated in place, in parallel.
    Host { m: Vec<f32>, v: Vec<f32> },
    /// Anything else: candle tensor ops.
    Device { m: Tensor, v: Tensor },
}

struct Param {
    name: String,
    var: Var,
    moments: Moments,
}

/// Adam over named variables. Names key the saved state (`adam.m.<name>`, `adam.v.<name>`,
/// `adam.step`).
pub struct Adam {
    params: Vec<Param>,
    config: AdamConfig,
    step: u64,
}

/// Key of the step count in [`Adam::state_tensors`].
pub const STEP_KEY: &str = "adam.step";
const CHUNK: usize = 1 << 14;

fn m_key(name: &str) -> String {
    format!("adam.m.{name}")
}
fn v_key(name: &str) -> String {
    format!("adam.v.{name}")
}

fn is_host_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

impl Adam {
    /// An optimizer over `vars` with zero moments and step 0. Names must be unique.
    pub fn new(vars: Vec<(String, Var)>, config: AdamConfig) -> Result<Self> {
        let ok = |x: f64, lo: f64, hi: f64| x.is_finite() && x >= lo && x < hi;
        if !(ok(config.lr, 0.0, f64::INFINITY)
            && ok(config.beta1, 0.0, 1.0)
            && ok(config.beta2, 0.0, 1.0)
            && config.eps.is_finite()
            && config.eps > 0.0
            && ok(config.weight_decay, 0.0, f64::INFINITY))
        {
            bail!("adam: invalid config {config:?} (need lr >= 0, 0 <= beta < 1, eps > 0, weight_decay >= 0)")
        }
        let mut seen = std::collections::HashSet::new();
        let mut params = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            if !seen.insert(name.clone()) {
                bail!("adam: parameter name {name:?} appears twice")
            }
            let moments = if is_host_f32(var.as_tensor()) {
                let n = var.elem_count();
                Moments::Host {
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                }
            } else {
                Moments::Device {
                    m: var.zeros_like()?,
                    v: var.zeros_like()?,
                }
            };
            params.push(Param { name, var, moments });
        }
        Ok(Adam {
            params,
            config,
            step: 0,
        })
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    pub fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Overwrites the value of the variable `name` in place (every tensor sharing it sees the
    /// new value); its moments are left as they are.
    pub fn set_variable(&mut self, name: &str, value: &Tensor) -> Result<()> {
        let Some(p) = self.params.iter().find(|p| p.name == name) else {
            bail!("adam: no variable {name}")
        };
        if value.dims() != p.var.dims() {
            bail!(
                "adam: {name} has shape {:?}, the new value {:?}",
                p.var.dims(),
                value.dims()
            )
        }
        p.var.set(value)
    }

    /// Steps taken so far (PyTorch's `state['step']`).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One Adam step with the gradients in `grads`; variables without a gradient are left as they are.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_scaled(grads, 1.0)
    }

    /// The L2 norm of all the parameters' gradients in `grads` together (summed in f64).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sum = 0f64;
        for p in &self.params {
            if let Some(g) = grads.get(p.var.as_tensor()) {
                let g = g.to_dtype(DType::F32)?;
                let squares = |v: &[f32]| {
                    v.par_chunks(CHUNK)
                        .map(|c| c.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>())
                        .collect::<Vec<f64>>()
                        .iter()
                        .sum::<f64>()
                };
                // On the CPU the gradient is read where it lies: a copy of every gradient per
                // step (17 MB for the small preset's network) bought nothing.
                sum += if g.device().is_cpu() {
                    super::storage::with_f32(&g, |v| Ok(squares(v)))?
                } else {
                    squares(&g.flatten_all()?.to_vec1::<f32>()?)
                };
            }
        }
        Ok(sum.sqrt())
    }

    /// One Adam step with every gradient multiplied by `grad_scale` first (gradient-norm
    /// clipping: `min(1, max_norm / norm)`), as `torch.nn.utils.clip_grad_norm_` before the step.
    pub fn step_scaled(&mut self, grads: &GradStore, grad_scale: f64) -> Result<()> {
        if !(grad_scale.is_finite() && grad_scale > 0.0) {
            bail!("adam: gradient scale {grad_scale} must be a positive number")
        }
        self.step += 1;
        let c = self.config;
        let t = self.step as f64;
        let bc1 = 1.0 - c.beta1.powf(t);
        let bc2 = 1.0 - c.beta2.powf(t);
        let coef = Coefficients {
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            eps: c.eps as f32,
            weight_decay: c.weight_decay as f32,
            step_size: (c.lr / bc1) as f32,
            bc2_sqrt: bc2.sqrt() as f32,
            grad_scale: grad_scale as f32,
        };
        for p in self.params.iter_mut() {
            let Some(grad) = grads.get(p.var.as_tensor()) else {
                continue;
            };
            if grad.dims() != p.var.dims() {
                bail!(
                    "adam: gradient of {} has shape {:?}, the parameter {:?}",
                    p.name,
                    grad.dims(),
                    p.var.dims()
                )
            }
            match &mut p.moments {
                Moments::Host { m, v } => {
                    let grad = grad.to_dtype(DType::F32)?.contiguous()?;
                    let op = HostUpdate {
                        coef,
                        moments: Mutex::new((m.as_mut_slice(), v.as_mut_slice())),
                    };
                    p.var.as_tensor().inplace_op2(&grad, &op)?;
                }
                Moments::Device { m, v } => {
                    let theta = p.var.as_tensor();
                    let grad = &if grad_scale != 1.0 {
                        (grad * grad_scale)?
                    } else {
                        grad.clone()
                    };
                    let g = if c.weight_decay != 0.0 {
                        (grad + (theta * c.weight_decay)?)?
                    } else {
                        grad.clone()
                    };
                    // Same order of operations as PyTorch: lerp, addcmul, then addcdiv.
                    let new_m = (&*m + ((&g - &*m)? * (1.0 - c.beta1))?)?;
                    let new_v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
                    let denom = ((new_v.sqrt()? / bc2.sqrt())? + c.eps)?;
                    let update = ((&new_m / denom)? * (c.lr / bc1))?;
                    p.var.set(&(theta - update)?)?;
                    *m = new_m;
                    *v = new_v;
                }
            }
        }
        Ok(())
    }

    /// The optimizer state as named tensors (on the CPU): `adam.step` (i64, shape `[1]`) and the
    /// first and second moments of every parameter.
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let cpu = candle_core::Device::Cpu;
        let mut out = Vec::with_capacity(1 + 2 * self.params.len());
        out.push((
            STEP_KEY.to_string(),
            Tensor::from_vec(vec![self.step as i64], 1, &cpu)?,
        ));
        for p in &self.params {
            let (m, v) = match &p.moments {
                Moments::Host { m, v } => (
                    Tensor::from_slice(m, p.var.shape(), &cpu)?,
                    Tensor::from_slice(v, p.var.shape(), &cpu)?,
                ),
                Moments::Device { m, v } => (m.to_device(&cpu)?, v.to_device(&cpu)?),
            };
            out.push((m_key(&p.name), m));
            out.push((v_key(&p.name), v));
        }
        Ok(out)
    }

    /// Restores what [`Adam::state_tensors`] saved. Everything is checked (every entry present,
    /// shapes equal) before anything changes, so a bad file leaves the optimizer as it was.
    pub fn load_state(&mut self, map: &HashMap<String, Tensor>) -> Result<()> {
        let step = map
            .get(STEP_KEY)
            .ok_or_else(|| candle_core::Error::Msg(format!("adam state: no {STEP_KEY} entry")))?;
        if step.elem_count() != 1 {
            bail!(
                "adam state: {STEP_KEY} has shape {:?}, expected one value",
                step.dims()
            )
        }
        let step = step.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?[0];
        if step < 0 {
            bail!("adam state: negative step count {step}")
        }
        let mut loaded = Vec::with_capacity(self.params.len());
        for p in &self.params {
            let get = |key: String| -> Result<Tensor> {
                let t = map.get(&key).ok_or_else(|| {
                    candle_core::Error::Msg(format!("adam state: no {key} entry"))
                })?;
                if t.dims() != p.var.dims() {
                    bail!(
                        "adam state: {key} has shape {:?}, the parameter {:?}",
                        t.dims(),
                        p.var.dims()
                    )
                }
                t.to_dtype(p.var.dtype())
            };
            loaded.push((get(m_key(&p.name))?, get(v_key(&p.name))?));
        }
        for (p, (m, v)) in self.params.iter_mut().zip(loaded) {
            p.moments = match p.moments {
                Moments::Host { .. } => Moments::Host {
                    m: m.flatten_all()?.to_vec1::<f32>()?,
                    v: v.flatten_all()?.to_vec1::<f32>()?,
                },
                Moments::Device { .. } => Moments::Device {
                    m: m.to_device(p.var.device())?,
                    v: v.to_device(p.var.device())?,
                },
            };
        }
        self.step = step as u64;
        Ok(())
    }
}

#[derive(Clone, Copy)]
struct Coefficients {
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    step_size: f32,
    bc2_sqrt: f32,
    grad_scale: f32,
}

/// The in-place update of one parameter buffer (dst) from its gradient (src).
struct HostUpdate<'a> {
    coef: Coefficients,
    moments: Mutex<(&'a mut [f32], &'a mut [f32])>,
}

impl candle_core::InplaceOp2 for HostUpdate<'_> {
    fn name(&self) -> &'static str {
        "adam-update"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        src: &CpuStorage,
        src_l: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(theta), CpuStorage::F32(grad)) = (dst, src) else {
            bail!("adam-update: f32 storage expected")
        };
        let (Some((t0, t1)), Some((g0, g1))) =
            (dst_l.contiguous_offsets(), src_l.contiguous_offsets())
        else {
            bail!("adam-update: contiguous parameter and gradient expected")
        };
        let theta = &mut theta[t0..t1];
        let grad = &grad[g0..g1];
        let mut guard = self
            .moments
            .lock()
            .map_err(|_| candle_core::Error::Msg("adam-update: poisoned".into()))?;
        let (m, v) = &mut *guard;
        if grad.len() != theta.len() || m.len() != theta.len() || v.len() != theta.len() {
            bail!("adam-update: buffer sizes differ")
        }
        let c = self.coef;
        theta
            .par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .zip(grad.par_chunks(CHUNK))
            .for_each(|(((theta, m), v), grad)| update_chunk(c, theta, m, v, grad));
        Ok(())
    }
}

#[inline]
fn update_chunk(c: Coefficients, theta: &mut [f32], m: &mut [f32], v: &mut [f32], grad: &[f32]) {
    let one_minus_beta1 = 1.0 - c.beta1;
    let one_minus_beta2 = 1.0 - c.beta2;
    for (((t, m), v), &g) in theta
        .iter_mut()
        .zip(m.iter_mut())
        .zip(v.iter_mut())
        .zip(grad)
    {
        let g = g * c.grad_scale;
        let g = if c.weight_decay != 0.0 {
            g + c.weight_decay * *t
        } else {
            g
        };
        // PyTorch: exp_avg.lerp_(grad, 1 - beta1); exp_avg_sq.mul_(beta2).addcmul_(grad, grad, 1 - beta2)
        *m += one_minus_beta1 * (g - *m);
        *v = *v * c.beta2 + one_minus_beta2 * g * g;
        let denom = v.sqrt() / c.bc2_sqrt + c.eps;
        *t -= c.step_size * (*m / denom);
    }
}
