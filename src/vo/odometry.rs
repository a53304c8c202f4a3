//! The VO an agent runs: CP-Net on its last two RGB-D frames, optionally refined at test time
//! (label-free), batched over environments. Frames are what the camera gives; the depth is
//! rounded to millimetres as the training dataset stores it.

use super::cues::frame_cues;
use super::data::cue_pair_input;
use super::eval::{refine_config, REFINE_LEVELS};
use super::heading::{wall_direction, HeadingConfig, ManhattanHeading, WallDirection};
use super::model::Weights;
use super::refine::pyramid::{
    action_space_starts, refine_pose_multistart, refine_pose_pyramid, standing_explains,
};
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
    /// The zero-motion test of the translation-only refinement (None: never).
    standing: Option<Standing>,
}

/// What the agent knows of a step besides its two frames.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepPrior {
    /// The step's yaw change pinned by the walls (`vo::heading`); None: the VO's own.
    pub yaw: Option<f32>,
    /// The step was a forward move its collision bit says was blocked (no sliding: the agent
    /// stopped where it touched, often where it stood).
    pub blocked: bool,
}

impl StepPrior {
    /// The prior of a step from the walls' pinned yaw and the agent's own proprioception: the
    /// action it took into the later frame and the collision bit that step returned.
    pub fn new(yaw: Option<f32>, action: Option<sim::agent::Action>, collided: bool) -> Self {
        Self {
            yaw,
            blocked: collided && action == Some(sim::agent::Action::MoveForward),
        }
    }
}

/// One pair's part in [`Odometry::heading_motions`]: its episode's heading, the yaw the
/// earlier frame was dead-reckoned at, the later frame's walls, and the agent's own
/// proprioception of the step (the action into the later frame, its collision bit).
pub struct HeadingStep<'a> {
    pub heading: &'a mut ManhattanHeading,
    pub prev_yaw: f32,
    pub wall: Option<WallDirection>,
    pub action: Option<sim::agent::Action>,
    pub collided: bool,
}

/// The zero-motion test after the translation-only refinement: where the robust photometric
/// cost of standing still (the refined yaw, no translation) is within `1 + margin` of the
/// refined pose's, the step's translation is zero. An agent pressed against a wall sees a
/// close, weakly textured surface, and the refinement drifts there by millimetres a step that
/// add up over the hundreds of blocked steps of a long episode. The margins were chosen on the
/// drift of the first 355 val episodes driven by the oracle policy (`eval-vo --episodes val
/// --driver oracle --limit 355`, see docs/results/vo.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Standing {
    /// For a forward step the collision bit says was blocked.
    pub blocked_margin: f64,
    /// For every other step.
    pub margin: f64,
}

impl Standing {
    fn margin(&self, blocked: bool) -> f64 {
        if blocked {
            self.blocked_margin
        } else {
            self.margin
        }
    }
}

impl Default for Standing {
    fn default() -> Self {
        // Oracle-driven drift of the first 355 val episodes within 0.36 m: 82.3% without the
        // test, 90.1% at 0.05 for every step, 93.5% at 0.2 for every step (turns' small
        // translations zeroed: their per-step error rises 10%), 92.1% at these (every kind of
        // step at its lowest per-step error; mean final error 0.141 m against 0.191 m).
        Self {
            blocked_margin: 0.2,
            margin: 0.05,
        }
    }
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
            standing: None,
        })
    }

    /// Pins the integrated yaw to the walls (`vo::heading`) when `heading` is Some.
    pub fn with_heading(mut self, heading: Option<HeadingConfig>) -> Self {
        self.heading = heading;
        self
    }

    /// Zeroes the translation of pinned steps that standing still explains (see [`Standing`]).
    pub fn with_standing(mut self, standing: Option<Standing>) -> Self {
        self.standing = standing;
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

    /// The cue image of one frame of [`camera`](Self::camera)'s size. Depth holes (0: no
    /// reading) first take their row's nearest reading (`sim::noise::sensor::fill_depth_holes`;
    /// a rendered frame has none): the network never met holes in training, and read as 0 m
    /// they wreck the step. With Redwood depth noise (whose invalid border is about a tenth of
    /// the image), the expert-driven drift of the first 30 val episodes fell from 2.18 m mean
    /// final error (0% within 0.36 m) to 0.41 m (53%) with the fill alone. The walls' heading
    /// reads the unfilled depth, where holes are simply invalid.
    pub fn cues(&self, rgb: &[u8], depth_m: &[f32]) -> Vec<f32> {
        let m = &self.weights.meta;
        let mut filled = depth_m.to_vec();
        sim::noise::sensor::fill_depth_holes(&mut filled, m.width, m.height);
        let mm: Vec<f32> = filled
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
        Ok(self.refine(pairs, &net, &vec![StepPrior::default(); pairs.len()]))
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

    /// One dead-reckoning step of a batch: each pair's motion, its yaw held by its episode's
    /// walls' heading where they measure it (the network's yaw picks the walls' branch, or the
    /// free refinement's where the walls are noisy), the translation then refined alone.
    /// `steps[i]` is pair i's heading state and proprioception.
    pub fn heading_motions(
        &self,
        pairs: &[(&[f32], &[f32])],
        steps: &mut [HeadingStep<'_>],
    ) -> Result<Vec<Motion>> {
        assert_eq!(pairs.len(), steps.len());
        let net = self.network(pairs)?;
        let noisy: Vec<bool> = steps.iter().map(|s| s.heading.noisy(s.wall)).collect();
        let predicted = self.yaw_predictions(pairs, &net, &noisy);
        let priors: Vec<StepPrior> = steps
            .iter_mut()
            .zip(predicted)
            .map(|(s, dyaw)| {
                let yaw = s.heading.step_yaw(s.prev_yaw, dyaw, s.wall);
                StepPrior::new(yaw, s.action, s.collided)
            })
            .collect();
        Ok(self.refine(pairs, &net, &priors))
    }

    /// The yaw change each pair's walls' heading filters with ([`ManhattanHeading`]): the
    /// network's where the walls pin the yaw outright, the free refinement's where `noisy[i]`
    /// (the walls too noisy to pin it: the refined yaw is about five times the network's
    /// precision under Redwood depth noise, 0.011 against 0.049 rad a step).
    fn yaw_predictions(
        &self,
        pairs: &[(&[f32], &[f32])],
        net: &[Motion],
        noisy: &[bool],
    ) -> Vec<f32> {
        let pick: Vec<usize> = (0..pairs.len()).filter(|&i| noisy[i]).collect();
        let mut out: Vec<f32> = net.iter().map(|n| n.dyaw).collect();
        if pick.is_empty() {
            return out;
        }
        let sub: Vec<_> = pick.iter().map(|&i| pairs[i]).collect();
        let sub_net: Vec<_> = pick.iter().map(|&i| net[i]).collect();
        let free = self.refine(&sub, &sub_net, &vec![StepPrior::default(); sub.len()]);
        for (&i, m) in pick.iter().zip(free) {
            out[i] = m.dyaw;
        }
        out
    }

    /// The refinement of each pair's network estimate `net[i]` (returned as is without one).
    /// Where `priors[i].yaw` is Some, the step's yaw is held there (known from the walls) and
    /// only the translation is refined: from the network's estimate alone, over two pyramid
    /// levels, until a step moves it by less than 0.1 mm (see [`PINNED_LEVELS`]); then, with
    /// [`Standing`], the translation is zeroed where standing still explains the pair about as
    /// well.
    pub fn refine(
        &self,
        pairs: &[(&[f32], &[f32])],
        net: &[Motion],
        priors: &[StepPrior],
    ) -> Vec<Motion> {
        assert!(net.len() == pairs.len() && priors.len() == pairs.len());
        let m = &self.weights.meta;
        let Some(cfg) = &self.refine else {
            return net
                .iter()
                .zip(priors)
                .map(|(n, p)| Motion {
                    dyaw: p.yaw.unwrap_or(n.dyaw),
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
            .zip(priors)
            .map(|(((a, b), n), p)| {
                let r = match &p.yaw {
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
                if let (Some(st), Some(_)) = (&self.standing, p.yaw) {
                    let margin = st.margin(p.blocked);
                    if standing_explains(a, b, m.width, m.height, m.hfov_deg, r, &held, margin) {
                        return motion_of([0.0, 0.0, r[2]]);
                    }
                }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::split_episodes;
    use crate::eval::EpisodeSet;
    use crate::se2::Pose2;
    use sim::agent::{Action, AgentState};
    use sim::env::{EnvConfig, NavEnv};
    use sim::noise::actuation::ActuationNoise;
    use sim::scene::apartment::Split;

    /// A val scene's environment (no actuation noise) after the first free forward step of a
    /// turning search from its start, with the true states before and after that step.
    fn first_free_forward_step() -> (NavEnv, AgentState, AgentState) {
        let eps = split_episodes(Split::Val, 2, 5, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let ep = &set.episodes[0];
        let cfg = EnvConfig {
            actuation: ActuationNoise::noiseless(),
            ..EnvConfig::default()
        };
        let mut env = NavEnv::new(set.scenes[&ep.scene_id].clone(), cfg, ep, 0).unwrap();
        let mut before = env.true_state();
        for _ in 0..24 {
            env.step(Action::MoveForward);
            if !env.proprio().collided {
                break;
            }
            env.step(Action::TurnLeft);
            before = env.true_state();
        }
        assert!(!env.proprio().collided, "no free forward step found");
        let after = env.true_state();
        (env, before, after)
    }

    /// The shipped VO's translation-only refinement on rendered frames of a val scene, with the
    /// yaw held at the truth: with the zero-motion test, a step that only turned (as a forward
    /// step blocked at once does, by the actuation's yaw noise) comes out with no translation,
    /// and a free forward step keeps its 25 cm. The true poses only place the camera here.
    #[test]
    fn the_standing_test_zeroes_a_turn_in_place_and_keeps_a_forward_step() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let load = |standing: Option<Standing>| {
            Odometry::load(&root.join("assets/vo/cpu/model.safetensors"), 2)
                .unwrap()
                .with_heading(Some(HeadingConfig::default()))
                .with_standing(standing)
        };
        let (with, without) = (load(Some(Standing::default())), load(None));
        let (env, before, after) = first_free_forward_step();
        let turned = AgentState {
            yaw_rad: before.yaw_rad + 0.05,
            ..before
        };
        let cam = with.camera();
        let cues = |s: &AgentState| {
            let f = env.assets().renderer.render(&cam, &cam.pose_of(s));
            with.cues(&f.rgb, &f.depth_m)
        };
        let pose = |s: &AgentState| Pose2::new(s.position.x, s.position.z, s.yaw_rad);
        let (c0, c_turned, c_forward) = (cues(&before), cues(&turned), cues(&after));
        let truth = pose(&before).relative(&pose(&after));
        assert!(truth.dz < -0.2, "{truth:?}");
        let pairs = [(&c0[..], &c_turned[..]), (&c0[..], &c_forward[..])];
        let net = with.network(&pairs).unwrap();
        let priors = [
            StepPrior::new(Some(0.05), Some(Action::MoveForward), true),
            StepPrior::new(Some(truth.dyaw), Some(Action::MoveForward), false),
        ];
        let on = with.refine(&pairs, &net, &priors);
        let off = without.refine(&pairs, &net, &priors);
        assert_eq!((on[0].dx, on[0].dz), (0.0, 0.0), "{:?}", on[0]);
        assert_eq!(on[0].dyaw, 0.05);
        assert!(
            off[0].dx != 0.0 || off[0].dz != 0.0,
            "the refinement alone is not exactly at rest: {:?}",
            off[0]
        );
        assert_eq!(on[1], off[1], "the forward step is kept as refined");
        let err = (on[1].dx - truth.dx).hypot(on[1].dz - truth.dz);
        assert!(err < 0.02, "{:?} vs {truth:?}", on[1]);
    }

    /// The same free forward step seen through Redwood depth noise (its invalid border, its
    /// disparity quantisation): the cues carry no hole, and the refined step, the yaw held at
    /// the truth, stays within 5 cm of the truth (0.6 cm measured; without the fill the cues
    /// keep the holes).
    #[test]
    fn a_step_through_redwood_depth_noise_fills_the_holes_and_keeps_its_translation() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let odo = Odometry::load(&root.join("assets/vo/cpu/model.safetensors"), 2)
            .unwrap()
            .with_heading(Some(HeadingConfig::default()));
        let redwood = sim::noise::sensor::RedwoodModel::load(
            &root.join("assets/noise/redwood-depth-dist-model.npy"),
        )
        .unwrap();
        let (env, before, after) = first_free_forward_step();
        let cam = odo.camera();
        let mut rng = sim::rng::Rng::new(3);
        let mut cues = |s: &AgentState| {
            let f = env.assets().renderer.render(&cam, &cam.pose_of(s));
            let noisy = redwood.apply(&f.depth_m, cam.width, cam.height, 1.0, &mut rng);
            assert!(noisy.contains(&0.0), "the noise leaves holes");
            odo.cues(&f.rgb, &noisy)
        };
        let (c0, c1) = (cues(&before), cues(&after));
        let px = cam.width * cam.height;
        for c in [&c0, &c1] {
            assert!(
                c[3 * px..4 * px].iter().all(|&d| d > 0.0),
                "a hole in the cues"
            );
        }
        let pose = |s: &AgentState| Pose2::new(s.position.x, s.position.z, s.yaw_rad);
        let truth = pose(&before).relative(&pose(&after));
        let pairs = [(&c0[..], &c1[..])];
        let net = odo.network(&pairs).unwrap();
        let prior = StepPrior::new(Some(truth.dyaw), Some(Action::MoveForward), false);
        let m = odo.refine(&pairs, &net, &[prior])[0];
        let err = (m.dx - truth.dx).hypot(m.dz - truth.dz);
        assert!(err < 0.05, "{m:?} vs {truth:?}");
    }
}
