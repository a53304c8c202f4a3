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
        // Indices in a plane are u32 (`plane_argmax`).
        let plane_fits = h * w < u32::MAX as usize;
        if k == 0 || s == 0 || h + 2 * p < k || w + 2 * p < k || n * c * h * w == 0 || !plane_fits {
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

/// max(a, v) where a NaN wins and sticks (nothing is larger than it); a select, not a branch.
#[inline(always)]
fn nan_max<T: Real>(a: T, v: T) -> T {
    if (v > a) | v.nan() {
        v
    } else {
        a
    }
}

/// One plane's window maxima (-inf for a window wholly in the padding), separably: every input
/// row's maximum over each output column's window (`hm`, h x ow), then the maximum over each
/// window's rows of those. For the row maxima each input row is split into its stride phases
/// (`phase`: phase r holds columns r, r + s, ...), so that each kernel column's values for all
/// output columns are one contiguous run of a phase; both passes then run along contiguous
/// slices with no comparison waiting on another (they vectorise). A window scanned element by
/// element, with its index, took 36 ms per call on ResNet18's 32x32x64x64 stem output (the first
/// separable version, still branching on the index), this 7.6-8.5 ms (one thread, two runs).
fn plane_max<T: Real>(
    g: &PoolGeom,
    rows: &[(usize, usize)],
    xp: &[T],
    (hm, phase): (&mut [T], &mut [T]),
    yp: &mut [T],
) {
    let (s, pw) = (g.s, g.w.div_ceil(g.s));
    for (hrow, xrow) in hm.chunks_exact_mut(g.ow).zip(xp.chunks_exact(g.w)) {
        split_row(xrow, s, pw, phase);
        hrow.fill(T::NEG_INF);
        for kx in 0..g.k {
            let (_, lo, hi, src) = column_run(g, kx, phase);
            for (m, &v) in hrow[lo..hi].iter_mut().zip(src) {
                *m = nan_max(*m, v);
            }
        }
    }
    for (yrow, &(y0, y1)) in yp.chunks_exact_mut(g.ow).zip(rows) {
        yrow.fill(T::NEG_INF);
        for hrow in hm[y0 * g.ow..y1 * g.ow].chunks_exact(g.ow) {
            for (b, &v) in yrow.iter_mut().zip(hrow) {
                *b = nan_max(*b, v);
            }
        }
    }
}

/// `if take { a } else { b }` on indices as mask arithmetic (the compiler turns a plain select
/// on them into a branch, which random data mispredicts half the time).
#[inline(always)]
fn pick(take: bool, a: u32, b: u32) -> u32 {
    b ^ ((a ^ b) & (take as u32).wrapping_neg())
}

/// Whether `v` replaces the running maximum `m` (index `at`) of a scan in row-major order: a
/// larger value, the first NaN, or anything where there is none yet.
#[inline(always)]
fn takes<T: Real>(v: T, m: T, at: u32) -> bool {
    (v > m) | (v.nan() & !m.nan()) | (at == u32::MAX)
}

/// Each window's first maximum in row-major order, as an index in the plane (`u32::MAX` for a
/// window wholly in the padding), by the same two passes and phases as `plane_max`, each
/// running maximum carrying its index: the row pass takes the kernel's columns left to right,
/// so it keeps each row's leftmost maximum, and the column pass the rows top to bottom.
fn plane_argmax<T: Real>(
    g: &PoolGeom,
    rows: &[(usize, usize)],
    xp: &[T],
    (hm, hi, phase): (&mut [T], &mut [u32], &mut [T]),
    (yp, ip): (&mut [T], &mut [u32]),
) {
    let (s, pw) = (g.s, g.w.div_ceil(g.s));
    for (iy, ((hrow, irow), xrow)) in hm
        .chunks_exact_mut(g.ow)
        .zip(hi.chunks_exact_mut(g.ow))
        .zip(xp.chunks_exact(g.w))
        .enumerate()
    {
        split_row(xrow, s, pw, phase);
        hrow.fill(T::NEG_INF);
        irow.fill(u32::MAX);
        for kx in 0..g.k {
            let (off, lo, hi, src) = column_run(g, kx, phase);
            for (ox, ((m, at), &v)) in hrow[lo..hi]
                .iter_mut()
                .zip(&mut irow[lo..hi])
                .zip(src)
                .enumerate()
            {
                let take = takes(v, *m, *at);
                *m = if take { v } else { *m };
                let col = ((lo + ox) * s) as isize + off;
                *at = pick(take, (iy * g.w) as u32 + col as u32, *at);
            }
        }
    }
    for ((yrow, irow), &(y0, y1)) in yp
        .chunks_exact_mut(g.ow)
        .zip(ip.chunks_exact_mut(g.ow))
        .zip(rows)
    {
        yrow.fill(T::NEG_INF);
        irow.fill(u32::MAX);
        for iy in y0..y1 {
            let (hrow, hidx) = (&hm[iy * g.ow..][..g.ow], &hi[iy * g.ow..][..g.ow]);
            for (((m, at), &v), &vi) in yrow.iter_mut().zip(irow.iter_mut()).zip(hrow).zip(hidx) {
                let take = takes(v, *m, *at) & (vi != u32::MAX);
                *m = if take { v } else { *m };
                *at = pick(take, vi, *at);
            }
        }
    }
}

/// One input row split into its `s` stride phases of `pw` values (phase r: columns r, r + s, ...).
fn split_row<T: Real>(xrow: &[T], s: usize, pw: usize, phase: &mut [T]) {
    for (r, ph) in phase.chunks_exact_mut(pw).enumerate() {
        for (d, &v) in ph.iter_mut().zip(xrow.iter().skip(r).step_by(s)) {
            *d = v;
        }
    }
}

/// Kernel column kx of every output column: (its offset off, so that output column ox reads
/// input column ox * s + off; the output columns lo..hi where that lies inside the row; their
/// inputs, contiguous in the phase `phase` holds).
fn column_run<'p, T: Real>(
    g: &PoolGeom,
    kx: usize,
    phase: &'p [T],
) -> (isize, usize, usize, &'p [T]) {
    let (s, pw) = (g.s, g.w.div_ceil(g.s));
    let off = kx as isize - g.p as isize;
    let (r, q) = (
        off.rem_euclid(s as isize) as usize,
        off.div_euclid(s as isize),
    );
    let lo = ((-off).max(0) as usize).div_ceil(s).min(g.ow);
    let hi = ((g.w as isize - off).max(0) as usize)
        .div_ceil(s)
        .clamp(lo, g.ow);
    let src = &phase[r * pw..][..pw][(lo as isize + q) as usize..];
    (off, lo, hi, &src[..hi - lo])
}

/// Per-worker scratch of `plane_max`: the row maxima and one row's stride phases.
fn max_scratch<T: Real>(g: &PoolGeom) -> (Vec<T>, Vec<T>) {
    (
        vec![T::ZERO; g.h * g.ow],
        vec![T::ZERO; g.s * g.w.div_ceil(g.s)],
    )
}

fn forward<T: Real>(g: &PoolGeom, x: &[T]) -> Vec<T> {
    let rows = g.ranges(g.h, g.oh);
    let (plane, oplane) = (g.h * g.w, g.oh * g.ow);
    let mut y = vec![T::ZERO; g.n * g.c * oplane];
    y.par_chunks_mut(oplane)
        .zip(x.par_chunks(plane))
        .with_min_len(min_blocks(plane))
        .for_each_init(
            || max_scratch::<T>(g),
            |(hm, ph), (yp, xp)| plane_max(g, &rows, xp, (hm, ph), yp),
        );
    y
}

/// dx: each output's gradient added onto its window's (recomputed) first maximum.
fn backward<T: Real>(g: &PoolGeom, x: &[T], dy: &[T]) -> Vec<T> {
    let rows = g.ranges(g.h, g.oh);
    let (plane, oplane) = (g.h * g.w, g.oh * g.ow);
    let mut dx = vec![T::ZERO; x.len()];
    let scratch = || {
        let (hm, ph) = max_scratch::<T>(g);
        let o = vec![T::ZERO; oplane];
        (hm, vec![0u32; g.h * g.ow], ph, o, vec![0u32; oplane])
    };
    dx.par_chunks_mut(plane)
        .zip(x.par_chunks(plane))
        .zip(dy.par_chunks(oplane))
        .with_min_len(min_blocks(plane))
        .for_each_init(scratch, |(hm, hi, ph, yp, ip), ((dxp, xp), dyp)| {
            plane_argmax(g, &rows, xp, (hm, hi, ph), (yp, ip));
            for (&at, &d) in ip.iter().zip(dyp) {
                if at != u32::MAX {
                    dxp[at as usize] += d;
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
