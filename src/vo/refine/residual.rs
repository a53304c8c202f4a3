//! The photometric model of one frame pair: where a pixel of frame a lands in frame b at a
//! planar pose, its residuals against b's cues (RGB, depth, edges), their analytic Jacobian in
//! the pose, and the robust (Huber) costs that compare two poses.

use super::RefineConfig;
use sim::render::Intrinsics;

/// Residual channels per pixel: RGB (3), depth (1), edges (3).
pub(super) const R: usize = 7;

/// One pair of cue images (CUE_CHANNELS, H, W) and the cameras' intrinsics: `a` is warped
/// into `b`.
pub(super) struct Pair<'a> {
    pub(super) a: &'a [f32],
    pub(super) b: &'a [f32],
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) intr: Intrinsics,
}

/// The bilinear sample of `plane` at (u, v).
#[inline(always)]
fn sample(plane: &[f32], w: usize, h: usize, u: f32, v: f32) -> f32 {
    sample_grad(plane, w, h, u, v).0
}

/// Where pixel `k` of `a` lands in `b` at pose `m`, with what the residual's derivative needs.
struct Landing {
    u: f32,
    v: f32,
    /// Depth of the point in b's camera, and its lateral coordinate there.
    ds: f32,
    xs: f32,
    /// Height of the point (the same in both frames: the motion is planar).
    y: f32,
    cos: f32,
    sin: f32,
}

/// The bilinear sample of `plane` at (u, v) and its derivatives in u and v (those of the bilinear
/// patch the point lies in).
#[inline(always)]
fn sample_grad(plane: &[f32], w: usize, h: usize, u: f32, v: f32) -> (f32, f32, f32) {
    let (u0, v0) = (u.floor(), v.floor());
    let (fu, fv) = (u - u0, v - v0);
    let (x0, y0) = (u0 as usize, v0 as usize);
    let x1 = (x0 + 1).min(w - 1);
    let y1 = (y0 + 1).min(h - 1);
    let p = |x: usize, y: usize| plane[y * w + x];
    let (p00, p10, p01, p11) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
    let val = (1.0 - fv) * ((1.0 - fu) * p00 + fu * p10) + fv * ((1.0 - fu) * p01 + fu * p11);
    let du = (1.0 - fv) * (p10 - p00) + fv * (p11 - p01);
    let dv = (1.0 - fu) * (p01 - p00) + fu * (p11 - p10);
    (val, du, dv)
}

/// A planar pose (dx, dz, dyaw) with its yaw's cosine and sine, computed once per pose rather
/// than once per pixel.
#[derive(Clone, Copy, Debug)]
pub(super) struct Warp {
    m: [f32; 3],
    cos: f32,
    sin: f32,
}

impl Warp {
    pub(super) fn new(m: [f32; 3]) -> Self {
        let (sin, cos) = m[2].sin_cos();
        Self { m, cos, sin }
    }
}

impl Pair<'_> {
    fn land(&self, k: usize, warp: &Warp, cfg: &RefineConfig) -> Option<Landing> {
        let m = warp.m;
        let (w, h) = (self.w, self.h);
        let d = self.a[3 * w * h + k];
        if d < cfg.min_depth_m {
            return None;
        }
        let (i, j) = ((k % w) as f32 + 0.5, (k / w) as f32 + 0.5);
        let x = (i - self.intr.cx) / self.intr.fx * d;
        let y = -(j - self.intr.cy) / self.intr.fy * d;
        let (qx, qz) = (x - m[0], -d - m[1]);
        let (cos, sin) = (warp.cos, warp.sin);
        let xs = cos * qx - sin * qz;
        let zs = sin * qx + cos * qz;
        let ds = -zs;
        if ds < 0.05 {
            return None;
        }
        let u = self.intr.cx + self.intr.fx * xs / ds - 0.5;
        let v = self.intr.cy - self.intr.fy * y / ds - 0.5;
        if !(0.0..=(w - 1) as f32).contains(&u) || !(0.0..=(h - 1) as f32).contains(&v) {
            return None;
        }
        Some(Landing {
            u,
            v,
            ds,
            xs,
            y,
            cos,
            sin,
        })
    }

    /// Residuals of pixel `k` of `a` at pose `m` (b's pose in a's frame), or None when invalid.
    pub(super) fn residual(&self, k: usize, m: &Warp, cfg: &RefineConfig) -> Option<[f32; R]> {
        let (w, h) = (self.w, self.h);
        let n = w * h;
        let l = self.land(k, m, cfg)?;
        let db = sample(&self.b[3 * n..4 * n], w, h, l.u, l.v);
        if db < cfg.min_depth_m {
            return None;
        }
        let mut r = [0f32; R];
        for (ch, rc) in r.iter_mut().enumerate().take(3) {
            *rc = sample(&self.b[ch * n..(ch + 1) * n], w, h, l.u, l.v) - self.a[ch * n + k];
        }
        r[3] = cfg.depth_weight * (db - l.ds);
        for (ch, rc) in r.iter_mut().enumerate().skip(4) {
            *rc = cfg.edge_weight
                * (sample(&self.b[ch * n..(ch + 1) * n], w, h, l.u, l.v) - self.a[ch * n + k]);
        }
        Some(r)
    }

    /// The residuals of pixel `k` at `m` (as [`Self::residual`]) and their analytic Jacobian in
    /// (dx, dz, dyaw): the bilinear patch's image gradient through the projection's derivative.
    pub(super) fn residual_jacobian(
        &self,
        k: usize,
        m: &Warp,
        cfg: &RefineConfig,
    ) -> Option<([f32; R], [[f32; 3]; R])> {
        let (w, h) = (self.w, self.h);
        let n = w * h;
        let l = self.land(k, m, cfg)?;
        let (db, db_u, db_v) = sample_grad(&self.b[3 * n..4 * n], w, h, l.u, l.v);
        if db < cfg.min_depth_m {
            return None;
        }
        // d(xs)/dm and d(ds)/dm, then the pixel's motion (du, dv) per pose parameter.
        let dxs = [-l.cos, l.sin, l.ds];
        let dds = [l.sin, l.cos, -l.xs];
        let inv = 1.0 / l.ds;
        let mut du = [0f32; 3];
        let mut dv = [0f32; 3];
        for p in 0..3 {
            du[p] = self.intr.fx * (dxs[p] - l.xs * inv * dds[p]) * inv;
            dv[p] = self.intr.fy * l.y * dds[p] * inv * inv;
        }
        let mut r = [0f32; R];
        let mut jac = [[0f32; 3]; R];
        for ch in 0..R {
            let (scale, val, gu, gv) = if ch == 3 {
                (cfg.depth_weight, db - l.ds, db_u, db_v)
            } else {
                let (s, gu, gv) = sample_grad(&self.b[ch * n..(ch + 1) * n], w, h, l.u, l.v);
                let scale = if ch < 3 { 1.0 } else { cfg.edge_weight };
                (scale, s - self.a[ch * n + k], gu, gv)
            };
            r[ch] = scale * val;
            for p in 0..3 {
                let own = if ch == 3 { dds[p] } else { 0.0 };
                jac[ch][p] = scale * (gu * du[p] + gv * dv[p] - own);
            }
        }
        Some((r, jac))
    }

    pub(super) fn huber_w(&self, r: f32, cfg: &RefineConfig) -> f32 {
        let a = r.abs();
        if a <= cfg.huber {
            1.0
        } else {
            cfg.huber / a
        }
    }

    pub(super) fn huber_cost(r: f32, cfg: &RefineConfig) -> f64 {
        let a = r.abs();
        (if a <= cfg.huber {
            0.5 * a * a
        } else {
            cfg.huber * (a - 0.5 * cfg.huber)
        }) as f64
    }

    /// As [`Self::compare`], with the costs at `m` given per pixel (NaN where invalid).
    pub(super) fn compare_from(
        &self,
        cost_m: &[f64],
        cand: [f32; 3],
        cfg: &RefineConfig,
    ) -> (f64, f64, usize) {
        let cand = Warp::new(cand);
        let (mut a, mut b, mut n) = (0f64, 0f64, 0usize);
        for (k, &c0) in cost_m.iter().enumerate() {
            if c0.is_nan() {
                continue;
            }
            if let Some(r1) = self.residual(k, &cand, cfg) {
                a += c0;
                b += r1.iter().map(|&v| Self::huber_cost(v, cfg)).sum::<f64>();
                n += 1;
            }
        }
        (a, b, n)
    }

    /// Robust costs of poses `m` and `cand` over the pixels valid at both, so that a step can
    /// neither win by pushing its worst pixels out of view nor lose because a correct forward
    /// move carries border pixels out of the image.
    pub(super) fn compare(
        &self,
        m: [f32; 3],
        cand: [f32; 3],
        cfg: &RefineConfig,
    ) -> (f64, f64, usize) {
        let (m, cand) = (Warp::new(m), Warp::new(cand));
        let (mut a, mut b, mut n) = (0f64, 0f64, 0usize);
        for k in 0..self.w * self.h {
            if let (Some(r0), Some(r1)) = (self.residual(k, &m, cfg), self.residual(k, &cand, cfg))
            {
                a += r0.iter().map(|&v| Self::huber_cost(v, cfg)).sum::<f64>();
                b += r1.iter().map(|&v| Self::huber_cost(v, cfg)).sum::<f64>();
                n += 1;
            }
        }
        (a, b, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vo::cues::CUE_CHANNELS;

    /// Smooth synthetic cue images (non-square), depth 1.5-3 m.
    fn pair_images(w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
        let n = w * h;
        let mut a = vec![0f32; CUE_CHANNELS * n];
        let mut b = vec![0f32; CUE_CHANNELS * n];
        for ch in 0..CUE_CHANNELS {
            for k in 0..n {
                let (x, y) = ((k % w) as f32, (k / w) as f32);
                let f = 0.3 + 0.1 * ch as f32;
                let (va, vb) = if ch == 3 {
                    (
                        2.2 + 0.7 * (0.11 * x + 0.05 * y).sin(),
                        2.0 + 0.6 * (0.09 * x - 0.07 * y).cos(),
                    )
                } else {
                    (
                        0.5 + 0.4 * (f * x + 0.2 * y).sin(),
                        0.5 + 0.4 * (0.2 * x - f * y).cos() * (0.05 * x).sin(),
                    )
                };
                a[ch * n + k] = va;
                b[ch * n + k] = vb;
            }
        }
        (a, b)
    }

    #[test]
    fn analytic_jacobian_matches_central_differences() {
        let (w, h) = (40, 28);
        let (a, b) = pair_images(w, h);
        let pair = Pair {
            a: &a,
            b: &b,
            w,
            h,
            intr: Intrinsics::from_hfov(w, h, 70.0),
        };
        let cfg = RefineConfig {
            depth_weight: 0.7,
            edge_weight: 1.3,
            ..Default::default()
        };
        let m = [0.03f32, -0.12, 0.08];
        let eps = 1e-3f32;
        let (mut checked, mut worst) = (0usize, 0f32);
        for k in 0..w * h {
            let Some((r0, jac)) = pair.residual_jacobian(k, &Warp::new(m), &cfg) else {
                continue;
            };
            assert_eq!(Some(r0), pair.residual(k, &Warp::new(m), &cfg), "pixel {k}");
            let l0 = pair.land(k, &Warp::new(m), &cfg).unwrap();
            let cell = |l: &Landing| (l.u.floor(), l.v.floor());
            let mut same_cell = true;
            let mut fd = [[0f32; 3]; R];
            for p in 0..3 {
                let (mut mp, mut mm) = (m, m);
                mp[p] += eps;
                mm[p] -= eps;
                match (
                    pair.land(k, &Warp::new(mp), &cfg),
                    pair.land(k, &Warp::new(mm), &cfg),
                    pair.residual(k, &Warp::new(mp), &cfg),
                    pair.residual(k, &Warp::new(mm), &cfg),
                ) {
                    (Some(lp), Some(lm), Some(rp), Some(rm)) => {
                        same_cell &= cell(&lp) == cell(&l0) && cell(&lm) == cell(&l0);
                        for c in 0..R {
                            fd[c][p] = (rp[c] - rm[c]) / (2.0 * eps);
                        }
                    }
                    _ => same_cell = false,
                }
            }
            // Across a cell border the bilinear patch changes: only same-patch pixels compare.
            if !same_cell {
                continue;
            }
            checked += 1;
            for c in 0..R {
                for p in 0..3 {
                    let err = (jac[c][p] - fd[c][p]).abs() / (1.0 + fd[c][p].abs());
                    worst = worst.max(err);
                }
            }
        }
        assert!(checked > w * h / 4, "only {checked} pixels compared");
        assert!(
            worst < 2e-2,
            "analytic and finite-difference Jacobians differ by {worst}"
        );
    }
}
