//! The reprojection loss's whole per-pixel error as one op: the weighted L1 terms of `cue_l1`
//! plus `ssim_weight` times the mean SSIM dissimilarity over a range of channels (the RGB ones):
//! e[b, 0] = sum_c w_c |src_c - ref_c| + ssim_weight / |S| sum_{c in S} dssim(src_c, tgt_c).
//!
//! Composed of the two ops, the graph holds a narrow of the source to its RGB channels, that
//! narrow made contiguous, the SSIM map, its channel mean, the weighting and the sum: six nodes
//! of image size, each zero-filled and added into on the way back, and two gradients for the
//! source added together. Fused, the source gets one gradient, written once.
//!
//! The target is data in the loss: a tracked target sends the call to the composition, which
//! gives it its gradient.

use super::cue_l1::{self, CueL1};
use super::eltwise::{dispatch, fast_ok, Kernel, Real};
use super::ssim::{self, BACKWARD_SCRATCH, FORWARD_SCRATCH};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::ops::Range;

/// The L1 terms, and the SSIM term's weight and channels.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelError {
    pub l1: CueL1,
    pub ssim_weight: f64,
    pub ssim_channels: Range<usize>,
}

impl PixelError {
    fn check(&self, src: &Tensor) -> Result<()> {
        let c = src.dims4()?.1;
        if self.ssim_weight != 0.0 && (self.ssim_channels.is_empty() || self.ssim_channels.end > c)
        {
            bail!(
                "pixel_error: SSIM channels {:?} of {c} channels",
                self.ssim_channels
            );
        }
        Ok(())
    }
    /// The SSIM weight per channel (0 without an SSIM term).
    fn per_channel(&self) -> f64 {
        if self.ssim_weight == 0.0 {
            0.0
        } else {
            self.ssim_weight / self.ssim_channels.len() as f64
        }
    }
}

type CueL1Fn = fn(&Tensor, &Tensor, &Tensor, &CueL1) -> Result<Tensor>;
type SsimFn = fn(&Tensor, &Tensor) -> Result<Tensor>;

/// `cue_l1` plus the weighted channel mean of `ssim`, as separate ops.
fn compose(
    (src, tgt, depth_ref): (&Tensor, &Tensor, &Tensor),
    op: &PixelError,
    cue_l1: CueL1Fn,
    ssim: SsimFn,
) -> Result<Tensor> {
    let mut e = cue_l1(src, tgt, depth_ref, &op.l1)?;
    if op.ssim_weight != 0.0 {
        let (at, len) = (op.ssim_channels.start, op.ssim_channels.len());
        let d = ssim(&src.narrow(1, at, len)?, &tgt.narrow(1, at, len)?)?;
        e = (e + (d.mean_keepdim(1)? * op.ssim_weight)?)?;
    }
    Ok(e)
}

/// The plain composition: `cue_l1` plus the weighted channel mean of `ssim_dissimilarity`.
pub fn pixel_error_plain(
    src: &Tensor,
    tgt: &Tensor,
    depth_ref: &Tensor,
    op: &PixelError,
) -> Result<Tensor> {
    op.check(src)?;
    let plain_l1: CueL1Fn = cue_l1::cue_l1_plain;
    compose(
        (src, tgt, depth_ref),
        op,
        plain_l1,
        ssim::ssim_dissimilarity_plain,
    )
}

/// The fused op regardless of the switch; the composition of the fast parts where it does not
/// apply: other dtypes or devices, maps under 2x2 with SSIM, a tracked target.
pub fn pixel_error_fast(
    src: &Tensor,
    tgt: &Tensor,
    depth_ref: &Tensor,
    op: &PixelError,
) -> Result<Tensor> {
    op.check(src)?;
    let (_, _, h, w) = src.dims4()?;
    let small = op.ssim_weight != 0.0 && (h < 2 || w < 2);
    if small || tgt.track_op() || !fast_ok(&[src, tgt, depth_ref]) {
        let fast_l1: CueL1Fn = cue_l1::cue_l1_fast;
        return compose(
            (src, tgt, depth_ref),
            op,
            fast_l1,
            ssim::ssim_dissimilarity_fast,
        );
    }
    op.l1.check(src, tgt, depth_ref)?;
    src.contiguous()?.apply_op3(
        &tgt.contiguous()?,
        &depth_ref.contiguous()?,
        Fused(op.clone()),
    )
}

struct Fused(PixelError);
/// (src, tgt, [depth_ref; g] stacked on dim 1) -> flat [d src | d depth_ref]; no backward.
struct FusedGrad(PixelError);

struct ForwardKernel<'a>(&'a PixelError, usize, usize, usize);
struct BackwardKernel<'a>(&'a PixelError, usize, usize, usize);

impl Kernel<3> for ForwardKernel<'_> {
    fn run<T: Real>(&self, [s, t, d]: [&[T]; 3]) -> Vec<T> {
        let (op, c, h, w) = (self.0, self.1, self.2, self.3);
        let hw = h * w;
        let mut out = cue_l1::forward(&op.l1, s, t, d, c, hw);
        let scale = op.per_channel();
        if scale != 0.0 {
            out.par_chunks_mut(hw).enumerate().for_each_init(
                || vec![0.0f64; FORWARD_SCRATCH * hw],
                |buf, (b, o)| {
                    for ch in op.ssim_channels.clone() {
                        let at = (b * c + ch) * hw;
                        let (sp, tp) = (&s[at..][..hw], &t[at..][..hw]);
                        ssim::plane_forward(sp, tp, h, w, buf, |i, v| {
                            o[i] += T::from_f64(scale * v)
                        });
                    }
                },
            );
        }
        out
    }
}

impl Kernel<3> for BackwardKernel<'_> {
    /// `dg` is (B, 2, hw): per image its reference plane, then its gradient plane.
    fn run<T: Real>(&self, [s, t, dg]: [&[T]; 3]) -> Vec<T> {
        let (op, c, h, w) = (self.0, self.1, self.2, self.3);
        let hw = h * w;
        let (d, g) = cue_l1::unpack_planes(dg, hw);
        let mut out = cue_l1::backward(&op.l1, s, t, &d, &g, c, hw);
        let scale = op.per_channel();
        if scale != 0.0 {
            let n = d.len();
            out[..n * c]
                .par_chunks_mut(c * hw)
                .enumerate()
                .for_each_init(
                    || vec![0.0f64; BACKWARD_SCRATCH * hw],
                    |buf, (b, ds)| {
                        let gp = &g[b * hw..][..hw];
                        for ch in op.ssim_channels.clone() {
                            let at = (b * c + ch) * hw;
                            let planes = (&s[at..][..hw], &t[at..][..hw], gp);
                            let dxp = &mut ds[ch * hw..][..hw];
                            ssim::plane_backward(planes, scale, h, w, buf, dxp, None);
                        }
                    },
                );
        }
        out
    }
}

impl CustomOp3 for Fused {
    fn name(&self) -> &'static str {
        "fast-pixel-error"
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
        let k = ForwardKernel(&self.0, c, h, w);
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
        let (d_src, d_ref) = cue_l1::grads_via(src, tgt, depth_ref, g, &FusedGrad(self.0.clone()))?;
        let d_ref = (self.0.l1.depth_channel.is_some() && depth_ref.track_op()).then_some(d_ref);
        // The target is untracked here (`pixel_error_fast` sends a tracked one elsewhere).
        Ok((Some(d_src), None, d_ref))
    }
}

impl CustomOp3 for FusedGrad {
    fn name(&self) -> &'static str {
        "fast-pixel-error-grad"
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
        let k = BackwardKernel(&self.0, c, h, w);
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], &k)?;
        Ok((out, Shape::from(b * c * h * w + b * h * w)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{det, rel_err};
    use candle_core::{DType, Var};

    /// Seven channels as the loss's cues: SSIM on the first three, depth (L1 against the
    /// reference) in the middle, one channel weighted zero.
    fn op(c: usize, ssim_weight: f64) -> PixelError {
        let mut weights: Vec<f64> = (0..c).map(|i| 0.05 + 0.1 * i as f64).collect();
        weights[c - 1] = 0.0;
        PixelError {
            l1: CueL1 {
                weights,
                depth_channel: Some(c / 2),
            },
            ssim_weight,
            ssim_channels: 0..c.min(3),
        }
    }

    /// Output and the source's and reference's gradients of sum(e * r); the target is data
    /// (untracked).
    fn run(
        f: fn(&Tensor, &Tensor, &Tensor, &PixelError) -> Result<Tensor>,
        dims: [usize; 4],
        op: &PixelError,
    ) -> Result<[Tensor; 3]> {
        let [b, _, h, w] = dims;
        // Images near 0.5 with the target close to the source, so SSIM stays off its clamp.
        let s0 = det(&dims, 51, DType::F64)?.affine(0.3, 0.5)?;
        let t = ((&s0 * 0.7)? + det(&dims, 52, DType::F64)?.affine(0.1, 0.1)?)?;
        let s = Var::from_tensor(&s0)?;
        let d = Var::from_tensor(&det(&[b, 1, h, w], 53, DType::F64)?)?;
        let y = f(s.as_tensor(), &t, d.as_tensor(), op)?;
        let r = det(y.dims(), 54, DType::F64)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let get = |v: &Var| match g.get(v.as_tensor()) {
            Some(t) => Ok(t.clone()),
            None => v.as_tensor().zeros_like(),
        };
        Ok([y, get(&s)?, get(&d)?])
    }

    #[test]
    fn fused_matches_the_composition_on_odd_shapes() -> Result<()> {
        for dims in [[1usize, 3, 2, 2], [2, 7, 5, 3], [3, 5, 9, 4]] {
            for ssim_weight in [0.85, 0.0] {
                let op = op(dims[1], ssim_weight);
                let fast = run(pixel_error_fast, dims, &op)?;
                let plain = run(pixel_error_plain, dims, &op)?;
                for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                    let e = rel_err(f, p)?;
                    assert!(
                        e < 1e-12,
                        "{dims:?} ssim {ssim_weight} output {i}: error {e}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn gradient_matches_finite_differences() -> Result<()> {
        let dims = [2usize, 4, 3, 5];
        let op = op(4, 0.85);
        let grads = run(pixel_error_fast, dims, &op)?;
        let s = det(&dims, 51, DType::F64)?.affine(0.3, 0.5)?;
        let t = ((&s * 0.7)? + det(&dims, 52, DType::F64)?.affine(0.1, 0.1)?)?;
        let d = det(&[2, 1, 3, 5], 53, DType::F64)?;
        let r = det(&[2, 1, 3, 5], 54, DType::F64)?;
        let f = |s: &Tensor| -> Result<f64> {
            (pixel_error_fast(s, &t, &d, &op)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let eps = 1e-6;
        let sv = s.flatten_all()?.to_vec1::<f64>()?;
        let gs = grads[1].flatten_all()?.to_vec1::<f64>()?;
        for i in 0..sv.len() {
            let bump = |delta: f64| -> Result<Tensor> {
                let mut v = sv.clone();
                v[i] += delta;
                Tensor::from_vec(v, &dims, s.device())
            };
            let fd = (f(&bump(eps)?)? - f(&bump(-eps)?)?) / (2.0 * eps);
            assert!((fd - gs[i]).abs() < 1e-6, "src {i}: {fd} vs {}", gs[i]);
        }
        Ok(())
    }

    #[test]
    fn tracked_target_and_bad_channels() -> Result<()> {
        let dims = [2usize, 4, 3, 5];
        let op = op(4, 0.85);
        let s = det(&dims, 51, DType::F64)?.affine(0.3, 0.5)?;
        let t = Var::from_tensor(&det(&dims, 52, DType::F64)?.affine(0.3, 0.5)?)?;
        let d = det(&[2, 1, 3, 5], 53, DType::F64)?;
        // A tracked target takes the composition and gets the composition's gradient.
        let grad_of = |f: fn(&Tensor, &Tensor, &Tensor, &PixelError) -> Result<Tensor>| {
            f(&s, t.as_tensor(), &d, &op)?
                .sum_all()?
                .backward()
                .map(|g| g.get(t.as_tensor()).unwrap().clone())
        };
        let e = rel_err(&grad_of(pixel_error_fast)?, &grad_of(pixel_error_plain)?)?;
        assert!(e < 1e-12, "target gradient: error {e}");
        let bad = PixelError {
            ssim_channels: 2..5,
            ..op.clone()
        };
        assert!(pixel_error_fast(&s, t.as_tensor(), &d, &bad).is_err());
        Ok(())
    }
}
