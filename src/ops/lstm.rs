//! The LSTM cell (stage II's action integration model) with its pointwise part as one fused op.
//! The gate pre-activations come from two ordinary matmuls (candle's gemm); then, per row,
//! with the gates in torch's order [i, f, g, o]:
//!   c = sigmoid(f) * c_prev + sigmoid(i) * tanh(g),   h = sigmoid(o) * tanh(c).
//! The fused op returns one (B, 2H) tensor [h | c]. The plain candle composition it replaces is
//! about fifteen elementwise ops forward and twice that backward, each one pass over (B, H).

use super::eltwise::{dispatch, fast_ok, min_blocks, Kernel, Real};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Checks (gates (B, 4H), c_prev (B, H)) and returns H.
fn hidden(gates: &Tensor, c_prev: &Tensor) -> Result<usize> {
    let (b, h) = c_prev.dims2()?;
    if gates.dims() != [b, 4 * h] {
        bail!(
            "lstm cell: gates {:?} do not match (B, 4H) for the cell state {:?}",
            gates.dims(),
            c_prev.dims()
        );
    }
    Ok(h)
}

fn sigmoid_plain(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}

/// The plain candle composition: (h, c) from the gate pre-activations and the previous cell.
pub fn lstm_pointwise_plain(gates: &Tensor, c_prev: &Tensor) -> Result<(Tensor, Tensor)> {
    let h = hidden(gates, c_prev)?;
    let part = |k: usize| gates.narrow(1, k * h, h);
    let i = sigmoid_plain(&part(0)?)?;
    let f = sigmoid_plain(&part(1)?)?;
    let g = part(2)?.tanh()?;
    let o = sigmoid_plain(&part(3)?)?;
    let c = ((f * c_prev)? + (i * g)?)?;
    let hn = (o * c.tanh()?)?;
    Ok((hn, c))
}

/// The fused op regardless of the switch; plain candle where it does not apply.
pub fn lstm_pointwise_fast(gates: &Tensor, c_prev: &Tensor) -> Result<(Tensor, Tensor)> {
    let h = hidden(gates, c_prev)?;
    if !fast_ok(&[gates, c_prev]) {
        return lstm_pointwise_plain(gates, c_prev);
    }
    let out = gates
        .contiguous()?
        .apply_op2(&c_prev.contiguous()?, Pointwise(h))?;
    Ok((out.narrow(1, 0, h)?, out.narrow(1, h, h)?))
}

/// (gates, c_prev) -> [h | c]; backward through `PointwiseGrad`.
struct Pointwise(usize);
/// (gates, c_prev, d[h | c]) -> [d gates | d c_prev] (B, 5H); no backward.
struct PointwiseGrad(usize);

#[inline(always)]
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The four gate activations of unit `j` of one row of gates.
#[inline(always)]
fn gates_at<T: Real>(g: &[T], h: usize, j: usize) -> [f64; 4] {
    [
        sigmoid(g[j].to_f64()),
        sigmoid(g[h + j].to_f64()),
        g[2 * h + j].to_f64().tanh(),
        sigmoid(g[3 * h + j].to_f64()),
    ]
}

impl Kernel<2> for Pointwise {
    fn run<T: Real>(&self, [g, c]: [&[T]; 2]) -> Vec<T> {
        let h = self.0;
        let mut out = vec![T::ZERO; 2 * c.len()];
        out.par_chunks_mut(2 * h)
            .zip(g.par_chunks(4 * h))
            .zip(c.par_chunks(h))
            .with_min_len(min_blocks(6 * h))
            .for_each(|((o, g), c)| {
                for j in 0..h {
                    let [i, f, gg, og] = gates_at(g, h, j);
                    let cn = f * c[j].to_f64() + i * gg;
                    o[j] = T::from_f64(og * cn.tanh());
                    o[h + j] = T::from_f64(cn);
                }
            });
        out
    }
}

impl Kernel<3> for PointwiseGrad {
    fn run<T: Real>(&self, [g, c, d]: [&[T]; 3]) -> Vec<T> {
        let h = self.0;
        let mut out = vec![T::ZERO; 5 * c.len()];
        out.par_chunks_mut(5 * h)
            .zip(g.par_chunks(4 * h))
            .zip(c.par_chunks(h))
            .zip(d.par_chunks(2 * h))
            .with_min_len(min_blocks(11 * h))
            .for_each(|(((o, g), c), d)| {
                for j in 0..h {
                    let [i, f, gg, og] = gates_at(g, h, j);
                    let cp = c[j].to_f64();
                    let tc = (f * cp + i * gg).tanh();
                    let (dh, dc_out) = (d[j].to_f64(), d[h + j].to_f64());
                    let dc = dc_out + dh * og * (1.0 - tc * tc);
                    o[j] = T::from_f64(dc * gg * i * (1.0 - i));
                    o[h + j] = T::from_f64(dc * cp * f * (1.0 - f));
                    o[2 * h + j] = T::from_f64(dc * i * (1.0 - gg * gg));
                    o[3 * h + j] = T::from_f64(dh * tc * og * (1.0 - og));
                    o[4 * h + j] = T::from_f64(dc * f);
                }
            });
        out
    }
}

impl CustomOp2 for Pointwise {
    fn name(&self) -> &'static str {
        "fast-lstm-cell"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let rows = l2.shape().dims()[0];
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], self)?;
        Ok((out, Shape::from((rows, 2 * self.0))))
    }
    fn bwd(
        &self,
        gates: &Tensor,
        c_prev: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let h = self.0;
        let d = gates.apply_op3_no_bwd(c_prev, &grad.contiguous()?, &PointwiseGrad(h))?;
        Ok((Some(d.narrow(1, 0, 4 * h)?), Some(d.narrow(1, 4 * h, h)?)))
    }
}

impl CustomOp3 for PointwiseGrad {
    fn name(&self) -> &'static str {
        "fast-lstm-cell-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let rows = l2.shape().dims()[0];
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, Shape::from((rows, 5 * self.0))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{det, rel_err};
    use candle_core::{DType, Var};

    type Pw = fn(&Tensor, &Tensor) -> Result<(Tensor, Tensor)>;

    /// h, c and the gradients of sum(h * r1 + c * r2) with respect to gates and c_prev.
    fn run(f: Pw, b: usize, h: usize, dtype: DType) -> Result<[Tensor; 4]> {
        // Pre-activations in [-3, 3): the gates reach well into their saturation.
        let gates = Var::from_tensor(&(det(&[b, 4 * h], 31, dtype)? * 3.0)?)?;
        let c = Var::from_tensor(&det(&[b, h], 32, dtype)?)?;
        let (hn, cn) = f(gates.as_tensor(), c.as_tensor())?;
        let (r1, r2) = (det(&[b, h], 33, dtype)?, det(&[b, h], 34, dtype)?);
        let loss = ((&hn * &r1)?.sum_all()? + (&cn * &r2)?.sum_all()?)?;
        let g = loss.backward()?;
        Ok([
            hn,
            cn,
            g.get(gates.as_tensor()).unwrap().clone(),
            g.get(c.as_tensor()).unwrap().clone(),
        ])
    }

    /// Odd shapes: batch 1, hidden sizes not a multiple of 8, and one large enough to split.
    #[test]
    fn fused_cell_matches_plain_candle() {
        for (b, h) in [(1, 5), (3, 13), (7, 300)] {
            for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
                let fast = run(lstm_pointwise_fast, b, h, dtype).unwrap();
                let plain = run(lstm_pointwise_plain, b, h, dtype).unwrap();
                for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
                    let e = rel_err(a, p).unwrap();
                    assert!(e < tol, "b {b} h {h} {dtype:?} output {k}: rel err {e}");
                }
            }
        }
    }

    /// The fused backward against central differences of the fused forward (f64).
    #[test]
    fn fused_cell_gradient_matches_finite_differences() {
        let (b, h) = (2, 3);
        let [_, _, dg, dc] = run(lstm_pointwise_fast, b, h, DType::F64).unwrap();
        let gates = (det(&[b, 4 * h], 31, DType::F64).unwrap() * 3.0).unwrap();
        let c = det(&[b, h], 32, DType::F64).unwrap();
        let (r1, r2) = (
            det(&[b, h], 33, DType::F64).unwrap(),
            det(&[b, h], 34, DType::F64).unwrap(),
        );
        let loss = |g: &Tensor, c: &Tensor| -> f64 {
            let (hn, cn) = lstm_pointwise_fast(g, c).unwrap();
            let l = ((&hn * &r1).unwrap().sum_all().unwrap()
                + (&cn * &r2).unwrap().sum_all().unwrap())
            .unwrap();
            l.to_scalar::<f64>().unwrap()
        };
        let eps = 1e-6;
        let bump = |t: &Tensor, k: usize, by: f64| -> Tensor {
            let mut v = t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            v[k] += by;
            Tensor::from_vec(v, t.dims(), t.device()).unwrap()
        };
        let dg = dg.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (k, want) in dg.iter().enumerate() {
            let fd =
                (loss(&bump(&gates, k, eps), &c) - loss(&bump(&gates, k, -eps), &c)) / (2.0 * eps);
            assert!((fd - want).abs() < 1e-7, "d gates[{k}]: fd {fd}, op {want}");
        }
        let dc = dc.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (k, want) in dc.iter().enumerate() {
            let fd =
                (loss(&gates, &bump(&c, k, eps)) - loss(&gates, &bump(&c, k, -eps))) / (2.0 * eps);
            assert!(
                (fd - want).abs() < 1e-7,
                "d c_prev[{k}]: fd {fd}, op {want}"
            );
        }
    }

    #[test]
    fn mismatched_shapes_are_rejected() {
        let g = det(&[2, 12], 1, DType::F32).unwrap();
        let c = det(&[2, 4], 2, DType::F32).unwrap();
        let e = lstm_pointwise_fast(&g, &c).unwrap_err();
        assert!(format!("{e}").contains("(B, 4H)"), "{e}");
    }

    /// The whole cell against torch's LSTMCell equations written out by hand in f64.
    #[test]
    fn cell_follows_torch_lstm_cell() {
        let (b, i_dim, h) = (2, 3, 4);
        let x = det(&[b, i_dim], 41, DType::F64).unwrap();
        let h0 = det(&[b, h], 42, DType::F64).unwrap();
        let c0 = det(&[b, h], 43, DType::F64).unwrap();
        let w_ih = det(&[4 * h, i_dim], 44, DType::F64).unwrap();
        let w_hh = det(&[4 * h, h], 45, DType::F64).unwrap();
        let bias = det(&[4 * h], 46, DType::F64).unwrap();
        let (hn, cn) = crate::ops::lstm_cell(&x, (&h0, &c0), &w_ih, &w_hh, &bias).unwrap();
        let v = |t: &Tensor| t.to_vec2::<f64>().unwrap();
        let (xv, hv, cv, wi, wh) = (v(&x), v(&h0), v(&c0), v(&w_ih), v(&w_hh));
        let bv = bias.to_vec1::<f64>().unwrap();
        let (hn, cn) = (v(&hn), v(&cn));
        for r in 0..b {
            let pre = |k: usize| -> f64 {
                bv[k]
                    + (0..i_dim).map(|q| wi[k][q] * xv[r][q]).sum::<f64>()
                    + (0..h).map(|q| wh[k][q] * hv[r][q]).sum::<f64>()
            };
            for j in 0..h {
                let ig = sigmoid(pre(j));
                let fg = sigmoid(pre(h + j));
                let gg = pre(2 * h + j).tanh();
                let og = sigmoid(pre(3 * h + j));
                let c = fg * cv[r][j] + ig * gg;
                assert!((cn[r][j] - c).abs() < 1e-12);
                assert!((hn[r][j] - og * c.tanh()).abs() < 1e-12);
            }
        }
    }
}
