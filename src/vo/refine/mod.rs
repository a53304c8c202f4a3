//! Test-time pose refinement (no labels): starting from CP-Net's estimate, a few Levenberg-Marquardt
//! iterations on the same cues the reprojection loss compares (RGB, depth, vertical edges), with
//! Huber weights, over the three planar pose parameters. This is direct RGB-D odometry seeded by
//! the network: the network supplies a start inside the basin, the photometric alignment the
//! sub-pixel precision. Plain Rust on the cue images; one pair per rayon task.
//!
//! [`residual`] is the photometric model of one pair, [`lm`] the iteration on one pair at one
//! resolution, [`pyramid`] the coarse-to-fine and multi-hypothesis drivers.

pub mod lm;
pub mod pyramid;
mod residual;
mod solve;

/// What the refinement weighs and how far it may move a pose.
#[derive(Clone, Debug, PartialEq)]
pub struct RefineConfig {
    /// Levenberg-Marquardt iterations per pyramid level (0: the start is returned).
    pub iters: usize,
    /// Weight of the depth residual (m) against the RGB residuals (0-1 units).
    pub depth_weight: f32,
    /// Weight of the edge residuals against the RGB residuals.
    pub edge_weight: f32,
    /// Huber threshold of the weighted residuals. Small (nearly L1), so that occlusions,
    /// disocclusions and specular-free but textureless pixels weigh little: on a train-split tuning
    /// set (1,000 steps, seed 7) 0.05 gave 1.81 cm / 0.0090 rad, 0.005 1.05 / 0.0060, 0.002
    /// 0.98 / 0.0057, 0.001 0.96 / 0.0056 with the shipped weights.
    pub huber: f32,
    /// Depth readings below this (m) are invalid, in either frame.
    pub min_depth_m: f32,
    /// The motion range (lo, hi) of (dx, dz, dyaw) a step is kept inside: the range of the
    /// network's LM bins, i.e. what one action can do. None: unbounded.
    pub bounds: Option<[[f32; 2]; 3]>,
    /// Whether the yaw is refined; false keeps the start's yaw and solves the translation
    /// alone (the yaw known from elsewhere: the walls' heading, `vo::heading`).
    pub free_yaw: bool,
    /// An iteration whose accepted step moves every parameter by less than this (metres,
    /// radians) ends the level's iterations: the pose has converged. 0: always `iters`.
    pub tolerance: f32,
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
            free_yaw: true,
            tolerance: 0.0,
        }
    }
}

impl RefineConfig {
    /// `m` kept inside [`Self::bounds`].
    pub(super) fn clamp(&self, m: [f32; 3]) -> [f32; 3] {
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
