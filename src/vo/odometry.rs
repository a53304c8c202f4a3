//! The VO an agent runs: CP-Net on its last two RGB-D frames, optionally refined at test time
//! (label-free), batched over environments. Frames are what the camera gives; the depth is
//! rounded to millimetres as the training dataset stores it.

use super::cues::frame_cues;
use super::data::cue_pair_input;
use super::eval::{refine_config, REFINE_LEVELS};
use super::heading::{wall_direction, HeadingConfig, ManhattanHeading, WallDirection};
use super::model::Weights;
use super::refine::pyramid::{action_space_starts, refine_pose_multistart, refine_pose_pyramid};
use super::refine::RefineConfig;
use crate::se2::Motion;
use anyhow::Result;
use candle_core::{Device, Tensor};
use rayon::prelude::*;
use sim::render::CameraSpec;
use std::path::Path;

/// Pyramid levels of the translation-only refinement (64 and 32 px at 64x64). With the yaw
/// held, the network's translation is inside the basin: on the first 142 val episodes
/// (`eval-vo --episodes val --limit 142`), two levels from the network's estimate alone end
/// within 0.36 m on 99.3% (mean 0.073 m), three levels with the standing and forward starts
/// on 98.6% (0.072 m) at 0.7x the speed, one level on 95.8% (0.139 m).
pub const PINNED_LEVELS: usize = 2;

/// Convergence tolerance of the translation-only refinement (metres): far below its error.
pub const PINNED_TOLERANCE: f32 = 1e-4;

/// Frozen stage-I weights and the refinement run on each estimate.
pub struct Odometry {
    pub weights: Weights,
    /// None: the network alone.
    refine: Option<RefineConfig>,
    starts: Vec<[f32; 3]>,
    /// The walls' heading prior (None: the VO's yaw alone).
    heading: Option<HeadingConfig>,
}

impl Odometry {
    /// Loads weights (file or folder); `refine_iters` = 0 runs the network alone.
    pub fn load(path: &Path, refine_iters: usize) -> Result<Self> {
        let weights = Weights::load(path)?;
        let c = &weights.config;
        let refine =
            (refine_iters > 0).then(|| refine_config(refine_iters, &c.loss, &c.model.bins));
        let env = sim::env::EnvConfig::default();
        Ok(Self {
            weights,
            refine,
            starts: action_space_starts(env.forward_step_m, env.turn_step_rad),
            heading: None,
        })
    }

    /// Pins the integrated yaw to the walls (`vo::heading`) when `heading` is Some.
    pub fn with_heading(mut self, heading: Option<HeadingConfig>) -> Self {
        self.heading = heading;
        self
    }

    /// A new episode's heading state (a no-op one without the walls' prior).
    pub fn episode_heading(&self) -> ManhattanHeading {
        ManhattanHeading::new(self.heading.unwrap_or_default())
    }

    /// The walls' direction in a frame of [`camera`](Self::camera)'s size (None without the
    /// walls' prior, or when the frame shows too little wall).
    pub fn wall(&self, depth_m: &[f32]) -> Option<WallDirection> {
        let cfg = self.heading.as_ref()?;
        let cam = self.camera();
        wall_direction(depth_m, cam.width, cam.height, cam.intrinsics(), cfg)
    }

    /// The camera the weights were trained for (resolution and field of view).
    pub fn camera(&self) -> CameraSpec {
        let m = &self.weights.meta;
        CameraSpec {
            hfov_deg: m.hfov_deg,
            ..CameraSpec::new(m.width, m.height)
        }
    }

    /// The cue image of one frame of [`camera`](Self::camera)'s size.
    pub fn cues(&self, rgb: &[u8], depth_m: &[f32]) -> Vec<f32> {
        let m = &self.weights.meta;
        let mm: Vec<f32> = depth_m
            .iter()
            .map(|&d| (d * 1000.0).round().clamp(0.0, u16::MAX as f32) / 1000.0)
            .collect();
        frame_cues(
            rgb,
            &mm,
            m.height,
            m.width,
            self.weights.config.loss.edge_sigma,
        )
    }

    /// The motion of each pair (earlier frame's cues, later frame's cues): the later pose in
    /// the earlier one's frame.
    pub fn estimate(&self, pairs: &[(&[f32], &[f32])]) -> Result<Vec<Motion>> {
        let net = self.network(pairs)?;
        Ok(self.refine(pairs, &net, &vec![None; pairs.len()]))
    }

    /// The network's estimate of each pair (no refinement).
    pub fn network(&self, pairs: &[(&[f32], &[f32])]) -> Result<Vec<Motion>> {
        if pairs.is_empty() {
            return Ok(vec![]);
        }
        let (m, net) = (&self.weights.meta, &self.weights.net);
        let n = m.width * m.height;
        let input = net.cfg.input;
        let per: Vec<Vec<f32>> = pairs
            .par_iter()
            .map(|(a, b)| cue_pair_input(a, b, input, n))
            .collect();
        let x = Tensor::from_vec(
            per.concat(),
            (pairs.len(), 2 * input.channels(), m.height, m.width),
            &Device::Cpu,
        )?;
        let rows = net.forward(&x)?.decoded(&net.cfg.bins, net.cfg.decode)?;
        Ok(rows.iter().map(|r| motion_of(*r)).collect())
    }

    /// The refinement of each pair's network estimate `net[i]` (returned as is without one).
    /// Where `yaw[i]` is Some, the step's yaw is held there (known from the walls) and only
    /// the translation is refined: from the network's estimate alone, over two pyramid levels,
    /// until a step moves it by less than 0.1 mm (see [`PINNED_LEVELS`]).
    pub fn refine(
        &self,
        pairs: &[(&[f32], &[f32])],
        net: &[Motion],
        yaw: &[Option<f32>],
    ) -> Vec<Motion> {
        assert!(net.len() == pairs.len() && yaw.len() == pairs.len());
        let m = &self.weights.meta;
        let Some(cfg) = &self.refine else {
            return net
                .iter()
                .zip(yaw)
                .map(|(n, y)| Motion {
                    dyaw: y.unwrap_or(n.dyaw),
                    ..*n
                })
                .collect();
        };
        let held = RefineConfig {
            free_yaw: false,
            tolerance: PINNED_TOLERANCE,
            ..cfg.clone()
        };
        pairs
            .par_iter()
            .zip(net)
            .zip(yaw)
            .map(|(((a, b), n), y)| {
                let r = match y {
                    None => refine_pose_multistart(
                        a,
                        b,
                        m.width,
                        m.height,
                        m.hfov_deg,
                        [n.dx, n.dz, n.dyaw],
                        &self.starts,
                        cfg,
                        REFINE_LEVELS,
                    ),
                    Some(dyaw) => refine_pose_pyramid(
                        a,
                        b,
                        m.width,
                        m.height,
                        m.hfov_deg,
                        [n.dx, n.dz, *dyaw],
                        &held,
                        PINNED_LEVELS,
                    ),
                };
                motion_of(r)
            })
            .collect()
    }
}

fn motion_of(r: [f32; 3]) -> Motion {
    Motion {
        dx: r[0],
        dz: r[1],
        dyaw: r[2],
    }
}
