//! Group normalisation (torch GroupNorm: biased variance, per-channel affine), optionally followed
//! by ReLU, as one fused custom op: per (image, group) block the statistics are taken in f64 in
//! two passes (mean, then centred variance) and the block is normalised in one more pass. The
//! backward pass recomputes the statistics and gives the gradients of x, gamma and beta in one op.

use super::eltwise::{dispatch, fast_ok, min_blocks, relu, Kernel, Real};
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The sizes of one group norm; everything the kernels need besides the data.
#[derive(Clone, Copy, Debug)]
pub(crate) struct GnGeom {
    n: usize,
    c: usize,
    groups: usize,
    hw: usize,
    eps: f64,
    relu: bool,
}

impl GnGeom {
    /// Sizes for a valid fast call; None sends the call to plain candle (which reports errors).
    fn new(
        x: &Tensor,
        groups: usize,
        gamma: &Tensor,
        beta: &Tensor,
        eps: f64,
        relu: bool,
    ) -> Option<GnGeom> {
        let (n, c, h, w) = x.dims4().ok()?;
        let affine_ok = gamma.dims() == [c] && beta.dims() == [c];
        if groups == 0 || c % groups != 0 || !affine_ok || n * c * h * w == 0 {
            return None;
        }
        Some(GnGeom {
            n,
            c,
            groups,
            hw: h * w,
            eps,
            relu,
        })
    }
    /// Channels per group.
    fn cpg(&self) -> usize {
        self.c / self.groups
    }
    /// Elements per (image, group) block; blocks are contiguous in NCHW.
    fn block(&self) -> usize {
        self.cpg() * self.hw
    }
}

/// f64 sum of f(x) with four accumulators, so the adds do not wait on each other.
#[inline(always)]
fn sum4<T: Real>(xs: &[T], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut chunks = xs.chunks_exact(4);
    for ch in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += f(v.to_f64());
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&v| f(v.to_f64())).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// Mean and 1/sqrt(biased variance + eps) of one block, in f64.
fn stats<T: Real>(xb: &[T], eps: f64) -> (f64, f64) {
    let m = xb.len() as f64;
    let mean = sum4(xb, |v| v) / m;
    let var = sum4(xb, |v| (v - mean) * (v - mean)) / m;
    (mean, 1.0 / (var + eps).sqrt())
}

/// y = (x - mean) * (rstd * gamma_c) + beta_c, then relu if asked.
fn forward<T: Real>(g: &GnGeom, x: &[T], gamma: &[T], beta: &[T]) -> Vec<T> {
    let (cpg, hw, block) = (g.cpg(), g.hw, g.block());
    let mut y = vec![T::ZERO; x.len()];
    y.par_chunks_mut(block)
        .zip(x.par_chunks(block))
        .enumerate()
        .with_min_len(min_blocks(block))
        .for_each(|(b, (yb, xb))| {
            let (mean, rstd) = stats(xb, g.eps);
            let m = T::from_f64(mean);
            let c0 = (b % g.groups) * cpg;
            for (ci, (yc, xc)) in yb.chunks_exact_mut(hw).zip(xb.chunks_exact(hw)).enumerate() {
                let s = T::from_f64(rstd * gamma[c0 + ci].to_f64());
                let t = beta[c0 + ci];
                if g.relu {
                    for (o, &v) in yc.iter_mut().zip(xc) {
                        *o = relu((v - m) * s + t);
                    }
                } else {
                    for (o, &v) in yc.iter_mut().zip(xc) {
                        *o = (v - m) * s + t;
                    }
                }
            }
        });
    y
}

/// Per channel of a block: (sum dy', sum dy' * (x - mean)) in f64, where dy' is dy masked by
/// y > 0 under relu.
#[inline(always)]
fn grad_sums<T: Real>(x: &[T], y: &[T], dy: &[T], mean: f64, relu: bool) -> (f64, f64) {
    let (mut s1, mut s2) = ([0.0f64; 4], [0.0f64; 4]);
    let one = |x: T, y: T, d: T| {
        let d = if !relu || y > T::ZERO {
            d.to_f64()
        } else {
            0.0
        };
        (d, d * (x.to_f64() - mean))
    };
    let (xc, yc, dc) = (x.chunks_exact(4), y.chunks_exact(4), dy.chunks_exact(4));
    let (xr, yr, dr) = (xc.remainder(), yc.remainder(), dc.remainder());
    for ((x4, y4), d4) in xc.zip(yc).zip(dc) {
        for l in 0..4 {
            let (a, b) = one(x4[l], y4[l], d4[l]);
            s1[l] += a;
            s2[l] += b;
        }
    }
    let (mut t1, mut t2) = (0.0, 0.0);
    for ((&x, &y), &d) in xr.iter().zip(yr).zip(dr) {
        let (a, b) = one(x, y, d);
        t1 += a;
        t2 += b;
    }
    (
        (s1[0] + s1[1]) + (s1[2] + s1[3]) + t1,
        (s2[0] + s2[1]) + (s2[2] + s2[3]) + t2,
    )
}

/// [dx (N*C*H*W) | dgamma (C) | dbeta (C)] in one buffer. With xhat = (x - mean) * rstd and
/// dxhat = dy' * gamma_c, over the M elements of a block:
/// dx = rstd * (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat)),
/// dgamma_c = sum dy' * xhat, dbeta_c = sum dy'.
fn backward<T: Real>(g: &GnGeom, gamma: &[f64], x: &[T], y: &[T], dy: &[T]) -> Vec<T> {
    let (cpg, hw, block) = (g.cpg(), g.hw, g.block());
    let len = x.len();
    let mut out = vec![T::ZERO; len + 2 * g.c];
    let (dx, tail) = out.split_at_mut(len);
    // Per (image, channel): [sum dy', sum dy' * xhat]; summed over images at the end.
    let mut sums = vec![[0.0f64; 2]; g.n * g.c];
    dx.par_chunks_mut(block)
        .zip(sums.par_chunks_mut(cpg))
        .zip(x.par_chunks(block))
        .zip(y.par_chunks(block))
        .zip(dy.par_chunks(block))
        .enumerate()
        .with_min_len(min_blocks(block))
        .for_each(|(b, ((((dxb, sb), xb), yb), dyb))| {
            let (mean, rstd) = stats(xb, g.eps);
            let gam = &gamma[(b % g.groups) * cpg..][..cpg];
            let (mut mean_dxhat, mut mean_dxhat_xhat) = (0.0, 0.0);
            for (ci, s) in sb.iter_mut().enumerate() {
                let r = ci * hw..(ci + 1) * hw;
                let (s1, s2) = grad_sums(&xb[r.clone()], &yb[r.clone()], &dyb[r], mean, g.relu);
                *s = [s1, rstd * s2];
                mean_dxhat += gam[ci] * s1;
                mean_dxhat_xhat += gam[ci] * rstd * s2;
            }
            mean_dxhat /= block as f64;
            mean_dxhat_xhat /= block as f64;
            // dx = dy' * (rstd gamma_c) + (x - mean) * (-rstd^2 mean(dxhat xhat)) - rstd mean(dxhat)
            let m = T::from_f64(mean);
            let bc = T::from_f64(-rstd * rstd * mean_dxhat_xhat);
            let dc = T::from_f64(-rstd * mean_dxhat);
            for (ci, dxc) in dxb.chunks_exact_mut(hw).enumerate() {
                let ac = T::from_f64(rstd * gam[ci]);
                let r = ci * hw..(ci + 1) * hw;
                let (xs, ds, ys) = (&xb[r.clone()], &dyb[r.clone()], &yb[r]);
                if g.relu {
                    for (((o, &xv), &d), &yv) in dxc.iter_mut().zip(xs).zip(ds).zip(ys) {
                        let d = if yv > T::ZERO { d } else { T::ZERO };
                        *o = d * ac + (xv - m) * bc + dc;
                    }
                } else {
                    for ((o, &xv), &d) in dxc.iter_mut().zip(xs).zip(ds) {
                        *o = d * ac + (xv - m) * bc + dc;
                    }
                }
            }
        });
    for c in 0..g.c {
        let (mut db, mut dg) = (0.0, 0.0);
        for n in 0..g.n {
            let [s1, s2] = sums[n * g.c + c];
            db += s1;
            dg += s2;
        }
        tail[c] = T::from_f64(dg);
        tail[g.c + c] = T::from_f64(db);
    }
    out
}

/// group_norm(x, gamma, beta) as a custom op whose backward is one more fast op.
struct GroupNormOp(GnGeom);
/// (x, y, dy) -> [dx | dgamma | dbeta]; gamma rides along in f64. No backward of its own.
struct GroupNormBwd {
    g: GnGeom,
    gamma: Vec<f64>,
}

impl Kernel<3> for GroupNormOp {
    fn run<T: Real>(&self, [x, gamma, beta]: [&[T]; 3]) -> Vec<T> {
        forward(&self.0, x, gamma, beta)
    }
}

impl Kernel<3> for GroupNormBwd {
    fn run<T: Real>(&self, [x, y, dy]: [&[T]; 3]) -> Vec<T> {
        backward(&self.g, &self.gamma, x, y, dy)
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "fast-group-norm"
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
        let (g, name) = (&self.0, self.name());
        if l1.shape().elem_count() != g.n * g.c * g.hw
            || l2.shape().elem_count() != g.c
            || l3.shape().elem_count() != g.c
        {
            bail!("{name}: shapes do not match the geometry {g:?}");
        }
        let out = dispatch(name, [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = GroupNormBwd {
            g: self.0,
            gamma: gamma.to_dtype(DType::F64)?.to_vec1::<f64>()?,
        };
        let packed = x.apply_op3_no_bwd(y, &dy.contiguous()?, &op)?;
        let (len, c) = (x.elem_count(), self.0.c);
        // Contiguous narrows of a flat buffer: views, no copies.
        let dx = packed.narrow(0, 0, len)?.reshape(x.shape())?;
        let dgamma = packed.narrow(0, len, c)?;
        let dbeta = packed.narrow(0, len + c, c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

impl CustomOp3 for GroupNormBwd {
    fn name(&self) -> &'static str {
        "fast-group-norm-bwd"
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
        let (g, name) = (&self.g, self.name());
        let len = g.n * g.c * g.hw;
        if [l1, l2, l3].iter().any(|l| l.shape().elem_count() != len) {
            bail!("{name}: shapes do not match the geometry {g:?}");
        }
        let out = dispatch(name, [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, Shape::from(len + 2 * g.c)))
    }
}

/// Plain candle group norm (+ relu): ordinary ops, so candle's autograd differentiates it.
pub(crate) fn plain(
    x: &Tensor,
    groups: usize,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if groups == 0 || c % groups != 0 {
        bail!("group_norm: {c} channels do not split into {groups} groups");
    }
    let xg = x.reshape((n, groups, (c / groups) * h * w))?;
    let centred = xg.broadcast_sub(&xg.mean_keepdim(2)?)?;
    let var = centred.sqr()?.mean_keepdim(2)?;
    let xhat = centred
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .reshape((n, c, h, w))?;
    let y = xhat
        .broadcast_mul(&gamma.reshape((1, c, 1, 1))?)?
        .broadcast_add(&beta.reshape((1, c, 1, 1))?)?;
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

/// The fast path where it applies (f32/f64 on the CPU, gamma and beta of shape (C,)), else plain.
pub(crate) fn fast(
    x: &Tensor,
    groups: usize,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    match GnGeom::new(x, groups, gamma, beta, eps, relu) {
        Some(g) if fast_ok(&[x, gamma, beta]) => {
            x.contiguous()?
                .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, GroupNormOp(g))
        }
        _ => plain(x, groups, gamma, beta, eps, relu),
    }
}
