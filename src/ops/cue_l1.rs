//! The L1 part of the reprojection loss's per-pixel error as one fused op:
//! out[b, 0, y, x] = sum_c w_c |src[b, c, y, x] - ref_c[b, y, x]|, where the reference is the
//! target's channel c, except for one optional channel (depth) whose reference is a separate
//! map (the point's depth in the source camera). The plain candle composition it replaces is
//! about a dozen elementwise ops forward and twice that backward, each a pass over the images.
//!
//! Gradient of |d| at d = 0: +1, as candle's own `abs` has it, so both paths agree exactly.

use super::eltwise::{dispatch, fast_ok, Kernel, Real, GRAIN};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Channel weights and which channel (if any) compares against the separate reference map.
#[derive(Clone, Debug, PartialEq)]
pub struct CueL1 {
    pub weights: Vec<f64>,
    pub depth_channel: Option<usize>,
}

impl CueL1 {
    pub(super) fn check(
        &self,
        src: &Tensor,
        tgt: &Tensor,
        depth_ref: &Tensor,
    ) -> Result<(usize, usize)> {
        let (b, c, h, w) = src.dims4()?;
        if tgt.dims() != src.dims() || depth_ref.dims() != [b, 1, h, w] {
            bail!(
                "cue_l1: shapes {:?}, {:?} and {:?} do not match (B, C, H, W), (B, C, H, W), (B, 1, H, W)",
                src.dims(),
                tgt.dims(),
                depth_ref.dims()
            );
        }
        if self.weights.len() != c || self.depth_channel.is_some_and(|d| d >= c) {
            bail!(
                "cue_l1: {} weights and depth channel {:?} for {c} channels",
                self.weights.len(),
                self.depth_channel
            );
        }
        Ok((c, h * w))
    }
}

/// The plain candle composition (what the loss runs with the switch off).
pub fn cue_l1_plain(src: &Tensor, tgt: &Tensor, depth_ref: &Tensor, op: &CueL1) -> Result<Tensor> {
    op.check(src, tgt, depth_ref)?;
    let mut out: Option<Tensor> = None;
    for (c, &wc) in op.weights.iter().enumerate() {
        if wc == 0.0 {
            continue;
        }
        let reference = if op.depth_channel == Some(c) {
            depth_ref.clone()
        } else {
            tgt.narrow(1, c, 1)?
        };
        let term = ((src.narrow(1, c, 1)? - reference)?.abs()? * wc)?;
        out = Some(match out {
            None => term,
            Some(o) => (o + term)?,
        });
    }
    match out {
        Some(o) => Ok(o),
        None => depth_ref.zeros_like(),
    }
}

/// The fast op regardless of the switch; plain candle where it does not apply.
pub fn cue_l1_fast(src: &Tensor, tgt: &Tensor, depth_ref: &Tensor, op: &CueL1) -> Result<Tensor> {
    op.check(src, tgt, depth_ref)?;
    if !fast_ok(&[src, tgt, depth_ref]) {
        return cue_l1_plain(src, tgt, depth_ref, op);
    }
    src.contiguous()?.apply_op3(
        &tgt.contiguous()?,
        &depth_ref.contiguous()?,
        Fused(op.clone()),
    )
}

/// (B, 2, hw) planes as two (B, hw) lists: per image the first plane, then the second.
pub(super) fn unpack_planes<T: Real>(dg: &[T], hw: usize) -> (Vec<T>, Vec<T>) {
    let (mut d, mut g) = (
        Vec::with_capacity(dg.len() / 2),
        Vec::with_capacity(dg.len() / 2),
    );
    for img in dg.chunks_exact(2 * hw) {
        d.extend_from_slice(&img[..hw]);
        g.extend_from_slice(&img[hw..]);
    }
    (d, g)
}

/// Runs a gradient op of (src, tgt, [depth_ref; g] stacked on dim 1) that returns the flat
/// [d src | d depth_ref], and splits that into the two gradients, (B, C, H, W) and (B, 1, H, W).
pub(super) fn grads_via(
    src: &Tensor,
    tgt: &Tensor,
    depth_ref: &Tensor,
    g: &Tensor,
    op: &impl CustomOp3,
) -> Result<(Tensor, Tensor)> {
    let (b, c, h, w) = src.dims4()?;
    // The reference map and the incoming gradient travel as one (B, 2, H, W) input.
    let dg = Tensor::cat(&[depth_ref, &g.contiguous()?], 1)?;
    let packed = src.apply_op3_no_bwd(tgt, &dg, op)?;
    let n = b * h * w;
    let d_src = packed.narrow(0, 0, n * c)?.reshape((b, c, h, w))?;
    let d_ref = packed.narrow(0, n * c, n)?.reshape((b, 1, h, w))?;
    Ok((d_src, d_ref))
}

struct Fused(CueL1);
/// (src, tgt, [depth_ref; g] stacked on dim 1) -> flat [d src | d depth_ref]; no backward.
struct FusedGrad(CueL1);

/// The reference plane of channel `c` of image `b`.
#[inline]
fn reference<'a, T>(
    op: &CueL1,
    c: usize,
    tgt_img: &'a [T],
    dref_img: &'a [T],
    hw: usize,
) -> &'a [T] {
    if op.depth_channel == Some(c) {
        dref_img
    } else {
        &tgt_img[c * hw..][..hw]
    }
}

fn abs<T: Real>(e: T) -> T {
    if e < T::ZERO {
        T::ZERO - e
    } else {
        e
    }
}

/// sign(e) with sign(0) = +1 (candle's `abs` gradient).
fn sign<T: Real>(e: T) -> T {
    if e < T::ZERO {
        T::ZERO - T::ONE
    } else {
        T::ONE
    }
}

/// Calls `f(image, first pixel, band)` over bands of `out`'s (B, hw) planes, in parallel.
fn bands<T: Real>(out: &mut [T], hw: usize, f: impl Fn(usize, usize, &mut [T]) + Sync) {
    let band = GRAIN.min(hw).max(1);
    out.par_chunks_mut(hw).enumerate().for_each(|(b, plane)| {
        plane
            .par_chunks_mut(band)
            .enumerate()
            .for_each(|(j, ob)| f(b, j * band, ob));
    });
}

pub(super) fn forward<T: Real>(
    op: &CueL1,
    s: &[T],
    t: &[T],
    d: &[T],
    c: usize,
    hw: usize,
) -> Vec<T> {
    let mut out = vec![T::ZERO; d.len()];
    bands(&mut out, hw, |b, at, ob| {
        let (si, ti, di) = (&s[b * c * hw..], &t[b * c * hw..], &d[b * hw..][..hw]);
        for (ch, &wc) in op.weights.iter().enumerate() {
            if wc == 0.0 {
                continue;
            }
            let wc = T::from_f64(wc);
            let sp = &si[ch * hw + at..][..ob.len()];
            let rp = &reference(op, ch, ti, di, hw)[at..][..ob.len()];
            for ((o, &sv), &rv) in ob.iter_mut().zip(sp).zip(rp) {
                *o += wc * abs(sv - rv);
            }
        }
    });
    out
}

/// Flat [d src (B, C, hw) | d depth_ref (B, hw)] from the incoming gradient `g` (B, hw).
pub(super) fn backward<T: Real>(
    op: &CueL1,
    s: &[T],
    t: &[T],
    d: &[T],
    g: &[T],
    c: usize,
    hw: usize,
) -> Vec<T> {
    let n = d.len();
    let mut out = vec![T::ZERO; n * c + n];
    let (ds, dd) = out.split_at_mut(n * c);
    // Source channels: one (image, channel) plane per task.
    ds.par_chunks_mut(hw).enumerate().for_each(|(bc, plane)| {
        let (b, ch) = (bc / c, bc % c);
        let wc = op.weights[ch];
        if wc == 0.0 {
            return;
        }
        let wc = T::from_f64(wc);
        let sp = &s[bc * hw..][..hw];
        let rp = reference(op, ch, &t[b * c * hw..], &d[b * hw..][..hw], hw);
        let gp = &g[b * hw..][..hw];
        for (((o, &sv), &rv), &gv) in plane.iter_mut().zip(sp).zip(rp).zip(gp) {
            *o = wc * sign(sv - rv) * gv;
        }
    });
    if let Some(dc) = op.depth_channel {
        let wd = T::from_f64(op.weights[dc]);
        dd.par_chunks_mut(hw).enumerate().for_each(|(b, plane)| {
            let sp = &s[(b * c + dc) * hw..][..hw];
            let (dp, gp) = (&d[b * hw..][..hw], &g[b * hw..][..hw]);
            for (((o, &sv), &rv), &gv) in plane.iter_mut().zip(sp).zip(dp).zip(gp) {
                *o = T::ZERO - wd * sign(sv - rv) * gv;
            }
        });
    }
    out
}

/// The kernels for `dispatch`: (op, channels, pixels per plane).
struct ForwardKernel<'a>(&'a CueL1, usize, usize);
struct BackwardKernel<'a>(&'a CueL1, usize, usize);

impl Kernel<3> for ForwardKernel<'_> {
    fn run<T: Real>(&self, [s, t, d]: [&[T]; 3]) -> Vec<T> {
        forward(self.0, s, t, d, self.1, self.2)
    }
}

impl Kernel<3> for BackwardKernel<'_> {
    /// `dg` is (B, 2, hw): per image its reference plane, then its gradient plane.
    fn run<T: Real>(&self, [s, t, dg]: [&[T]; 3]) -> Vec<T> {
        let hw = self.2;
        let (d, g) = unpack_planes(dg, hw);
        backward(self.0, s, t, &d, &g, self.1, hw)
    }
}

impl CustomOp3 for Fused {
    fn name(&self) -> &'static str {
        "fast-cue-l1"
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
        let k = ForwardKernel(&self.0, c, h * w);
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], &k)?;
        Ok((out, Shape::from((b, 1, h, w))))
    }
    fn bwd(
        &self,
        src: &Tensor,
        tgt: &Tensor,
        depth_ref: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = src.dim(1)?;
        let (d_src, d_ref) = grads_via(src, tgt, depth_ref, g, &FusedGrad(self.0.clone()))?;
        // The target is data in the loss; should it be tracked, its gradient is minus the
        // source's on every channel it is the reference of.
        let d_tgt = if tgt.track_op() {
            let keep: Vec<f64> = (0..c)
                .map(|ch| {
                    if self.0.depth_channel == Some(ch) {
                        0.0
                    } else {
                        -1.0
                    }
                })
                .collect();
            let keep = Tensor::from_vec(keep, (1, c, 1, 1), src.device())?.to_dtype(src.dtype())?;
            Some(d_src.broadcast_mul(&keep)?)
        } else {
            None
        };
        let d_ref = if self.0.depth_channel.is_some() {
            Some(d_ref)
        } else {
            None
        };
        Ok((Some(d_src), d_tgt, d_ref))
    }
}

impl CustomOp3 for FusedGrad {
    fn name(&self) -> &'static str {
        "fast-cue-l1-grad"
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
        let hw = h * w;
        let k = BackwardKernel(&self.0, c, hw);
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], &k)?;
        Ok((out, Shape::from(b * c * hw + b * hw)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{det, rel_err};
    use candle_core::{DType, Var};

    fn op(c: usize) -> CueL1 {
        // Uneven weights, one channel switched off, the depth channel in the middle.
        let mut w: Vec<f64> = (0..c).map(|i| 0.05 + 0.1 * i as f64).collect();
        w[c - 1] = 0.0;
        CueL1 {
            weights: w,
            depth_channel: Some(c / 2),
        }
    }

    /// Output and the three gradients of sum(cue_l1(s, t, d) * r), all inputs tracked.
    fn run(
        f: fn(&Tensor, &Tensor, &Tensor, &CueL1) -> Result<Tensor>,
        dims: [usize; 4],
        op: &CueL1,
    ) -> Result<[Tensor; 4]> {
        let [b, _, h, w] = dims;
        let s = Var::from_tensor(&det(&dims, 21, DType::F64)?)?;
        let t = Var::from_tensor(&det(&dims, 22, DType::F64)?)?;
        let d = Var::from_tensor(&det(&[b, 1, h, w], 23, DType::F64)?)?;
        let y = f(s.as_tensor(), t.as_tensor(), d.as_tensor(), op)?;
        let r = det(y.dims(), 24, DType::F64)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        // An input the output does not depend on (the reference map without a depth channel)
        // gets no gradient from either path: compare zeros then.
        let get = |v: &Var| match g.get(v.as_tensor()) {
            Some(t) => Ok(t.clone()),
            None => v.as_tensor().zeros_like(),
        };
        Ok([y, get(&s)?, get(&t)?, get(&d)?])
    }

    #[test]
    fn fast_matches_plain_forward_and_gradients_on_odd_shapes() -> Result<()> {
        for dims in [[1usize, 3, 1, 1], [2, 7, 5, 3], [3, 5, 9, 4]] {
            for depth_channel in [Some(dims[1] / 2), None] {
                let op = CueL1 {
                    depth_channel,
                    ..op(dims[1])
                };
                let fast = run(cue_l1_fast, dims, &op)?;
                let plain = run(cue_l1_plain, dims, &op)?;
                for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                    let e = rel_err(f, p)?;
                    assert!(
                        e < 1e-12,
                        "{dims:?} {depth_channel:?} output {i}: error {e}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn gradient_matches_finite_differences() -> Result<()> {
        let dims = [2usize, 4, 3, 5];
        let op = op(4);
        let grads = run(cue_l1_fast, dims, &op)?;
        let s = det(&dims, 21, DType::F64)?;
        let t = det(&dims, 22, DType::F64)?;
        let d = det(&[2, 1, 3, 5], 23, DType::F64)?;
        let r = det(&[2, 1, 3, 5], 24, DType::F64)?;
        let f = |s: &Tensor, d: &Tensor| -> Result<f64> {
            (cue_l1_fast(s, &t, d, &op)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let eps = 1e-6;
        let sv = s.flatten_all()?.to_vec1::<f64>()?;
        let gs = grads[1].flatten_all()?.to_vec1::<f64>()?;
        for i in (0..sv.len()).step_by(7) {
            let bump = |delta: f64| -> Result<Tensor> {
                let mut v = sv.clone();
                v[i] += delta;
                Tensor::from_vec(v, &dims, s.device())
            };
            let fd = (f(&bump(eps)?, &d)? - f(&bump(-eps)?, &d)?) / (2.0 * eps);
            assert!((fd - gs[i]).abs() < 1e-6, "src {i}: {fd} vs {}", gs[i]);
        }
        let dv = d.flatten_all()?.to_vec1::<f64>()?;
        let gd = grads[3].flatten_all()?.to_vec1::<f64>()?;
        for i in 0..dv.len() {
            let bump = |delta: f64| -> Result<Tensor> {
                let mut v = dv.clone();
                v[i] += delta;
                Tensor::from_vec(v, (2, 1, 3, 5), s.device())
            };
            let fd = (f(&s, &bump(eps)?)? - f(&s, &bump(-eps)?)?) / (2.0 * eps);
            assert!((fd - gd[i]).abs() < 1e-6, "depth {i}: {fd} vs {}", gd[i]);
        }
        Ok(())
    }

    #[test]
    fn mismatched_shapes_are_an_error() {
        let dev = candle_core::Device::Cpu;
        let s = Tensor::zeros((1, 3, 4, 4), DType::F32, &dev).unwrap();
        let d = Tensor::zeros((1, 1, 4, 5), DType::F32, &dev).unwrap();
        assert!(cue_l1_fast(&s, &s, &d, &op(3)).is_err());
        let d = Tensor::zeros((1, 1, 4, 4), DType::F32, &dev).unwrap();
        let two = CueL1 {
            weights: vec![1.0, 1.0],
            depth_channel: None,
        };
        assert!(cue_l1_fast(&s, &s, &d, &two).is_err());
    }
}
