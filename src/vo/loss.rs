//! The unsupervised reprojection loss (paper eqs. 3 and 5, Monodepth2's per-pixel minimum and
//! auto-masking): the target frame's pixels are back-projected with its SENSOR depth, moved by the
//! predicted pose into each source frame (t-1, t+1) and compared with the source's cues there.
//!
//! Per pixel and source: 0.15 L1 + 0.85 SSIM (3x3) on RGB, plus L1 on depth and on the vertical
//! edges (weights 1.0). The depth term compares the source's depth reading with the point's
//! depth in the source camera (not the target's reading: those differ by the motion itself).
//! A pixel counts where the target depth exceeds `min_depth_m`; a source counts for it where the
//! warp lands inside the image, in front of the camera and on a valid source depth reading.

use super::cues::{self, CueSet, CUE_CHANNELS};
use super::geometry::{reproject, MotionBatch, PixelRays};
use crate::ops;
use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// The reconstruction cues (ablation axis): rgb, rgbd or rgbd+e.
    pub cues: CueSet,
    pub rgb_l1: f64,
    pub rgb_ssim: f64,
    pub depth: f64,
    pub edge: f64,
    pub min_depth_m: f64,
    /// Per-pixel minimum over the sources (false: their valid mean).
    pub min_reprojection: bool,
    /// The unwarped sources compete in the minimum (Monodepth2 auto-masking).
    pub automask: bool,
    /// Sigma of the vertical-edge filter in pixels.
    pub edge_sigma: f32,
    /// Scales of the loss: 1 = full resolution only; k adds k-1 levels, each half the size of the
    /// one before (2x2 means of the cue images). Coarse levels widen the basin of the pose.
    pub scales: usize,
    /// CP-Net only, not in the paper (0 = off): the floor, in bins, under the standard deviation
    /// of each LM probability volume (see `volume_spread_penalty`).
    pub volume_std_floor_bins: f64,
    /// CP-Net only, not in the paper (0 = off): a ceiling, in bins, over the same standard
    /// deviation, so that the volumes carry the step's uncertainty instead of staying near
    /// uniform over the whole bin range (see `volume_spread_penalty`).
    pub volume_std_ceiling_bins: f64,
    /// The weight of the floor's and the ceiling's hinges.
    pub volume_std_weight: f64,
    /// `supervision = "distilled"` only: the weight of the error against the teacher's motions
    /// (L1, plus the bins' cross-entropy for CP-Net) beside the reprojection loss.
    pub distill: f64,
    /// The weight of the L1 term (metres, radians) inside that label loss, against CP-Net's
    /// cross-entropy over its bins (nats); the supervised baseline's loss uses it too. At 1 the
    /// cross-entropy (about 8 nats over the three heads) outweighs the L1 (about 0.1) some 80x,
    /// so the expectation is trained at the bins' posterior mean, not at the error's median.
    pub label_l1: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            cues: CueSet::RgbdEdge,
            rgb_l1: 0.15,
            rgb_ssim: 0.85,
            depth: 1.0,
            edge: 1.0,
            min_depth_m: 0.1,
            min_reprojection: true,
            automask: true,
            edge_sigma: 1.0,
            scales: 1,
            volume_std_floor_bins: 0.0,
            volume_std_ceiling_bins: 0.0,
            volume_std_weight: 0.0,
            distill: 1.0,
            label_l1: 1.0,
        }
    }
}

/// Hinges on the log standard deviation of each LM probability volume: below `floor_bins` bin
/// steps and (when `ceiling_bins` > 0) above `ceiling_bins`; mean over rows, summed over the
/// three volumes, times `weight`.
///
/// The floor: without labels, a volume can settle on one wrong bin for a whole class of inputs
/// (seen: a seed that learned right turns at a tenth of their size, its yaw volume 0.003 rad
/// wide). Its expectation then hardly moves, since d E / d l_k = p_k (v_k - E) shrinks with the
/// spread, while d log(sigma) / d l_k = p_k ((v_k - E)^2 - sigma^2) / (2 sigma^2) does not; so
/// the hinge widens such a volume again and the reprojection loss can move it.
///
/// The ceiling: trained with the floor alone, the volumes stay nearly uniform over the whole
/// range (forward steps: 0.12 m lateral std of a possible 0.14), the pose a fragile balance of
/// far bins. Above the ceiling the gradient p_k ((v_k - E)^2 - sigma^2) takes mass from the
/// tails and gives it to the bins near the volume's own expectation: it sharpens the volume
/// where it stands. On a volume off the range's centre the longer tail loses more, so the
/// expectation also drifts away from it (in the test below by 0.4 of the std's fall); the
/// reprojection loss holds the pose against that, and it stops once the volume is under the
/// ceiling.
///
/// Between the two the penalty and its gradient are exactly zero, and the expectation can take
/// any value inside the range at any spread, so a trained volume between them has no bias from
/// either hinge.
pub fn volume_spread_penalty(
    logits: &[Tensor; 3],
    bins: &crate::vo::net::BinSet,
    floor_bins: f64,
    ceiling_bins: f64,
    weight: f64,
) -> Result<Tensor> {
    let vars = crate::vo::net::volume_variances(logits, bins)?;
    let mut total: Option<Tensor> = None;
    for (var, b) in vars.iter().zip([&bins.lateral, &bins.forward, &bins.yaw]) {
        let log_sd = ((var + 1e-12)?.log()? * 0.5)?;
        let step = b.step() as f64;
        let mut hinge = (log_sd.neg()? + (floor_bins * step).ln())?
            .relu()?
            .mean_all()?;
        if ceiling_bins > 0.0 {
            let over = (log_sd - (ceiling_bins * step).ln())?.relu()?.mean_all()?;
            hinge = (hinge + over)?;
        }
        total = Some(match total {
            None => hinge,
            Some(t) => (t + hinge)?,
        });
    }
    total.expect("three volumes") * weight
}

/// Error of an invalid candidate, so the minimum never picks it.
const INVALID: f64 = 1e4;

pub use crate::ops::ssim_dissimilarity;

/// Photometric error (B, 1, H, W) of `src` (B, 7, H, W) against `tgt` (B, 7, H, W);
/// `point_depth` (B, 1, H, W) is what the source's depth should read at each pixel.
fn pixel_error(
    src: &Tensor,
    tgt: &Tensor,
    point_depth: &Tensor,
    cfg: &LossConfig,
) -> Result<Tensor> {
    // One fused pass: the L1 terms (RGB and edges averaged over their channels, depth against
    // the point's depth in the source camera) and the RGB channels' mean SSIM.
    let mut weights = vec![0.0; CUE_CHANNELS];
    for c in cues::RGB {
        weights[c] = cfg.rgb_l1 / cues::RGB.len() as f64;
    }
    if cfg.cues.depth() {
        weights[cues::DEPTH.start] = cfg.depth;
    }
    if cfg.cues.edge() {
        for c in cues::EDGE {
            weights[c] = cfg.edge / cues::EDGE.len() as f64;
        }
    }
    let op = ops::PixelError {
        l1: ops::CueL1 {
            weights,
            depth_channel: Some(cues::DEPTH.start),
        },
        ssim_weight: cfg.rgb_ssim,
        ssim_channels: cues::RGB,
    };
    ops::pixel_error(src, tgt, point_depth, &op)
}

/// One source frame of a target: its cue image and its pose in the target frame.
pub struct Source<'a> {
    pub cues: &'a Tensor,
    pub pose_in_target: MotionBatch,
}

pub struct LossOut {
    /// Mean per-pixel error over the valid pixels (a scalar).
    pub loss: Tensor,
    /// Fraction of target pixels that counted.
    pub valid_fraction: f32,
    /// Fraction of counted pixels where an unwarped source won (auto-masked).
    pub automasked_fraction: f32,
}

/// The reprojection loss of target cues `tgt` (B, 7, H, W) given its sources. `tie_noise`
/// (B, 1, H, W), small uniform values (1e-5 scale), breaks ties in favour of a warped source.
pub fn reprojection_loss(
    rays: &PixelRays,
    tgt: &Tensor,
    sources: &[Source],
    cfg: &LossConfig,
    tie_noise: &Tensor,
) -> Result<LossOut> {
    let (b, c, h, w) = tgt.dims4()?;
    assert_eq!(c, CUE_CHANNELS);
    let depth_t = tgt.narrow(1, cues::DEPTH.start, 1)?;
    let pixel_ok = depth_t.ge(cfg.min_depth_m)?.to_dtype(tgt.dtype())?;
    let mut warped_errors = Vec::new();
    let mut valids = Vec::new();
    for s in sources {
        // Everything per pixel stays (B, 1, H, W) or (B, C, H, W): no reshapes in the graph,
        // each of which would cost its own gradient pass on the way back.
        let r = reproject(rays, &depth_t, &s.pose_in_target)?;
        let warped = ops::bilinear_sample(s.cues, &r.u, &r.v)?;
        let inside = ops::inside_mask(&r.u, &r.v, w, h)?;
        let src_depth_ok = warped
            .narrow(1, cues::DEPTH.start, 1)?
            .detach()
            .ge(cfg.min_depth_m)?
            .to_dtype(tgt.dtype())?;
        let valid = (inside.mul(&r.in_front)? * src_depth_ok)?;
        let e = pixel_error(&warped, tgt, &r.depth, cfg)?;
        warped_errors.push(e);
        valids.push(valid);
    }
    let mut any_valid = valids[0].clone();
    for v in &valids[1..] {
        any_valid = any_valid.maximum(v)?;
    }
    let mask = (any_valid * &pixel_ok)?;
    let per_pixel = if cfg.min_reprojection {
        let mut cands: Vec<Tensor> = warped_errors
            .iter()
            .zip(&valids)
            .map(|(e, v)| e + (v.affine(-INVALID, INVALID)?))
            .collect::<Result<_>>()?;
        let n_warped = cands.len();
        if cfg.automask {
            for s in sources {
                // "No motion": the point's depth in the source camera is the target's reading.
                let id = pixel_error(s.cues, tgt, &depth_t, cfg)?;
                cands.push((id + tie_noise)?);
            }
        }
        let all = Tensor::cat(&cands, 1)?;
        let min = all.min_keepdim(1)?;
        let automasked = if cfg.automask {
            let best_warped = all.narrow(1, 0, n_warped)?.min_keepdim(1)?;
            let masked = best_warped.gt(&min)?.to_dtype(tgt.dtype())?;
            (masked * &mask)?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?
        } else {
            0.0
        };
        (min, automasked)
    } else {
        let mut num = (&warped_errors[0] * &valids[0])?;
        let mut den = valids[0].clone();
        for (e, v) in warped_errors.iter().zip(&valids).skip(1) {
            num = (num + (e * v)?)?;
            den = (den + v)?;
        }
        ((num / den.clamp(1.0, f64::INFINITY)?)?, 0.0)
    };
    let (per_pixel, automasked) = per_pixel;
    let count = mask
        .sum_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_scalar::<f64>()?;
    let loss = ((per_pixel * &mask)?.sum_all()? / count.max(1.0))?;
    Ok(LossOut {
        loss,
        valid_fraction: (count / (b * h * w) as f64) as f32,
        automasked_fraction: (automasked / count.max(1.0)) as f32,
    })
}

/// The cue images of the loss pyramid: level 0 is `cues` itself, each next level the 2x2 mean
/// of the previous one (data only, outside autograd). Depth averages only its valid readings
/// (> 0); a coarse pixel with no valid reading below it reads 0 (no reading).
pub fn cue_pyramid(cues: &Tensor, scales: usize) -> Result<Vec<Tensor>> {
    let mut out = vec![cues.clone()];
    for _ in 1..scales.max(1) {
        let last = out.last().unwrap();
        let (_, c, h, w) = last.dims4()?;
        if h < 8 || w < 8 {
            break;
        }
        let d = last.narrow(1, cues::DEPTH.start, 1)?;
        let valid = d.gt(0.0)?.to_dtype(d.dtype())?;
        let mean_valid = valid.avg_pool2d(2)?;
        let depth = (d.avg_pool2d(2)? / mean_valid.clamp(1e-6, 1.0)?)?;
        let rest = last.avg_pool2d(2)?;
        let parts = [
            rest.narrow(1, 0, cues::DEPTH.start)?,
            depth,
            rest.narrow(1, cues::DEPTH.end, c - cues::DEPTH.end)?,
        ];
        out.push(Tensor::cat(&parts, 1)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn ssim_of_an_image_with_itself_is_zero() {
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1f32, (2, 3, 7, 9), &dev).unwrap();
        let d = ssim_dissimilarity(&x, &x).unwrap();
        assert!(
            d.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                < 1e-6
        );
        let y = Tensor::rand(0f32, 1f32, (2, 3, 7, 9), &dev).unwrap();
        let d = ssim_dissimilarity(&x, &y).unwrap();
        assert!(d.mean_all().unwrap().to_scalar::<f32>().unwrap() > 0.1);
    }

    /// The volume floor is zero on wide volumes; on a volume settled on one bin it is positive and
    /// its gradient stays O(1) where the expectation's has all but vanished.
    #[test]
    fn volume_floor_acts_only_below_the_floor_and_keeps_its_gradient() {
        use crate::vo::net::{lm_expectation, BinSet};
        use candle_core::{DType, Var};
        let dev = Device::Cpu;
        let bins = BinSet::default();
        let zeros = |n: usize| Tensor::zeros((2, n), DType::F64, &dev).unwrap();
        let wide = [
            zeros(bins.lateral.n),
            zeros(bins.forward.n),
            zeros(bins.yaw.n),
        ];
        let p = volume_spread_penalty(&wide, &bins, 2.0, 0.0, 1.0).unwrap();
        assert_eq!(p.to_scalar::<f64>().unwrap(), 0.0);

        // Yaw settled on bin 40 (0 rad): a logit gap of 16 leaves each other bin ~1e-7 of the
        // mass, a std of ~7e-4 rad.
        let mut l = vec![0f64; bins.yaw.n];
        l[40] = 16.0;
        let yaw = Var::from_vec(l, (1, bins.yaw.n), &dev).unwrap();
        let one_row = |n: usize| Tensor::zeros((1, n), DType::F64, &dev).unwrap();
        let logits = [
            one_row(bins.lateral.n),
            one_row(bins.forward.n),
            yaw.as_tensor().clone(),
        ];
        let pen = volume_spread_penalty(&logits, &bins, 2.0, 0.0, 1.0).unwrap();
        // The std is far below 2 bins (0.02 rad): the hinge is log(0.02 / std) > 1.
        assert!(pen.to_scalar::<f64>().unwrap() > 1.0);
        let g_pen = pen.backward().unwrap();
        let g_pen = g_pen.get(&yaw).unwrap().abs().unwrap().max_all().unwrap();
        let v = Tensor::from_vec(bins.yaw.values(), (1, bins.yaw.n), &dev)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let e = lm_expectation(yaw.as_tensor(), &v)
            .unwrap()
            .sum_all()
            .unwrap();
        let g_e = e.backward().unwrap();
        let g_e = g_e.get(&yaw).unwrap().abs().unwrap().max_all().unwrap();
        let (g_pen, g_e) = (
            g_pen.to_scalar::<f64>().unwrap(),
            g_e.to_scalar::<f64>().unwrap(),
        );
        assert!(g_pen > 0.1, "floor gradient {g_pen}");
        assert!(g_e < 1e-4, "expectation gradient {g_e}");
    }

    /// The ceiling is zero on volumes narrower than it and positive on a nearly uniform one,
    /// whose gradient then sharpens the volume where it stands: one descent step lowers its std
    /// by more than 10% and moves its expectation by less than half as much as the std falls.
    #[test]
    fn volume_ceiling_sharpens_wide_volumes_around_their_expectation() {
        use crate::vo::net::{lm_expectation, BinSet};
        use candle_core::{DType, Var};
        let dev = Device::Cpu;
        let bins = BinSet::default();
        // Yaw: a Gaussian bump 4 bins wide around bin 50 (0.1 rad); the others uniform.
        let bump: Vec<f64> = (0..bins.yaw.n)
            .map(|k| -0.5 * ((k as f64 - 50.0) / 4.0).powi(2))
            .collect();
        let row = |v: Vec<f64>| Tensor::from_vec(v.clone(), (1, v.len()), &dev).unwrap();
        let narrow = [
            row(bump[..bins.lateral.n].to_vec()),
            row(bump[..bins.forward.n].to_vec()),
            row(bump.clone()),
        ];
        // Lateral and forward bumps sit at bin 50 of 51: one-sided, narrower still.
        let p = volume_spread_penalty(&narrow, &bins, 0.0, 8.0, 1.0).unwrap();
        assert_eq!(p.to_scalar::<f64>().unwrap(), 0.0);

        // A tilted, nearly uniform yaw volume: wide, its expectation off centre.
        let tilt: Vec<f64> = (0..bins.yaw.n).map(|k| 0.02 * k as f64).collect();
        let yaw = Var::from_vec(tilt.clone(), (1, bins.yaw.n), &dev).unwrap();
        let logits = [
            row(vec![0.0; bins.lateral.n]),
            row(vec![0.0; bins.forward.n]),
            yaw.as_tensor().clone(),
        ];
        let pen = volume_spread_penalty(&logits, &bins, 0.0, 8.0, 1.0).unwrap();
        assert!(pen.to_scalar::<f64>().unwrap() > 0.5);
        let g = pen
            .backward()
            .unwrap()
            .get(&yaw)
            .unwrap()
            .to_vec2::<f64>()
            .unwrap()[0]
            .clone();
        // One gradient-descent step: the std falls; the expectation moves less than the std does.
        let vals = Tensor::from_vec(bins.yaw.values(), (1, bins.yaw.n), &dev)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let stats = |l: &[f64]| {
            let t = row(l.to_vec());
            let e = lm_expectation(&t, &vals).unwrap().sum_all().unwrap();
            let e = e.to_scalar::<f64>().unwrap();
            let flat = [
                row(vec![0.0; bins.lateral.n]),
                row(vec![0.0; bins.forward.n]),
                t,
            ];
            let sd = crate::vo::net::volume_variances(&flat, &bins).unwrap()[2]
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                .sqrt();
            (e, sd)
        };
        let stepped: Vec<f64> = tilt.iter().zip(&g).map(|(l, g)| l - 100.0 * g).collect();
        let (e0, sd0) = stats(&tilt);
        let (e1, sd1) = stats(&stepped);
        assert!(sd1 < 0.9 * sd0, "std {sd0} -> {sd1}");
        assert!(
            (e1 - e0).abs() < 0.5 * (sd0 - sd1),
            "expectation {e0} -> {e1}"
        );
    }
}
