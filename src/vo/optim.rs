//! Optimisers with PyTorch's update rules (RMSprop as the authors used; Adam as the PyTorch peer
//! bench uses) and a state that is saved with each checkpoint, so a resumed run continues exactly.

use anyhow::{Context, Result};
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};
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
    pub steps: u64,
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
        Ok(Self {
            kind,
            params,
            m,
            v,
            steps: 0,
        })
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
        for i in 0..self.params.len() {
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
                    let (alpha, eps) = (0.99, 1e-8);
                    let v = ((&self.v[i] * alpha)? + (g.sqr()? * (1.0 - alpha))?)?;
                    let upd = (g / (v.sqrt()? + eps)?)?;
                    p.set(&(p.as_tensor() - (upd * lr)?)?)?;
                    self.v[i] = v;
                }
                OptimizerKind::Adam => {
                    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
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

    /// The update of parameter `i` in one pass over plain f32 slices: the tensor path's rule,
    /// f32 per element, with the bias corrections computed once per step in f64.
    fn fused_step_f32(&mut self, i: usize, g: &Tensor, lr: f64) -> Result<()> {
        let p = &self.params[i].1;
        let shape = p.shape().clone();
        let flat = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1::<f32>()?) };
        let (g, mut w) = (
            flat(&g.to_dtype(candle_core::DType::F32)?)?,
            flat(p.as_tensor())?,
        );
        let mut v = flat(&self.v[i])?;
        let dev = p.device().clone();
        match self.kind {
            OptimizerKind::RmsProp => {
                let (alpha, eps, lr) = (0.99f32, 1e-8f32, lr as f32);
                for ((w, v), g) in w.iter_mut().zip(&mut v).zip(&g) {
                    *v = alpha * *v + (1.0 - alpha) * g * g;
                    *w -= lr * (g / (v.sqrt() + eps));
                }
            }
            OptimizerKind::Adam => {
                let t = self.steps as i32;
                let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
                let c1 = (1.0 - 0.9f64.powi(t)) as f32;
                let c2 = (1.0 - 0.999f64.powi(t)) as f32;
                let lr = lr as f32;
                let mut m = flat(&self.m[i])?;
                for (((w, m), v), g) in w.iter_mut().zip(&mut m).zip(&mut v).zip(&g) {
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *w -= lr * ((*m / c1) / ((*v / c2).sqrt() + eps));
                }
                self.m[i] = Tensor::from_vec(m, shape.clone(), &dev)?;
            }
        }
        self.v[i] = Tensor::from_vec(v, shape.clone(), &dev)?;
        p.set(&Tensor::from_vec(w, shape, &dev)?)?;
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
}
