//! The environments of a `train-policy` run: a batch stepped together (one render call per step,
//! the VO's camera as an extra view for a GPS-free run), fresh episodes drawn as others end, the
//! run's sensor noise on their frames (`[env] noise`), and the policy's (and the AIM's) inputs
//! read out of them for the goal sensor of the run.

use crate::eval::drift::goal_point;
use crate::eval::episodes::EpisodeSet;
use crate::eval::Sensors;
use crate::mapping::guide::{GuideInput, GuideParams, MapGuide};
use crate::policy::agent::start_frame_pose;
use crate::policy::config::GoalSensor;
use crate::policy::obs::{
    action_id, goal_features, normalise_depth, ExtraRows, ExtraTensors, StepTensors,
};
use crate::policy::vo_goal::VoGoalSensor;
use crate::policy::{PolicyNet, RecurrentState};
use anyhow::Result;
use candle_core::{Device, Tensor};
use sim::agent::Action;
use sim::env::{BatchEnv, EnvConfig, NavEnv, StepOutcome};
use sim::rng::Rng;

/// The environments of a run and everything per environment the runner carries between steps.
pub(super) struct Envs<'a> {
    pub(super) set: &'a EpisodeSet,
    pub(super) config: EnvConfig,
    pub(super) batch: BatchEnv,
    /// Each environment's running reward sum.
    pub(super) reward_sum: Vec<f32>,
    /// Drawing the next episode of each slot.
    pub(super) rng: Rng,
    pub(super) seed: u64,
    pub(super) started: u64,
    /// The GPS-free goal sensor (`goal_sensor = "vo"`) and each environment's current goal
    /// from it (rho, phi), updated once per step from the VO camera's view.
    pub(super) vo: Option<VoGoalSensor>,
    pub(super) vo_goal: Vec<[f32; 2]>,
    /// The map guide (`[env.map]`, not the paper's design: `crate::mapping`) and each
    /// environment's guided goal from it, which then is the policy's goal input; the pose it
    /// maps with is the goal sensor's (the true one relative to the start for GPS+compass, the
    /// VO's dead reckoning for a VO goal).
    guide: Option<MapGuide>,
    guide_goal: Vec<[f32; 2]>,
    /// The sensor noise on every frame (clean: none), and each environment's noise streams
    /// (the main camera's, then each extra view's), drawn afresh with each episode.
    sensors: Sensors,
    noise_rngs: Vec<Vec<Rng>>,
}

impl<'a> Envs<'a> {
    pub(super) fn new(
        set: &'a EpisodeSet,
        config: EnvConfig,
        n: usize,
        seed: u64,
        vo: Option<VoGoalSensor>,
        sensors: Sensors,
    ) -> Result<Self> {
        let mut rng = Rng::derive(seed, 0xe915);
        let mut started = 0;
        let mut envs = Vec::with_capacity(n);
        for _ in 0..n {
            envs.push(Self::draw(set, &config, &mut rng, seed, started)?);
            started += 1;
        }
        let views = vo.iter().map(|v| v.camera()).collect();
        let mut envs = Self {
            set,
            config,
            batch: BatchEnv::new(envs).with_views(views),
            reward_sum: vec![0.0; n],
            rng,
            seed,
            started,
            vo,
            vo_goal: vec![[0.0; 2]; n],
            guide: None,
            guide_goal: vec![[0.0; 2]; n],
            sensors,
            noise_rngs: vec![],
        };
        for i in 0..n {
            envs.noise_rngs.push(envs.noise_streams(i as u64));
            envs.corrupt(i);
        }
        if let Some(vo) = &mut envs.vo {
            for i in 0..n {
                vo.reset(i);
            }
        }
        envs.update_vo_goals(&vec![true; n])?;
        Ok(envs)
    }

    /// The noise streams of the `started`-th episode of the run.
    fn noise_streams(&self, started: u64) -> Vec<Rng> {
        let base = Rng::derive(self.seed, 0x0b5e_0000 ^ started).next_u64();
        (0..=self.batch.views.len() as u64)
            .map(|k| Rng::derive(base, k))
            .collect()
    }

    /// Puts the run's sensor noise on environment `i`'s frames, as rendered. The policy reads
    /// the main camera's depth alone (its RGB is left as rendered); the VO reads its view's
    /// RGB and depth.
    fn corrupt(&mut self, i: usize) {
        if self.sensors.is_clean() {
            return;
        }
        let (w, h) = (self.config.camera.width, self.config.camera.height);
        let rngs = &mut self.noise_rngs[i];
        let b = &mut self.batch;
        let px = w * h;
        let depth = &mut b.depth_m[i * px..(i + 1) * px];
        self.sensors.apply_to(None, depth, w, h, &mut rngs[0]);
        for (v, rng) in b.views.iter_mut().zip(&mut rngs[1..]) {
            let (w, h) = (v.camera.width, v.camera.height);
            let px = w * h;
            self.sensors.apply(
                &mut v.rgb[i * px * 3..(i + 1) * px * 3],
                &mut v.depth_m[i * px..(i + 1) * px],
                w,
                h,
                rng,
            );
        }
    }

    /// Steps every environment (one render call), puts the noise on the new frames and moves
    /// the VO goals on.
    pub(super) fn step(&mut self, actions: &[Action]) -> Result<Vec<Option<StepOutcome>>> {
        let outs = self.batch.step(actions);
        for i in 0..self.batch.envs.len() {
            self.corrupt(i);
        }
        self.update_vo_goals(&vec![true; actions.len()])?;
        self.update_guide_goals(&vec![true; actions.len()]);
        Ok(outs)
    }

    /// The same environments with the map guide `params` (None: without), every environment's
    /// map starting from its current frame.
    pub(super) fn with_map_guide(mut self, params: Option<GuideParams>) -> Self {
        let n = self.batch.envs.len();
        self.guide = params.map(|p| MapGuide::new(p, self.config.camera.clone()));
        if let Some(g) = &mut self.guide {
            for i in 0..n {
                g.reset(i);
            }
        }
        self.update_guide_goals(&vec![true; n]);
        self
    }

    /// Maps the latest frames of the environments `active` and plans their guided goals.
    fn update_guide_goals(&mut self, active: &[bool]) {
        let Some(guide) = &mut self.guide else {
            return;
        };
        let px = self.config.camera.width * self.config.camera.height;
        let inputs: Vec<GuideInput> = self
            .batch
            .envs
            .iter()
            .enumerate()
            .map(|(i, e)| GuideInput {
                pose: match &self.vo {
                    Some(vo) => vo.pose(i),
                    // BASELINE with the true pose (the oracle being trained).
                    None => start_frame_pose(e),
                },
                goal: goal_point(e.proprio().pointgoal),
                depth_m: &self.batch.depth_m[i * px..(i + 1) * px],
            })
            .collect();
        let goals = guide.goals(&inputs, active);
        for (i, g) in goals.into_iter().enumerate() {
            if active[i] {
                self.guide_goal[i] = g;
            }
        }
    }

    /// Moves the VO goal of the environments `active` on by their latest frames (a first frame
    /// gives the static start goal). Nothing without a VO goal sensor.
    pub(super) fn update_vo_goals(&mut self, active: &[bool]) -> Result<()> {
        let Some(vo) = &mut self.vo else {
            return Ok(());
        };
        let v = &self.batch.views[0];
        let p = v.camera.width * v.camera.height;
        let frames: Vec<(&[u8], &[f32])> = (0..self.batch.envs.len())
            .map(|i| {
                (
                    &v.rgb[i * p * 3..(i + 1) * p * 3],
                    &v.depth_m[i * p..(i + 1) * p],
                )
            })
            .collect();
        let proprio: Vec<_> = self.batch.envs.iter().map(|e| e.proprio()).collect();
        let goals = vo.goals(&frames, &proprio, active)?;
        for (i, g) in goals.into_iter().enumerate() {
            if active[i] {
                self.vo_goal[i] = g;
            }
        }
        Ok(())
    }

    fn draw(
        set: &EpisodeSet,
        config: &EnvConfig,
        rng: &mut Rng,
        seed: u64,
        started: u64,
    ) -> Result<NavEnv> {
        let ep = &set.episodes[rng.below(set.episodes.len())];
        let actuation_seed = Rng::derive(seed, 0xac70_0000 ^ started).next_u64();
        Ok(NavEnv::new(
            set.scenes[&ep.scene_id].clone(),
            config.clone(),
            ep,
            actuation_seed,
        )?)
    }

    pub(super) fn restart(&mut self, i: usize) -> Result<()> {
        let env = Self::draw(
            self.set,
            &self.config,
            &mut self.rng,
            self.seed,
            self.started,
        )?;
        self.noise_rngs[i] = self.noise_streams(self.started);
        self.started += 1;
        self.batch.replace(i, env);
        self.corrupt(i);
        self.reward_sum[i] = 0.0;
        let only: Vec<bool> = (0..self.batch.envs.len()).map(|k| k == i).collect();
        if let Some(vo) = &mut self.vo {
            vo.reset(i);
            self.update_vo_goals(&only)?;
        }
        if let Some(g) = &mut self.guide {
            g.reset(i);
            self.update_guide_goals(&only);
        }
        Ok(())
    }
}

/// The goal input of environment `i` for the run's goal sensor.
pub(super) fn goal_of(sensor: GoalSensor, envs: &Envs, i: usize) -> [f32; 3] {
    if envs.guide.is_some() {
        return goal_features(envs.guide_goal[i]);
    }
    match sensor {
        // BASELINE with the true pose (the oracle being trained).
        GoalSensor::GpsCompass => {
            goal_features(envs.batch.envs[i].oracle_pointgoal_with_gps_compass())
        }
        GoalSensor::Vo => goal_features(envs.vo_goal[i]),
    }
}

/// Writes the policy inputs of every environment (or only `which`) into `depth` and `goal`.
pub(super) fn observe(
    envs: &Envs,
    sensor: GoalSensor,
    which: &[usize],
    depth: &mut [f32],
    goal: &mut [f32],
    prev: &mut [u32],
) {
    let px = envs.config.camera.width * envs.config.camera.height;
    for (k, &i) in which.iter().enumerate() {
        let e = &envs.batch.envs[i];
        normalise_depth(
            &envs.batch.depth_m[i * px..(i + 1) * px],
            envs.config.camera.width,
            &mut depth[k * px..(k + 1) * px],
        );
        goal[k * 3..k * 3 + 3].copy_from_slice(&goal_of(sensor, envs, i));
        prev[k] = action_id(e.proprio().prev_action);
    }
}

/// [`ExtraRows`] of the environments `which`.
pub(super) fn extra_rows(net: &PolicyNet, envs: &Envs, which: &[usize]) -> ExtraRows {
    let props: Vec<_> = which
        .iter()
        .map(|&i| envs.batch.envs[i].proprio())
        .collect();
    ExtraRows::of(net, &props)
}

/// Values (and the state they leave) of one step for the environments `which`.
pub(super) fn step_values(
    net: &PolicyNet,
    envs: &Envs,
    sensor: GoalSensor,
    which: &[usize],
    state: &RecurrentState,
    dev: &Device,
) -> Result<Vec<f32>> {
    let px = envs.config.camera.width * envs.config.camera.height;
    let n = which.len();
    let (mut d, mut g, mut p) = (vec![0.0; n * px], vec![0.0; n * 3], vec![0; n]);
    observe(envs, sensor, which, &mut d, &mut g, &mut p);
    let cam = &envs.config.camera;
    let x = StepTensors::new(d, g, p, vec![0.0; n], (cam.height, cam.width), dev)?;
    let idx = Tensor::from_vec(which.iter().map(|&i| i as u32).collect::<Vec<_>>(), n, dev)?;
    let sub = state.select(&idx)?;
    let extra = ExtraTensors::new(&extra_rows(net, envs, which), n, dev)?;
    let mut input = x.input();
    extra.fill(&mut input);
    let out = net.forward(&input, &sub)?;
    Ok(out.values.flatten_all()?.to_vec1::<f32>()?)
}

/// The yaw the VO integrated since environment `i`'s episode started (the AIM's head-direction
/// target); 0 without a VO goal sensor.
pub(super) fn vo_yaw(envs: &Envs, i: usize) -> f32 {
    envs.vo.as_ref().map_or(0.0, |v| v.yaw(i))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::split_episodes;
    use sim::render::CameraSpec;
    use sim::scene::apartment::Split;

    /// Environments of a GPS-free run with RGB and Redwood noise in training: holes in the
    /// policy camera's depth (its RGB as rendered), the VO camera's RGB and depth noisy; the
    /// same seed gives the same noise, and a restarted episode draws fresh noise streams.
    #[test]
    fn training_noise_corrupts_the_frames_reproducibly() {
        let eps = split_episodes(Split::Val, 2, 5, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let config = EnvConfig {
            camera: CameraSpec::new(24, 16),
            ..EnvConfig::default()
        };
        let weights = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("assets/vo/cpu/model.safetensors");
        let make = |noise: &str| {
            let sensors = Sensors::new(noise.parse().unwrap(), None).unwrap();
            let vo = VoGoalSensor::new(crate::vo::odometry::Odometry::load(&weights, 0).unwrap());
            let mut envs = Envs::new(&set, config.clone(), 2, 7, Some(vo), sensors).unwrap();
            envs.step(&[Action::TurnLeft, Action::MoveForward]).unwrap();
            envs
        };
        let (clean, a, b) = (
            make("none"),
            make("rgb=0.05,redwood"),
            make("rgb=0.05,redwood"),
        );
        assert!(
            clean.batch.depth_m.iter().all(|&d| d > 0.0),
            "rendered: no hole"
        );
        assert!(a.batch.depth_m.contains(&0.0), "Redwood's border: holes");
        assert_eq!(a.batch.rgb, clean.batch.rgb, "the policy reads depth only");
        assert_ne!(
            a.batch.views[0].rgb, clean.batch.views[0].rgb,
            "the VO's RGB is noisy"
        );
        assert!(a.batch.views[0].depth_m.contains(&0.0));
        assert_eq!(a.batch.depth_m, b.batch.depth_m, "same seed, same noise");
        assert_eq!(a.batch.views[0].rgb, b.batch.views[0].rgb);
        let mut c = make("redwood");
        let before = c.noise_rngs[0][0].clone().next_u64();
        c.restart(0).unwrap();
        assert_ne!(
            c.noise_rngs[0][0].clone().next_u64(),
            before,
            "fresh streams"
        );
    }

    /// With the map guide the policy's goal input is the guided goal: never nearer than the
    /// straight line to the goal (its distance is the planned path's), and not the goal vector
    /// itself, whose direction the grid's path differs from by a little at least.
    #[test]
    fn with_the_map_guide_the_goal_input_is_the_way_along_the_map() {
        let eps = split_episodes(Split::Val, 2, 5, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let config = EnvConfig {
            camera: CameraSpec::new(32, 18),
            ..EnvConfig::default()
        };
        let sensors = Sensors::new(Default::default(), None).unwrap();
        let mut envs = Envs::new(&set, config, 2, 7, None, sensors)
            .unwrap()
            .with_map_guide(Some(GuideParams::default()));
        let mut differs = 0;
        for step in 0..12 {
            for i in 0..2 {
                let guided = goal_of(GoalSensor::GpsCompass, &envs, i);
                let direct = goal_features(envs.batch.envs[i].oracle_pointgoal_with_gps_compass());
                assert!(
                    guided[0] >= direct[0] - 1e-4,
                    "step {step}: {guided:?} {direct:?}"
                );
                let dot = guided[1] * direct[1] + guided[2] * direct[2];
                if dot < 0.9999 {
                    differs += 1;
                }
            }
            let a = [Action::MoveForward, Action::TurnLeft][step % 2];
            envs.step(&[a, a]).unwrap();
        }
        assert!(differs > 0, "the guided goal is in use");
        // A restarted environment starts a fresh map: its first guided goal is as a fresh
        // guide gives it.
        envs.restart(0).unwrap();
        let mut fresh = MapGuide::new(GuideParams::default(), envs.config.camera.clone());
        fresh.reset(0);
        let px = envs.config.camera.width * envs.config.camera.height;
        let e = &envs.batch.envs[0];
        let want = fresh.goals(
            &[GuideInput {
                pose: start_frame_pose(e),
                goal: goal_point(e.proprio().pointgoal),
                depth_m: &envs.batch.depth_m[..px],
            }],
            &[true],
        )[0];
        assert_eq!(envs.guide_goal[0], want);
    }
}
