//! The kernels of the whole-sequence LSTM op (`lstm_sequence`): the forward over all steps,
//! which keeps each step's activations, and the backpropagation through time.

use super::eltwise::{min_blocks, Kernel, Real};
use super::im2col::{matmul, threads};
use super::lstm::{pre_at, unit_backward, unit_forward};
use super::permute::reverse_axes;
use super::skinny;
use gemm::Parallelism;
use rayon::prelude::*;

/// Values per step and row in the sequence op's output: [h | c | i f g o | tanh(c)], each H.
pub(super) const SEQ_ROW: usize = 7;

/// (the forward's output, its gradient, w_hh) -> flat [d xproj | d w_hh | d [h0 | c0]]; the
/// initial state rides along. No backward of its own.
pub(super) struct SequenceGrad {
    /// The initial state [h0 | c0] (B, 2H), row-major.
    pub(super) state0: Vec<f64>,
    /// (T, B, H).
    pub(super) dims: (usize, usize, usize),
    /// (T * B): false where the state is reset to zero before the step (see [`SequenceFwd`]).
    pub(super) keep: Option<Vec<bool>>,
}

/// The forward kernel for `dispatch`: (T, B, H), and where the state is reset: `keep[k * B + r]`
/// false zeroes row r's h and c before step k (an episode starts there), so one op runs a
/// rollout whose episodes end inside it.
pub(super) struct SequenceFwd(
    pub(super) (usize, usize, usize),
    pub(super) Option<Vec<bool>>,
);

/// `dst (m x n, row stride dst_rs) (+)= lhs (m x k) rhs (k x n)` for the recurrence's per-step
/// products, with the n output columns split in two halves computed on two threads into
/// temporaries (rows of a few sequences are too few to split, columns are not) when the product
/// is large enough to pay for it; one thread otherwise.
#[allow(clippy::too_many_arguments)]
fn step_product<T: Real>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[T],
    lhs_rs: usize,
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    // A few rows (the batch of one step): without packing the weights.
    let few = skinny::product(
        (m, n, k),
        dst,
        dst_rs,
        accumulate,
        lhs,
        lhs_rs,
        rhs,
        (rhs_rs, rhs_cs),
    );
    if few.is_some() {
        return;
    }
    const SPLIT_MACS: usize = 1 << 20;
    if threads() < 2 || m * n * k < SPLIT_MACS || n < 64 {
        matmul(
            (m, n, k),
            dst,
            (dst_rs, 1),
            accumulate,
            lhs,
            (lhs_rs, 1),
            rhs,
            (rhs_rs, rhs_cs),
            Parallelism::None,
        );
        return;
    }
    let half = n / 2;
    let part = |c0: usize, w: usize| -> Vec<T> {
        let mut out = vec![T::ZERO; m * w];
        matmul(
            (m, w, k),
            &mut out[..],
            (w, 1),
            false,
            lhs,
            (lhs_rs, 1),
            &rhs[c0 * rhs_cs..],
            (rhs_rs, rhs_cs),
            Parallelism::None,
        );
        out
    };
    let (a, b) = rayon::join(|| part(0, half), || part(half, n - half));
    for r in 0..m {
        let row = &mut dst[r * dst_rs..][..n];
        for (cols, src, w) in [(0, &a, half), (half, &b, n - half)] {
            for (d, &v) in row[cols..cols + w].iter_mut().zip(&src[r * w..(r + 1) * w]) {
                *d = if accumulate { *d + v } else { v };
            }
        }
    }
}

/// Whether any row is reset before step `k`.
fn resets_at(keep: &Option<Vec<bool>>, k: usize, b: usize) -> bool {
    keep.as_ref()
        .is_some_and(|m| m[k * b..(k + 1) * b].iter().any(|&x| !x))
}

/// The [h | c] rows of `prev` (stride `rs`) with the reset rows of step `k` zeroed, stride 2H.
fn masked_prev<T: Real>(
    prev: &[T],
    rs: usize,
    keep: &[bool],
    k: usize,
    b: usize,
    h: usize,
) -> Vec<T> {
    let mut out = vec![T::ZERO; b * 2 * h];
    for r in 0..b {
        if keep[k * b + r] {
            out[r * 2 * h..][..2 * h].copy_from_slice(&prev[r * rs..][..2 * h]);
        }
    }
    out
}

impl Kernel<3> for SequenceFwd {
    fn run<T: Real>(&self, [xp, w, s0]: [&[T]; 3]) -> Vec<T> {
        let (t, b, h) = self.0;
        let (row, step) = (SEQ_ROW * h, b * SEQ_ROW * h);
        let mut out = vec![T::ZERO; t * step];
        // h_prev W_hh^T reads W_hh (4H x H) with each output column's weights contiguous, the
        // layout a general product handles worst (it packs the whole matrix each step, gathering
        // with a power-of-two stride). Over a sequence, W_hh^T (H x 4H) is laid out once instead
        // and each step's product reads it row by row; a single step (a rollout's) takes the
        // few-rows product on W_hh as it is (`skinny`).
        let transposed;
        let (w, w_strides) = if t > 1 {
            transposed = reverse_axes(w, 4 * h, 1, h);
            (&transposed[..], (4 * h, 1))
        } else {
            (w, (1, h))
        };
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
            let masked;
            let (prev, prev_rs) = if resets_at(&self.1, k, b) {
                let keep = self.1.as_ref().expect("resets imply a mask");
                masked = masked_prev(prev, prev_rs, keep, k, b, h);
                (&masked[..], 2 * h)
            } else {
                (prev, prev_rs)
            };
            // Splitting a B-row product (B ~ 16) over the cores by rows cost more than it saved
            // (interleaved, 102-110 ms per 64-step unroll with 2 threads, 95-102 with one); by
            // output columns it pays for large hidden sizes (see `step_product`).
            step_product(
                (b, 4 * h, h),
                &mut cur[2 * h..],
                row,
                true,
                prev,
                prev_rs,
                w,
                w_strides,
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
        let mut s0: Vec<T> = self.state0.iter().map(|&v| T::from_f64(v)).collect();
        if resets_at(&self.keep, 0, b) {
            s0 = masked_prev(&s0, 2 * h, self.keep.as_ref().expect("a mask"), 0, b, h);
        }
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
            let reset = |r: usize| k > 0 && self.keep.as_ref().is_some_and(|m| !m[k * b + r]);
            let zeros = vec![T::ZERO; h];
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
                    } else if reset(r) {
                        &zeros[..]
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
            // d h_prev = d gates W_hh (as the forward's product).
            step_product(
                (b, h, 4 * h),
                &mut dh_next[..],
                h,
                false,
                dg,
                4 * h,
                w,
                (h, 1),
            );
            // A reset step read a zero state: nothing flows back into the step before it.
            if let Some(m) = &self.keep {
                for r in 0..b {
                    if !m[k * b + r] {
                        dh_next[r * h..][..h].fill(T::ZERO);
                        dc_next[r * h..][..h].fill(T::ZERO);
                    }
                }
            }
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
        // The product above read h_prev from the forward's output also where a reset had zeroed
        // it: take those rows' terms back out.
        if let Some(m) = &self.keep {
            for k in 1..t {
                for r in 0..b {
                    if m[k * b + r] {
                        continue;
                    }
                    let dg = &dx[(k * b + r) * 4 * h..][..4 * h];
                    let hp = &res[(k - 1) * step + r * row..][..h];
                    for (q, &d) in dg.iter().enumerate() {
                        for (j, &x) in hp.iter().enumerate() {
                            dw[q * h + j] = dw[q * h + j] - d * x;
                        }
                    }
                }
            }
        }
        for r in 0..b {
            ds0[r * 2 * h..][..h].copy_from_slice(&dh_next[r * h..][..h]);
            ds0[r * 2 * h + h..][..h].copy_from_slice(&dc_next[r * h..][..h]);
        }
        out
    }
}
