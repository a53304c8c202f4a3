//! Test-time pose refinement (no labels): starting from CP-Net's estimate, a few Levenberg-Marquardt
//! iterations on the same cues the reprojection loss compares (RGB, depth, vertical edges), with
//! Huber weights, over the three planar pose parameters. This is direct RGB-D odometry seeded by
//! the network: the network supplies a start inside the basin, the photometric alignment the
//! sub-pixel precision. Plain Rust on the cue images; one pair per rayon task.

use super::cues::CUE_CHANNELS;
use sim::render::Intrinsics;

#[derive(Clone, Debug, PartialEq)]
pub struct RefineConfig {
    pub iters: usize,
    /// Weight of the depth residual (m) against the RGB residuals (0-1 units).
    pub depth_weight: f32,
    pub edge_weight: f32,
    /// Huber threshold of the weighted residuals. Small (nearly L1), so that occlusions,
    /// disocclusions and specular-free but textureless pixels weigh little: on a train-split tuning
    /// set (1,000 steps, seed 7) 0.05 gave 1.81 cm / 0.0090 rad, 0.005 1.05 / 0.0060, 0.002
    /// 0.98 / 0.0057, 0.001 0.96 / 0.0056 with the shipped weights.
    pub huber: f32,
    pub min_depth_m: f32,
    /// The motion range (lo, hi) of (dx, dz, dyaw) a step is kept inside: the range of the
    /// network's LM bins, i.e. what one action can do. None: unbounded.
    pub bounds: Option<[[f32; 2]; 3]>,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            iters: 10,
            depth_weight: 1.0,
            edge_weight: 1.0,
            huber: 0.002,
            min_depth_m: 0.1,
            bounds: None,
        }
    }
}

impl RefineConfig {
    fn clamp(&self, m: [f32; 3]) -> [f32; 3] {
        match self.bounds {
            None => m,
            Some(b) => [
                m[0].clamp(b[0][0], b[0][1]),
                m[1].clamp(b[1][0], b[1][1]),
                m[2].clamp(b[2][0], b[2][1]),
            ],
        }
    }
}

/// Residual channels per pixel: RGB (3), depth (1), edges (3).
const R: usize = 7;

struct Pair<'a> {
    a: &'a [f32],
    b: &'a [f32],
    w: usize,
    h: usize,
    intr: Intrinsics,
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

impl Pair<'_> {
    fn land(&self, k: usize, m: [f32; 3], cfg: &RefineConfig) -> Option<Landing> {
        let (w, h) = (self.w, self.h);
        let d = self.a[3 * w * h + k];
        if d < cfg.min_depth_m {
            return None;
        }
        let (i, j) = ((k % w) as f32 + 0.5, (k / w) as f32 + 0.5);
        let x = (i - self.intr.cx) / self.intr.fx * d;
        let y = -(j - self.intr.cy) / self.intr.fy * d;
        let (qx, qz) = (x - m[0], -d - m[1]);
        let (cos, sin) = (m[2].cos(), m[2].sin());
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
    fn residual(&self, k: usize, m: [f32; 3], cfg: &RefineConfig) -> Option<[f32; R]> {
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
    fn residual_jacobian(
        &self,
        k: usize,
        m: [f32; 3],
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

    fn huber_w(&self, r: f32, cfg: &RefineConfig) -> f32 {
        let a = r.abs();
        if a <= cfg.huber {
            1.0
        } else {
            cfg.huber / a
        }
    }

    fn huber_cost(r: f32, cfg: &RefineConfig) -> f64 {
        let a = r.abs();
        (if a <= cfg.huber {
            0.5 * a * a
        } else {
            cfg.huber * (a - 0.5 * cfg.huber)
        }) as f64
    }

    /// Which pixels are valid at pose `m`.
    fn valid_set(&self, m: [f32; 3], cfg: &RefineConfig) -> Vec<bool> {
        (0..self.w * self.h)
            .map(|k| self.residual(k, m, cfg).is_some())
            .collect()
    }

    /// As [`Self::compare`], with the costs at `m` given per pixel (NaN where invalid).
    fn compare_from(
        &self,
        cost_m: &[f64],
        cand: [f32; 3],
        cfg: &RefineConfig,
    ) -> (f64, f64, usize) {
        let (mut a, mut b, mut n) = (0f64, 0f64, 0usize);
        for (k, &c0) in cost_m.iter().enumerate() {
            if c0.is_nan() {
                continue;
            }
            if let Some(r1) = self.residual(k, cand, cfg) {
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
    fn compare(&self, m: [f32; 3], cand: [f32; 3], cfg: &RefineConfig) -> (f64, f64, usize) {
        let (mut a, mut b, mut n) = (0f64, 0f64, 0usize);
        for k in 0..self.w * self.h {
            if let (Some(r0), Some(r1)) = (self.residual(k, m, cfg), self.residual(k, cand, cfg)) {
                a += r0.iter().map(|&v| Self::huber_cost(v, cfg)).sum::<f64>();
                b += r1.iter().map(|&v| Self::huber_cost(v, cfg)).sum::<f64>();
                n += 1;
            }
        }
        (a, b, n)
    }
}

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
    if pair.valid_set(m, cfg).iter().filter(|&&v| v).count() < 32 {
        return init;
    }
    let mut lambda = 1e-3f64;
    let mut cost_m = vec![f64::NAN; w * h];
    for _ in 0..cfg.iters {
        // Normal equations from the residuals' analytic Jacobians.
        let mut jtj = [[0f64; 3]; 3];
        let mut jtr = [0f64; 3];
        // Each pixel's robust cost at m (NaN where invalid), for judging the candidate steps.
        cost_m.fill(f64::NAN);
        for (k, cost) in cost_m.iter_mut().enumerate() {
            let Some((r0, jac)) = pair.residual_jacobian(k, m, cfg) else {
                continue;
            };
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
        let mut improved = false;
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
                m = cand;
                lambda = (lambda * 0.3).max(1e-7);
                improved = true;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    m
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&a);
    if d.abs() < 1e-30 || !d.is_finite() {
        return None;
    }
    let mut x = [0f64; 3];
    for (i, xi) in x.iter_mut().enumerate() {
        let mut m = a;
        for r in 0..3 {
            m[r][i] = b[r];
        }
        *xi = det(&m) / d;
    }
    Some(x)
}

/// The 2x2 mean of a cue image (CUE_CHANNELS, H, W); depth averages only its valid readings.
pub fn half_cues(c: &[f32], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
    let (w2, h2) = (w / 2, h / 2);
    let mut out = vec![0f32; CUE_CHANNELS * w2 * h2];
    for ch in 0..CUE_CHANNELS {
        let src = &c[ch * w * h..][..w * h];
        let dst = &mut out[ch * w2 * h2..][..w2 * h2];
        for y in 0..h2 {
            for x in 0..w2 {
                let q = [
                    src[2 * y * w + 2 * x],
                    src[2 * y * w + 2 * x + 1],
                    src[(2 * y + 1) * w + 2 * x],
                    src[(2 * y + 1) * w + 2 * x + 1],
                ];
                dst[y * w2 + x] = if ch == 3 {
                    let valid: Vec<f32> = q.iter().copied().filter(|&d| d > 0.0).collect();
                    if valid.is_empty() {
                        0.0
                    } else {
                        valid.iter().sum::<f32>() / valid.len() as f32
                    }
                } else {
                    0.25 * (q[0] + q[1] + q[2] + q[3])
                };
            }
        }
    }
    (out, w2, h2)
}

/// Cue pyramids of a pair, finest first: `levels` levels at most; a level under 16 px on a side
/// is not halved further (64x64 frames, 3 levels: 64, 32, 16).
type Pyramid = Vec<(Vec<f32>, Vec<f32>, usize, usize)>;

fn pyramid(a: &[f32], b: &[f32], w: usize, h: usize, levels: usize) -> Pyramid {
    let mut pyr = vec![(a.to_vec(), b.to_vec(), w, h)];
    for _ in 1..levels.max(1) {
        let (pa, pb, pw, ph) = pyr.last().unwrap();
        if *pw < 16 || *ph < 16 {
            break;
        }
        let (na, nw, nh) = half_cues(pa, *pw, *ph);
        let (nb, _, _) = half_cues(pb, *pw, *ph);
        pyr.push((na, nb, nw, nh));
    }
    pyr
}

/// Refines `m` through the levels of `pyr` from index `from` down to the finest.
fn refine_down(
    pyr: &Pyramid,
    from: usize,
    hfov_deg: f32,
    m: [f32; 3],
    cfg: &RefineConfig,
) -> [f32; 3] {
    let mut m = m;
    for (pa, pb, pw, ph) in pyr[..=from].iter().rev() {
        let intr = Intrinsics::from_hfov(*pw, *ph, hfov_deg);
        m = refine_pose(pa, pb, *pw, *ph, intr, m, cfg);
    }
    m
}

/// Whether `cand` has a lower robust cost than `best` on the pixels both keep valid (at least
/// a quarter of the image), at pyramid level `level`.
fn beats(
    pyr: &Pyramid,
    level: usize,
    hfov_deg: f32,
    best: [f32; 3],
    cand: [f32; 3],
    cfg: &RefineConfig,
) -> bool {
    let (pa, pb, pw, ph) = &pyr[level];
    let intr = Intrinsics::from_hfov(*pw, *ph, hfov_deg);
    let pair = Pair {
        a: pa,
        b: pb,
        w: *pw,
        h: *ph,
        intr,
    };
    let (now, then, shared) = pair.compare(best, cand, cfg);
    4 * shared >= pw * ph && then < now
}

/// Coarse to fine: `levels` pyramid levels (1 = full resolution only), refining at the coarsest
/// first, where a wrong start of several pixels is still inside the basin.
#[allow(clippy::too_many_arguments)]
pub fn refine_pose_pyramid(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    init: [f32; 3],
    cfg: &RefineConfig,
    levels: usize,
) -> [f32; 3] {
    let pyr = pyramid(a, b, w, h, levels);
    refine_down(&pyr, pyr.len() - 1, hfov_deg, init, cfg)
}

/// Start poses that cover what one action can do when the network's estimate is off by more
/// than the basin (a turn read the wrong way, a forward step read as none): standing, the
/// forward step, and turns of 1 and 2 nominal steps either way. From the action space, not data.
pub fn action_space_starts(forward_step_m: f32, turn_step_rad: f32) -> Vec<[f32; 3]> {
    let mut v = vec![[0.0, 0.0, 0.0], [0.0, -forward_step_m, 0.0]];
    for k in [1.0f32, 2.0] {
        v.push([0.0, 0.0, k * turn_step_rad]);
        v.push([0.0, 0.0, -k * turn_step_rad]);
    }
    v
}

/// Multi-hypothesis refinement: the network's estimate `init` refined coarse to fine as in
/// [`refine_pose_pyramid`], and every pose of `starts` refined at the coarsest level; the best
/// coarse hypothesis, when it beats the network's there, is refined down too, and of the two
/// final poses the one with the lower robust cost at full resolution wins. Every decision is on
/// the robust photometric cost alone (no labels).
#[allow(clippy::too_many_arguments)]
pub fn refine_pose_multistart(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    init: [f32; 3],
    starts: &[[f32; 3]],
    cfg: &RefineConfig,
    levels: usize,
) -> [f32; 3] {
    let pyr = pyramid(a, b, w, h, levels);
    let top = pyr.len() - 1;
    let (pa, pb, pw, ph) = &pyr[top];
    let intr = Intrinsics::from_hfov(*pw, *ph, hfov_deg);
    let coarse = |m: [f32; 3]| refine_pose(pa, pb, *pw, *ph, intr, m, cfg);
    let net_coarse = coarse(init);
    let mut best: Option<[f32; 3]> = None;
    for &s in starts {
        let c = coarse(s);
        let incumbent = best.unwrap_or(net_coarse);
        if beats(&pyr, top, hfov_deg, incumbent, c, cfg) {
            best = Some(c);
        }
    }
    let from_net = if top == 0 {
        net_coarse
    } else {
        refine_down(&pyr, top - 1, hfov_deg, net_coarse, cfg)
    };
    let Some(alt) = best else {
        return from_net;
    };
    let from_alt = if top == 0 {
        alt
    } else {
        refine_down(&pyr, top - 1, hfov_deg, alt, cfg)
    };
    if beats(&pyr, 0, hfov_deg, from_net, from_alt, cfg) {
        from_alt
    } else {
        from_net
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            let Some((r0, jac)) = pair.residual_jacobian(k, m, &cfg) else {
                continue;
            };
            assert_eq!(Some(r0), pair.residual(k, m, &cfg), "pixel {k}");
            let l0 = pair.land(k, m, &cfg).unwrap();
            let cell = |l: &Landing| (l.u.floor(), l.v.floor());
            let mut same_cell = true;
            let mut fd = [[0f32; 3]; R];
            for p in 0..3 {
                let (mut mp, mut mm) = (m, m);
                mp[p] += eps;
                mm[p] -= eps;
                match (
                    pair.land(k, mp, &cfg),
                    pair.land(k, mm, &cfg),
                    pair.residual(k, mp, &cfg),
                    pair.residual(k, mm, &cfg),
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
