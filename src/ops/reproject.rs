//! The reprojection of every target pixel into a source camera under a planar motion, as fused
//! ops: back-projection with the target's depth, the motion (dx, dz, dyaw) and the pinhole
//! projection, giving the source pixel coordinates (u, v) and the point's source depth.
//!
//! The plain candle composition is about twenty elementwise ops over (B, H*W) forward, each a
//! node of the graph whose gradient candle zero-fills and adds into on the way back; the fused
//! path is one op per output, and its backward one pass that sums straight into the motion's
//! (B, 3) gradient.
//!
//! Conventions are the VO's (`vo::geometry`): camera x right, y up, looking along -z; depth is
//! z-depth (d = -z). With q = P - t and p_s = R(dyaw)^T q:
//! xs = c qx - s qz, zs = s qx + c qz, ds = -zs, u = fx xs / ds + cx - 1/2,
//! v = -fy y / ds + cy - 1/2, the divisor clamped below at `min_depth` (no gradient through the
//! clamp where it holds, as candle's `clamp`).

use super::eltwise::{dispatch, fast_ok, Kernel, Real};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// A pinhole camera in pixel units (principal point in continuous image coordinates, pixel
/// (i, j)'s centre at (i + 1/2, j + 1/2)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Which per-pixel output of the reprojection an op computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Out {
    U,
    V,
    Depth,
}

/// The plain candle composition: `depth` (B, ...) with N pixels per image (say (B, N) or
/// (B, 1, H, W)), rays `rx`, `ry` (1, N), the motion's components (B,) each; returns u, v and the
/// source depth, each shaped as `depth`.
pub fn reproject_plain(
    depth_in: &Tensor,
    rx: &Tensor,
    ry: &Tensor,
    [dx, dz, dyaw]: [&Tensor; 3],
    cam: Pinhole,
    min_depth: f64,
) -> Result<[Tensor; 3]> {
    let b = depth_in.dim(0)?;
    let depth = &depth_in.reshape((b, depth_in.elem_count() / b.max(1)))?;
    let col = |t: &Tensor| t.unsqueeze(1);
    let x = depth.broadcast_mul(rx)?;
    let y = depth.broadcast_mul(ry)?;
    // q = P - t, then p_s = R(dyaw)^T q.
    let qx = x.broadcast_sub(&col(dx)?)?;
    let qz = depth.neg()?.broadcast_sub(&col(dz)?)?;
    let (c, s) = (col(&dyaw.cos()?)?, col(&dyaw.sin()?)?);
    let xs = (qx.broadcast_mul(&c)? - qz.broadcast_mul(&s)?)?;
    let zs = (qx.broadcast_mul(&s)? + qz.broadcast_mul(&c)?)?;
    let ds = zs.neg()?;
    let inv = ds.clamp(min_depth, f64::INFINITY)?.recip()?;
    let u = (xs * &inv)?.affine(cam.fx, cam.cx - 0.5)?;
    let v = (y * &inv)?.affine(-cam.fy, cam.cy - 0.5)?;
    let shaped = |t: Tensor| t.reshape(depth_in.dims());
    Ok([shaped(u)?, shaped(v)?, shaped(ds)?])
}

/// The fast ops regardless of the switch; plain candle where they do not apply (other dtypes or
/// devices, shapes other than the above).
pub fn reproject_fast(
    depth: &Tensor,
    rx: &Tensor,
    ry: &Tensor,
    motion: [&Tensor; 3],
    cam: Pinhole,
    min_depth: f64,
) -> Result<[Tensor; 3]> {
    let [dx, dz, dyaw] = motion;
    let shapes_ok = match depth.dims() {
        &[b, ..] if depth.rank() >= 2 && b > 0 => {
            let n = depth.elem_count() / b;
            rx.dims() == [1, n] && ry.dims() == [1, n] && motion.iter().all(|m| m.dims() == [b])
        }
        _ => false,
    };
    if !shapes_ok || !fast_ok(&[depth, rx, ry, dx, dz, dyaw]) {
        return reproject_plain(depth, rx, ry, motion, cam, min_depth);
    }
    let m = Tensor::stack(&[dx, dz, dyaw], 1)?;
    let rays = Tensor::cat(&[rx, ry], 0)?;
    let depth = depth.contiguous()?;
    let run = |out| {
        m.apply_op3(
            &depth,
            &rays,
            Reproject {
                out,
                cam,
                min_depth,
            },
        )
    };
    Ok([run(Out::U)?, run(Out::V)?, run(Out::Depth)?])
}

/// (motion (B, 3), depth (B, ...), rays (2, N)) -> one output shaped as depth.
struct Reproject {
    out: Out,
    cam: Pinhole,
    min_depth: f64,
}

/// ([motion; rays] flat, depth, d output) -> flat [d motion (B, 3) | d depth (B, N) if asked].
struct ReprojectGrad {
    out: Out,
    cam: Pinhole,
    min_depth: f64,
    batch: usize,
    with_depth: bool,
}

/// One pixel's geometry, in f64.
struct Pixel {
    /// The target-frame point minus the motion's translation.
    qx: f64,
    qz: f64,
    y: f64,
    xs: f64,
    ds: f64,
    /// 1 / max(ds, min_depth).
    inv: f64,
    /// Whether the clamp lets the gradient through (ds >= min_depth).
    live: bool,
}

/// The motion row (dx, dz, cos, sin) of image `b`.
fn motion_row<T: Real>(m: &[T], b: usize) -> [f64; 4] {
    let (dx, dz, yaw) = (
        m[3 * b].to_f64(),
        m[3 * b + 1].to_f64(),
        m[3 * b + 2].to_f64(),
    );
    [dx, dz, yaw.cos(), yaw.sin()]
}

#[inline(always)]
fn pixel([dx, dz, c, s]: [f64; 4], d: f64, rx: f64, ry: f64, min_depth: f64) -> Pixel {
    let (qx, qz, y) = (d * rx - dx, -d - dz, d * ry);
    let xs = c * qx - s * qz;
    let ds = -(s * qx + c * qz);
    let live = ds >= min_depth;
    Pixel {
        qx,
        qz,
        y,
        xs,
        ds,
        inv: 1.0 / ds.max(min_depth),
        live,
    }
}

impl Kernel<3> for Reproject {
    fn run<T: Real>(&self, [m, d, rays]: [&[T]; 3]) -> Vec<T> {
        let n = rays.len() / 2;
        let (rx, ry) = rays.split_at(n);
        let Pinhole { fx, fy, cx, cy } = self.cam;
        let mut out = vec![T::ZERO; d.len()];
        out.par_chunks_mut(n).enumerate().for_each(|(b, row)| {
            let mr = motion_row(m, b);
            let dr = &d[b * n..][..n];
            for i in 0..n {
                let p = pixel(
                    mr,
                    dr[i].to_f64(),
                    rx[i].to_f64(),
                    ry[i].to_f64(),
                    self.min_depth,
                );
                row[i] = T::from_f64(match self.out {
                    Out::U => p.xs * p.inv * fx + (cx - 0.5),
                    Out::V => p.y * p.inv * -fy + (cy - 0.5),
                    Out::Depth => p.ds,
                });
            }
        });
        out
    }
}

impl Kernel<3> for ReprojectGrad {
    fn run<T: Real>(&self, [mr, d, g]: [&[T]; 3]) -> Vec<T> {
        let b_n = self.batch;
        let (m, rays) = mr.split_at(3 * b_n);
        let n = rays.len() / 2;
        let (rx, ry) = rays.split_at(n);
        let Pinhole { fx, fy, .. } = self.cam;
        let mut d_depth = if self.with_depth {
            vec![T::ZERO; d.len()]
        } else {
            Vec::new()
        };
        // Per image: the motion's gradient, and that image's depth gradient row if asked.
        let row_grad = |b: usize, dd: &mut [T]| -> [f64; 3] {
            let mrow = motion_row(m, b);
            let [_, _, c, s] = mrow;
            let (dr, gr) = (&d[b * n..][..n], &g[b * n..][..n]);
            let (mut gdx, mut gdz, mut gc, mut gs) = (0.0, 0.0, 0.0, 0.0);
            for i in 0..n {
                let (rxi, ryi) = (rx[i].to_f64(), ry[i].to_f64());
                let p = pixel(mrow, dr[i].to_f64(), rxi, ryi, self.min_depth);
                let gi = gr[i].to_f64();
                let inv2 = if p.live { p.inv * p.inv } else { 0.0 };
                // The gradient with respect to xs, y and ds.
                let (g_xs, g_y, g_ds) = match self.out {
                    Out::U => (gi * fx * p.inv, 0.0, -gi * fx * p.xs * inv2),
                    Out::V => (0.0, -gi * fy * p.inv, gi * fy * p.y * inv2),
                    Out::Depth => (0.0, 0.0, gi),
                };
                let g_zs = -g_ds;
                let g_qx = g_xs * c + g_zs * s;
                let g_qz = -g_xs * s + g_zs * c;
                gc += g_xs * p.qx + g_zs * p.qz;
                gs += -g_xs * p.qz + g_zs * p.qx;
                gdx -= g_qx;
                gdz -= g_qz;
                if !dd.is_empty() {
                    dd[i] = T::from_f64(g_qx * rxi + g_y * ryi - g_qz);
                }
            }
            [gdx, gdz, -s * gc + c * gs]
        };
        let rows: Vec<[f64; 3]> = if self.with_depth {
            d_depth
                .par_chunks_mut(n)
                .enumerate()
                .map(|(b, dd)| row_grad(b, dd))
                .collect()
        } else {
            (0..b_n)
                .into_par_iter()
                .map(|b| row_grad(b, &mut []))
                .collect()
        };
        let mut out: Vec<T> = rows.iter().flatten().map(|&v| T::from_f64(v)).collect();
        out.extend_from_slice(&d_depth);
        out
    }
}

impl CustomOp3 for Reproject {
    fn name(&self) -> &'static str {
        match self.out {
            Out::U => "fast-reproject-u",
            Out::V => "fast-reproject-v",
            Out::Depth => "fast-reproject-depth",
        }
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
        let b = l2.shape().dims()[0];
        let n = l2.shape().elem_count() / b;
        if l1.shape().dims() != [b, 3] || l3.shape().dims() != [2, n] {
            bail!("{}: shapes {:?}, {:?}, {:?}", self.name(), l1, l2, l3);
        }
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, l2.shape().clone()))
    }
    fn bwd(
        &self,
        m: &Tensor,
        depth: &Tensor,
        rays: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let b = depth.dim(0)?;
        // The motion and the rays are small: they travel as one flat input.
        let mr = Tensor::cat(&[m.flatten_all()?, rays.flatten_all()?], 0)?;
        let with_depth = depth.track_op();
        let grad = ReprojectGrad {
            out: self.out,
            cam: self.cam,
            min_depth: self.min_depth,
            batch: b,
            with_depth,
        };
        let packed = mr.apply_op3_no_bwd(depth, &g.contiguous()?, &grad)?;
        let d_m = packed.narrow(0, 0, 3 * b)?.reshape((b, 3))?;
        let d_depth = if with_depth {
            Some(
                packed
                    .narrow(0, 3 * b, depth.elem_count())?
                    .reshape(depth.dims())?,
            )
        } else {
            None
        };
        // The rays are the camera's constants.
        Ok((Some(d_m), d_depth, None))
    }
}

impl CustomOp3 for ReprojectGrad {
    fn name(&self) -> &'static str {
        "fast-reproject-grad"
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
        let len = 3 * self.batch
            + if self.with_depth {
                l2.shape().elem_count()
            } else {
                0
            };
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, Shape::from(len)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{det, rel_err};
    use candle_core::{DType, Var};

    const CAM: Pinhole = Pinhole {
        fx: 4.5,
        fy: 3.5,
        cx: 3.5,
        cy: 2.5,
    };

    type ReprojectFn =
        fn(&Tensor, &Tensor, &Tensor, [&Tensor; 3], Pinhole, f64) -> Result<[Tensor; 3]>;

    /// Depths in [0.2, 3.8) m, rays of a small camera, motions of up to 0.5 m and 0.5 rad.
    fn inputs(b: usize, n: usize) -> Result<(Tensor, Tensor, Tensor, [Tensor; 3])> {
        let depth = det(&[b, n], 31, DType::F64)?.affine(1.8, 2.0)?;
        let rx = det(&[1, n], 32, DType::F64)?.affine(0.7, 0.0)?;
        let ry = det(&[1, n], 33, DType::F64)?.affine(0.6, 0.0)?;
        let m = det(&[3, b], 34, DType::F64)?.affine(0.5, 0.0)?;
        let motion = [m.get(0)?, m.get(1)?, m.get(2)?];
        Ok((depth, rx, ry, motion))
    }

    /// The three outputs and the gradients of sum(sum_k out_k r_k) for depth and the motion.
    fn run(f: ReprojectFn, b: usize, n: usize, min_depth: f64) -> Result<Vec<Tensor>> {
        let (depth, rx, ry, motion) = inputs(b, n)?;
        let d = Var::from_tensor(&depth)?;
        let m: Vec<Var> = motion.iter().map(Var::from_tensor).collect::<Result<_>>()?;
        let outs = f(
            d.as_tensor(),
            &rx,
            &ry,
            [m[0].as_tensor(), m[1].as_tensor(), m[2].as_tensor()],
            CAM,
            min_depth,
        )?;
        let mut total = Tensor::zeros((), DType::F64, depth.device())?;
        for (k, o) in outs.iter().enumerate() {
            let r = det(o.dims(), 40 + k as u64, DType::F64)?;
            total = (total + (o * r)?.sum_all()?)?;
        }
        let g = total.backward()?;
        let mut all: Vec<Tensor> = outs.to_vec();
        all.push(g.get(d.as_tensor()).unwrap().clone());
        for v in &m {
            all.push(g.get(v.as_tensor()).unwrap().clone());
        }
        Ok(all)
    }

    #[test]
    fn fast_matches_plain_outputs_and_gradients_on_odd_shapes() -> Result<()> {
        // min_depth 0.05 keeps every point live; 1.5 clamps some (no gradient through those).
        for (b, n) in [(1usize, 1usize), (3, 7), (2, 37)] {
            // (B, N) depth here; (B, 1, H, W) in `image_shaped_depth_gives_image_shaped_outputs`.
            for min_depth in [0.05, 1.5] {
                let fast = run(reproject_fast, b, n, min_depth)?;
                let plain = run(reproject_plain, b, n, min_depth)?;
                for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                    let e = rel_err(f, p)?;
                    assert!(
                        e < 1e-12,
                        "({b}, {n}) min {min_depth} output {i}: error {e}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn image_shaped_depth_gives_image_shaped_outputs() -> Result<()> {
        let (depth, rx, ry, motion) = inputs(2, 12)?;
        let m = [&motion[0], &motion[1], &motion[2]];
        let flat = reproject_fast(&depth, &rx, &ry, m, CAM, 0.05)?;
        let img = depth.reshape((2, 1, 3, 4))?;
        for f in [reproject_fast as ReprojectFn, reproject_plain] {
            for (o, fo) in f(&img, &rx, &ry, m, CAM, 0.05)?.iter().zip(&flat) {
                assert_eq!(o.dims(), [2, 1, 3, 4]);
                assert!(rel_err(&o.reshape((2, 12))?, fo)? < 1e-12);
            }
        }
        Ok(())
    }

    #[test]
    fn gradient_matches_finite_differences() -> Result<()> {
        let (b, n) = (2, 9);
        let grads = run(reproject_fast, b, n, 0.05)?;
        let (depth, rx, ry, motion) = inputs(b, n)?;
        let r: Vec<Tensor> = (0..3)
            .map(|k| det(&[b, n], 40 + k as u64, DType::F64))
            .collect::<Result<_>>()?;
        let f = |depth: &Tensor, motion: &[Tensor; 3]| -> Result<f64> {
            let outs = reproject_fast(
                depth,
                &rx,
                &ry,
                [&motion[0], &motion[1], &motion[2]],
                CAM,
                0.05,
            )?;
            let mut t = 0.0;
            for (o, r) in outs.iter().zip(&r) {
                t += (o * r)?.sum_all()?.to_scalar::<f64>()?;
            }
            Ok(t)
        };
        let eps = 1e-6;
        let bump = |t: &Tensor, i: usize, delta: f64| -> Result<Tensor> {
            let mut v = t.flatten_all()?.to_vec1::<f64>()?;
            v[i] += delta;
            Tensor::from_vec(v, t.dims(), t.device())
        };
        let gd = grads[3].flatten_all()?.to_vec1::<f64>()?;
        for (i, &a) in gd.iter().enumerate() {
            let fd = (f(&bump(&depth, i, eps)?, &motion)? - f(&bump(&depth, i, -eps)?, &motion)?)
                / (2.0 * eps);
            assert!(
                (fd - a).abs() < 1e-6 * fd.abs().max(1.0),
                "depth {i}: {fd} vs {a}"
            );
        }
        for k in 0..3 {
            let gm = grads[4 + k].to_vec1::<f64>()?;
            assert_eq!(gm.len(), b);
            for (i, &a) in gm.iter().enumerate() {
                let mut plus = motion.clone();
                plus[k] = bump(&motion[k], i, eps)?;
                let mut minus = motion.clone();
                minus[k] = bump(&motion[k], i, -eps)?;
                let fd = (f(&depth, &plus)? - f(&depth, &minus)?) / (2.0 * eps);
                assert!(
                    (fd - a).abs() < 1e-6 * fd.abs().max(1.0),
                    "motion {k} image {i}: {fd} vs {a}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn untracked_depth_gets_no_gradient_and_bad_shapes_fall_back() -> Result<()> {
        let (depth, rx, ry, motion) = inputs(2, 5)?;
        let m = Var::from_tensor(&motion[0])?;
        let [u, _, _] = reproject_fast(
            &depth,
            &rx,
            &ry,
            [m.as_tensor(), &motion[1], &motion[2]],
            CAM,
            0.05,
        )?;
        let g = u.sum_all()?.backward()?;
        assert!(g.get(&depth).is_none());
        assert_eq!(g.get(m.as_tensor()).unwrap().dims(), [2]);
        // Rays of the wrong length: the plain path runs, and candle reports the mismatch.
        let short = rx.narrow(1, 0, 4)?;
        let m = [&motion[0], &motion[1], &motion[2]];
        assert!(reproject_fast(&depth, &short, &ry, m, CAM, 0.05).is_err());
        Ok(())
    }
}
