//! The GPS-free goal sensor (the paper's eq. 1): the frozen stage-I VO estimates each step's
//! motion from the last two RGB-D frames, and the static start-relative goal is dead-reckoned
//! through those motions, `goal <- R(dyaw)^-1 (goal - [dx, dz])`. Nothing here reads the true
//! pose: the inputs are the VO camera's frames and the pointgoal given once at the start.

use crate::eval::drift::goal_point;
use crate::se2::{Motion, Pose2};
use crate::vo::heading::{ManhattanHeading, WallDirection};
use crate::vo::odometry::{HeadingStep, Odometry};
use anyhow::Result;
use rayon::prelude::*;
use sim::env::Proprio;
use sim::render::CameraSpec;

/// The goal (x right, z back, metres) of the agent's frame as the pointgoal (rho m, phi rad,
/// phi > 0 left) that the GPS+compass sensor would give.
pub fn polar_of((x, z): (f32, f32)) -> [f32; 2] {
    [x.hypot(z), (-x).atan2(-z)]
}

/// One episode's dead reckoning: the estimated pose in the start frame and the goal there.
#[derive(Clone, Debug, Default)]
pub struct DeadReckonedGoal {
    /// The goal in the start frame, set from the static pointgoal at the first step.
    goal: Option<(f32, f32)>,
    pose: Pose2,
    heading: ManhattanHeading,
}

impl DeadReckonedGoal {
    /// Dead reckoning whose yaw `heading` pins to the walls (a default one does nothing
    /// without wall measurements).
    pub fn new(heading: ManhattanHeading) -> Self {
        Self {
            heading,
            ..Default::default()
        }
    }

    /// The first frame's walls (the heading's reference).
    pub fn pin_start(&mut self, wall: Option<WallDirection>) {
        self.heading.start(wall);
    }

    /// The next step's part in [`Odometry::heading_motions`]: this episode's heading at the
    /// current yaw, the next frame's walls and the proprioception `p` of the step into it.
    pub fn heading_step(&mut self, wall: Option<WallDirection>, p: &Proprio) -> HeadingStep<'_> {
        HeadingStep {
            prev_yaw: self.pose.yaw,
            heading: &mut self.heading,
            wall,
            action: p.prev_action,
            collided: p.collided,
        }
    }

    /// The pointgoal relative to the estimated pose: `start_pointgoal` is read once, at the first
    /// call of the episode; `motion` is the step's estimated motion (None at the first step).
    pub fn step(&mut self, start_pointgoal: [f32; 2], motion: Option<Motion>) -> [f32; 2] {
        let goal = *self.goal.get_or_insert_with(|| goal_point(start_pointgoal));
        if let Some(m) = motion {
            self.pose = self.pose.compose(m);
        }
        let rel = self.pose.relative(&Pose2::new(goal.0, goal.1, 0.0));
        polar_of((rel.dx, rel.dz))
    }

    /// The yaw integrated since the start (radians, wrapped).
    pub fn yaw(&self) -> f32 {
        sim::agent::wrap_angle(self.pose.yaw)
    }

    /// The dead-reckoned pose in the start frame.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }
}

/// The VO goal sensor of a batch of slots.
pub struct VoGoalSensor {
    odometry: Odometry,
    slots: Vec<Slot>,
}

#[derive(Default)]
struct Slot {
    goal: DeadReckonedGoal,
    prev_cues: Option<Vec<f32>>,
}

impl VoGoalSensor {
    pub fn new(odometry: Odometry) -> Self {
        Self {
            odometry,
            slots: vec![],
        }
    }

    /// The VO's camera: the frames [`goals`](Self::goals) takes come from it.
    pub fn camera(&self) -> CameraSpec {
        self.odometry.camera()
    }

    /// The yaw the VO integrated in `slot` since its episode's start.
    pub fn yaw(&self, slot: usize) -> f32 {
        self.slots.get(slot).map_or(0.0, |s| s.goal.yaw())
    }

    /// The pose the VO dead-reckoned in `slot` since its episode's start (start frame).
    pub fn pose(&self, slot: usize) -> Pose2 {
        self.slots
            .get(slot)
            .map_or_else(Pose2::default, |s| s.goal.pose())
    }

    /// A new episode starts in `slot`.
    pub fn reset(&mut self, slot: usize) {
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, Slot::default);
        }
        self.slots[slot] = Slot {
            goal: DeadReckonedGoal::new(self.odometry.episode_heading()),
            prev_cues: None,
        };
    }

    /// The dead-reckoned pointgoal of every slot: `frames[i]` is slot i's VO-camera frame (RGB,
    /// depth in metres), `proprio[i]` its proprioception (the static pointgoal, the action that
    /// led into the frame and the collision bit it returned); inactive slots get [0, 0] and
    /// keep their state. The motions of all slots with a previous frame run as one VO batch.
    pub fn goals(
        &mut self,
        frames: &[(&[u8], &[f32])],
        proprio: &[Proprio],
        active: &[bool],
    ) -> Result<Vec<[f32; 2]>> {
        let n = frames.len();
        if self.slots.len() < n {
            self.slots.resize_with(n, Slot::default);
        }
        let odo = &self.odometry;
        let (mut cues, walls): (Vec<Option<Vec<f32>>>, Vec<Option<WallDirection>>) = frames
            .par_iter()
            .zip(active)
            .map(|((rgb, depth), &on)| match on {
                true => (Some(odo.cues(rgb, depth)), odo.wall(depth)),
                false => (None, None),
            })
            .unzip();
        let with_prev: Vec<usize> = (0..n)
            .filter(|&i| active[i] && self.slots[i].prev_cues.is_some())
            .collect();
        // The earlier frames' cues, taken out of the slots (replaced by this frame's below).
        let prevs: Vec<Vec<f32>> = with_prev
            .iter()
            .map(|&i| self.slots[i].prev_cues.take().expect("filtered"))
            .collect();
        let pairs: Vec<(&[f32], &[f32])> = with_prev
            .iter()
            .zip(&prevs)
            .map(|(&i, prev)| (&prev[..], cues[i].as_deref().expect("active")))
            .collect();
        let mut steps: Vec<HeadingStep> = self
            .slots
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| with_prev.contains(i))
            .map(|(i, s)| s.goal.heading_step(walls[i], &proprio[i]))
            .collect();
        let motions = odo.heading_motions(&pairs, &mut steps)?;
        let mut motion_of = vec![None; n];
        for (&i, m) in with_prev.iter().zip(motions) {
            motion_of[i] = Some(m);
        }
        let mut out = vec![[0.0; 2]; n];
        for i in 0..n {
            if !active[i] {
                continue;
            }
            let s = &mut self.slots[i];
            if motion_of[i].is_none() {
                s.goal.pin_start(walls[i]);
            }
            out[i] = s.goal.step(proprio[i].pointgoal, motion_of[i]);
            s.prev_cues = cues[i].take();
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::split_episodes;
    use crate::eval::EpisodeSet;
    use sim::agent::Action;
    use sim::env::{EnvConfig, NavEnv};
    use sim::scene::apartment::Split;

    #[test]
    fn polar_of_inverts_goal_point() {
        for polar in [[2.0, 0.3], [5.0, -2.5], [0.7, 3.0], [1.0, 0.0]] {
            let back = polar_of(goal_point(polar));
            assert!((back[0] - polar[0]).abs() < 1e-5, "{back:?} vs {polar:?}");
            assert!((back[1] - polar[1]).abs() < 1e-5, "{back:?} vs {polar:?}");
        }
    }

    #[test]
    fn fed_the_true_motions_the_dead_reckoned_goal_is_the_true_relative_goal() {
        let eps = split_episodes(Split::Val, 2, 5, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let ep = &set.episodes[0];
        let cfg = EnvConfig {
            camera: CameraSpec::new(8, 8),
            ..EnvConfig::default()
        };
        let mut env = NavEnv::new(set.scenes[&ep.scene_id].clone(), cfg, ep, 11).unwrap();
        let start_goal = env.proprio().pointgoal;
        let mut dr = DeadReckonedGoal::default();
        let pose = |e: &NavEnv| {
            let s = e.true_state();
            Pose2::new(s.position.x, s.position.z, s.yaw_rad)
        };
        let mut prev = pose(&env);
        let mut motion = None;
        let actions = [
            Action::MoveForward,
            Action::TurnLeft,
            Action::MoveForward,
            Action::MoveForward,
            Action::TurnRight,
            Action::TurnRight,
            Action::MoveForward,
        ];
        for k in 0..40 {
            // Privileged in this test only: the truth the dead reckoning is checked against.
            let truth = env.oracle_pointgoal_with_gps_compass();
            let got = dr.step(start_goal, motion);
            assert!(
                (got[0] - truth[0]).abs() < 1e-3,
                "step {k}: {got:?} vs {truth:?}"
            );
            let dphi = sim::agent::wrap_angle(got[1] - truth[1]);
            assert!(dphi.abs() < 1e-3, "step {k}: {got:?} vs {truth:?}");
            let out = env.step(actions[k % actions.len()]);
            if out.done() {
                break;
            }
            let now = pose(&env);
            motion = Some(prev.relative(&now));
            prev = now;
        }
    }

    /// The shipped VO with the walls' heading, on rendered frames of one val episode: the
    /// dead-reckoned goal stays near the true relative goal, nearer at the end than with the
    /// VO's own yaw. The true pose drives nothing here: it is read only to check.
    #[test]
    fn the_walls_keep_the_shipped_vos_goal_on_the_true_goal() {
        use crate::vo::heading::HeadingConfig;
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let weights = root.join("assets/vo/cpu/model.safetensors");
        let eps = split_episodes(Split::Val, 2, 5, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let ep = &set.episodes[0];
        // The final error (m) of the dead-reckoned goal after a fixed drive of 48 steps.
        let run = |heading: Option<HeadingConfig>| -> f32 {
            let odo = Odometry::load(&weights, 2).unwrap().with_heading(heading);
            let cam = odo.camera();
            let cfg = EnvConfig {
                camera: CameraSpec::new(8, 8),
                ..EnvConfig::default()
            };
            let mut env = NavEnv::new(set.scenes[&ep.scene_id].clone(), cfg, ep, 3).unwrap();
            let mut sensor = VoGoalSensor::new(odo);
            sensor.reset(0);
            let actions = [
                Action::MoveForward,
                Action::MoveForward,
                Action::TurnLeft,
                Action::MoveForward,
                Action::TurnRight,
                Action::TurnRight,
                Action::MoveForward,
                Action::TurnLeft,
            ];
            let mut err = 0.0;
            for k in 0..48 {
                let frame = env
                    .assets()
                    .renderer
                    .render(&cam, &cam.pose_of(&env.true_state()));
                let got = sensor
                    .goals(&[(&frame.rgb, &frame.depth_m)], &[env.proprio()], &[true])
                    .unwrap()[0];
                // Privileged in this test only: the truth the estimate is checked against.
                let (e, t) = (
                    goal_point(got),
                    goal_point(env.oracle_pointgoal_with_gps_compass()),
                );
                err = (e.0 - t.0).hypot(e.1 - t.1);
                if env.step(actions[k % actions.len()]).done() {
                    break;
                }
            }
            err
        };
        let (walls, own) = (run(Some(HeadingConfig::default())), run(None));
        // (Two refinement iterations here, for speed: 0.19 m against 0.81 m when written.)
        assert!(walls < 0.36, "with the walls: {walls} m (own yaw {own} m)");
        assert!(
            2.0 * walls < own,
            "with the walls: {walls} m, own yaw {own} m"
        );
    }
}
