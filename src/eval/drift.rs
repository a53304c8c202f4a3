//! The VO's drift over whole episodes: the shortest-path expert drives each episode (LoCoBot
//! noise) while a motion estimator dead-reckons the goal from the static start-relative goal,
//! as a GPS-free agent would. The final error of the dead-reckoned goal caps GPS-free success:
//! an agent that stops where its estimate says the goal is fails when the error exceeds the
//! success radius.

use super::agent::{Agent, ExpertAgent, Observation};
use crate::se2::{wrap_angle, Motion, Pose2};
use crate::vo::heading::{wall_direction, HeadingConfig, ManhattanHeading};
use crate::vo::odometry::{HeadingStep, Odometry};
use rayon::prelude::*;
use sim::agent::{Action, AgentState};
use sim::env::NavEnv;
use sim::noise::actuation::ActuationNoise;
use sim::render::CameraSpec;
use std::collections::BTreeMap;

/// Where the per-step motions come from.
pub enum Estimator<'a> {
    /// The stage-I VO on the last two frames (no pose label).
    Vo(&'a Odometry),
    /// The commanded action's nominal motion (0.25 m forward, 10 degree turns), blind to noise
    /// and collisions: the floor any VO must beat.
    Nominal,
    /// REFERENCE for tests: the true motions (zero drift by construction).
    Truth,
}

/// One episode's dead reckoning: estimated and true poses in the start frame, step by step.
#[derive(Clone, Debug, Default)]
pub struct Track {
    pub index: usize,
    /// The goal in the start frame, from the static pointgoal (x right, z back).
    pub goal: (f32, f32),
    pub estimated: Vec<Pose2>,
    pub truth: Vec<Pose2>,
    /// Per pose after the first: whether the step into it collided (the agent's own bit).
    pub collided: Vec<bool>,
    /// Per pose after the first: the action that led to it.
    pub actions: Vec<Action>,
    start: Option<Pose2>,
    prev_cues: Option<Vec<f32>>,
    heading: ManhattanHeading,
}

impl Track {
    /// The final error of the dead-reckoned goal (metres) and of the heading (radians).
    pub fn final_error(&self) -> (f32, f32) {
        let (Some(e), Some(t)) = (self.estimated.last(), self.truth.last()) else {
            return (0.0, 0.0);
        };
        let g = Pose2::new(self.goal.0, self.goal.1, 0.0);
        let (ge, gt) = (e.relative(&g), t.relative(&g));
        (
            (ge.dx - gt.dx).hypot(ge.dz - gt.dz),
            wrap_angle(e.yaw - t.yaw).abs(),
        )
    }

    /// Steps dead-reckoned.
    pub fn steps(&self) -> usize {
        self.estimated.len().saturating_sub(1)
    }
}

/// Cue images of (the previous frame, this frame).
type CuePair<'c> = (&'c [f32], &'c [f32]);

/// The static pointgoal (rho m, phi rad, phi > 0 left) as a point of the agent's frame.
pub fn goal_point([rho, phi]: [f32; 2]) -> (f32, f32) {
    (-rho * phi.sin(), -rho * phi.cos())
}

/// The estimator's frame (RGB, depth): the main camera's, or its own (first) extra view.
fn estimator_frame<'o>(o: &Observation<'o>, own_view: bool) -> (&'o [u8], &'o [f32]) {
    match own_view {
        true => (o.views[0].rgb, o.views[0].depth_m),
        false => (o.rgb, o.depth_m),
    }
}

/// The floor-plane pose of a simulator state.
pub fn pose_of(s: &AgentState) -> Pose2 {
    Pose2::new(s.position.x, s.position.z, s.yaw_rad)
}

/// The commanded motion of an action (Stop and the first step: none).
pub fn nominal_motion(action: Option<Action>) -> Motion {
    let (fwd, turn) = match action {
        Some(a) => ActuationNoise::commanded(a),
        None => (0.0, 0.0),
    };
    Motion {
        dx: 0.0,
        dz: -fwd,
        dyaw: turn,
    }
}

/// A driver (the expert by default) driving, an estimator dead-reckoning beside it (privileged:
/// the expert and the report read the true pose; the estimator never does, except
/// [`Estimator::Truth`]).
pub struct DeadReckoning<'a> {
    driver: Box<dyn Agent + 'a>,
    /// The estimator reads its own view (a driver other than the expert has its own camera).
    own_view: bool,
    estimator: Estimator<'a>,
    camera: CameraSpec,
    /// The walls' heading prior (None: the estimator's yaw alone).
    heading: Option<HeadingConfig>,
    slots: Vec<Option<Track>>,
    /// Finished episodes by index.
    pub done: BTreeMap<usize, Track>,
}

impl<'a> DeadReckoning<'a> {
    pub fn new(estimator: Estimator<'a>) -> Self {
        let camera = match &estimator {
            Estimator::Vo(o) => o.camera(),
            _ => CameraSpec::new(32, 32),
        };
        Self {
            driver: Box::new(ExpertAgent::default()),
            own_view: false,
            estimator,
            camera,
            heading: None,
            slots: vec![],
            done: BTreeMap::new(),
        }
    }

    /// Another driver than the expert (a policy: the drift along its own trajectories); the
    /// estimator's camera becomes an extra view. A driver with extra views of its own is refused.
    pub fn with_driver(mut self, driver: Box<dyn Agent + 'a>) -> anyhow::Result<Self> {
        anyhow::ensure!(
            driver.extra_cameras().is_empty(),
            "a driver with cameras of its own beside the main one is not supported"
        );
        self.driver = driver;
        self.own_view = true;
        Ok(self)
    }

    /// Pins the estimator's integrated yaw to the walls (`vo::heading`) when Some.
    pub fn with_heading(mut self, heading: Option<HeadingConfig>) -> Self {
        self.heading = heading;
        self
    }

    /// Every track, the unfinished ones (cut by the step limit) included.
    pub fn into_tracks(mut self) -> BTreeMap<usize, Track> {
        for t in self.slots.drain(..).flatten() {
            self.done.insert(t.index, t);
        }
        self.done
    }
}

impl Agent for DeadReckoning<'_> {
    fn name(&self) -> String {
        self.driver.name()
    }

    fn camera(&self) -> CameraSpec {
        match self.own_view {
            true => self.driver.camera(),
            false => self.camera.clone(),
        }
    }

    fn extra_cameras(&self) -> Vec<CameraSpec> {
        match self.own_view {
            true => vec![self.camera.clone()],
            false => vec![],
        }
    }

    fn privileged(&self) -> bool {
        true
    }

    fn reset(&mut self, slot: usize, index: usize, seed: u64) {
        self.driver.reset(slot, index, seed);
        if self.slots.len() <= slot {
            self.slots.resize(slot + 1, None);
        }
        if let Some(t) = self.slots[slot].take() {
            self.done.insert(t.index, t);
        }
        self.slots[slot] = Some(Track {
            index,
            heading: ManhattanHeading::new(self.heading.unwrap_or_default()),
            ..Default::default()
        });
    }

    fn act(
        &mut self,
        obs: &[Observation],
        active: &[bool],
        envs: Option<&[NavEnv]>,
    ) -> anyhow::Result<Vec<Action>> {
        let envs = envs.ok_or_else(|| anyhow::anyhow!("the expert needs the true pose"))?;
        // The estimator's frame: the main camera's, or its own view beside a driver's camera.
        let own_view = self.own_view;
        // The VO's motions for every active slot that has a previous frame, in one batch.
        let mut cues: Vec<Option<Vec<f32>>> = obs
            .par_iter()
            .zip(active)
            .map(|(o, &on)| match (&self.estimator, on) {
                (Estimator::Vo(v), true) => {
                    let (rgb, depth) = estimator_frame(o, own_view);
                    Some(v.cues(rgb, depth))
                }
                _ => None,
            })
            .collect();
        let (heading, cam) = (self.heading, &self.camera);
        let walls: Vec<_> = obs
            .par_iter()
            .zip(active)
            .map(|(o, &on)| {
                let cfg = heading.as_ref().filter(|_| on)?;
                wall_direction(
                    estimator_frame(o, own_view).1,
                    cam.width,
                    cam.height,
                    cam.intrinsics(),
                    cfg,
                )
            })
            .collect();
        let wall = |i: usize| walls[i];
        let mut vo = BTreeMap::new();
        if let Estimator::Vo(v) = &self.estimator {
            // The earlier frames' cues, taken out of the slots that pair now (replaced below).
            let prevs: Vec<(usize, Vec<f32>)> = self
                .slots
                .iter_mut()
                .enumerate()
                .filter(|(i, _)| cues[*i].is_some())
                .filter_map(|(i, t)| Some((i, t.as_mut()?.prev_cues.take()?)))
                .collect();
            let pairs: Vec<(usize, CuePair)> = prevs
                .iter()
                .map(|(i, prev)| (*i, (&prev[..], cues[*i].as_deref().expect("filtered"))))
                .collect();
            let pairs_only: Vec<_> = pairs.iter().map(|p| p.1).collect();
            let mut steps: Vec<HeadingStep> = self
                .slots
                .iter_mut()
                .enumerate()
                .filter(|(i, _)| pairs.iter().any(|(j, _)| j == i))
                .map(|(i, t)| {
                    let t = t.as_mut().expect("paired");
                    let p = &obs[i].proprio;
                    HeadingStep {
                        prev_yaw: t.estimated.last().expect("a start pose").yaw,
                        heading: &mut t.heading,
                        wall: wall(i),
                        action: p.prev_action,
                        collided: p.collided,
                    }
                })
                .collect();
            let motions = v.heading_motions(&pairs_only, &mut steps)?;
            for ((i, _), m) in pairs.iter().zip(motions) {
                vo.insert(*i, m);
            }
        }
        let driver_envs = self.driver.privileged().then_some(envs);
        let actions = self.driver.act(obs, active, driver_envs)?;
        for (i, slot) in self.slots.iter_mut().enumerate() {
            let (Some(t), true) = (slot.as_mut(), active.get(i).copied().unwrap_or(false)) else {
                continue;
            };
            let world = pose_of(&envs[i].true_state());
            let start = *t.start.get_or_insert(world);
            let truth = start.relative(&world);
            let truth = Pose2::new(truth.dx, truth.dz, truth.dyaw);
            match t.truth.last().copied() {
                None => {
                    t.goal = goal_point(obs[i].proprio.pointgoal);
                    t.heading.start(wall(i));
                    t.estimated.push(Pose2::default());
                }
                Some(prev_truth) => {
                    let e = *t.estimated.last().expect("a start pose");
                    let mut m = match &self.estimator {
                        Estimator::Vo(_) => vo[&i],
                        Estimator::Nominal => nominal_motion(obs[i].proprio.prev_action),
                        Estimator::Truth => prev_truth.relative(&truth),
                    };
                    if !matches!(self.estimator, Estimator::Vo(_)) {
                        if let Some(dyaw) = t.heading.step_yaw(e.yaw, m.dyaw, wall(i)) {
                            m.dyaw = dyaw;
                        }
                    }
                    t.estimated.push(e.compose(m));
                    t.collided.push(obs[i].proprio.collided);
                    t.actions
                        .push(obs[i].proprio.prev_action.unwrap_or(Action::Stop));
                }
            }
            t.truth.push(truth);
            t.prev_cues = cues[i].take();
        }
        Ok(actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::split_episodes;
    use crate::eval::{evaluate, EpisodeSet, EvalSettings, RunOptions, Sensors};
    use sim::env::EnvConfig;
    use sim::scene::apartment::Split;
    use std::f32::consts::FRAC_PI_2;

    #[test]
    fn final_error_of_a_hand_built_track() {
        // The goal 2 m to the left: the agent turns left and walks 2 m; the estimate says it
        // arrived, the truth stopped 0.1 m short and 0.05 rad further left.
        let goal = goal_point([2.0, FRAC_PI_2]);
        assert!(
            (goal.0 + 2.0).abs() < 1e-6 && goal.1.abs() < 1e-6,
            "{goal:?}"
        );
        let t = Track {
            goal,
            estimated: vec![Pose2::default(), Pose2::new(-2.0, 0.0, FRAC_PI_2)],
            truth: vec![Pose2::default(), Pose2::new(-1.9, 0.0, FRAC_PI_2 + 0.05)],
            ..Default::default()
        };
        let (d, y) = t.final_error();
        // Estimated: the goal is where it stands. True: 0.1 m ahead, seen 0.05 rad to the right.
        assert!((d - 0.1).abs() < 1e-5, "{d}");
        assert!((y - 0.05).abs() < 1e-5, "{y}");
        assert_eq!(t.steps(), 1);
        let m = nominal_motion(Some(Action::MoveForward));
        assert_eq!((m.dx, m.dz, m.dyaw), (0.0, -0.25, 0.0));
    }

    fn drift(estimator: Estimator, env: &EnvConfig, n: usize) -> BTreeMap<usize, Track> {
        drift_with(estimator, None, env, n)
    }

    fn drift_with(
        estimator: Estimator,
        heading: Option<HeadingConfig>,
        env: &EnvConfig,
        n: usize,
    ) -> BTreeMap<usize, Track> {
        let eps = split_episodes(Split::Val, 3, 0, Some(2)).unwrap();
        let set = EpisodeSet::new(eps.into_iter().take(n).collect(), false, "val").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let settings = EvalSettings {
            source: "test".into(),
            episodes: n,
            agent: "x".into(),
            weights: None,
            vo: None,
            map: None,
            noise: Default::default(),
            denoise: None,
            deterministic: true,
            seed: 0,
            actuation: String::new(),
        };
        let opts = RunOptions {
            out: dir.path().to_path_buf(),
            envs: 2,
            pictures: 0,
        };
        let sensors = Sensors::new(Default::default(), None).unwrap();
        let mut agent = DeadReckoning::new(estimator).with_heading(heading);
        evaluate(&mut agent, &set, env, &sensors, &settings, &opts).unwrap();
        agent.into_tracks()
    }

    #[test]
    fn dead_reckoning_with_the_true_motions_ends_on_the_goal_estimate_exactly() {
        let tracks = drift(Estimator::Truth, &EnvConfig::default(), 4);
        assert_eq!(tracks.len(), 4);
        let rows = crate::eval::drift_report::action_rows(&tracks);
        let all = rows.iter().find(|r| r.0 == "all").unwrap();
        assert_eq!(all.1, tracks.values().map(Track::steps).sum::<usize>());
        assert!(all.2.iter().all(|v| v.abs() < 1e-5), "{rows:?}");
        for t in tracks.values() {
            assert!(t.steps() > 5);
            let (d, y) = t.final_error();
            assert!(d < 1e-4 && y < 1e-5, "episode {}: {d} m, {y} rad", t.index);
        }
    }

    #[test]
    fn nominal_motions_drift_only_under_actuation_noise() {
        let noiseless = EnvConfig {
            actuation: ActuationNoise::noiseless(),
            ..Default::default()
        };
        // Without noise the commanded motion is the motion until a step collides (it is cut
        // short there); turns never collide, so the heading stays exact throughout.
        let clean = drift(Estimator::Nominal, &noiseless, 4);
        for t in clean.values() {
            let first_hit = t
                .collided
                .iter()
                .position(|&c| c)
                .unwrap_or(t.collided.len());
            for k in 0..=first_hit {
                let (e, g) = (t.estimated[k], t.truth[k]);
                assert!(
                    (e.x - g.x).hypot(e.z - g.z) < 1e-3,
                    "episode {} step {k} (first collision {first_hit}): {e:?} vs {g:?}",
                    t.index
                );
            }
            assert!(t.final_error().1 < 1e-5, "{:?}", t.final_error());
            if first_hit == t.collided.len() {
                assert!(t.final_error().0 < 1e-3);
            }
        }
        let rows = crate::eval::drift_report::action_rows(&clean);
        for (name, n, m) in &rows {
            if *name != "forward, collided" && *name != "all" {
                assert!(*n > 0 && m.iter().all(|v| v.abs() < 1e-4), "{name}: {m:?}");
            }
        }
        let noisy = drift(Estimator::Nominal, &EnvConfig::default(), 4);
        let mean = noisy.values().map(|t| t.final_error().0).sum::<f32>() / 4.0;
        assert!(
            mean > 0.05,
            "LoCoBot noise makes blind dead reckoning drift: {mean} m"
        );
    }

    #[test]
    fn the_walls_hold_the_heading_of_blind_dead_reckoning() {
        // The commanded motions under LoCoBot noise drift in yaw; pinned to the apartment's
        // walls (at right angles, as every procedural room) the heading stays near the truth.
        let free = drift(Estimator::Nominal, &EnvConfig::default(), 4);
        let walls = drift_with(
            Estimator::Nominal,
            Some(HeadingConfig::default()),
            &EnvConfig::default(),
            4,
        );
        let yaw = |ts: &BTreeMap<usize, Track>| {
            ts.values().map(|t| t.final_error().1).fold(0f32, f32::max)
        };
        assert!(
            yaw(&free) > 0.05,
            "blind dead reckoning drifts: {}",
            yaw(&free)
        );
        assert!(
            yaw(&walls) < 0.01,
            "the walls pin the heading: {}",
            yaw(&walls)
        );
        for t in walls.values() {
            assert!(
                t.heading.used * 2 > t.steps(),
                "{} of {} steps",
                t.heading.used,
                t.steps()
            );
        }
    }
}
