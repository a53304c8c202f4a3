//! 2-D max pooling (torch MaxPool2d with padding acting as -inf) with a backward pass, as a
//! custom op, plus a plain candle composition that candle can differentiate.
//!
//! Ties: the fast path sends the gradient to the FIRST maximum of a window in row-major order
//! (as torch does); the plain composition splits it by candle's `maximum` rule instead, so the
//! two agree only on inputs without ties inside a window. A NaN in a window is the window's
//! maximum (it propagates, as in torch).

use super::eltwise::{dispatch, fast_ok, min_blocks, Kernel, Real};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The sizes of one pooling; everything the kernels need besides the data.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PoolGeom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    oh: usize,
    ow: usize,
}

impl PoolGeom {
    /// None where the pooling is not valid or the input is empty (plain candle then decides).
    fn new(
        (n, c, h, w): (usize, usize, usize, usize),
        k: usize,
        s: usize,
        p: usize,
    ) -> Option<PoolGeom> {
        if k == 0 || s == 0 || h + 2 * p < k || w + 2 * p < k || n * c * h * w == 0 {
            return None;
        }
        Some(PoolGeom {
            n,
            c,
            h,
            w,
            k,
            s,
            p,
            oh: (h + 2 * p - k) / s + 1,
            ow: (w + 2 * p - k) / s + 1,
        })
    }
    /// Input index range [lo, hi) of every output position along an axis of length `len`;
    /// empty only where a window lies wholly in the padding (padding >= kernel).
    fn ranges(&self, len: usize, out: usize) -> Vec<(usize, usize)> {
        (0..out)
            .map(|o| {
                let start = (o * self.s) as isize - self.p as isize;
                let hi = (start + self.k as isize).clamp(0, len as isize) as usize;
                let lo = (start.max(0) as usize).min(hi);
                (lo, hi)
            })
            .collect()
    }
}

/// The maximum of plane[y0..y1][x0..x1] and its index in the plane (first maximum wins; a NaN
/// wins and sticks); (-inf, usize::MAX) for an empty window.
#[inline(always)]
fn argmax<T: Real>(
    plane: &[T],
    w: usize,
    (y0, y1): (usize, usize),
    (x0, x1): (usize, usize),
) -> (T, usize) {
    if y0 == y1 || x0 == x1 {
        return (T::NEG_INF, usize::MAX);
    }
    let mut at = y0 * w + x0;
    let mut best = plane[at];
    for iy in y0..y1 {
        let row = &plane[iy * w + x0..iy * w + x1];
        for (j, &v) in row.iter().enumerate() {
            // Branch-free (selects, not jumps): on real activations the comparison's outcome is
            // unpredictable, and mispredictions were most of this op's time.
            let take = (v > best) | v.nan();
            best = if take { v } else { best };
            at = if take { iy * w + x0 + j } else { at };
        }
    }
    (best, at)
}

fn forward<T: Real>(g: &PoolGeom, x: &[T]) -> Vec<T> {
    let (rows, cols) = (g.ranges(g.h, g.oh), g.ranges(g.w, g.ow));
    let (plane, oplane) = (g.h * g.w, g.oh * g.ow);
    let mut y = vec![T::ZERO; g.n * g.c * oplane];
    y.par_chunks_mut(oplane)
        .zip(x.par_chunks(plane))
        .with_min_len(min_blocks(plane))
        .for_each(|(yp, xp)| {
            for (orow, &ry) in yp.chunks_exact_mut(g.ow).zip(&rows) {
                for (o, &rx) in orow.iter_mut().zip(&cols) {
                    *o = argmax(xp, g.w, ry, rx).0;
                }
            }
        });
    y
}

/// dx: each output's gradient added onto its window's (recomputed) argmax.
fn backward<T: Real>(g: &PoolGeom, x: &[T], dy: &[T]) -> Vec<T> {
    let (rows, cols) = (g.ranges(g.h, g.oh), g.ranges(g.w, g.ow));
    let (plane, oplane) = (g.h * g.w, g.oh * g.ow);
    let mut dx = vec![T::ZERO; x.len()];
    dx.par_chunks_mut(plane)
        .zip(x.par_chunks(plane))
        .zip(dy.par_chunks(oplane))
        .with_min_len(min_blocks(plane))
        .for_each(|((dxp, xp), dyp)| {
            for (drow, &ry) in dyp.chunks_exact(g.ow).zip(&rows) {
                for (&d, &rx) in drow.iter().zip(&cols) {
                    let at = argmax(xp, g.w, ry, rx).1;
                    if at != usize::MAX {
                        dxp[at] += d;
                    }
                }
            }
        });
    dx
}

/// max_pool2d(x) as a custom op whose backward is one more fast op.
struct MaxPoolOp(PoolGeom);
/// (x, dy) -> dx; no backward of its own.
struct MaxPoolBwd(PoolGeom);

impl Kernel<1> for MaxPoolOp {
    fn run<T: Real>(&self, [x]: [&[T]; 1]) -> Vec<T> {
        forward(&self.0, x)
    }
}

impl Kernel<2> for MaxPoolBwd {
    fn run<T: Real>(&self, [x, dy]: [&[T]; 2]) -> Vec<T> {
        backward(&self.0, x, dy)
    }
}

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "fast-max-pool2d"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, name) = (&self.0, self.name());
        if l.shape().elem_count() != g.n * g.c * g.h * g.w {
            bail!("{name}: shape does not match the geometry {g:?}");
        }
        let out = dispatch(name, [(s, l)], self)?;
        Ok((out, Shape::from((g.n, g.c, g.oh, g.ow))))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &dy.contiguous()?,
            &MaxPoolBwd(self.0),
        )?))
    }
}

impl CustomOp2 for MaxPoolBwd {
    fn name(&self) -> &'static str {
        "fast-max-pool2d-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, name) = (&self.0, self.name());
        if l1.shape().elem_count() != g.n * g.c * g.h * g.w
            || l2.shape().elem_count() != g.n * g.c * g.oh * g.ow
        {
            bail!("{name}: shapes do not match the geometry {g:?}");
        }
        let out = dispatch(name, [(s1, l1), (s2, l2)], self)?;
        Ok((out, l1.shape().clone()))
    }
}

/// max over the k windows taps[j] = t[.., j + s*i, ..] (i < out) along `dim`.
fn window_max(t: &Tensor, dim: usize, k: usize, s: usize, out: usize) -> Result<Tensor> {
    // index_select reads contiguous tensors only (free when `t` already is).
    let t = t.contiguous()?;
    let mut acc: Option<Tensor> = None;
    for j in 0..k {
        let idx: Vec<u32> = (0..out).map(|i| (j + s * i) as u32).collect();
        let tap = t.index_select(&Tensor::from_vec(idx, out, t.device())?, dim)?;
        acc = Some(match acc {
            None => tap,
            Some(a) => a.maximum(&tap)?,
        });
    }
    acc.ok_or_else(|| candle_core::Error::Msg("max_pool2d: kernel 0".into()))
}

/// Plain candle max pooling with a backward pass: pad with -inf by concatenation, then take the
/// (separable) max over strided taps along the width and then the height.
pub(crate) fn plain(x: &Tensor, k: usize, s: usize, p: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if k == 0 || s == 0 || h + 2 * p < k || w + 2 * p < k {
        bail!("max_pool2d: kernel {k}, stride {s}, padding {p} do not fit a {h}x{w} input");
    }
    let mut xp = x.clone();
    if p > 0 {
        for dim in [2, 3] {
            let mut dims = xp.dims().to_vec();
            dims[dim] = p;
            let pad = Tensor::full(f64::NEG_INFINITY, dims, x.device())?.to_dtype(x.dtype())?;
            xp = Tensor::cat(&[&pad, &xp, &pad], dim)?;
        }
    }
    let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
    let cols = window_max(&xp, 3, k, s, ow)?;
    window_max(&cols, 2, k, s, oh)
}

/// The fast path where it applies (f32/f64 on the CPU, a valid geometry), else plain candle.
pub(crate) fn fast(x: &Tensor, k: usize, s: usize, p: usize) -> Result<Tensor> {
    let geom = x.dims4().ok().and_then(|d| PoolGeom::new(d, k, s, p));
    match geom {
        Some(g) if fast_ok(&[x]) => x.contiguous()?.apply_op1(MaxPoolOp(g)),
        _ => plain(x, k, s, p),
    }
}
