//! A drift-free heading from the scene's walls: the Manhattan-world prior of indoor scenes.
//!
//! Most rooms are built from walls at right angles. The normals of a depth image's vertical
//! surfaces then point along two horizontal directions 90 degrees apart, so one depth frame
//! tells the camera's yaw relative to the walls, modulo 90 degrees. Frame-to-frame VO
//! accumulates its yaw errors step by step (the heading error is what caps GPS-free success:
//! `docs/results/vo.md`); the wall direction does not accumulate: the yaw since the start is
//! pinned to the start frame's wall direction, and the VO's own integrated yaw only picks the
//! right one of the four 90-degree branches. This is the decoupling of rotation from
//! translation of structured-scene RGB-D odometry (Kim, Coltin and Kim, "Low-drift visual
//! odometry in structured environments by decoupling rotational and translational motion",
//! ICRA 2018; the Manhattan world of Coughlan and Yuille, ICCV 1999), here with the
//! vertical known (the camera is level on a wheeled robot).
//!
//! With a noisy depth sensor (Redwood's: each frame's walls off by about a degree) the pin
//! becomes a filter ([`ManhattanHeading`]): the walls are weighed against the refined VO step
//! by their measured precision, and later frames refine the start frame's reference.
//!
//! Nothing here reads a pose: the inputs are depth images and the VO's own estimates. Scenes
//! whose walls are not at right angles fail the measurement's checks (too little support on
//! one direction pair) or the gate against the VO's prediction, and the VO's yaw is kept.

use crate::se2::wrap_angle;
use sim::render::Intrinsics;
use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// The walls' direction seen in one depth frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WallDirection {
    /// The camera-frame yaw of the walls' normals, modulo 90 degrees, in [-pi/4, pi/4) (yaw
    /// counter-clockwise seen from above, 0 = the camera's forward axis, as `se2::Pose2`). A
    /// camera at start-relative yaw `psi` sees walls of start-frame direction `alpha` at
    /// `alpha - psi`.
    pub angle: f32,
    /// The share of the image's pixels whose normal agrees with `angle` (within the inlier
    /// band).
    pub support: f32,
    /// The spread of the inliers' normals about `angle` (radians of wall yaw, their
    /// standard deviation): how well the frame's normals agree.
    pub spread: f32,
}

/// How the wall direction is measured and used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadingConfig {
    /// Depth readings below this (m) are invalid.
    pub min_depth_m: f32,
    /// A pixel is on a vertical surface when its normal's vertical component is below this
    /// (a fraction of the unit normal).
    pub max_vertical: f32,
    /// Half-width of the inlier band around the histogram's peak, radians of wall yaw.
    pub inlier_rad: f32,
    /// The least share of pixels that must agree for a measurement.
    pub min_support: f32,
    /// A measurement further than this (radians) from the VO's predicted yaw is ignored.
    pub gate_rad: f32,
    /// The normals are central differences over this many pixels each side at an image 64
    /// pixels wide (the VO camera's), scaled with the width (at least one). One pixel is
    /// exact on rendered depth but reads a noisy sensor's quantisation steps as tilted
    /// surfaces: with Redwood depth noise, the expert-driven drift of the first 30 val episodes
    /// (`eval-vo --episodes val --limit 30 --noise redwood`) ends within 0.36 m on 53% at one
    /// pixel, 70% at two, 77% at three, 67% at four and five; on clean depth three pixels
    /// leave it as it was (mean final error 0.067 m against 0.066 m, 100% within 0.36 m).
    /// Unscaled, three pixels at 32 px lose the walls of a small room's views.
    pub normal_step_px: usize,
    /// The variance (rad^2) the yaw gains per step between measurements: the error of a
    /// refined VO step's yaw (under Redwood depth noise about 0.011 rad mean absolute, on
    /// clean depth 0.006; `ManhattanHeading`).
    pub step_var: f32,
    /// 0 (the default): every wall measurement is taken as exact and pins the yaw. Above 0
    /// (`filtered`: 16), a frame's wall measurement has standard deviation `noise_gain * s^2 /
    /// support`, s the median spread of the episode's measurements so far (the sensor's
    /// noise: about 0.0024 rad on rendered depth, 0.013 under Redwood's), `support` the
    /// frame's. Fitted on the expert-driven first 100 val episodes, where the frames' errors
    /// (against the truth) fall as 1 / support: rms 0.047 rad at support 0.065, 0.0097 at
    /// 0.35 under Redwood; 0.0006 and 0.0002 on clean depth.
    pub noise_gain: f32,
    /// Measurements more precise than this (standard deviation, rad) pin the yaw outright;
    /// less precise ones are worth a refined yaw prediction ([`ManhattanHeading::noisy`]).
    pub precise_rad: f32,
}

impl HeadingConfig {
    /// The walls weighed by their measured precision ([`ManhattanHeading`]'s filter), for a
    /// noisy depth sensor. EXPERIMENT, not the default: under Redwood depth noise it halves
    /// the per-step error of the expert-driven VO (first 100 val episodes: 2.44 cm / 0.0108 rad
    /// against 4.10 cm / 0.0200) but not its final error (0.272 m mean against 0.266), which a
    /// forward under-estimate (+0.44 cm a forward step) dominates, and the navigation of the
    /// first 142 val episodes under Redwood ties (38.0% against 38.7%), at the cost of a free
    /// refinement before the pinned one on every noisy step (not timed side by side).
    pub fn filtered() -> Self {
        Self {
            noise_gain: 16.0,
            ..Self::default()
        }
    }

    /// The normals' half-stencil (pixels) at an image `width` pixels wide.
    pub fn normal_step_at(&self, width: usize) -> usize {
        ((self.normal_step_px as f32 * width as f32 / 64.0).round() as usize).max(1)
    }
}

impl Default for HeadingConfig {
    fn default() -> Self {
        Self {
            min_depth_m: 0.1,
            max_vertical: 0.2,
            inlier_rad: 2f32.to_radians(),
            min_support: 0.05,
            gate_rad: 0.5,
            normal_step_px: 3,
            step_var: 1e-4,
            noise_gain: 0.0,
            precise_rad: 2e-3,
        }
    }
}

/// What holds a dead-reckoned heading, for reports and progress lines: "" for the VO's own yaw
/// (`None`), else the walls (plain or `HeadingConfig::filtered`) and whether the zero-motion
/// test runs. `eval`, `eval-vo` and `train-policy` all describe their VO with it.
pub fn describe(heading: Option<&HeadingConfig>, standing: bool) -> &'static str {
    match heading {
        None => "",
        Some(h) if *h == HeadingConfig::filtered() => {
            if standing {
                ", heading filtered against the walls, zero-motion test"
            } else {
                ", heading filtered against the walls"
            }
        }
        Some(_) if standing => ", heading pinned to the walls, zero-motion test",
        Some(_) => ", heading pinned to the walls",
    }
}

/// `a` wrapped to [-pi/4, pi/4): the 90-degree ambiguity of a wall direction.
pub fn wrap_quarter(a: f32) -> f32 {
    (a + FRAC_PI_4).rem_euclid(FRAC_PI_2) - FRAC_PI_4
}

/// Histogram bins over the fourfold angle (each bin is 1 degree of wall yaw).
const BINS: usize = 90;

/// The walls' direction in a z-depth image (metres, row-major, `width x height`, pinhole
/// `intr`; 0 = no reading), or None when too few pixels agree on one (or the image is
/// narrower than the normals' stencil).
pub fn wall_direction(
    depth_m: &[f32],
    width: usize,
    height: usize,
    intr: Intrinsics,
    cfg: &HeadingConfig,
) -> Option<WallDirection> {
    assert_eq!(depth_m.len(), width * height, "depth image size");
    let valid = |d: f32| d.is_finite() && d >= cfg.min_depth_m;
    let point = |i: usize, j: usize| {
        let d = depth_m[j * width + i];
        intr.ray(i as f32 + 0.5, j as f32 + 0.5) * d
    };
    // Fourfold angles of the vertical surfaces' normals (the fourfold angle makes the four
    // directions of a right-angled pair of walls one).
    let mut votes: Vec<f32> = Vec::with_capacity(width * height / 2);
    let st = cfg.normal_step_at(width);
    if width < 2 * st + 1 || height < 2 * st + 1 {
        return None;
    }
    for j in st..height - st {
        for i in st..width - st {
            let ds = [
                depth_m[j * width + i],
                depth_m[j * width + i - st],
                depth_m[j * width + i + st],
                depth_m[(j - st) * width + i],
                depth_m[(j + st) * width + i],
            ];
            if !ds.iter().all(|&d| valid(d)) {
                continue;
            }
            // Silhouettes: a neighbour far off the centre's depth is another surface.
            if ds[1..].iter().any(|&d| (d - ds[0]).abs() > 0.1 * ds[0]) {
                continue;
            }
            let du = point(i + st, j) - point(i - st, j);
            let dv = point(i, j + st) - point(i, j - st);
            let n = du.cross(dv);
            let len = n.length();
            if len <= 0.0 || (n.y / len).abs() > cfg.max_vertical {
                continue;
            }
            // The normal's yaw in the Pose2 convention: 0 along forward (-z), positive left.
            let theta = (-n.x).atan2(-n.z);
            votes.push(wrap_angle(4.0 * theta));
        }
    }
    if votes.is_empty() {
        return None;
    }
    let bin_of = |phi: f32| (((phi + PI) / (2.0 * PI) * BINS as f32) as usize).min(BINS - 1);
    let mut hist = [0u32; BINS];
    for &phi in &votes {
        hist[bin_of(phi)] += 1;
    }
    // The peak of the circularly smoothed histogram.
    let smoothed = |b: usize| hist[(b + BINS - 1) % BINS] + 2 * hist[b] + hist[(b + 1) % BINS];
    let peak = (0..BINS).max_by_key(|&b| smoothed(b)).expect("bins");
    let centre = -PI + (peak as f32 + 0.5) * 2.0 * PI / BINS as f32;
    // The circular mean of the inliers around the peak.
    let band = 4.0 * cfg.inlier_rad;
    let (mut s, mut c, mut n) = (0f64, 0f64, 0usize);
    for &phi in &votes {
        let d = wrap_angle(phi - centre);
        if d.abs() <= band {
            s += (d as f64).sin();
            c += (d as f64).cos();
            n += 1;
        }
    }
    let support = n as f32 / (width * height) as f32;
    if n == 0 || support < cfg.min_support {
        return None;
    }
    let mean = s.atan2(c) as f32;
    // Their spread about that mean: a second pass over the votes (no buffer per frame).
    let var = votes
        .iter()
        .map(|&phi| wrap_angle(phi - centre))
        .filter(|d| d.abs() <= band)
        .map(|d| (d - mean).powi(2))
        .sum::<f32>()
        / n as f32;
    let phi = wrap_angle(centre + mean);
    Some(WallDirection {
        angle: wrap_quarter(phi / 4.0),
        support,
        spread: var.sqrt() / 4.0,
    })
}

/// One episode's heading: the VO's integrated yaw, pinned to the start frame's walls whenever
/// a frame measures them.
///
/// A Kalman filter over two angles: the walls' direction in the start frame (`reference`,
/// modulo 90 degrees, set by the first measurement) and the current yaw. Between frames the
/// yaw moves by the estimator's step (its variance grows by `step_var`); a frame's walls
/// measure `reference - yaw` with the variance of [`HeadingConfig::noise_gain`]. By default
/// (`noise_gain` 0) every measurement is exact and pins the yaw outright. With
/// [`HeadingConfig::filtered`], on rendered depth a measurement's error (about 1e-4 rad) is
/// still far below a step's and it pins alike; under a noisy sensor (Redwood: about 0.02 rad
/// a frame) it weighs the walls against the refined VO step, and later frames refine the
/// reference instead of the first frame's error staying all episode long.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ManhattanHeading {
    cfg: HeadingConfig,
    /// The walls' start-frame direction, modulo 90 degrees (set by the first measurement).
    reference: Option<f32>,
    /// The covariance of (reference, yaw).
    cov: [[f32; 2]; 2],
    /// The spreads of the episode's measurements so far (the sensor's noise level).
    spreads: Vec<f32>,
    /// Measurements used so far.
    pub used: usize,
}

impl ManhattanHeading {
    pub fn new(cfg: HeadingConfig) -> Self {
        Self {
            cfg,
            ..Default::default()
        }
    }

    /// The episode's first frame (start-relative yaw 0): its walls, if measured, become the
    /// reference.
    pub fn start(&mut self, wall: Option<WallDirection>) {
        self.correct(0.0, wall);
    }

    /// The standard deviation (rad) of a measurement `wall` (None without one), the
    /// episode's spreads so far and this frame's taken as the sensor's noise.
    fn measurement_sd(&self, wall: Option<WallDirection>) -> Option<f32> {
        let w = wall?;
        if self.cfg.noise_gain == 0.0 {
            return Some(0.0); // every measurement exact: no need for the sensor's noise level
        }
        let mut s: Vec<f32> = self.spreads.iter().copied().chain([w.spread]).collect();
        let mid = s.len() / 2;
        let (_, median, _) = s.select_nth_unstable_by(mid, f32::total_cmp);
        Some(self.cfg.noise_gain * *median * *median / w.support.max(1e-3))
    }

    /// Whether the walls of this frame, if measured, are too noisy to pin the yaw outright: the
    /// step's prediction then matters and should be the refined VO's yaw, not the network's.
    pub fn noisy(&self, wall: Option<WallDirection>) -> bool {
        self.measurement_sd(wall)
            .is_some_and(|sd| sd > self.cfg.precise_rad)
    }

    /// A step's yaw change pinned to the walls: `prev_yaw` is the earlier frame's (pinned)
    /// start-relative yaw, `predicted_dyaw` the estimator's yaw change, `wall` the later
    /// frame's walls. None when the walls give nothing (the estimator's yaw stands).
    pub fn step_yaw(
        &mut self,
        prev_yaw: f32,
        predicted_dyaw: f32,
        wall: Option<WallDirection>,
    ) -> Option<f32> {
        self.cov[1][1] += self.cfg.step_var;
        let pinned = self.correct(prev_yaw + predicted_dyaw, wall)?;
        Some(wrap_angle(pinned - prev_yaw))
    }

    /// The filtered yaw of a frame whose predicted (start-relative) yaw is `yaw` and whose
    /// walls were measured as `wall`; None when there is no measurement, it is the first
    /// (the reference is set), or it is further than the gate from `yaw`.
    pub fn correct(&mut self, yaw: f32, wall: Option<WallDirection>) -> Option<f32> {
        let r_sd = self.measurement_sd(wall)?;
        let w = wall?;
        if self.cfg.noise_gain > 0.0 {
            self.spreads.push(w.spread);
        }
        let r_var = r_sd * r_sd;
        let p = self.cov;
        let Some(alpha) = self.reference else {
            // reference = yaw + angle: its variance is the yaw's plus the measurement's.
            self.reference = Some(wrap_quarter(yaw + w.angle));
            self.cov = [[p[1][1] + r_var, p[1][1]], [p[1][1], p[1][1]]];
            return None;
        };
        if r_var == 0.0 {
            // Exact walls (`noise_gain` 0): the plain pin.
            let d = wrap_quarter(alpha - w.angle - yaw);
            if d.abs() > self.cfg.gate_rad {
                return None;
            }
            self.used += 1;
            return Some(wrap_angle(yaw + d));
        }
        // The innovation: the walls measured against the walls predicted (reference - yaw).
        let y = wrap_quarter(w.angle - (alpha - yaw));
        if y.abs() > self.cfg.gate_rad {
            return None;
        }
        self.used += 1;
        // H = [1, -1]: S = H P H^T + R, K = P H^T / S.
        let s = p[0][0] + p[1][1] - 2.0 * p[0][1] + r_var;
        if s <= 1e-12 {
            // Nothing uncertain: the walls pin the yaw.
            return Some(wrap_angle(yaw - y));
        }
        let k = [(p[0][0] - p[0][1]) / s, (p[1][0] - p[1][1]) / s];
        let h = [p[0][0] - p[1][0], p[0][1] - p[1][1]];
        self.cov = [
            [p[0][0] - k[0] * h[0], p[0][1] - k[0] * h[1]],
            [p[1][0] - k[1] * h[0], p[1][1] - k[1] * h[1]],
        ];
        self.reference = Some(wrap_quarter(alpha + k[0] * y));
        Some(wrap_angle(yaw + k[1] * y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// The z-depth image of a camera at yaw `psi` (start frame) standing at (x, z) inside the
    /// axis-aligned box [-3, 2] x [-4, 1.5] (walls only: the floor and ceiling are beyond the
    /// image's vertical field of view at this size), ray-cast.
    fn box_depth(psi: f32, x: f32, z: f32, w: usize, h: usize, intr: Intrinsics) -> Vec<f32> {
        let (lo, hi) = ((-3.0f32, -4.0f32), (2.0f32, 1.5f32));
        let mut out = vec![0f32; w * h];
        for j in 0..h {
            for i in 0..w {
                let r = intr.ray(i as f32 + 0.5, j as f32 + 0.5);
                // Camera to world: rotation about +y by psi.
                let (s, c) = psi.sin_cos();
                let dir = Vec3::new(c * r.x + s * r.z, r.y, -s * r.x + c * r.z);
                let mut t = f32::INFINITY;
                for (p, d, a, b) in [(x, dir.x, lo.0, hi.0), (z, dir.z, lo.1, hi.1)] {
                    if d > 0.0 {
                        t = t.min((b - p) / d);
                    } else if d < 0.0 {
                        t = t.min((a - p) / d);
                    }
                }
                out[j * w + i] = t; // the ray has z = -1: t is the z-depth
            }
        }
        out
    }

    #[test]
    fn wrap_quarter_folds_right_angles() {
        for (a, want) in [
            (0.1, 0.1),
            (FRAC_PI_2 + 0.1, 0.1),
            (-PI + 0.2, 0.2),
            (0.9, 0.9 - FRAC_PI_2),
        ] {
            assert!(
                (wrap_quarter(a) - want).abs() < 1e-5,
                "{a} -> {}",
                wrap_quarter(a)
            );
        }
    }

    #[test]
    fn a_box_room_gives_the_cameras_yaw_modulo_90_degrees() {
        let (w, h) = (64, 64);
        let intr = Intrinsics::from_hfov(w, h, 70.0);
        let cfg = HeadingConfig::default();
        for (k, psi) in [0.0f32, 0.3, -0.62, 1.2, 2.9, -2.0].into_iter().enumerate() {
            let (x, z) = (-0.5 + 0.3 * k as f32, -1.0 + 0.2 * k as f32);
            let wall = wall_direction(&box_depth(psi, x, z, w, h, intr), w, h, intr, &cfg)
                .expect("walls in view");
            // Walls at start-frame direction 0 (mod 90 degrees) are seen at -psi.
            let err = wrap_quarter(wall.angle + psi);
            assert!(
                err.abs() < 2e-3,
                "psi {psi}: angle {} err {err}",
                wall.angle
            );
            assert!(wall.support > 0.5, "{wall:?}");
        }
    }

    /// Mean absolute wall-direction error (radians) over box-room views corrupted by Redwood
    /// depth noise (the shipped table), normals `step` pixels each side.
    fn redwood_wall_error(step: usize) -> f32 {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("assets/noise/redwood-depth-dist-model.npy");
        let model = sim::noise::sensor::RedwoodModel::load(&path).expect("the shipped table");
        let (w, h) = (64, 64);
        let intr = Intrinsics::from_hfov(w, h, 70.0);
        let cfg = HeadingConfig {
            normal_step_px: step,
            ..Default::default()
        };
        let mut rng = sim::rng::Rng::new(5);
        let mut errs = vec![];
        for k in 0..24 {
            let psi = -1.5 + 0.13 * k as f32;
            let (x, z) = (-1.0 + 0.1 * k as f32, -2.0 + 0.12 * k as f32);
            let clean = box_depth(psi, x, z, w, h, intr);
            let noisy = model.apply(&clean, w, h, 1.0, &mut rng);
            let wall = wall_direction(&noisy, w, h, intr, &cfg).expect("walls in view");
            errs.push(wrap_quarter(wall.angle + psi).abs());
        }
        errs.iter().sum::<f32>() / errs.len() as f32
    }

    #[test]
    fn wider_normals_read_the_walls_through_redwood_depth_noise() {
        // 24 views: 0.066 rad at one pixel, 0.030 at the default three.
        let one = redwood_wall_error(1);
        let default = redwood_wall_error(HeadingConfig::default().normal_step_at(64));
        assert!(default < 0.04, "default {default}");
        assert!(
            default < 0.6 * one,
            "default {default} against one pixel {one}"
        );
        // And on clean depth the wider stencil stays exact (see the box-room test above).
    }

    #[test]
    fn no_vertical_surface_no_measurement() {
        let (w, h) = (16, 16);
        let intr = Intrinsics::from_hfov(w, h, 70.0);
        // Every pixel invalid, then a floor seen from above (z-depth constant along rows).
        assert!(wall_direction(&vec![0.0; w * h], w, h, intr, &HeadingConfig::default()).is_none());
        let floor: Vec<f32> = (0..w * h)
            .map(|p| {
                let v = (p / w) as f32 + 0.5;
                if v > intr.cy {
                    1.0 * intr.fy / (v - intr.cy)
                } else {
                    0.0
                }
            })
            .collect();
        assert!(wall_direction(&floor, w, h, intr, &HeadingConfig::default()).is_none());
    }

    #[test]
    fn the_heading_is_pinned_to_the_start_walls_and_gated() {
        let mut hd = ManhattanHeading::default();
        let wall = |a: f32| {
            Some(WallDirection {
                angle: wrap_quarter(a),
                support: 1.0,
                spread: 0.0,
            })
        };
        // Start: walls seen at 0.2 rad, yaw 0.
        hd.start(wall(0.2));
        // The camera turned by 1.0 rad (walls at 0.2 - 1.0), the VO says 1.05: pinned to 1.0.
        let y = hd.correct(1.05, wall(0.2 - 1.0)).unwrap();
        assert!((y - 1.0).abs() < 1e-5, "{y}");
        // A quarter turn and more: the right branch is the VO's.
        let y = hd.correct(2.0, wall(0.2 - 1.97)).unwrap();
        assert!((y - 1.97).abs() < 1e-5, "{y}");
        // As a step: from 1.97, the VO says +0.12, the walls +0.1.
        let d = hd.step_yaw(1.97, 0.12, wall(0.2 - 2.07)).unwrap();
        assert!((d - 0.1).abs() < 1e-5, "{d}");
        // Off by more than the gate, or no measurement: nothing.
        assert_eq!(hd.correct(0.5, wall(0.2 - 0.5 - 0.6)), None);
        assert_eq!(hd.correct(0.5, None), None);
        assert_eq!(hd.used, 3);
    }

    #[test]
    fn noisy_walls_are_weighed_against_the_step_and_refine_the_reference() {
        // An episode of turns and straight runs; the walls (start-frame direction 0.3) are
        // measured with 0.02 rad of noise (Redwood-like: spread 0.0158 at support 0.2), the
        // step's yaw predicted with 0.01 rad (a refined VO step's).
        let wall = |angle: f32, spread: f32| WallDirection {
            angle: wrap_quarter(angle),
            support: 0.2,
            spread,
        };
        let cfg = HeadingConfig::filtered();
        let mut rng = sim::rng::Rng::new(3);
        let (mut filt_err, mut pin_err, mut filt_final, mut pin_final) = (0.0, 0.0, 0.0, 0.0);
        for _episode in 0..20 {
            let mut filt = ManhattanHeading::new(cfg);
            let mut pin = ManhattanHeading::new(HeadingConfig {
                // Measurements taken as exact: the plain pin.
                noise_gain: 0.0,
                ..cfg
            });
            let (mut truth, mut yf, mut yp) = (0.0f32, 0.0f32, 0.0f32);
            let w0 = wall(0.3 + 0.02 * rng.normal() as f32, 0.0158);
            assert!(filt.noisy(Some(w0)));
            assert!(!pin.noisy(Some(w0)));
            filt.start(Some(w0));
            pin.start(Some(w0));
            for k in 0..80 {
                let d = if k % 5 == 0 { 0.17 } else { 0.0 };
                truth += d;
                let pred = d + 0.01 * rng.normal() as f32;
                let w = wall(0.3 - truth + 0.02 * rng.normal() as f32, 0.0158);
                let df = filt.step_yaw(yf, pred, Some(w)).unwrap_or(pred);
                let dp = pin.step_yaw(yp, pred, Some(w)).unwrap_or(pred);
                filt_err += (df - d).abs();
                pin_err += (dp - d).abs();
                yf += df;
                yp += dp;
            }
            filt_final += (yf - truth).abs();
            pin_final += (yp - truth).abs();
        }
        // Per step: the pin carries two frames' noise (about 0.023 rad), the filter about the
        // prediction's; at the end the filter's reference has averaged many frames.
        assert!(filt_err < 0.6 * pin_err, "{filt_err} vs {pin_err}");
        assert!(filt_final < 0.8 * pin_final, "{filt_final} vs {pin_final}");
    }

    #[test]
    fn rendered_depth_walls_pin_outright() {
        let hd = ManhattanHeading::new(HeadingConfig::filtered());
        // The spread of rendered depth's normals (about 0.0024 rad) at a third of the image.
        let w = WallDirection {
            angle: 0.1,
            support: 0.3,
            spread: 0.0024,
        };
        assert!(!hd.noisy(Some(w)));
        assert!(!hd.noisy(None));
        let redwood = WallDirection {
            spread: 0.0126,
            support: 0.2,
            ..w
        };
        assert!(hd.noisy(Some(redwood)));
        // The default takes every measurement as exact.
        assert!(!ManhattanHeading::default().noisy(Some(redwood)));
    }
}
