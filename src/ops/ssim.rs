//! SSIM dissimilarity (1 - SSIM) / 2, clamped to [0, 1], per pixel and channel over reflect-padded
//! 3x3 windows (Monodepth2's SSIM, the paper's RGB term): a fused op (the window statistics as
//! separable box sums per plane, then the index; the backward back through the box's adjoint) and
//! the plain candle composition it is tested against.
//!
//! Backward: with per-window means mx, my and second moments Exx, Eyy, Exy,
//! S = A B / (C D), A = 2 mx my + c1, B = 2 (Exy - mx my) + c2, C = mx^2 + my^2 + c1,
//! D = Exx - mx^2 + Eyy - my^2 + c2; each window's gradient with respect to its five statistics
//! goes back to the pixels it averaged through the adjoint of the reflect-padded box.

use super::eltwise::{dispatch, fast_ok, Kernel, Real};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// Reflect-padded 3x3 box mean of (B, C, H, W), plain candle.
fn box3(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let x = Tensor::cat(&[x.narrow(2, 1, 1)?, x.clone(), x.narrow(2, h - 2, 1)?], 2)?;
    let rows = ((x.narrow(2, 0, h)? + x.narrow(2, 1, h)?)? + x.narrow(2, 2, h)?)?;
    let x = Tensor::cat(
        &[
            rows.narrow(3, 1, 1)?,
            rows.clone(),
            rows.narrow(3, w - 2, 1)?,
        ],
        3,
    )?;
    let s = ((x.narrow(3, 0, w)? + x.narrow(3, 1, w)?)? + x.narrow(3, 2, w)?)?;
    s.affine(1.0 / 9.0, 0.0)
}

/// The plain candle composition (what `ssim_dissimilarity` runs with the switch off).
pub fn ssim_dissimilarity_plain(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let (mx, my) = (box3(x)?, box3(y)?);
    let (mx2, my2, mxy) = (mx.sqr()?, my.sqr()?, (&mx * &my)?);
    let sx = (box3(&x.sqr()?)? - &mx2)?;
    let sy = (box3(&y.sqr()?)? - &my2)?;
    let sxy = (box3(&(x * y)?)? - &mxy)?;
    let num = (mxy.affine(2.0, C1)? * sxy.affine(2.0, C2)?)?;
    let den = ((mx2 + my2)?.affine(1.0, C1)? * (sx + sy)?.affine(1.0, C2)?)?;
    (num / den)?.affine(-0.5, 0.5)?.clamp(0.0, 1.0)
}

/// The fast op regardless of the switch; plain candle where it does not apply (other dtypes or
/// devices, maps under 2x2, shape mismatches, which then read as candle's own errors).
pub fn ssim_dissimilarity_fast(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let ok = fast_ok(&[x, y])
        && x.dims() == y.dims()
        && matches!(x.dims4(), Ok((_, _, h, w)) if h >= 2 && w >= 2);
    if !ok {
        return ssim_dissimilarity_plain(x, y);
    }
    x.contiguous()?.apply_op2(&y.contiguous()?, Ssim)
}

/// 1-D reflect-padded sum of three along a row of `n` >= 2: out[i] = v[i-1] + v[i] + v[i+1],
/// with v[-1] = v[1] and v[n] = v[n-2]; strided so that it also runs down columns.
#[inline(always)]
fn sum3(v: &[f64], out: &mut [f64], n: usize, stride: usize) {
    let at = |i: usize| v[i * stride];
    out[0] = at(1) + at(0) + at(1);
    for i in 1..n - 1 {
        out[i * stride] = at(i - 1) + at(i) + at(i + 1);
    }
    out[(n - 1) * stride] = at(n - 2) + at(n - 1) + at(n - 2);
}

/// The adjoint of `sum3`: a[j] = g[j-1] + g[j] + g[j+1] (each inside the row), plus g[0] once
/// more at j = 1 and g[n-1] once more at j = n-2 (the reflected taps).
#[inline(always)]
fn sum3_adjoint(g: &[f64], a: &mut [f64], n: usize, stride: usize) {
    let at = |i: usize| g[i * stride];
    for j in 0..n {
        let mut s = at(j);
        if j >= 1 {
            s += at(j - 1);
        }
        if j + 1 < n {
            s += at(j + 1);
        }
        a[j * stride] = s;
    }
    a[stride] += at(0);
    a[(n - 2) * stride] += at(n - 1);
}

/// The reflect-padded 3x3 box SUM of an (h, w) plane (rows, then columns; `tmp` is scratch).
fn box_sum(v: &[f64], out: &mut [f64], tmp: &mut [f64], h: usize, w: usize) {
    for (src, dst) in v.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        sum3(src, dst, w, 1);
    }
    // Down the columns, a whole row at a time so the adds run along contiguous rows.
    let row = |r: usize| &tmp[r * w..][..w];
    for r in 0..h {
        let (up, down) = match r {
            0 => (1, 1),
            _ if r == h - 1 => (h - 2, h - 2),
            _ => (r - 1, r + 1),
        };
        for (((o, &a), &b), &c) in out[r * w..][..w]
            .iter_mut()
            .zip(row(up))
            .zip(row(r))
            .zip(row(down))
        {
            *o = a + b + c;
        }
    }
}

/// The adjoint of `box_sum`.
fn box_sum_adjoint(g: &[f64], out: &mut [f64], tmp: &mut [f64], h: usize, w: usize) {
    for c in 0..w {
        sum3_adjoint(&g[c..], &mut tmp[c..], h, w);
    }
    for (src, dst) in tmp.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
        sum3_adjoint(src, dst, w, 1);
    }
}

/// One plane's window statistics as five maps, each the 3x3 box mean of x, y, x^2, y^2, xy:
/// `m` holds [mx | my | Exx | Eyy | Exy], each h * w long. Separable box sums along contiguous
/// rows, in f64: the variances Exx - mx^2 cancel, and in f32 that cost 1e-5 of the index. They
/// replaced a 3x3 window per pixel, with reflect arithmetic per tap.
fn plane_stats<T: Real>(x: &[T], y: &[T], h: usize, w: usize, m: &mut [f64], tmp: &mut [f64]) {
    let n = h * w;
    let (prod, rest) = tmp.split_at_mut(n);
    let ninth = 1.0 / 9.0;
    for k in 0..5 {
        for (i, p) in prod.iter_mut().enumerate() {
            let (a, b) = (x[i].to_f64(), y[i].to_f64());
            *p = match k {
                0 => a,
                1 => b,
                2 => a * a,
                3 => b * b,
                _ => a * b,
            };
        }
        let out = &mut m[k * n..][..n];
        box_sum(prod, out, &mut rest[..n], h, w);
        for v in out.iter_mut() {
            *v *= ninth;
        }
    }
}

/// (A, B, C, D) of the index from one pixel's window statistics.
#[inline(always)]
fn terms(mx: f64, my: f64, exx: f64, eyy: f64, exy: f64) -> (f64, f64, f64, f64) {
    (
        2.0 * mx * my + C1,
        2.0 * (exy - mx * my) + C2,
        mx * mx + my * my + C1,
        exx - mx * mx + eyy - my * my + C2,
    )
}

/// f64 scratch planes that `plane_forward` needs.
pub(super) const FORWARD_SCRATCH: usize = 7;
/// f64 scratch planes that `plane_backward` needs.
pub(super) const BACKWARD_SCRATCH: usize = 11;

/// The dissimilarity of one plane pair: `emit(i, value)` per pixel. `buf` holds
/// `FORWARD_SCRATCH` planes.
pub(super) fn plane_forward<T: Real>(
    xp: &[T],
    yp: &[T],
    h: usize,
    w: usize,
    buf: &mut [f64],
    mut emit: impl FnMut(usize, f64),
) {
    let n = h * w;
    let (m, tmp) = buf.split_at_mut(5 * n);
    plane_stats(xp, yp, h, w, m, tmp);
    for i in 0..n {
        let (a, b, c, d) = terms(m[i], m[n + i], m[2 * n + i], m[3 * n + i], m[4 * n + i]);
        emit(i, (0.5 - 0.5 * a * b / (c * d)).clamp(0.0, 1.0));
    }
}

fn forward<T: Real>(x: &[T], y: &[T], h: usize, w: usize) -> Vec<T> {
    let n = h * w;
    let mut out = vec![T::ZERO; x.len()];
    out.par_chunks_mut(n).enumerate().for_each_init(
        || vec![0.0f64; FORWARD_SCRATCH * n],
        |buf, (pl, o)| {
            let (xp, yp) = (&x[pl * n..][..n], &y[pl * n..][..n]);
            plane_forward(xp, yp, h, w, buf, |i, v| o[i] = T::from_f64(v));
        },
    );
    out
}

/// Adds the gradient of sum_i scale g[i] dissim[i] over one plane pair to `dxp` (and `dyp`):
/// each pixel's gradient with respect to its window's five statistics (zero where the output is
/// clamped), taken back through the box mean's adjoint to the pixels the window averaged.
/// `buf` holds `BACKWARD_SCRATCH` planes.
#[allow(clippy::too_many_arguments)]
pub(super) fn plane_backward<T: Real>(
    (xp, yp, gp): (&[T], &[T], &[T]),
    scale: f64,
    h: usize,
    w: usize,
    buf: &mut [f64],
    dxp: &mut [T],
    dyp: Option<&mut [T]>,
) {
    let n = h * w;
    let (m, rest) = buf.split_at_mut(5 * n);
    let (wg, tmp) = rest.split_at_mut(4 * n);
    plane_stats(xp, yp, h, w, m, tmp);
    // Window gradients with respect to mx, my, Exx (= Eyy's), Exy.
    for i in 0..n {
        let (mx, my) = (m[i], m[n + i]);
        let (a, b, c, d) = terms(mx, my, m[2 * n + i], m[3 * n + i], m[4 * n + i]);
        let idx = a * b / (c * d);
        let v = 0.5 - 0.5 * idx;
        let live = v > 0.0 && v < 1.0; // clamped: no gradient
        let up = if live {
            -0.5 * scale * gp[i].to_f64()
        } else {
            0.0
        };
        let (da, db) = (b / (c * d), a / (c * d));
        let (dc, dd) = (-idx / c, -idx / d);
        wg[i] = up * (2.0 * my * (da - db) + 2.0 * mx * (dc - dd));
        wg[n + i] = up * (2.0 * mx * (da - db) + 2.0 * my * (dc - dd));
        wg[2 * n + i] = up * dd;
        wg[3 * n + i] = up * 2.0 * db;
    }
    // Back through the box: each map's adjoint, in place of the map.
    let (plane, work) = tmp.split_at_mut(n);
    for k in 0..4 {
        let map = &mut wg[k * n..][..n];
        box_sum_adjoint(map, plane, &mut work[..n], h, w);
        map.copy_from_slice(plane);
    }
    let e = |k: usize| (wg[k], wg[n + k], wg[2 * n + k], wg[3 * n + k]);
    for k in 0..n {
        let (a, b) = (xp[k].to_f64(), yp[k].to_f64());
        let (e0, _, e2, e3) = e(k);
        dxp[k] += T::from_f64((e0 + 2.0 * a * e2 + b * e3) / 9.0);
    }
    if let Some(dyp) = dyp {
        for k in 0..n {
            let (a, b) = (xp[k].to_f64(), yp[k].to_f64());
            let (_, e1, e2, e3) = e(k);
            dyp[k] += T::from_f64((e1 + 2.0 * b * e2 + a * e3) / 9.0);
        }
    }
}

/// Gradients (dx, dy) packed one after the other.
fn backward<T: Real>(x: &[T], y: &[T], g: &[T], h: usize, w: usize) -> Vec<T> {
    let n = h * w;
    let mut out = vec![T::ZERO; 2 * x.len()];
    let (dx, dy) = out.split_at_mut(x.len());
    dx.par_chunks_mut(n)
        .zip(dy.par_chunks_mut(n))
        .enumerate()
        .for_each_init(
            || vec![0.0f64; BACKWARD_SCRATCH * n],
            |buf, (pl, (dxp, dyp))| {
                let planes = (&x[pl * n..][..n], &y[pl * n..][..n], &g[pl * n..][..n]);
                plane_backward(planes, 1.0, h, w, buf, dxp, Some(dyp));
            },
        );
    out
}

/// The two kernels for `dispatch`, over (H, W) planes.
struct Forward {
    h: usize,
    w: usize,
}
struct Backward {
    h: usize,
    w: usize,
}
impl Kernel<2> for Forward {
    fn run<T: Real>(&self, [x, y]: [&[T]; 2]) -> Vec<T> {
        forward(x, y, self.h, self.w)
    }
}
impl Kernel<3> for Backward {
    fn run<T: Real>(&self, [x, y, g]: [&[T]; 3]) -> Vec<T> {
        backward(x, y, g, self.h, self.w)
    }
}

struct Ssim;
/// (x, y, dOut) -> [dx; dy]; no backward of its own.
struct SsimGrad;

impl CustomOp2 for Ssim {
    fn name(&self) -> &'static str {
        "fast-ssim"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = l1.shape().dims4()?;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], &Forward { h, w })?;
        Ok((out, l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        y: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(y, &g.contiguous()?, &SsimGrad)?;
        let dx = packed.get(0)?;
        let dy = if y.track_op() {
            Some(packed.get(1)?)
        } else {
            None
        };
        Ok((Some(dx), dy))
    }
}

impl CustomOp3 for SsimGrad {
    fn name(&self) -> &'static str {
        "fast-ssim-grad"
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
        let dims = l1.shape().dims4()?;
        let (_, _, h, w) = dims;
        let out = dispatch(
            self.name(),
            [(s1, l1), (s2, l2), (s3, l3)],
            &Backward { h, w },
        )?;
        let (b, c, _, _) = dims;
        Ok((out, Shape::from((2, b, c, h, w))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{det, rel_err};
    use candle_core::{DType, Var};

    /// Smooth-ish random images whose SSIM stays away from the clamp, odd shapes.
    fn pair(dims: &[usize], dtype: DType) -> Result<(Tensor, Tensor)> {
        let x = (det(dims, 11, dtype)?.affine(0.3, 0.5))?;
        let y = ((&x * 0.7)? + det(dims, 12, dtype)?.affine(0.1, 0.1)?)?;
        Ok((x, y))
    }

    #[test]
    fn fast_matches_plain_forward_and_gradients() -> Result<()> {
        for dims in [[1usize, 1, 2, 2], [2, 3, 5, 7], [1, 3, 9, 4]] {
            let (x, y) = pair(&dims, DType::F64)?;
            let (xv, yv) = (Var::from_tensor(&x)?, Var::from_tensor(&y)?);
            let r = det(&dims, 13, DType::F64)?;
            let run = |f: fn(&Tensor, &Tensor) -> Result<Tensor>| -> Result<[Tensor; 3]> {
                let d = f(xv.as_tensor(), yv.as_tensor())?;
                let g = (&d * &r)?.sum_all()?.backward()?;
                Ok([
                    d,
                    g.get(xv.as_tensor()).unwrap().clone(),
                    g.get(yv.as_tensor()).unwrap().clone(),
                ])
            };
            let (fast, plain) = (
                run(ssim_dissimilarity_fast)?,
                run(ssim_dissimilarity_plain)?,
            );
            for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                let e = rel_err(f, p)?;
                assert!(e < 1e-10, "{dims:?} output {i}: relative error {e}");
            }
            // f32 agrees with f64 closely.
            let d32 = ssim_dissimilarity_fast(&x.to_dtype(DType::F32)?, &y.to_dtype(DType::F32)?)?;
            let e = rel_err(&d32.to_dtype(DType::F64)?, &fast[0])?;
            assert!(e < 1e-5, "{dims:?} f32: relative error {e}");
        }
        Ok(())
    }

    #[test]
    fn gradient_matches_finite_differences() -> Result<()> {
        let dims = [1usize, 2, 4, 5];
        let (x, y) = pair(&dims, DType::F64)?;
        let r = det(&dims, 14, DType::F64)?;
        let loss = |x: &Tensor| -> Result<f64> {
            (ssim_dissimilarity_fast(x, &y)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let xv = Var::from_tensor(&x)?;
        let g = (ssim_dissimilarity_fast(xv.as_tensor(), &y)? * &r)?
            .sum_all()?
            .backward()?;
        let analytic = g
            .get(xv.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f64>()?;
        let base = x.flatten_all()?.to_vec1::<f64>()?;
        let eps = 1e-6;
        for (k, a) in analytic.iter().enumerate() {
            let (mut p, mut m) = (base.clone(), base.clone());
            p[k] += eps;
            m[k] -= eps;
            let t = |v: Vec<f64>| Tensor::from_vec(v, &dims, x.device());
            let fd = (loss(&t(p)?)? - loss(&t(m)?)?) / (2.0 * eps);
            assert!(
                (fd - a).abs() < 1e-6 * (1.0 + fd.abs()),
                "entry {k}: {a} vs {fd}"
            );
        }
        // The target is data here: it gets no gradient.
        assert!(g.get(&y).is_none());
        Ok(())
    }

    #[test]
    fn box_filter_is_a_reflect_padded_mean() {
        let dev = candle_core::Device::Cpu;
        let v: Vec<f64> = (0..20).map(|i| (i * i % 7) as f64).collect();
        let x = Tensor::from_vec(v.clone(), (1, 1, 4, 5), &dev).unwrap();
        let b = box3(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let refl = |i: isize, n: isize| {
            if i < 0 {
                -i
            } else if i >= n {
                2 * n - 2 - i
            } else {
                i
            }
        };
        for y in 0..4isize {
            for xx in 0..5isize {
                let mut s = 0.0;
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        s += v[(refl(y + dy, 4) * 5 + refl(xx + dx, 5)) as usize];
                    }
                }
                assert!((b[(y * 5 + xx) as usize] - s / 9.0).abs() < 1e-12);
            }
        }
    }
}
