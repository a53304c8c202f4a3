//! Evaluating visual odometry on the floor plane: SE(2) poses and per-step motions, their
//! integration, per-step errors, ATE (unaligned and rigidly aligned), RPE over a frame delta as in
//! the TUM RGB-D benchmark, TUM-format trajectory files, and a top-down picture of paths.
//!
//! Conventions are habitat's: world +Y up, +X right, the agent faces -Z at yaw 0 and yaw turns
//! counter-clockwise seen from above (rotation about +Y). A [`Motion`] is expressed in the frame of
//! the earlier pose: `dx` along its right, `dz` along its back, so a forward step has `dz < 0`
//! (the same definition as [`crate::dataset::stats::relative_motion`]).
//!
//! Every function works on one trajectory; callers aggregate over many.

use anyhow::{bail, ensure, Context, Result};
use image::{Rgb, RgbImage};
use sim::agent::{wrap_angle, AgentState};
use std::fmt::Write as _;
use std::path::Path;

/// An agent pose on the floor plane: world position (x, z) and yaw about +Y.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Pose2 {
    pub x: f32,
    pub z: f32,
    pub yaw: f32,
}

/// A relative motion in the frame of the earlier pose: right, back, and yaw change.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Motion {
    pub dx: f32,
    pub dz: f32,
    pub dyaw: f32,
}

impl Pose2 {
    pub fn new(x: f32, z: f32, yaw: f32) -> Self {
        Self { x, z, yaw }
    }

    /// The agent's right in the world (x, z): rotation by `yaw` about +Y applied to +X.
    fn right(&self) -> (f32, f32) {
        (self.yaw.cos(), -self.yaw.sin())
    }

    /// The agent's back in the world (x, z): rotation by `yaw` about +Y applied to +Z.
    fn back(&self) -> (f32, f32) {
        (self.yaw.sin(), self.yaw.cos())
    }

    /// The pose reached by moving `step` from here; the yaw is wrapped to (-pi, pi].
    /// The exact inverse of [`Pose2::relative`].
    pub fn compose(&self, step: Motion) -> Pose2 {
        let (r, b) = (self.right(), self.back());
        Pose2 {
            x: self.x + step.dx * r.0 + step.dz * b.0,
            z: self.z + step.dx * r.1 + step.dz * b.1,
            yaw: wrap_angle(self.yaw + step.dyaw),
        }
    }

    /// The motion from `self` to `other` in `self`'s frame (yaw change wrapped to (-pi, pi]).
    pub fn relative(&self, other: &Pose2) -> Motion {
        let (ddx, ddz) = (other.x - self.x, other.z - self.z);
        let (r, b) = (self.right(), self.back());
        Motion {
            dx: ddx * r.0 + ddz * r.1,
            dz: ddx * b.0 + ddz * b.1,
            dyaw: wrap_angle(other.yaw - self.yaw),
        }
    }

    /// `self ∘ p`: the pose `p`, given in `self`'s frame, in the world. With `self` a rigid
    /// transform this moves a whole trajectory.
    pub fn transform(&self, p: Pose2) -> Pose2 {
        self.compose(Motion {
            dx: p.x,
            dz: p.z,
            dyaw: p.yaw,
        })
    }

    /// The inverse transform: `self.inverse().transform(self.transform(p)) == p`.
    pub fn inverse(&self) -> Pose2 {
        let m = self.relative(&Pose2::default());
        Pose2::new(m.dx, m.dz, m.dyaw)
    }
}

/// The poses visited from `start` by the `steps` (`steps.len() + 1` poses, `start` first).
pub fn integrate(start: Pose2, steps: &[Motion]) -> Vec<Pose2> {
    let mut out = Vec::with_capacity(steps.len() + 1);
    out.push(start);
    let mut p = start;
    for &s in steps {
        p = p.compose(s);
        out.push(p);
    }
    out
}

/// The motions between consecutive poses (`poses.len() - 1` of them).
pub fn motions(poses: &[Pose2]) -> Vec<Motion> {
    poses.windows(2).map(|w| w[0].relative(&w[1])).collect()
}

/// Errors of estimated against true per-step motions.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct StepErrors {
    /// Euclidean norm of the (dx, dz) difference, metres.
    pub translation_m: Vec<f32>,
    /// |wrap(dyaw difference)|, radians.
    pub rotation_rad: Vec<f32>,
}

impl StepErrors {
    /// Panics if the slices differ in length.
    pub fn new(estimated: &[Motion], truth: &[Motion]) -> Self {
        assert_eq!(estimated.len(), truth.len(), "step counts differ");
        let (translation_m, rotation_rad) = estimated
            .iter()
            .zip(truth)
            .map(|(e, t)| {
                (
                    (e.dx - t.dx).hypot(e.dz - t.dz),
                    wrap_angle(e.dyaw - t.dyaw).abs(),
                )
            })
            .unzip();
        Self {
            translation_m,
            rotation_rad,
        }
    }
}

/// Summary statistics of a set of values. `std` is the population standard deviation (divides by
/// n). All fields are NaN for an empty set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub mean: f32,
    pub std: f32,
    pub median: f32,
    pub max: f32,
}

impl Summary {
    pub fn of(values: &[f32]) -> Self {
        if values.is_empty() {
            return Self {
                mean: f32::NAN,
                std: f32::NAN,
                median: f32::NAN,
                max: f32::NAN,
            };
        }
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        let mut s = values.to_vec();
        s.sort_by(f32::total_cmp);
        let k = s.len() / 2;
        let median = if s.len() % 2 == 1 {
            s[k]
        } else {
            0.5 * (s[k - 1] + s[k])
        };
        Self {
            mean: mean as f32,
            std: var.sqrt() as f32,
            median,
            max: values.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        }
    }
}

/// Absolute trajectory error without alignment: RMS of the position differences over all poses
/// (the shared start included). Navigation knows its start, so this is the error an agent sees.
/// Panics if the lengths differ; NaN for empty trajectories.
pub fn ate(truth: &[Pose2], estimated: &[Pose2]) -> f32 {
    assert_eq!(truth.len(), estimated.len(), "trajectory lengths differ");
    rms(truth
        .iter()
        .zip(estimated)
        .map(|(t, e)| ((t.x - e.x) as f64).hypot((t.z - e.z) as f64)))
}

/// The rigid transform `T` (rotation about +Y and translation, no scale) minimising
/// `sum |truth_i - T(estimated_i)|^2` over positions, in closed form (Horn/Umeyama in 2-D).
/// Apply it with [`Pose2::transform`]. Identity when the estimate has no spread.
pub fn align_se2(truth: &[Pose2], estimated: &[Pose2]) -> Pose2 {
    assert_eq!(truth.len(), estimated.len(), "trajectory lengths differ");
    if truth.is_empty() {
        return Pose2::default();
    }
    let n = truth.len() as f64;
    let mean = |p: &[Pose2]| {
        let (sx, sz) = p
            .iter()
            .fold((0.0, 0.0), |a, q| (a.0 + q.x as f64, a.1 + q.z as f64));
        (sx / n, sz / n)
    };
    let (mt, me) = (mean(truth), mean(estimated));
    // Rotation by yaw about +Y maps (x, z) to (x c + z s, -x s + z c); maximise
    // sum t . R e = c * sum(t.e) + s * sum(tx ez - tz ex).
    let (mut cos_term, mut sin_term) = (0.0f64, 0.0f64);
    for (t, e) in truth.iter().zip(estimated) {
        let (tx, tz) = (t.x as f64 - mt.0, t.z as f64 - mt.1);
        let (ex, ez) = (e.x as f64 - me.0, e.z as f64 - me.1);
        cos_term += tx * ex + tz * ez;
        sin_term += tx * ez - tz * ex;
    }
    let yaw = if cos_term == 0.0 && sin_term == 0.0 {
        0.0
    } else {
        sin_term.atan2(cos_term)
    };
    let (c, s) = (yaw.cos(), yaw.sin());
    Pose2 {
        x: (mt.0 - (me.0 * c + me.1 * s)) as f32,
        z: (mt.1 - (-me.0 * s + me.1 * c)) as f32,
        yaw: yaw as f32,
    }
}

/// Absolute trajectory error after the least-squares rigid alignment of [`align_se2`] (the TUM
/// benchmark's ATE, without scale). Panics if the lengths differ; NaN for empty trajectories.
pub fn ate_aligned(truth: &[Pose2], estimated: &[Pose2]) -> f32 {
    let t = align_se2(truth, estimated);
    let moved: Vec<Pose2> = estimated.iter().map(|&e| t.transform(e)).collect();
    ate(truth, &moved)
}

/// Relative pose error over a frame delta.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rpe {
    /// RMS of the translation of the relative-pose error, metres.
    pub translation_rms_m: f32,
    /// RMS of the rotation angle of the relative-pose error, radians.
    pub rotation_rms_rad: f32,
    /// Number of pose pairs (i, i + delta); to pool trajectories weight the squared RMS by it.
    pub count: usize,
}

/// RPE as in the TUM benchmark: for every pair (i, i + delta),
/// `E_i = (Q_i^-1 Q_{i+delta})^-1 (P_i^-1 P_{i+delta})` with Q the truth and P the estimate; the
/// translation and rotation-angle RMS over all pairs. `None` when no pair exists.
/// Panics if the lengths differ or `delta == 0`.
pub fn rpe(truth: &[Pose2], estimated: &[Pose2], delta: usize) -> Option<Rpe> {
    assert_eq!(truth.len(), estimated.len(), "trajectory lengths differ");
    assert!(delta >= 1, "frame delta must be at least 1");
    if truth.len() <= delta {
        return None;
    }
    let pairs = truth.len() - delta;
    let (mut st, mut sr) = (0.0f64, 0.0f64);
    for i in 0..pairs {
        let q = truth[i].relative(&truth[i + delta]);
        let p = estimated[i].relative(&estimated[i + delta]);
        // E = q^-1 p: its translation is R(q)^-1 (t_p - t_q), whose norm is |t_p - t_q|, and its
        // angle is the yaw difference.
        st += ((p.dx - q.dx) as f64).powi(2) + ((p.dz - q.dz) as f64).powi(2);
        sr += (wrap_angle(p.dyaw - q.dyaw) as f64).powi(2);
    }
    Some(Rpe {
        translation_rms_m: (st / pairs as f64).sqrt() as f32,
        rotation_rms_rad: (sr / pairs as f64).sqrt() as f32,
        count: pairs,
    })
}

fn rms(values: impl Iterator<Item = f64>) -> f32 {
    let (mut s, mut n) = (0.0f64, 0usize);
    for v in values {
        s += v * v;
        n += 1;
    }
    if n == 0 {
        f32::NAN
    } else {
        (s / n as f64).sqrt() as f32
    }
}

/// Writes a trajectory in the TUM format: a `#` header line, then one line
/// `timestamp tx ty tz qx qy qz qw` per pose in habitat's world frame, with `ty` the camera height
/// and the unit quaternion of the rotation by yaw about +Y (`qw >= 0`).
pub fn write_tum(
    path: &Path,
    timestamps: &[f64],
    poses: &[Pose2],
    camera_height_m: f32,
) -> Result<()> {
    ensure!(
        timestamps.len() == poses.len(),
        "{} timestamps for {} poses",
        timestamps.len(),
        poses.len()
    );
    let mut s = String::from(
        "# timestamp tx ty tz qx qy qz qw (habitat world frame: +Y up, agent faces -Z at yaw 0)\n",
    );
    for (t, p) in timestamps.iter().zip(poses) {
        let mut q = AgentState::new(glam::Vec3::ZERO, wrap_angle(p.yaw)).quat_xyzw();
        if q[3] < 0.0 {
            q = q.map(|c| -c);
        }
        writeln!(
            s,
            "{t} {} {camera_height_m} {} {} {} {} {}",
            p.x, p.z, q[0], q[1], q[2], q[3]
        )
        .expect("writing to a string");
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Reads a TUM-format trajectory (as [`write_tum`] writes it; `#` comments and blank lines are
/// skipped). The height is dropped and the yaw is that of the quaternion about +Y.
pub fn read_tum(path: &Path) -> Result<(Vec<f64>, Vec<Pose2>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let (mut times, mut poses) = (Vec::new(), Vec::new());
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = || format!("{}:{}", path.display(), k + 1);
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 8 {
            bail!("{}: expected 8 fields, found {}", at(), fields.len());
        }
        let mut v = [0.0f64; 8];
        for (j, f) in fields.iter().enumerate() {
            v[j] = f
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| {
                    format!("{}: field {} is not a finite number: {f:?}", at(), j + 1)
                })?;
        }
        let q = [v[4] as f32, v[5] as f32, v[6] as f32, v[7] as f32];
        let norm = q.iter().map(|c| c * c).sum::<f32>().sqrt();
        if norm <= 1e-6 {
            bail!("{}: zero quaternion", at());
        }
        times.push(v[0]);
        poses.push(Pose2::new(
            v[1] as f32,
            v[3] as f32,
            AgentState::yaw_from_quat_xyzw(q),
        ));
    }
    Ok((times, poses))
}

/// Colours of [`plot_trajectories`].
pub const TRUE_RGB: [u8; 3] = [0, 160, 0];
pub const ESTIMATED_RGB: [u8; 3] = [220, 0, 0];
const GRID_RGB: [u8; 3] = [222, 222, 222];
const START_RGB: [u8; 3] = [0, 0, 0];

/// Draws each (true, estimated) pair top-down on a white `size_px` square, north (-Z) up and +X
/// right: true paths green, estimated red (on top), each start a black disc, a light grey grid
/// every metre (every 10^k m when 1 m lines would be under 4 px apart), all auto-scaled to fit
/// with a margin. Non-finite poses are left out.
pub fn plot_trajectories(
    path: &Path,
    pairs: &[(Vec<Pose2>, Vec<Pose2>)],
    size_px: u32,
) -> Result<()> {
    ensure!(size_px >= 16, "picture size {size_px} px is too small");
    let finite = |p: &&Pose2| p.x.is_finite() && p.z.is_finite();
    let all = pairs
        .iter()
        .flat_map(|(t, e)| t.iter().chain(e.iter()))
        .filter(finite);
    let (mut x0, mut x1, mut z0, mut z1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    for p in all {
        (x0, x1, z0, z1) = (x0.min(p.x), x1.max(p.x), z0.min(p.z), z1.max(p.z));
    }
    if x0 > x1 {
        (x0, x1, z0, z1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // At least 2 m shown in each direction, centred on the paths.
    let span = (x1 - x0).max(z1 - z0).max(2.0);
    let (cx, cz) = (0.5 * (x0 + x1), 0.5 * (z0 + z1));
    let margin = (size_px as f32 * 0.06).max(4.0);
    let scale = (size_px as f32 - 2.0 * margin) / span;
    let half = 0.5 * size_px as f32;
    let to_px = |x: f32, z: f32| ((x - cx) * scale + half, (z - cz) * scale + half);

    let mut img = RgbImage::from_pixel(size_px, size_px, Rgb([255, 255, 255]));
    let mut grid_m = 1.0f32;
    while grid_m * scale < 4.0 {
        grid_m *= 10.0;
    }
    let (wx0, wz0) = (cx - half / scale, cz - half / scale);
    let (wx1, wz1) = (cx + half / scale, cz + half / scale);
    let mut g = (wx0 / grid_m).ceil() * grid_m;
    while g <= wx1 {
        let px = to_px(g, 0.0).0.round() as i64;
        for y in 0..size_px as i64 {
            put(&mut img, px, y, GRID_RGB);
        }
        g += grid_m;
    }
    let mut g = (wz0 / grid_m).ceil() * grid_m;
    while g <= wz1 {
        let py = to_px(0.0, g).1.round() as i64;
        for x in 0..size_px as i64 {
            put(&mut img, x, py, GRID_RGB);
        }
        g += grid_m;
    }

    let draw = |img: &mut RgbImage, poses: &[Pose2], c: [u8; 3]| {
        for w in poses.windows(2) {
            if finite(&&w[0]) && finite(&&w[1]) {
                line(img, to_px(w[0].x, w[0].z), to_px(w[1].x, w[1].z), c);
            }
        }
    };
    for (t, _) in pairs {
        draw(&mut img, t, TRUE_RGB);
    }
    for (_, e) in pairs {
        draw(&mut img, e, ESTIMATED_RGB);
    }
    for (t, e) in pairs {
        if let Some(s) = t.first().or(e.first()).filter(finite) {
            let (sx, sy) = to_px(s.x, s.z);
            disc(
                &mut img,
                sx,
                sy,
                (size_px as f32 * 0.008).max(3.0),
                START_RGB,
            );
        }
    }
    crate::viz::save_rgb(img.as_raw(), size_px as usize, size_px as usize, path)
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

/// A Bresenham line two pixels thick (each point stamps a 2x2 block).
fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: [u8; 3]) {
    // Clamp far-off endpoints so a diverged estimate cannot make the loop run for ages.
    let lim = 4.0 * img.width().max(img.height()) as f32;
    let clampv = |v: f32| v.clamp(-lim, lim).round() as i64;
    let (mut x, mut y) = (clampv(a.0), clampv(a.1));
    let (x1, y1) = (clampv(b.0), clampv(b.1));
    let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
    let (sx, sy) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        for (ox, oy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            put(img, x + ox, y + oy, c);
        }
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

fn disc(img: &mut RgbImage, cx: f32, cy: f32, r: f32, c: [u8; 3]) {
    for y in (cy - r).floor() as i64..=(cy + r).ceil() as i64 {
        for x in (cx - r).floor() as i64..=(cx + r).ceil() as i64 {
            if (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2) <= r * r {
                put(img, x, y, c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::format::PoseRecord;
    use crate::dataset::stats::relative_motion;
    use std::f32::consts::{FRAC_PI_2, PI};

    /// A small deterministic generator (xorshift), uniform in [lo, hi).
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            lo + (hi - lo) * ((self.0 >> 40) as f32 / (1u64 << 24) as f32)
        }
        fn pose(&mut self) -> Pose2 {
            Pose2::new(
                self.uniform(-20.0, 20.0),
                self.uniform(-20.0, 20.0),
                self.uniform(-PI, PI),
            )
        }
    }

    fn close(a: Pose2, b: Pose2, tol: f32) -> bool {
        (a.x - b.x).abs() < tol && (a.z - b.z).abs() < tol && wrap_angle(a.yaw - b.yaw).abs() < tol
    }

    /// A wiggly path of forward steps and turns.
    fn path(n: usize) -> Vec<Pose2> {
        let steps: Vec<Motion> = (0..n)
            .map(|i| Motion {
                dx: 0.01 * (i % 3) as f32,
                dz: -0.25,
                dyaw: 0.2 * ((i as f32) * 0.7).sin(),
            })
            .collect();
        integrate(Pose2::new(1.0, -2.0, 0.3), &steps)
    }

    #[test]
    fn compose_inverts_relative_and_matches_the_dataset_definition() {
        let mut r = Rng(0x9e3779b97f4a7c15);
        for _ in 0..200 {
            let (p, q) = (r.pose(), r.pose());
            let m = p.relative(&q);
            assert!(close(p.compose(m), q, 1e-4), "{p:?} {q:?} {m:?}");
            let back = p.relative(&p.compose(m));
            assert!((back.dx - m.dx).abs() < 1e-4 && (back.dz - m.dz).abs() < 1e-4);
            let rec = |p: Pose2| PoseRecord {
                position: [p.x, 1.25, p.z],
                yaw_rad: p.yaw,
            };
            let (dx, dz, dyaw) = relative_motion(&rec(p), &rec(q));
            assert!(
                (dx - m.dx).abs() < 1e-4
                    && (dz - m.dz).abs() < 1e-4
                    && (dyaw - m.dyaw).abs() < 1e-5,
                "{m:?} vs {dx} {dz} {dyaw}"
            );
            let t = r.pose();
            assert!(close(t.inverse().transform(t.transform(p)), p, 1e-4));
        }
        // A forward step moves along AgentState::forward; a positive dyaw is a left turn.
        let p = Pose2::new(1.0, 2.0, 0.5);
        let s = AgentState::new(glam::Vec3::new(1.0, 0.0, 2.0), 0.5);
        let q = p.compose(Motion {
            dx: 0.0,
            dz: -0.25,
            dyaw: 0.1,
        });
        let f = s.position + s.forward() * 0.25;
        assert!((q.x - f.x).abs() < 1e-6 && (q.z - f.z).abs() < 1e-6 && (q.yaw - 0.6).abs() < 1e-6);
    }

    #[test]
    fn a_square_path_returns_to_its_start() {
        let start = Pose2::new(3.0, -1.0, 0.4);
        let side = Motion {
            dx: 0.0,
            dz: -1.5,
            dyaw: FRAC_PI_2,
        };
        let poses = integrate(start, &[side; 4]);
        assert_eq!(poses.len(), 5);
        assert!(close(poses[4], start, 1e-5), "{:?}", poses[4]);
        // The corners are 1.5 m apart and the first one is ahead of the start.
        let f = AgentState::new(glam::Vec3::ZERO, 0.4).forward();
        assert!((poses[1].x - (3.0 + 1.5 * f.x)).abs() < 1e-5);
        assert!(((poses[2].x - poses[1].x).hypot(poses[2].z - poses[1].z) - 1.5).abs() < 1e-5);
        assert_eq!(motions(&poses).len(), 4);
    }

    #[test]
    fn step_errors_and_summary() {
        let t = [Motion {
            dx: 0.0,
            dz: -0.25,
            dyaw: PI - 0.05,
        }; 2];
        let e = [
            Motion {
                dx: 0.03,
                dz: -0.21,
                dyaw: -PI + 0.05,
            },
            t[0],
        ];
        let s = StepErrors::new(&e, &t);
        assert!((s.translation_m[0] - 0.05).abs() < 1e-6 && s.translation_m[1] == 0.0);
        assert!(
            (s.rotation_rad[0] - 0.1).abs() < 1e-5,
            "{:?}",
            s.rotation_rad
        );
        let m = Summary::of(&[4.0, 1.0, 3.0, 2.0]);
        assert_eq!((m.mean, m.median, m.max), (2.5, 2.5, 4.0));
        assert!((m.std - 1.25f32.sqrt()).abs() < 1e-6);
        assert_eq!(Summary::of(&[3.0, 1.0, 2.0]).median, 2.0);
        assert!(Summary::of(&[]).mean.is_nan());
    }

    #[test]
    fn ate_unaligned_and_aligned() {
        let t = path(30);
        assert_eq!(ate(&t, &t), 0.0);
        assert_eq!(ate_aligned(&t, &t), 0.0);
        let shifted: Vec<Pose2> = t
            .iter()
            .map(|p| Pose2::new(p.x + 0.3, p.z - 0.4, p.yaw))
            .collect();
        assert!((ate(&t, &shifted) - 0.5).abs() < 1e-5);
        assert!(ate_aligned(&t, &shifted) < 1e-4);
        // A rigidly moved copy: large unaligned error, none after alignment, and the alignment
        // found is the inverse motion.
        let m = Pose2::new(2.0, -1.0, 0.7);
        let moved: Vec<Pose2> = t.iter().map(|&p| m.transform(p)).collect();
        assert!(ate(&t, &moved) > 1.0);
        assert!(
            ate_aligned(&t, &moved) < 1e-4,
            "{}",
            ate_aligned(&t, &moved)
        );
        let a = align_se2(&t, &moved);
        assert!(close(a, m.inverse(), 1e-4), "{a:?} vs {:?}", m.inverse());
        // Alignment never makes it worse than no alignment.
        let noisy: Vec<Pose2> = t
            .iter()
            .enumerate()
            .map(|(i, p)| Pose2::new(p.x + 0.02 * i as f32, p.z, p.yaw))
            .collect();
        assert!(ate_aligned(&t, &noisy) <= ate(&t, &noisy) + 1e-6);
    }

    #[test]
    fn rpe_of_one_wrong_step() {
        let n = 20;
        let t = path(n);
        let mut steps = motions(&t);
        let k = 7;
        steps[k].dx += 0.1;
        steps[k].dyaw += 0.05;
        let e = integrate(t[0], &steps);
        let r = rpe(&t, &e, 1).unwrap();
        assert_eq!(r.count, n);
        assert!((r.translation_rms_m - (0.01 / n as f32).sqrt()).abs() < 1e-5);
        assert!((r.rotation_rms_rad - 0.05 / (n as f32).sqrt()).abs() < 1e-5);
        // A translation-only error shows in the two pairs of delta 2 that span it.
        let mut steps = motions(&t);
        steps[k].dz += 0.1;
        let e = integrate(t[0], &steps);
        let r = rpe(&t, &e, 2).unwrap();
        assert_eq!(r.count, n - 1);
        assert!((r.translation_rms_m - (0.02 / (n - 1) as f32).sqrt()).abs() < 1e-5);
        assert!(r.rotation_rms_rad < 1e-5);
        assert!(rpe(&t, &e, n + 1).is_none());
        assert_eq!(rpe(&t, &t, 3).unwrap().translation_rms_m, 0.0);
    }

    #[test]
    fn tum_round_trip_and_bad_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("traj.txt");
        let mut poses = path(12);
        poses.push(Pose2::new(0.5, 0.5, PI));
        poses.push(Pose2::new(0.5, 0.5, -3.0));
        let times: Vec<f64> = (0..poses.len()).map(|i| 1000.0 + 0.1 * i as f64).collect();
        write_tum(&p, &times, &poses, 1.25).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.starts_with('#'));
        for l in text.lines().skip(1) {
            let v: Vec<f64> = l.split(' ').map(|f| f.parse().unwrap()).collect();
            assert_eq!(v.len(), 8);
            assert_eq!(v[2], 1.25);
            let norm = v[4..].iter().map(|c| c * c).sum::<f64>().sqrt();
            assert!((norm - 1.0).abs() < 1e-6 && v[7] >= 0.0 && v[4] == 0.0 && v[6] == 0.0);
        }
        let (t2, p2) = read_tum(&p).unwrap();
        assert_eq!(t2, times);
        assert_eq!(p2.len(), poses.len());
        for (a, b) in poses.iter().zip(&p2) {
            assert!(close(*a, *b, 1e-5), "{a:?} {b:?}");
        }
        assert!(write_tum(&p, &times[1..], &poses, 1.25).is_err());

        std::fs::write(&p, "# header\n0 1 1.25 2 0 0 0 1\n\n1 1 1.25 x 0 0 0 1\n").unwrap();
        let err = format!("{:#}", read_tum(&p).unwrap_err());
        assert!(err.contains(":4:") && err.contains("field 4"), "{err}");
        std::fs::write(&p, "0 1 1.25 2 0 0 0 1\n1 2 3\n").unwrap();
        let err = format!("{:#}", read_tum(&p).unwrap_err());
        assert!(err.contains(":2:") && err.contains("8 fields"), "{err}");
        std::fs::write(&p, "0 1 1.25 2 0 0 0 0\n").unwrap();
        assert!(read_tum(&p).is_err());
    }

    #[test]
    fn plot_writes_a_png_with_both_colours() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("paths.png");
        let t = path(40);
        let mut steps = motions(&t);
        for s in &mut steps {
            s.dyaw += 0.02;
        }
        let e = integrate(t[0], &steps);
        let other = integrate(Pose2::default(), &[Motion::default(); 3]);
        plot_trajectories(&p, &[(t, e), (other.clone(), other)], 200).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (200, 200));
        let has = |c: [u8; 3]| img.pixels().any(|px| px.0 == c);
        assert!(has(TRUE_RGB) && has(ESTIMATED_RGB) && has(START_RGB) && has(GRID_RGB));
        assert!(plot_trajectories(&p, &[], 4).is_err());
        plot_trajectories(&p, &[], 64).unwrap();
    }
}
