//! Levenberg-Marquardt on one frame pair at one resolution: normal equations from the analytic
//! Jacobians with Huber weights, and a step kept only when it lowers the robust cost on the
//! pixels valid at both poses.

use super::residual::{Pair, Warp, R};
use super::solve::solve3;
use super::RefineConfig;
use crate::vo::cues::CUE_CHANNELS;
use sim::render::Intrinsics;

/// Refines one pose estimate `init` of frame b relative to frame a; `a`, `b` are cue images
/// (CUE_CHANNELS, H, W). Returns `init` unchanged if no step lowers the robust cost.
pub fn refine_pose(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    intr: Intrinsics,
    init: [f32; 3],
    cfg: &RefineConfig,
) -> [f32; 3] {
    assert_eq!(a.len(), CUE_CHANNELS * w * h);
    let pair = Pair { a, b, w, h, intr };
    let init = cfg.clamp(init);
    let mut m = init;
    let mut lambda = 1e-3f64;
    let mut cost_m = vec![f64::NAN; w * h];
    for iter in 0..cfg.iters {
        // Normal equations from the residuals' analytic Jacobians.
        let mut jtj = [[0f64; 3]; 3];
        let mut jtr = [0f64; 3];
        // Each pixel's robust cost at m (NaN where invalid), for judging the candidate steps.
        cost_m.fill(f64::NAN);
        let warp = Warp::new(m);
        let mut valid = 0usize;
        for (k, cost) in cost_m.iter_mut().enumerate() {
            let Some((r0, jac)) = pair.residual_jacobian(k, &warp, cfg) else {
                continue;
            };
            valid += 1;
            *cost = r0.iter().map(|&v| Pair::huber_cost(v, cfg)).sum();
            for c in 0..R {
                let wgt = pair.huber_w(r0[c], cfg) as f64;
                for p in 0..3 {
                    jtr[p] += wgt * jac[c][p] as f64 * r0[c] as f64;
                    for q in 0..3 {
                        jtj[p][q] += wgt * jac[c][p] as f64 * jac[c][q] as f64;
                    }
                }
            }
        }
        // Too few pixels land validly at the start: nothing to align.
        if iter == 0 && valid < 32 {
            return init;
        }
        if !cfg.free_yaw {
            // The yaw held: its row and column of the normal equations become the identity.
            jtj[2] = [0.0, 0.0, 1.0];
            for row in jtj.iter_mut().take(2) {
                row[2] = 0.0;
            }
            jtr[2] = 0.0;
        }
        let mut improved = false;
        let mut converged = false;
        for _ in 0..5 {
            let mut a = jtj;
            for (p, row) in a.iter_mut().enumerate() {
                row[p] += lambda * (jtj[p][p] + 1e-9);
            }
            let Some(delta) = solve3(a, [-jtr[0], -jtr[1], -jtr[2]]) else {
                break;
            };
            let cand = cfg.clamp([
                m[0] + delta[0] as f32,
                m[1] + delta[1] as f32,
                m[2] + delta[2] as f32,
            ]);
            if cand == m {
                break;
            }
            let (now, then, shared) = pair.compare_from(&cost_m, cand, cfg);
            if shared >= 32 && then < now {
                converged = (0..3).all(|p| (cand[p] - m[p]).abs() < cfg.tolerance);
                m = cand;
                lambda = (lambda * 0.3).max(1e-7);
                improved = true;
                break;
            }
            lambda *= 10.0;
        }
        if !improved || converged {
            break;
        }
    }
    m
}
