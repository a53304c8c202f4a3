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
        if !affine_ok {
            return None;
        }
        Self::from_dims((n, c, h * w), groups, eps, relu)
    }
    /// Sizes for (N, C, H*W) maps with per-channel affine parameters.
    pub(super) fn from_dims(
        (n, c, hw): (usize, usize, usize),
        groups: usize,
        eps: f64,
        relu: bool,
    ) -> Option<GnGeom> {
        if groups == 0 || c % groups != 0 || n * c * hw == 0 {
            return None;
        }
        Some(GnGeom {
            n,
            c,
            groups,
            hw,
            eps,
            relu,
        })
    }
    /// Channels.
    pub(super) fn channels(&self) -> usize {
        self.c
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

/// Lanes of the partial sums: enough independent adds to fill two AVX2 registers of f32.
const LANES: usize = 16;
/// Elements summed in the input's own precision before the partial sums go into f64: short
/// enough that f32 partial sums (16 lanes of 16 values each) lose nothing a test can see,
/// long enough that the f64 adds are rare.
const CHUNK: usize = 256;

/// Sum of f(x) in f64: `LANES` independent partial sums in T over each `CHUNK`, added into an
/// f64 total per chunk. In T = f32 the lanes vectorise; the earlier f64 sums with four
/// accumulators took 2.9% of a 128x128 step in `stats` alone, these 1.5% (perf, one window).
#[inline(always)]
fn sum_lanes<T: Real>(xs: &[T], f: impl Fn(T) -> T) -> f64 {
    let mut total = 0.0f64;
    for ch in xs.chunks(CHUNK) {
        let mut acc = [T::ZERO; LANES];
        let mut it = ch.chunks_exact(LANES);
        for v in &mut it {
            for (a, &x) in acc.iter_mut().zip(v) {
                *a += f(x);
            }
        }
        let tail = it.remainder().iter().fold(T::ZERO, |a, &x| a + f(x));
        total += acc.iter().map(|a| a.to_f64()).sum::<f64>() + tail.to_f64();
    }
    total
}

/// Mean and 1/sqrt(biased variance + eps) of one block (two passes: the mean, then the centred
/// variance), accumulated as `sum_lanes` does.
fn stats<T: Real>(xb: &[T], eps: f64) -> (f64, f64) {
    let m = xb.len() as f64;
    let mean = sum_lanes(xb, |v| v) / m;
    let mt = T::from_f64(mean);
    // The centred pass around the mean rounded to T; the rounding's offset d = mean_T - mean
    // adds d^2 to the mean square, removed below.
    let d = mt.to_f64() - mean;
    let var = (sum_lanes(xb, |v| (v - mt) * (v - mt)) / m - d * d).max(0.0);
    (mean, 1.0 / (var + eps).sqrt())
}

/// y = (x - mean) * (rstd * gamma_c) + beta_c, then relu if asked.
fn forward<T: Real>(g: &GnGeom, x: &[T], gamma: &[T], beta: &[T]) -> Vec<T> {
    let (cpg, hw, block) = (g.cpg(), g.hw, g.block());
    // Every element of every block is written (blocks tile x exactly).
    super::im2col::written(x.len(), |y| {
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
                            o.write(relu((v - m) * s + t));
                        }
                    } else {
                        for (o, &v) in yc.iter_mut().zip(xc) {
                            o.write((v - m) * s + t);
                        }
                    }
                }
            });
    })
}

/// Per channel of a block: (sum dy', sum dy' * (x - mean)) in f64, where dy' is dy masked by
/// y > 0 under relu; partial sums in T by lanes and chunks, as `sum_lanes` does.
#[inline(always)]
fn grad_sums<T: Real>(x: &[T], y: &[T], dy: &[T], mean: f64, relu: bool) -> (f64, f64) {
    let mt = T::from_f64(mean);
    // sum dy' (x - mean) = sum dy' (x - mean_T) + (mean_T - mean) sum dy'.
    let d = mt.to_f64() - mean;
    let (mut t1, mut t2) = (0.0f64, 0.0f64);
    let one = |x: T, y: T, g: T| {
        let g = if !relu || y > T::ZERO { g } else { T::ZERO };
        (g, g * (x - mt))
    };
    for ((xc, yc), dc) in x.chunks(CHUNK).zip(y.chunks(CHUNK)).zip(dy.chunks(CHUNK)) {
        let (mut s1, mut s2) = ([T::ZERO; LANES], [T::ZERO; LANES]);
        let (xl, yl, dl) = (
            xc.chunks_exact(LANES),
            yc.chunks_exact(LANES),
            dc.chunks_exact(LANES),
        );
        let (xr, yr, dr) = (xl.remainder(), yl.remainder(), dl.remainder());
        for ((x4, y4), d4) in xl.zip(yl).zip(dl) {
            for l in 0..LANES {
                let (a, b) = one(x4[l], y4[l], d4[l]);
                s1[l] += a;
                s2[l] += b;
            }
        }
        let (mut r1, mut r2) = (T::ZERO, T::ZERO);
        for ((&x, &y), &g) in xr.iter().zip(yr).zip(dr) {
            let (a, b) = one(x, y, g);
            r1 += a;
            r2 += b;
        }
        t1 += s1.iter().map(|a| a.to_f64()).sum::<f64>() + r1.to_f64();
        t2 += s2.iter().map(|a| a.to_f64()).sum::<f64>() + r2.to_f64();
    }
    (t1, t2 + d * t1)
}

/// [dx (N*C*H*W) | dgamma (C) | dbeta (C)] in one buffer. With xhat = (x - mean) * rstd and
/// dxhat = dy' * gamma_c, over the M elements of a block:
/// dx = rstd * (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat)),
/// dgamma_c = sum dy' * xhat, dbeta_c = sum dy'.
fn backward<T: Real>(g: &GnGeom, gamma: &[f64], x: &[T], y: &[T], dy: &[T]) -> Vec<T> {
    let (cpg, hw, block) = (g.cpg(), g.hw, g.block());
    let len = x.len();
    // Every element is written: dx block by block (blocks tile it), then dgamma and dbeta.
    super::im2col::written(len + 2 * g.c, |out| {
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
                // dx = dy' * (rstd gamma_c) + (x - mean) * (-rstd^2 mean(dxhat xhat))
                //      - rstd mean(dxhat)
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
                            o.write(d * ac + (xv - m) * bc + dc);
                        }
                    } else {
                        for ((o, &xv), &d) in dxc.iter_mut().zip(xs).zip(ds) {
                            o.write(d * ac + (xv - m) * bc + dc);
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
            tail[c].write(T::from_f64(dg));
            tail[g.c + c].write(T::from_f64(db));
        }
    })
}

/// group_norm(x, gamma, beta) as a custom op whose backward is one more fast op.
pub(super) struct GroupNormOp(pub(super) GnGeom);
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
