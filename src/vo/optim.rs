//! Optimisers with PyTorch's update rules (RMSprop as the authors used; Adam as the PyTorch peer
//! bench uses) and a state that is saved with each checkpoint, so a resumed run continues exactly.

use anyhow::{Context, Result};
use candle_core::{CpuStorage, InplaceOp1, Layout, Tensor, Var};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OptimizerKind {
    /// torch.optim.RMSprop defaults: alpha 0.99, eps 1e-8, no momentum.
    #[serde(rename = "rmsprop")]
    RmsProp,
    /// torch.optim.Adam defaults: betas (0.9, 0.999), eps 1e-8.
    #[serde(rename = "adam")]
    Adam,
}

pub struct Optimizer {
    kind: OptimizerKind,
    /// (name, parameter), sorted by name so state files line up.
    params: Vec<(String, Var)>,
    /// First and second moment per parameter (RMSprop uses only the second).
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Per parameter, the factor on the step's learning rate (1 unless `scale_lr` set it).
    lr_scale: Vec<f64>,
    pub steps: u64,
    /// The denominator's epsilon (PyTorch's default 1e-8; habitat's DD-PPO sets Adam's to 1e-5).
    pub eps: f64,
}

impl Optimizer {
    pub fn new(kind: OptimizerKind, mut params: Vec<(String, Var)>) -> Result<Self> {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |p: &Var| p.as_tensor().zeros_like();
        let m = params
            .iter()
            .map(|(_, p)| zeros(p))
            .collect::<candle_core::Result<_>>()?;
        let v = params
            .iter()
            .map(|(_, p)| zeros(p))
            .collect::<candle_core::Result<_>>()?;
        let lr_scale = vec![1.0; params.len()];
        Ok(Self {
            kind,
            params,
            m,
            v,
            lr_scale,
            steps: 0,
            eps: 1e-8,
        })
    }

    /// Multiplies the learning rate of the parameters whose name `pick` accepts by `scale`
    /// (a parameter group, as in PyTorch). Not saved with the state: it comes from the config.
    pub fn scale_lr(&mut self, pick: impl Fn(&str) -> bool, scale: f64) {
        for ((name, _), s) in self.params.iter().zip(&mut self.lr_scale) {
            if pick(name) {
                *s *= scale;
            }
        }
    }

    /// The factor on the learning rate of the parameter `name` (None: not one of these).
    pub fn lr_scale(&self, name: &str) -> Option<f64> {
        let i = self.params.iter().position(|(n, _)| n == name)?;
        Some(self.lr_scale[i])
    }

    /// Scales the gradients of this optimiser's parameters so that their global L2 norm is at
    /// most `max_norm` (torch.nn.utils.clip_grad_norm_) and returns the norm before the clip.
    pub fn clip_grad_norm(
        &self,
        grads: &mut candle_core::backprop::GradStore,
        max_norm: f64,
    ) -> Result<f64> {
        let mut sq = 0f64;
        for (_, p) in &self.params {
            if let Some(g) = grads.get(p.as_tensor()) {
                if g.dtype() == candle_core::DType::F32 && g.is_contiguous() {
                    // Read in place (lent mutably only to be read): no squared copy.
                    with_f32_mut(g, |v| {
                        sq += v
                            .par_chunks(CHUNK)
                            .map(|c| c.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>())
                            .sum::<f64>();
                        Ok(())
                    })?;
                } else {
                    sq += g
                        .to_dtype(candle_core::DType::F64)?
                        .sqr()?
                        .sum_all()?
                        .to_scalar::<f64>()?;
                }
            }
        }
        let norm = sq.sqrt();
        let scale = max_norm / (norm + 1e-6);
        if scale < 1.0 {
            for (_, p) in &self.params {
                if let Some(g) = grads.remove(p.as_tensor()) {
                    grads.insert(p.as_tensor(), (g * scale)?);
                }
            }
        }
        Ok(norm)
    }

    /// Replaces every parameter's gradient by what `reduce` makes of them all, laid end to end
    /// in the parameters' (sorted) order, a missing gradient as zeros (data-parallel training:
    /// an all-reduce averaging the workers' gradients). Every worker runs the same graph, so
    /// the same parameters have gradients everywhere.
    pub fn reduce_grads(
        &self,
        grads: &mut candle_core::backprop::GradStore,
        reduce: impl FnOnce(&mut [f32]) -> Result<()>,
    ) -> Result<()> {
        let mut flat = Vec::new();
        let mut present = Vec::with_capacity(self.params.len());
        for (_, p) in &self.params {
            let n = p.as_tensor().elem_count();
            match grads.get(p.as_tensor()) {
                Some(g) => {
                    flat.extend(
                        g.flatten_all()?
                            .to_dtype(candle_core::DType::F32)?
                            .to_vec1::<f32>()?,
                    );
                    present.push(true);
                }
                None => {
                    flat.resize(flat.len() + n, 0.0);
                    present.push(false);
                }
            }
        }
        reduce(&mut flat)?;
        let mut at = 0;
        for ((_, p), &has) in self.params.iter().zip(&present) {
            let t = p.as_tensor();
            let n = t.elem_count();
            if has {
                let g = Tensor::from_slice(&flat[at..at + n], t.shape(), t.device())?
                    .to_dtype(t.dtype())?;
                grads.insert(t, g);
            }
            at += n;
        }
        Ok(())
    }

    /// Passes the parameters and the moments, end to end, through `sync` and takes back what it
    /// leaves (data-parallel training: a broadcast from the first worker, so that every worker
    /// starts from the same weights and optimiser state).
    pub fn sync_state(&mut self, sync: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<()> {
        let tensors: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.as_tensor().clone())
            .chain(self.m.iter().cloned())
            .chain(self.v.iter().cloned())
            .collect();
        let mut flat = Vec::new();
        for t in &tensors {
            flat.extend(
                t.flatten_all()?
                    .to_dtype(candle_core::DType::F32)?
                    .to_vec1::<f32>()?,
            );
        }
        sync(&mut flat)?;
        let mut at = 0;
        let k = self.params.len();
        for (i, t) in tensors.iter().enumerate() {
            let n = t.elem_count();
            let new = Tensor::from_slice(&flat[at..at + n], t.shape(), t.device())?
                .to_dtype(t.dtype())?;
            at += n;
            match i {
                i if i < k => self.params[i].1.set(&new)?,
                i if i < 2 * k => self.m[i - k] = new,
                i => self.v[i - 2 * k] = new,
            }
        }
        Ok(())
    }

    /// One update with learning rate `lr` from the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads, lr)
    }

    /// One update with learning rate `lr` from `grads` (parameters without a gradient keep
    /// their value and state). f32 parameters take one fused pass over their data; others go
    /// through the same rule as candle tensor ops.
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore, lr: f64) -> Result<()> {
        self.steps += 1;
        let t = self.steps as i32;
        let base = lr;
        for i in 0..self.params.len() {
            let lr = base * self.lr_scale[i];
            let p = self.params[i].1.clone();
            let Some(g) = grads.get(p.as_tensor()) else {
                continue;
            };
            if p.dtype() == candle_core::DType::F32 {
                self.fused_step_f32(i, g, lr)?;
                continue;
            }
            match self.kind {
                OptimizerKind::RmsProp => {
                    let (alpha, eps) = (0.99, self.eps);
                    let v = ((&self.v[i] * alpha)? + (g.sqr()? * (1.0 - alpha))?)?;
                    let upd = (g / (v.sqrt()? + eps)?)?;
                    p.set(&(p.as_tensor() - (upd * lr)?)?)?;
                    self.v[i] = v;
                }
                OptimizerKind::Adam => {
                    let (b1, b2, eps) = (0.9f64, 0.999f64, self.eps);
                    let m = ((&self.m[i] * b1)? + (g * (1.0 - b1))?)?;
                    let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
                    let mh = (&m / (1.0 - b1.powi(t)))?;
                    let vh = (&v / (1.0 - b2.powi(t)))?;
                    let upd = (mh / (vh.sqrt()? + eps)?)?;
                    p.set(&(p.as_tensor() - (upd * lr)?)?)?;
                    self.m[i] = m;
                    self.v[i] = v;
                }
            }
        }
        Ok(())
    }

    /// The update of parameter `i` in place on plain f32 slices: the tensor path's rule, f32 per
    /// element, with the bias corrections computed once per step in f64. One pass over chunks
    /// spread on the rayon pool updates the moments and the parameter together, in their own
    /// storage, nothing allocated or copied. (Three passes, one per moment and one for the
    /// parameter, read the gradient twice and the moments twice: 10 streams of the parameter's
    /// size instead of 7.)
    fn fused_step_f32(&mut self, i: usize, g: &Tensor, lr: f64) -> Result<()> {
        let g = g.to_dtype(candle_core::DType::F32)?.contiguous()?;
        let (lr, b1, b2, eps) = (lr as f32, 0.9f32, 0.999f32, self.eps as f32);
        let t = self.steps as i32;
        let (c1, c2) = (
            (1.0 - 0.9f64.powi(t)) as f32,
            (1.0 - 0.999f64.powi(t)) as f32,
        );
        let kind = self.kind;
        let (p, m, v) = (self.params[i].1.as_tensor(), &self.m[i], &self.v[i]);
        // The gradient is this step's own tensor: lent mutably only to be read.
        with_f32_mut(&g, |g| {
            with_f32_mut(p, |w| {
                with_f32_mut(v, |v| {
                    same_len(&[g.len(), w.len(), v.len()], "optimiser step")?;
                    match kind {
                        OptimizerKind::RmsProp => {
                            let b = 0.99f32;
                            w.par_chunks_mut(CHUNK)
                                .zip(v.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)))
                                .for_each(|(w, (v, g))| {
                                    for ((w, v), &g) in w.iter_mut().zip(v).zip(g) {
                                        *v = b * *v + (1.0 - b) * (g * g);
                                        *w -= lr * (g / (v.sqrt() + eps));
                                    }
                                });
                            Ok(())
                        }
                        OptimizerKind::Adam => with_f32_mut(m, |m| {
                            same_len(&[g.len(), m.len()], "optimiser step")?;
                            w.par_chunks_mut(CHUNK)
                                .zip(m.par_chunks_mut(CHUNK))
                                .zip(v.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)))
                                .for_each(|((w, m), (v, g))| {
                                    for (((w, m), v), &g) in w.iter_mut().zip(m).zip(v).zip(g) {
                                        *m = b1 * *m + (1.0 - b1) * g;
                                        *v = b2 * *v + (1.0 - b2) * (g * g);
                                        *w -= lr * ((*m / c1) / ((*v / c2).sqrt() + eps));
                                    }
                                });
                            Ok(())
                        }),
                    }
                })
            })
        })?;
        Ok(())
    }

    /// Saves the moments (safetensors) to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            map.insert(format!("{name}.m"), self.m[i].clone());
            map.insert(format!("{name}.v"), self.v[i].clone());
        }
        map.insert(
            "__steps".into(),
            Tensor::new(&[self.steps as u32], &candle_core::Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)
            .with_context(|| format!("writing optimiser state {}", path.display()))
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("reading optimiser state {}", path.display()))?;
        for (i, (name, p)) in self.params.iter().enumerate() {
            for (suffix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = map
                    .get(&format!("{name}.{suffix}"))
                    .with_context(|| format!("{}: no state for {name}", path.display()))?;
                anyhow::ensure!(
                    t.dims() == p.dims(),
                    "{}: state of {name} has shape {:?}, the parameter {:?}",
                    path.display(),
                    t.dims(),
                    p.dims()
                );
                *slot = t.to_dtype(p.dtype())?;
            }
        }
        let s = map
            .get("__steps")
            .with_context(|| format!("{}: no step count", path.display()))?;
        // u32 since this version; older state files stored an f32.
        self.steps = s.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>()?[0] as u64;
        Ok(())
    }
}

/// Entries per task of the passes: large enough that the pool's overhead is small, small
/// enough that the 2 MB-per-core caches hold a chunk of every operand.
const CHUNK: usize = 1 << 14;

/// The f32 slice of a contiguous storage, or an error naming the caller.
fn f32_slice_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a mut [f32]> {
    let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
        candle_core::bail!("{what}: wants contiguous f32 storage")
    };
    Ok(&mut v[a..b])
}

fn same_len(lens: &[usize], what: &str) -> candle_core::Result<()> {
    if lens.iter().any(|&n| n != lens[0]) {
        candle_core::bail!("{what}: operands of lengths {lens:?}")
    }
    Ok(())
}

/// An in-place op that lends its tensor's f32 data to a closure, once: the way to hold several
/// tensors' storage mutably at the same time (each nested call locks one more), for the fused
/// update.
struct Lend<F>(RefCell<Option<F>>);

impl<F: FnOnce(&mut [f32]) -> candle_core::Result<()>> InplaceOp1 for Lend<F> {
    fn name(&self) -> &'static str {
        "optimiser-lend"
    }
    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let Some(f) = self.0.borrow_mut().take() else {
            candle_core::bail!("optimiser-lend: called twice")
        };
        f(f32_slice_mut(s, l, "optimiser-lend")?)
    }
}

/// Runs `f` on the f32 data of `t` (contiguous, on the CPU), which it may change in place.
fn with_f32_mut(
    t: &Tensor,
    f: impl FnOnce(&mut [f32]) -> candle_core::Result<()>,
) -> candle_core::Result<()> {
    t.inplace_op1(&Lend(RefCell::new(Some(f))))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Both rules minimise a quadratic, and a saved-and-loaded optimiser continues identically.
    #[test]
    fn minimises_and_resumes_exactly() {
        for kind in [OptimizerKind::RmsProp, OptimizerKind::Adam] {
            let dev = Device::Cpu;
            let make = || Var::from_tensor(&Tensor::new(&[3.0f32, -2.0], &dev).unwrap()).unwrap();
            let run = |opt: &mut Optimizer, x: &Var, n: usize| {
                for _ in 0..n {
                    let l = x.as_tensor().sqr().unwrap().sum_all().unwrap();
                    opt.backward_step(&l, 0.05).unwrap();
                }
            };
            let x = make();
            let mut o = Optimizer::new(kind, vec![("x".into(), x.clone())]).unwrap();
            run(&mut o, &x, 200);
            let v = x.as_tensor().to_vec1::<f32>().unwrap();
            assert!(v.iter().all(|a| a.abs() < 0.2), "{kind:?}: {v:?}");
            // Resume: 10 steps, save, load into a fresh optimiser, 10 more == 20 straight.
            let (a, b) = (make(), make());
            let mut oa = Optimizer::new(kind, vec![("x".into(), a.clone())]).unwrap();
            run(&mut oa, &a, 20);
            let mut ob = Optimizer::new(kind, vec![("x".into(), b.clone())]).unwrap();
            run(&mut ob, &b, 10);
            let dir = tempfile::tempdir().unwrap();
            ob.save(&dir.path().join("o.safetensors")).unwrap();
            let mut oc = Optimizer::new(kind, vec![("x".into(), b.clone())]).unwrap();
            oc.load(&dir.path().join("o.safetensors")).unwrap();
            run(&mut oc, &b, 10);
            assert_eq!(
                a.as_tensor().to_vec1::<f32>().unwrap(),
                b.as_tensor().to_vec1::<f32>().unwrap()
            );
        }
    }

    /// The fused f32 update follows the same rule as the tensor path (run here in f64).
    #[test]
    fn fused_f32_step_matches_the_tensor_rule() {
        let dev = Device::Cpu;
        for kind in [OptimizerKind::RmsProp, OptimizerKind::Adam] {
            let init: Vec<f64> = (0..37)
                .map(|i| ((i * 7919) % 23) as f64 / 5.0 - 2.0)
                .collect();
            let run = |dtype: candle_core::DType| -> Vec<f64> {
                let x = Var::from_tensor(
                    &Tensor::new(init.as_slice(), &dev)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap(),
                )
                .unwrap();
                let mut o = Optimizer::new(kind, vec![("x".into(), x.clone())]).unwrap();
                for _ in 0..30 {
                    // A loss with a different curvature per entry.
                    let w = Tensor::arange(1.0, 38.0, &dev)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap();
                    let l = (x.as_tensor().sqr().unwrap() * w)
                        .unwrap()
                        .sum_all()
                        .unwrap();
                    o.backward_step(&l, 0.01).unwrap();
                }
                x.as_tensor()
                    .to_dtype(candle_core::DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
            };
            let (a, b) = (run(candle_core::DType::F32), run(candle_core::DType::F64));
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "{kind:?}: {x} vs {y}"
                );
            }
            assert!(
                a.iter().zip(&init).any(|(x, y)| (x - y).abs() > 0.1),
                "{kind:?} moved"
            );
        }
    }

    /// A scaled parameter group moves by the scale times what it moves unscaled (RMSprop's
    /// first step is the same size whatever the gradient, so the ratio is exact), and the other
    /// parameters are untouched by the scale.
    #[test]
    fn scaled_group_takes_scaled_steps() {
        let dev = Device::Cpu;
        for kind in [OptimizerKind::RmsProp, OptimizerKind::Adam] {
            let step = |scale: f64| -> (f32, f32) {
                let a = Var::from_tensor(&Tensor::new(&[1.0f32], &dev).unwrap()).unwrap();
                let b = Var::from_tensor(&Tensor::new(&[1.0f32], &dev).unwrap()).unwrap();
                let mut o = Optimizer::new(
                    kind,
                    vec![("head_x".into(), a.clone()), ("trunk".into(), b.clone())],
                )
                .unwrap();
                o.scale_lr(|n| n.starts_with("head_"), scale);
                let l = (a.as_tensor().sqr().unwrap() + b.as_tensor().sqr().unwrap())
                    .unwrap()
                    .sum_all()
                    .unwrap();
                o.backward_step(&l, 0.01).unwrap();
                let v = |x: &Var| 1.0 - x.as_tensor().to_vec1::<f32>().unwrap()[0];
                (v(&a), v(&b))
            };
            let (full_a, full_b) = step(1.0);
            let (tenth_a, tenth_b) = step(0.1);
            assert!(full_a > 0.0);
            assert!(
                (tenth_a / full_a - 0.1).abs() < 1e-3,
                "{kind:?}: {tenth_a} vs {full_a}"
            );
            assert_eq!(tenth_b, full_b, "{kind:?}");
        }
    }
}
