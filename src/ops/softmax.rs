//! The softmax-expectation head of CP-Net: e = sum_k softmax(l)_k v_k over the last dimension,
//! with its backward de/dl_k = p_k (v_k - e). (candle-nn's `softmax_last_dim` has no backward,
//! which silently cuts the graph; this op and its plain composition both have one.)

use super::eltwise::{input, is_f64, Real};
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// `logits` (B, N), `values` (1, N) or (N,): the expectation (B,). No gradient for the values.
pub fn softmax_expectation(logits: &Tensor, values: &Tensor) -> Result<Tensor> {
    if super::fast_ops() {
        softmax_expectation_fast(logits, values)
    } else {
        softmax_expectation_plain(logits, values)
    }
}

pub fn softmax_expectation_plain(logits: &Tensor, values: &Tensor) -> Result<Tensor> {
    let n = logits.dim(D::Minus1)?;
    candle_nn::ops::softmax(logits, D::Minus1)?
        .broadcast_mul(&values.reshape((1, n))?.detach())?
        .sum(D::Minus1)
}

pub fn softmax_expectation_fast(logits: &Tensor, values: &Tensor) -> Result<Tensor> {
    let ok = matches!(logits.dtype(), DType::F32 | DType::F64)
        && values.dtype() == logits.dtype()
        && logits.device().is_cpu()
        && logits.rank() == 2
        && values.elem_count() == logits.dim(1)?;
    if !ok {
        return softmax_expectation_plain(logits, values);
    }
    let n = logits.dim(1)?;
    logits
        .contiguous()?
        .apply_op2(&values.reshape(n)?.contiguous()?, SoftmaxExpectation)
}

struct SoftmaxExpectation;
/// (logits, values) -> softmax probabilities (B, N), for the backward.
struct Probs;

fn probs<T: Real>(l: &[T], n: usize) -> Vec<T> {
    let mut p = l.to_vec();
    p.par_chunks_mut(n).for_each(|row| {
        let m = row
            .iter()
            .map(|v| v.to_f64())
            .fold(f64::NEG_INFINITY, f64::max);
        let mut s = 0f64;
        for v in row.iter_mut() {
            let e = (v.to_f64() - m).exp();
            s += e;
            *v = T::from_f64(e);
        }
        for v in row.iter_mut() {
            *v = T::from_f64(v.to_f64() / s);
        }
    });
    p
}

fn expectation<T: Real>(l: &[T], v: &[T]) -> Vec<T> {
    let n = v.len();
    probs(l, n)
        .chunks(n)
        .map(|p| T::from_f64(p.iter().zip(v).map(|(p, v)| p.to_f64() * v.to_f64()).sum()))
        .collect()
}

fn run<T: Real>(
    name: &str,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> Result<CpuStorage> {
    Ok(T::storage(expectation::<T>(
        input(name, s1, l1)?,
        input(name, s2, l2)?,
    )))
}

impl CustomOp2 for SoftmaxExpectation {
    fn name(&self) -> &'static str {
        "fast-softmax-expectation"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, _) = l1.shape().dims2()?;
        let out = if is_f64(self.name(), s1)? {
            run::<f64>(self.name(), s1, l1, s2, l2)?
        } else {
            run::<f32>(self.name(), s1, l1, s2, l2)?
        };
        Ok((out, Shape::from(b)))
    }
    fn bwd(
        &self,
        logits: &Tensor,
        values: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let p = logits.apply_op2_no_bwd(values, &Probs)?;
        let n = values.elem_count();
        // p_k (v_k - e) g
        let centred = values.reshape((1, n))?.broadcast_sub(&res.unsqueeze(1)?)?;
        let dl = (p * centred)?.broadcast_mul(&g.unsqueeze(1)?)?;
        Ok((Some(dl), None))
    }
}

impl CustomOp2 for Probs {
    fn name(&self) -> &'static str {
        "fast-softmax-probs"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        _l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, n) = l1.shape().dims2()?;
        let out = if is_f64(self.name(), s1)? {
            f64::storage(probs::<f64>(input(self.name(), s1, l1)?, n))
        } else {
            f32::storage(probs::<f32>(input(self.name(), s1, l1)?, n))
        };
        Ok((out, Shape::from((b, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn grad(
        f: fn(&Tensor, &Tensor) -> Result<Tensor>,
        l: &Tensor,
        v: &Tensor,
        r: &Tensor,
    ) -> (Tensor, Tensor) {
        let lv = Var::from_tensor(l).unwrap();
        let e = f(lv.as_tensor(), v).unwrap();
        let g = (&e * r).unwrap().sum_all().unwrap().backward().unwrap();
        (
            e,
            g.get(lv.as_tensor())
                .expect("a gradient reaches the logits")
                .clone(),
        )
    }

    #[test]
    fn fast_matches_plain_and_finite_differences() {
        let dev = Device::Cpu;
        let (b, n) = (3, 7);
        let l = Tensor::from_vec(
            (0..b * n)
                .map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.7)
                .collect::<Vec<_>>(),
            (b, n),
            &dev,
        )
        .unwrap();
        let v = Tensor::from_vec(
            (0..n).map(|i| -0.3 + 0.1 * i as f64).collect::<Vec<_>>(),
            (1, n),
            &dev,
        )
        .unwrap();
        let r = Tensor::new(&[0.5f64, -1.2, 2.0], &dev).unwrap();
        let (ef, gf) = grad(softmax_expectation_fast, &l, &v, &r);
        let (ep, gp) = grad(softmax_expectation_plain, &l, &v, &r);
        let md = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!(md(&ef, &ep) < 1e-12 && md(&gf, &gp) < 1e-12);
        let lv = l.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let gv = gf.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let f = |x: Vec<f64>| {
            let t = Tensor::from_vec(x, (b, n), &dev).unwrap();
            (softmax_expectation_fast(&t, &v).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        for i in 0..lv.len() {
            let (mut a, mut c) = (lv.clone(), lv.clone());
            a[i] += 1e-6;
            c[i] -= 1e-6;
            let num = (f(a) - f(c)) / 2e-6;
            assert!((num - gv[i]).abs() < 1e-8, "{i}: {num} vs {}", gv[i]);
        }
    }
}
