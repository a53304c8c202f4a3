//! The LSTM cell (stage II's action integration model) with its pointwise part as one fused op.
//! The gate pre-activations come from two ordinary matmuls (candle's gemm); then, per row,
//! with the gates in torch's order [i, f, g, o]:
//!   c = sigmoid(f) * c_prev + sigmoid(i) * tanh(g),   h = sigmoid(o) * tanh(c).
//! The fused op returns one (B, 2H) tensor [h | c]. The plain candle composition it replaces is
//! about fifteen elementwise ops forward and twice that backward, each one pass over (B, H).

use super::eltwise::{dispatch, fast_ok, min_blocks, Kernel, Real};
use super::im2col::{matmul, threads};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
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

/// One unit's step from its gate pre-activations [i, f, g, o] and previous cell:
/// (the activations, the new cell c, tanh(c)). Shared by the cell op and the sequence op.
#[inline(always)]
fn unit_forward<T: Real>(pre: [T; 4], c_prev: T) -> ([T; 4], T, T) {
    let act = [
        pre[0].sigmoid(),
        pre[1].sigmoid(),
        pre[2].tanh(),
        pre[3].sigmoid(),
    ];
    let c = act[1] * c_prev + act[0] * act[2];
    (act, c, c.tanh())
}

/// One unit's backward: from the activations [i, f, g, o], the previous cell, tanh(c) and the
/// gradients of h and of c, the gradients of the four pre-activations and of the previous cell.
#[inline(always)]
fn unit_backward<T: Real>(act: [T; 4], c_prev: T, tc: T, dh: T, dc_out: T) -> ([T; 4], T) {
    let [i, f, g, o] = act;
    let dc = dc_out + dh * o * (T::ONE - tc * tc);
    (
        [
            dc * g * i * (T::ONE - i),
            dc * c_prev * f * (T::ONE - f),
            dc * i * (T::ONE - g * g),
            dh * tc * o * (T::ONE - o),
        ],
        dc * f,
    )
}

/// The four pre-activations of unit `j` of one row of gates (B, 4H).
#[inline(always)]
fn pre_at<T: Real>(g: &[T], h: usize, j: usize) -> [T; 4] {
    [g[j], g[h + j], g[2 * h + j], g[3 * h + j]]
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
                    let ([.., og], cn, tc) = unit_forward(pre_at(g, h, j), c[j]);
                    o[j] = og * tc;
                    o[h + j] = cn;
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
                    // The cell op keeps nothing for its backward: recompute the activations.
                    let (act, _, tc) = unit_forward(pre_at(g, h, j), c[j]);
                    let (dpre, dc_prev) = unit_backward(act, c[j], tc, d[j], d[h + j]);
                    for (q, v) in dpre.into_iter().enumerate() {
                        o[q * h + j] = v;
                    }
                    o[4 * h + j] = dc_prev;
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

/// Checks (xproj (T, B, 4H), w_hh (4H, H), h0 and c0 (B, H)) and returns (T, B, H).
fn seq_dims(
    xproj: &Tensor,
    w_hh: &Tensor,
    h0: &Tensor,
    c0: &Tensor,
) -> Result<(usize, usize, usize)> {
    let (t, b, g) = xproj.dims3()?;
    let (gw, h) = w_hh.dims2()?;
    if g != 4 * h || gw != g || h0.dims() != [b, h] || c0.dims() != [b, h] || t == 0 {
        bail!(
            "lstm sequence: shapes xproj {:?}, w_hh {:?}, h0 {:?}, c0 {:?} do not match (T >= 1, B, 4H), (4H, H), (B, H), (B, H)",
            xproj.dims(),
            w_hh.dims(),
            h0.dims(),
            c0.dims()
        );
    }
    Ok((t, b, h))
}

/// The plain candle composition: one `lstm_pointwise_plain` per step. Returns (hs, cs), each
/// (T, B, H): the hidden and cell state after every step.
pub fn lstm_sequence_plain(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (t, _, _) = seq_dims(xproj, w_hh, h0, c0)?;
    let (mut h, mut c) = (h0.clone(), c0.clone());
    let (mut hs, mut cs) = (Vec::with_capacity(t), Vec::with_capacity(t));
    for k in 0..t {
        let gates = (xproj.get(k)? + h.matmul(&w_hh.t()?)?)?;
        (h, c) = lstm_pointwise_plain(&gates, &c)?;
        hs.push(h.clone());
        cs.push(c.clone());
    }
    Ok((Tensor::stack(&hs, 0)?, Tensor::stack(&cs, 0)?))
}

/// The whole recurrence as one op (forward over all steps, then backpropagation through time in
/// one backward): per step one (B x H) x (H x 4H) product and the fused pointwise part; the
/// weight gradient is ONE product over all T x B rows instead of T small ones summed.
pub fn lstm_sequence_fast(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (_, _, h) = seq_dims(xproj, w_hh, h0, c0)?;
    if !fast_ok(&[xproj, w_hh, h0, c0]) {
        return lstm_sequence_plain(xproj, (h0, c0), w_hh);
    }
    let state0 = Tensor::cat(&[h0, c0], 1)?;
    let out = xproj
        .contiguous()?
        .apply_op3(&w_hh.contiguous()?, &state0, Sequence)?;
    Ok((out.narrow(2, 0, h)?, out.narrow(2, h, h)?))
}

/// Values per step and row in the sequence op's output: [h | c | i f g o | tanh(c)], each H.
const SEQ_ROW: usize = 7;

/// (xproj (T, B, 4H), w_hh (4H, H), [h0 | c0] (B, 2H)) -> (T, B, 7H): per step and row
/// [h | c | the four gates' activations | tanh(c)], the last five kept for the backward.
struct Sequence;
/// (the forward's output, its gradient, w_hh) -> flat [d xproj | d w_hh | d [h0 | c0]]; the
/// initial state rides along. No backward of its own.
struct SequenceGrad {
    state0: Vec<f64>,
    dims: (usize, usize, usize),
}

/// The forward kernel for `dispatch`: (T, B, H).
struct SequenceFwd((usize, usize, usize));

impl Kernel<3> for SequenceFwd {
    fn run<T: Real>(&self, [xp, w, s0]: [&[T]; 3]) -> Vec<T> {
        let (t, b, h) = self.0;
        let (row, step) = (SEQ_ROW * h, b * SEQ_ROW * h);
        let mut out = vec![T::ZERO; t * step];
        for k in 0..t {
            let (done, rest) = out.split_at_mut(k * step);
            let cur = &mut rest[..step];
            // The pre-activations: xproj, plus h_prev W_hh^T.
            for r in 0..b {
                cur[r * row + 2 * h..][..4 * h]
                    .copy_from_slice(&xp[(k * b + r) * 4 * h..][..4 * h]);
            }
            let (prev, prev_rs): (&[T], usize) = if k == 0 {
                (s0, 2 * h)
            } else {
                (&done[(k - 1) * step..], row)
            };
            // One thread: splitting a B-row product (B ~ 16) over the cores cost more than it
            // saved (interleaved, 102-110 ms per 64-step unroll with 2 threads, 95-102 with one).
            matmul(
                (b, 4 * h, h),
                &mut cur[2 * h..],
                (row, 1),
                true,
                prev,
                (prev_rs, 1),
                w,
                (1, h),
                Parallelism::None,
            );
            // Activations in place of the pre-activations, then c, h and tanh(c): the backward
            // needs no transcendental function.
            cur.par_chunks_mut(row)
                .enumerate()
                .with_min_len(min_blocks(row))
                .for_each(|(r, o)| {
                    let (hc, rest) = o.split_at_mut(2 * h);
                    let (gates, tc) = rest.split_at_mut(4 * h);
                    for j in 0..h {
                        let (act, c, t_c) =
                            unit_forward(pre_at(gates, h, j), prev[r * prev_rs + h + j]);
                        for (q, v) in act.into_iter().enumerate() {
                            gates[q * h + j] = v;
                        }
                        tc[j] = t_c;
                        hc[j] = act[3] * t_c;
                        hc[h + j] = c;
                    }
                });
        }
        out
    }
}

impl Kernel<3> for SequenceGrad {
    fn run<T: Real>(&self, [res, gr, w]: [&[T]; 3]) -> Vec<T> {
        let (t, b, h) = self.dims;
        let (row, step) = (SEQ_ROW * h, b * SEQ_ROW * h);
        let s0: Vec<T> = self.state0.iter().map(|&v| T::from_f64(v)).collect();
        let n_x = t * b * 4 * h;
        let mut out = vec![T::ZERO; n_x + 4 * h * h + b * 2 * h];
        let (dx, rest) = out.split_at_mut(n_x);
        let (dw, ds0) = rest.split_at_mut(4 * h * h);
        let mut dh_next = vec![T::ZERO; b * h];
        let mut dc_next = vec![T::ZERO; b * h];
        for k in (0..t).rev() {
            let cur = &res[k * step..][..step];
            let g = &gr[k * step..][..step];
            let dg = &mut dx[k * b * 4 * h..][..b * 4 * h];
            dg.par_chunks_mut(4 * h)
                .zip(dc_next.par_chunks_mut(h))
                .zip(dh_next.par_chunks(h))
                .enumerate()
                .with_min_len(min_blocks(row))
                .for_each(|(r, ((dgr, dcn), dhn))| {
                    let o = &cur[r * row..][..row];
                    let gv = &g[r * row..][..row];
                    let c_prev = if k == 0 {
                        &s0[r * 2 * h + h..][..h]
                    } else {
                        &res[(k - 1) * step + r * row + h..][..h]
                    };
                    for j in 0..h {
                        let act = pre_at(&o[2 * h..], h, j);
                        let (dh, dc_out) = (gv[j] + dhn[j], gv[h + j] + dcn[j]);
                        let (dpre, dc_prev) =
                            unit_backward(act, c_prev[j], o[6 * h + j], dh, dc_out);
                        for (q, v) in dpre.into_iter().enumerate() {
                            dgr[q * h + j] = v;
                        }
                        dcn[j] = dc_prev;
                    }
                });
            // d h_prev = d gates W_hh (one thread, as the forward's product).
            matmul(
                (b, h, 4 * h),
                &mut dh_next[..],
                (h, 1),
                false,
                dg,
                (4 * h, 1),
                w,
                (h, 1),
                Parallelism::None,
            );
        }
        // d W_hh = sum over steps and rows of d gates^T h_prev: the steps after the first read
        // h_prev from the forward's output, the first from the initial state.
        if t > 1 {
            matmul(
                (4 * h, h, (t - 1) * b),
                dw,
                (h, 1),
                false,
                &dx[b * 4 * h..],
                (1, 4 * h),
                res,
                (row, 1),
                Parallelism::Rayon(threads()),
            );
        }
        matmul(
            (4 * h, h, b),
            dw,
            (h, 1),
            t > 1,
            &dx[..b * 4 * h],
            (1, 4 * h),
            &s0,
            (2 * h, 1),
            Parallelism::Rayon(threads()),
        );
        for r in 0..b {
            ds0[r * 2 * h..][..h].copy_from_slice(&dh_next[r * h..][..h]);
            ds0[r * 2 * h + h..][..h].copy_from_slice(&dc_next[r * h..][..h]);
        }
        out
    }
}

impl CustomOp3 for Sequence {
    fn name(&self) -> &'static str {
        "fast-lstm-sequence"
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
        let (t, b, _) = l1.shape().dims3()?;
        let (_, h) = l2.shape().dims2()?;
        let k = SequenceFwd((t, b, h));
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], &k)?;
        Ok((out, Shape::from((t, b, SEQ_ROW * h))))
    }
    fn bwd(
        &self,
        _xproj: &Tensor,
        w_hh: &Tensor,
        state0: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (t, b, _) = res.dims3()?;
        let h = w_hh.dim(1)?;
        let op = SequenceGrad {
            state0: state0
                .to_dtype(candle_core::DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?,
            dims: (t, b, h),
        };
        let packed = res.apply_op3_no_bwd(&grad.contiguous()?, w_hh, &op)?;
        let n_x = t * b * 4 * h;
        let dx = packed.narrow(0, 0, n_x)?.reshape((t, b, 4 * h))?;
        let dw = packed.narrow(0, n_x, 4 * h * h)?.reshape((4 * h, h))?;
        let ds = packed
            .narrow(0, n_x + 4 * h * h, b * 2 * h)?
            .reshape((b, 2 * h))?;
        Ok((Some(dx), Some(dw), Some(ds)))
    }
}

impl CustomOp3 for SequenceGrad {
    fn name(&self) -> &'static str {
        "fast-lstm-sequence-grad"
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
        let (t, b, h) = self.dims;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, Shape::from(t * b * 4 * h + 4 * h * h + b * 2 * h)))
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

    type Seq = fn(&Tensor, (&Tensor, &Tensor), &Tensor) -> Result<(Tensor, Tensor)>;

    /// hs, cs and the gradients of sum(hs * r1) + sum(c_T * r2) with respect to xproj, w_hh,
    /// h0 and c0.
    fn run_seq(f: Seq, t: usize, b: usize, h: usize, dtype: DType) -> Result<[Tensor; 6]> {
        let xp = Var::from_tensor(&(det(&[t, b, 4 * h], 51, dtype)? * 2.0)?)?;
        let w = Var::from_tensor(&(det(&[4 * h, h], 52, dtype)? * 0.7)?)?;
        let h0 = Var::from_tensor(&det(&[b, h], 53, dtype)?)?;
        let c0 = Var::from_tensor(&det(&[b, h], 54, dtype)?)?;
        let (hs, cs) = f(
            xp.as_tensor(),
            (h0.as_tensor(), c0.as_tensor()),
            w.as_tensor(),
        )?;
        let r1 = det(&[t, b, h], 55, dtype)?;
        let r2 = det(&[b, h], 56, dtype)?;
        let loss = ((&hs * &r1)?.sum_all()? + (cs.get(t - 1)? * &r2)?.sum_all()?)?;
        let g = loss.backward()?;
        let get = |v: &Var| g.get(v.as_tensor()).unwrap().clone();
        Ok([hs, cs, get(&xp), get(&w), get(&h0), get(&c0)])
    }

    /// The fused sequence against step-by-step plain candle: one step, batch 1, odd sizes.
    #[test]
    fn fused_sequence_matches_plain_candle() {
        for (t, b, h) in [(1, 1, 3), (2, 1, 5), (6, 3, 7), (4, 5, 33)] {
            for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-5)] {
                let fast = run_seq(lstm_sequence_fast, t, b, h, dtype).unwrap();
                let plain = run_seq(lstm_sequence_plain, t, b, h, dtype).unwrap();
                for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
                    let e = rel_err(a, p).unwrap();
                    assert!(
                        e < tol,
                        "T {t} B {b} H {h} {dtype:?} output {k}: rel err {e}"
                    );
                }
            }
        }
    }

    /// The fused sequence's weight and initial-state gradients against central differences.
    #[test]
    fn fused_sequence_gradient_matches_finite_differences() {
        let (t, b, h) = (3, 2, 2);
        let [_, _, _, dw, dh0, _] = run_seq(lstm_sequence_fast, t, b, h, DType::F64).unwrap();
        let xp = (det(&[t, b, 4 * h], 51, DType::F64).unwrap() * 2.0).unwrap();
        let w = (det(&[4 * h, h], 52, DType::F64).unwrap() * 0.7).unwrap();
        let h0 = det(&[b, h], 53, DType::F64).unwrap();
        let c0 = det(&[b, h], 54, DType::F64).unwrap();
        let r1 = det(&[t, b, h], 55, DType::F64).unwrap();
        let r2 = det(&[b, h], 56, DType::F64).unwrap();
        let loss = |w: &Tensor, h0: &Tensor| -> f64 {
            let (hs, cs) = lstm_sequence_fast(&xp, (h0, &c0), w).unwrap();
            ((&hs * &r1).unwrap().sum_all().unwrap()
                + (cs.get(t - 1).unwrap() * &r2).unwrap().sum_all().unwrap())
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
        };
        let bump = |x: &Tensor, k: usize, by: f64| -> Tensor {
            let mut v = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            v[k] += by;
            Tensor::from_vec(v, x.dims(), x.device()).unwrap()
        };
        let eps = 1e-6;
        let dw = dw.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (k, want) in dw.iter().enumerate() {
            let fd = (loss(&bump(&w, k, eps), &h0) - loss(&bump(&w, k, -eps), &h0)) / (2.0 * eps);
            assert!((fd - want).abs() < 1e-7, "d w_hh[{k}]: fd {fd}, op {want}");
        }
        let dh0 = dh0.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for (k, want) in dh0.iter().enumerate() {
            let fd = (loss(&w, &bump(&h0, k, eps)) - loss(&w, &bump(&h0, k, -eps))) / (2.0 * eps);
            assert!((fd - want).abs() < 1e-7, "d h0[{k}]: fd {fd}, op {want}");
        }
    }

    /// The sequence equals the cell applied step after step (the public entries, weights in).
    #[test]
    fn sequence_equals_the_cell_step_by_step() {
        let (t, b, i, h) = (5, 2, 3, 4);
        let xs = det(&[t, b, i], 61, DType::F64).unwrap();
        let h0 = det(&[b, h], 62, DType::F64).unwrap();
        let c0 = det(&[b, h], 63, DType::F64).unwrap();
        let w_ih = det(&[4 * h, i], 64, DType::F64).unwrap();
        let w_hh = det(&[4 * h, h], 65, DType::F64).unwrap();
        let bias = det(&[4 * h], 66, DType::F64).unwrap();
        let (hs, cs) = crate::ops::lstm_sequence(&xs, (&h0, &c0), &w_ih, &w_hh, &bias).unwrap();
        let (mut hh, mut cc) = (h0, c0);
        for k in 0..t {
            let x = xs.get(k).unwrap();
            (hh, cc) = crate::ops::lstm_cell(&x, (&hh, &cc), &w_ih, &w_hh, &bias).unwrap();
            assert!(rel_err(&hs.get(k).unwrap(), &hh).unwrap() < 1e-12);
            assert!(rel_err(&cs.get(k).unwrap(), &cc).unwrap() < 1e-12);
        }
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
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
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
