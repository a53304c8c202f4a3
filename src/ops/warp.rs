//! Bilinear sampling ("warping") of an image batch at per-pixel coordinates, differentiable with
//! respect to the coordinates (so the reprojection loss reaches the pose) and to the image.
//!
//! Coordinates are in pixel-index space: (u, v) = (column, row), pixel (i, j)'s centre is (i, j).
//! A tap outside the image reads 0 (zero padding, like `grid_sample(align_corners=True,
//! padding_mode="zeros")`).

use super::eltwise::{dispatch, Kernel, Real};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Samples `src` (B, C, H, W) at `u`, `v` (B, N each): the result is (B, C, N). Coordinates
/// (B, 1, H', W') give (B, C, H', W'), the coordinates' own unit channel replaced by the source's.
pub fn bilinear_sample(src: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    super::note(|| super::OpCall::Sample {
        src: src.dims().to_vec(),
        points: u.elem_count(),
    });
    if super::fast_ops() {
        bilinear_sample_fast(src, u, v)
    } else {
        bilinear_sample_plain(src, u, v)
    }
}

/// 1 where all four taps of (u, v) are inside a `w x h` image, else 0 (not differentiable).
pub fn inside_mask(u: &Tensor, v: &Tensor, w: usize, h: usize) -> Result<Tensor> {
    let (u, v) = (u.detach(), v.detach());
    let m = u
        .ge(0.0)?
        .mul(&u.le((w - 1) as f64)?)?
        .mul(&v.ge(0.0)?)?
        .mul(&v.le((h - 1) as f64)?)?;
    m.to_dtype(u.dtype())
}

/// The output shape for coordinates of shape `uv` (see `bilinear_sample`), if they have one.
fn sampled_shape(c: usize, uv: &[usize]) -> Option<Vec<usize>> {
    match *uv {
        [b, n] => Some(vec![b, c, n]),
        [b, 1, h, w] => Some(vec![b, c, h, w]),
        _ => None,
    }
}

/// Plain candle composition: four gathers weighted by the bilinear weights.
pub fn bilinear_sample_plain(src: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    if u.rank() == 4 {
        let (b, c) = (src.dim(0)?, src.dim(1)?);
        let flat = |t: &Tensor| t.reshape((b, t.elem_count() / b.max(1)));
        let out = bilinear_sample_plain(src, &flat(u)?, &flat(v)?)?;
        return match sampled_shape(c, u.dims()) {
            Some(dims) => out.reshape(dims),
            None => candle_core::bail!("bilinear_sample: coordinates {:?}", u.dims()),
        };
    }
    let (b, c, h, w) = src.dims4()?;
    let n = u.dim(1)?;
    let u0 = u.detach().floor()?;
    let v0 = v.detach().floor()?;
    let fu = (u - &u0)?;
    let fv = (v - &v0)?;
    let flat = src.reshape((b, c, h * w))?;
    let one_minus = |t: &Tensor| t.affine(-1.0, 1.0);
    let mut out: Option<Tensor> = None;
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let x = (&u0 + dx)?;
        let y = (&v0 + dy)?;
        let inside = inside_mask(&x, &y, w, h)?;
        let xi = x.clamp(0.0, (w - 1) as f64)?;
        let yi = y.clamp(0.0, (h - 1) as f64)?;
        let idx = (yi * w as f64 + xi)?
            .to_dtype(DType::U32)?
            .unsqueeze(1)?
            .broadcast_as((b, c, n))?
            .contiguous()?;
        let wx = if dx == 0.0 {
            one_minus(&fu)?
        } else {
            fu.clone()
        };
        let wy = if dy == 0.0 {
            one_minus(&fv)?
        } else {
            fv.clone()
        };
        let weight = (wx * wy)?.mul(&inside)?.unsqueeze(1)?;
        let tap = flat.gather(&idx, 2)?.broadcast_mul(&weight)?;
        out = Some(match out {
            None => tap,
            Some(acc) => (acc + tap)?,
        });
    }
    Ok(out.expect("four taps"))
}

/// The fast path regardless of the switch; plain candle for what it does not handle.
pub fn bilinear_sample_fast(src: &Tensor, u: &Tensor, v: &Tensor) -> Result<Tensor> {
    let ok = matches!(src.dtype(), DType::F32 | DType::F64)
        && u.dtype() == src.dtype()
        && v.dtype() == src.dtype()
        && src.device().is_cpu()
        && src.rank() == 4
        && sampled_shape(1, u.dims()).is_some()
        && u.dims() == v.dims()
        && u.dim(0)? == src.dim(0)?;
    if !ok {
        return bilinear_sample_plain(src, u, v);
    }
    src.contiguous()?
        .apply_op3(&u.contiguous()?, &v.contiguous()?, SampleOp)
}

/// The four taps of one coordinate: flat index (None when outside) and weight.
#[inline]
fn taps<T: Real>(u: T, v: T, w: usize, h: usize) -> ([Option<usize>; 4], [T; 4], T, T) {
    let (u0, v0) = (u.floor(), v.floor());
    let (fu, fv) = (u - u0, v - v0);
    let (x0, y0) = (u0.to_isize(), v0.to_isize());
    let at = |x: isize, y: isize| {
        (x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h)
            .then(|| y as usize * w + x as usize)
    };
    let (gu, gv) = (T::ONE - fu, T::ONE - fv);
    (
        [
            at(x0, y0),
            at(x0 + 1, y0),
            at(x0, y0 + 1),
            at(x0 + 1, y0 + 1),
        ],
        [gu * gv, fu * gv, gu * fv, fu * fv],
        fu,
        fv,
    )
}

fn fwd<T: Real>(src: &[T], u: &[T], v: &[T], (b, c, h, w): (usize, usize, usize, usize)) -> Vec<T> {
    let n = u.len() / b;
    let mut out = vec![T::ZERO; b * c * n];
    out.par_chunks_mut(c * n).enumerate().for_each(|(bi, o)| {
        let img = &src[bi * c * h * w..][..c * h * w];
        for p in 0..n {
            let (idx, wt, _, _) = taps(u[bi * n + p], v[bi * n + p], w, h);
            for ch in 0..c {
                let plane = &img[ch * h * w..][..h * w];
                let mut acc = T::ZERO;
                for k in 0..4 {
                    if let Some(i) = idx[k] {
                        acc += wt[k] * plane[i];
                    }
                }
                o[ch * n + p] = acc;
            }
        }
    });
    out
}

/// Gradients for (src, u, v) from the upstream gradient `g` (B, C, N).
fn bwd<T: Real>(
    src: &[T],
    u: &[T],
    v: &[T],
    g: &[T],
    (b, c, h, w): (usize, usize, usize, usize),
    want_src: bool,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let n = u.len() / b;
    let mut dsrc = if want_src {
        vec![T::ZERO; b * c * h * w]
    } else {
        Vec::new()
    };
    let mut du = vec![T::ZERO; b * n];
    let mut dv = vec![T::ZERO; b * n];
    // Without the source's gradient each image's share of it is empty; the zip below still pairs
    // images with their coordinates' gradients.
    let chunks: Vec<&mut [T]> = if want_src {
        dsrc.chunks_mut(c * h * w).collect()
    } else {
        (0..b).map(|_| <&mut [T]>::default()).collect()
    };
    chunks
        .into_par_iter()
        .zip(du.par_chunks_mut(n).zip(dv.par_chunks_mut(n)))
        .enumerate()
        .for_each(|(bi, (ds, (du, dv)))| {
            let img = &src[bi * c * h * w..][..c * h * w];
            let gb = &g[bi * c * n..][..c * n];
            for p in 0..n {
                let (idx, wt, fu, fv) = taps(u[bi * n + p], v[bi * n + p], w, h);
                let (gu, gv) = (T::ONE - fu, T::ONE - fv);
                let (mut su, mut sv) = (T::ZERO, T::ZERO);
                for ch in 0..c {
                    let go = gb[ch * n + p];
                    let plane = &img[ch * h * w..][..h * w];
                    let s = |k: usize| idx[k].map_or(T::ZERO, |i| plane[i]);
                    let (s00, s10, s01, s11) = (s(0), s(1), s(2), s(3));
                    su += go * (gv * (s10 - s00) + fv * (s11 - s01));
                    sv += go * (gu * (s01 - s00) + fu * (s11 - s10));
                    if want_src {
                        let dplane = &mut ds[ch * h * w..][..h * w];
                        for k in 0..4 {
                            if let Some(i) = idx[k] {
                                dplane[i] += wt[k] * go;
                            }
                        }
                    }
                }
                du[p] = su;
                dv[p] = sv;
            }
        });
    (dsrc, du, dv)
}

/// The kernels for `dispatch`: the source's (B, C, H, W); the backward's also B * N and whether
/// the source's gradient is wanted.
struct FwdKernel((usize, usize, usize, usize));
struct BwdKernel((usize, usize, usize, usize), usize, bool);

impl Kernel<3> for FwdKernel {
    fn run<T: Real>(&self, [s, u, v]: [&[T]; 3]) -> Vec<T> {
        fwd(s, u, v, self.0)
    }
}

impl Kernel<3> for BwdKernel {
    /// `uv` is u then v, each (B, N); the result is src's gradient (when wanted), then u's,
    /// then v's.
    fn run<T: Real>(&self, [s, uv, g]: [&[T]; 3]) -> Vec<T> {
        let (u, v) = uv.split_at(self.1);
        let (mut out, du, dv) = bwd(s, u, v, g, self.0, self.2);
        out.extend(du);
        out.extend(dv);
        out
    }
}

struct SampleOp;
/// (src, [u; v] stacked as (2, B, N), upstream gradient) -> the three gradients, packed into one
/// flat tensor (src's, then u's, then v's) that `SampleOp::bwd` splits. Without the source's
/// gradient (`SampleGrad(false)`: the source is data, as the reprojection loss's cues are), only
/// u's and v's: the source's would be a zero-filled image-sized buffer, scattered into and then
/// added into a gradient nothing reads.
struct SampleGrad(bool);

impl CustomOp3 for SampleOp {
    fn name(&self) -> &'static str {
        "fast-bilinear-sample"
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
        let (b, c, h, w) = l1.shape().dims4()?;
        let n = l2.shape().elem_count() / b.max(1);
        let out = dispatch(
            self.name(),
            [(s1, l1), (s2, l2), (s3, l3)],
            &FwdKernel((b, c, h, w)),
        )?;
        let dims = sampled_shape(c, l2.shape().dims()).expect("checked by bilinear_sample_fast");
        debug_assert_eq!(dims.iter().product::<usize>(), b * c * n);
        Ok((out, Shape::from(dims)))
    }
    fn bwd(
        &self,
        src: &Tensor,
        u: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = src.dims4()?;
        let uv = Tensor::stack(&[u, v], 0)?;
        let want_src = src.track_op();
        let packed = src.apply_op3_no_bwd(&uv, &g.contiguous()?, &SampleGrad(want_src))?;
        let (b, c, h, w) = dims;
        let n = u.elem_count() / b.max(1);
        let img = if want_src { b * c * h * w } else { 0 };
        let dsrc = if want_src {
            Some(packed.narrow(0, 0, img)?.reshape((b, c, h, w))?)
        } else {
            None
        };
        let du = packed.narrow(0, img, b * n)?.reshape(u.dims())?;
        let dv = packed.narrow(0, img + b * n, b * n)?.reshape(v.dims())?;
        Ok((dsrc, Some(du), Some(dv)))
    }
}

impl CustomOp3 for SampleGrad {
    fn name(&self) -> &'static str {
        "fast-bilinear-sample-grad"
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
        let b = l2.shape().dims()[1];
        let n = l2.shape().elem_count() / (2 * b.max(1));
        let out = dispatch(
            self.name(),
            [(s1, l1), (s2, l2), (s3, l3)],
            &BwdKernel(dims, b * n, self.0),
        )?;
        let (_, c, h, w) = dims;
        let img = if self.0 { b * c * h * w } else { 0 };
        Ok((out, Shape::from(img + 2 * b * n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn det(dims: &[usize], seed: u64, lo: f64, hi: f64, dtype: DType) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        let n: usize = dims.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
            })
            .collect();
        Tensor::from_vec(v, dims, &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    /// Coordinates spread over the image and 1.5 px beyond it (zero padding), away from
    /// integer values so the bilinear kinks do not meet the finite differences.
    fn coords(b: usize, n: usize, w: usize, h: usize, seed: u64, dtype: DType) -> (Tensor, Tensor) {
        let nudge = |t: Tensor| {
            let r = t.round().unwrap();
            let frac = (&t - &r).unwrap().abs().unwrap();
            // Push values within 0.05 of an integer to 0.1 from it.
            let near = frac.lt(0.05).unwrap().to_dtype(t.dtype()).unwrap();
            (t + (near * 0.1).unwrap()).unwrap()
        };
        (
            nudge(det(&[b, n], seed, -1.5, w as f64 + 0.5, dtype)),
            nudge(det(&[b, n], seed + 1, -1.5, h as f64 + 0.5, dtype)),
        )
    }

    fn grads(
        f: fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
        src: &Tensor,
        u: &Tensor,
        v: &Tensor,
        r: &Tensor,
    ) -> Vec<Tensor> {
        let (s, uu, vv) = (
            Var::from_tensor(src).unwrap(),
            Var::from_tensor(u).unwrap(),
            Var::from_tensor(v).unwrap(),
        );
        let y = f(s.as_tensor(), uu.as_tensor(), vv.as_tensor()).unwrap();
        let g = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        [s, uu, vv]
            .iter()
            .map(|x| g.get(x.as_tensor()).unwrap().clone())
            .collect()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        let s = b.abs().unwrap().max_all().unwrap();
        let (d, s) = (
            d.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap(),
            s.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap(),
        );
        d / s.max(1e-12)
    }

    #[test]
    fn fast_matches_plain_values_and_gradients() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            for (b, c, h, w, n) in [(1, 1, 5, 7, 9), (2, 3, 6, 4, 13), (3, 7, 9, 6, 20)] {
                let src = det(&[b, c, h, w], 3, -1.0, 1.0, dtype);
                let (u, v) = coords(b, n, w, h, 5, dtype);
                let r = det(&[b, c, n], 9, -1.0, 1.0, dtype);
                let yf = bilinear_sample_fast(&src, &u, &v).unwrap();
                let yp = bilinear_sample_plain(&src, &u, &v).unwrap();
                assert!(max_rel(&yf, &yp) < tol, "forward {dtype:?} {b}x{c}x{h}x{w}");
                let gf = grads(bilinear_sample_fast, &src, &u, &v, &r);
                let gp = grads(bilinear_sample_plain, &src, &u, &v, &r);
                for (k, (a, p)) in gf.iter().zip(&gp).enumerate() {
                    assert!(max_rel(a, p) < tol, "grad {k} {dtype:?} {b}x{c}x{h}x{w}");
                }
            }
        }
    }

    /// (B, 1, H', W') coordinates give (B, C, H', W'): the (B, N) result reshaped, gradients too.
    #[test]
    fn image_shaped_coordinates_give_image_shaped_samples() {
        let (b, c, h, w, (h2, w2)) = (2, 3, 6, 5, (3, 4));
        let src = det(&[b, c, h, w], 6, -1.0, 1.0, DType::F64);
        let (u, v) = coords(b, h2 * w2, w, h, 7, DType::F64);
        let r = det(&[b, c, h2 * w2], 8, -1.0, 1.0, DType::F64);
        let flat = grads(bilinear_sample_fast, &src, &u, &v, &r);
        let img = |t: &Tensor, c: usize| t.reshape((b, c, h2, w2)).unwrap();
        for f in [bilinear_sample_fast, bilinear_sample_plain] {
            let y = f(&src, &img(&u, 1), &img(&v, 1)).unwrap();
            assert_eq!(y.dims(), [b, c, h2, w2]);
            let y0 = f(&src, &u, &v).unwrap();
            assert_eq!(max_rel(&y.reshape((b, c, h2 * w2)).unwrap(), &y0), 0.0);
            let g = grads(f, &src, &img(&u, 1), &img(&v, 1), &img(&r, c));
            assert_eq!(g[1].dims(), [b, 1, h2, w2]);
            for (k, (a, p)) in g.iter().zip(&flat).enumerate() {
                assert!(
                    max_rel(&a.reshape(p.dims()).unwrap(), p) < 1e-12,
                    "grad {k}"
                );
            }
        }
    }

    #[test]
    fn untracked_source_skips_its_gradient_only() {
        let (b, c, h, w, n) = (2, 3, 6, 5, 11);
        let src = det(&[b, c, h, w], 6, -1.0, 1.0, DType::F64);
        let (u, v) = coords(b, n, w, h, 7, DType::F64);
        let r = det(&[b, c, n], 8, -1.0, 1.0, DType::F64);
        let tracked = grads(bilinear_sample_fast, &src, &u, &v, &r);
        let (uu, vv) = (Var::from_tensor(&u).unwrap(), Var::from_tensor(&v).unwrap());
        let y = bilinear_sample_fast(&src, uu.as_tensor(), vv.as_tensor()).unwrap();
        let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(&src).is_none(), "data source got a gradient");
        for (k, x) in [uu, vv].iter().enumerate() {
            let got = g.get(x.as_tensor()).unwrap();
            assert_eq!(max_rel(got, &tracked[1 + k]), 0.0, "coordinate {k}");
        }
    }

    #[test]
    fn coordinate_gradients_match_finite_differences() {
        let (b, c, h, w, n) = (2, 3, 6, 5, 11);
        let src = det(&[b, c, h, w], 1, -1.0, 1.0, DType::F64);
        let (u, v) = coords(b, n, w, h, 2, DType::F64);
        let r = det(&[b, c, n], 4, -1.0, 1.0, DType::F64);
        let g = grads(bilinear_sample_fast, &src, &u, &v, &r);
        let f = |u: &Tensor, v: &Tensor| -> f64 {
            (bilinear_sample_fast(&src, u, v).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let eps = 1e-6;
        for which in 0..2 {
            let base = if which == 0 { &u } else { &v };
            let vals = base.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let an = g[1 + which]
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            for i in 0..vals.len() {
                let mut p = vals.clone();
                let mut m = vals.clone();
                p[i] += eps;
                m[i] -= eps;
                let p = Tensor::from_vec(p, (b, n), &Device::Cpu).unwrap();
                let m = Tensor::from_vec(m, (b, n), &Device::Cpu).unwrap();
                let num = if which == 0 {
                    (f(&p, &v) - f(&m, &v)) / (2.0 * eps)
                } else {
                    (f(&u, &p) - f(&u, &m)) / (2.0 * eps)
                };
                assert!(
                    (num - an[i]).abs() < 1e-6,
                    "d/d{which}[{i}]: {num} vs {}",
                    an[i]
                );
            }
        }
    }

    #[test]
    fn integer_coordinates_read_pixels_and_outside_reads_zero() {
        let src = det(&[1, 2, 4, 5], 7, -1.0, 1.0, DType::F32);
        let u = Tensor::new(&[[2.0f32, 0.0, 4.0, -1.0, 5.0]], &Device::Cpu).unwrap();
        let v = Tensor::new(&[[1.0f32, 3.0, 0.0, 2.0, 2.0]], &Device::Cpu).unwrap();
        let y = bilinear_sample_fast(&src, &u, &v)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let s4 = src.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        for ch in 0..2 {
            assert_eq!(y[0][ch][0], s4[ch][1][2]);
            assert_eq!(y[0][ch][1], s4[ch][3][0]);
            assert_eq!(y[0][ch][2], s4[ch][0][4]);
            assert_eq!(y[0][ch][3], 0.0);
            assert_eq!(y[0][ch][4], 0.0);
        }
        let m = inside_mask(&u, &v, 5, 4).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(m[0], vec![1.0, 1.0, 1.0, 0.0, 0.0]);
    }
}
