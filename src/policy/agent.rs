//! A trained policy as an evaluated agent: the weights folder `train-policy` writes (or the one
//! shipped under `assets/policy/`), its goal input, one recurrent state per slot, actions
//! sampled from the policy (the authors' evaluation) or its most likely one (`--deterministic`).
//!
//! The goal input comes from the true pose (the GPS+compass oracle, a labelled baseline) or from
//! the VO's dead reckoning ([`GoalSource::Vo`], GPS-free: the agent is then not privileged and
//! the evaluation never hands it the environments). A policy trained with GPS+compass and run
//! with the VO's goal is the paper's drop-in agent (Table II, without fine-tuning).
//!
//! With the map guide (`--map`, or a `policy.json` trained with one; not the paper's design)
//! the policy reads the way along its own map instead (`crate::mapping`), built with the same
//! source's pose: the true one for GPS+compass, the VO's dead reckoning otherwise.

use super::config::{GoalSensor, PolicyMeta};
use super::obs::{
    action_id, choose, goal_features, normalise_depth, ExtraRows, ExtraTensors, StepTensors,
};
use super::vo_goal::VoGoalSensor;
use super::{PolicyNet, RecurrentState};
use crate::eval::agent::{Agent, Observation};
use crate::eval::drift::{goal_point, pose_of};
use crate::mapping::guide::{GuideInput, GuideParams, MapGuide};
use crate::se2::Pose2;
use anyhow::{Context, Result};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use sim::agent::Action;
use sim::env::NavEnv;
use sim::render::CameraSpec;
use sim::rng::Rng;
use std::path::Path;

/// The weights file of a folder: `model.safetensors` when the run finished (or was exported),
/// else the last checkpoint its `state.json` names.
pub fn weights_file(dir: &Path) -> Result<std::path::PathBuf> {
    let done = dir.join("model.safetensors");
    if done.exists() {
        return Ok(done);
    }
    let state = dir.join("state.json");
    let s = std::fs::read_to_string(&state).with_context(|| {
        format!(
            "{}: neither model.safetensors nor a checkpoint's state.json",
            dir.display()
        )
    })?;
    let st: crate::rl::run_folder::TrainState =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", state.display()))?;
    Ok(dir.join(st.model_file))
}

/// Loads the network of a weights folder (`policy.json` + weights).
pub fn load(dir: &Path, dev: &Device) -> Result<(VarMap, PolicyNet, PolicyMeta)> {
    load_file(dir, &weights_file(dir)?, dev)
}

/// Loads the network of a weights folder from a weights file of its own choosing (e.g. a
/// phase's final weights in a run folder).
pub fn load_file(
    dir: &Path,
    weights: &Path,
    dev: &Device,
) -> Result<(VarMap, PolicyNet, PolicyMeta)> {
    let meta = PolicyMeta::load(&dir.join("policy.json"))
        .with_context(|| format!("{} is not a policy weights folder", dir.display()))?;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    let net = PolicyNet::new(vb, &meta.net)?;
    crate::nn::io::load_into(&vm, weights, "policy weights", dev)?;
    Ok((vm, net, meta))
}

/// The camera a policy reads: its depth size and field of view.
fn camera_of(meta: &PolicyMeta) -> CameraSpec {
    let mut c = CameraSpec::new(meta.net.depth_width, meta.net.depth_height);
    c.hfov_deg = meta.hfov_deg;
    c
}

/// BASELINE with the true pose: the agent's pose in its episode's start frame, what a
/// GPS+compass sensor gives (the map guide's pose for the oracle).
pub fn start_frame_pose(e: &NavEnv) -> Pose2 {
    let m = pose_of(&e.start_state()).relative(&pose_of(&e.true_state()));
    Pose2::new(m.dx, m.dz, m.dyaw)
}

/// Where the policy's goal input comes from at evaluation.
pub enum GoalSource {
    /// BASELINE with the true pose: habitat's `pointgoal_with_gps_compass`.
    GpsCompass,
    /// GPS-free: the static start goal dead-reckoned by the frozen VO.
    Vo(Box<VoGoalSensor>),
}

pub struct PolicyAgent {
    net: PolicyNet,
    source: GoalSource,
    meta: PolicyMeta,
    name: String,
    deterministic: bool,
    dev: Device,
    /// One row per slot.
    state: Option<RecurrentState>,
    reset: Vec<bool>,
    rngs: Vec<Rng>,
    /// The map-guided goal (`--map`; not the paper's design): the policy is given the way along
    /// the agent's own map in place of the goal vector.
    guide: Option<MapGuide>,
}

impl PolicyAgent {
    /// The policy in `dir`; `name` is what reports call it.
    pub fn load(dir: &Path, name: &str, deterministic: bool) -> Result<Self> {
        let dev = Device::Cpu;
        let (_, net, meta) = load(dir, &dev)?;
        let source = match meta.goal_sensor {
            GoalSensor::GpsCompass => GoalSource::GpsCompass,
            GoalSensor::Vo => {
                let v = meta
                    .vo
                    .as_ref()
                    .context("policy.json of a GPS-free policy names its VO")?;
                GoalSource::Vo(Box::new(VoGoalSensor::new(v.odometry()?)))
            }
        };
        let guide = meta.map.clone().map(|p| MapGuide::new(p, camera_of(&meta)));
        Ok(Self {
            net,
            source,
            meta,
            name: name.to_string(),
            deterministic,
            dev,
            state: None,
            reset: vec![],
            rngs: vec![],
            guide,
        })
    }

    /// The map guide's settings, when it has one (from `--map` or its `policy.json`).
    pub fn map_guide(&self) -> Option<&GuideParams> {
        self.guide.as_ref().map(|g| g.params())
    }

    /// The same policy guided by its own map (`crate::mapping`): it is then named `<name>+map`.
    /// The map is built from the policy's depth frames and the pose its goal source gives (the
    /// true one for GPS+compass, the VO's dead reckoning for a VO goal).
    pub fn with_map_guide(mut self, params: GuideParams) -> Self {
        self.guide = Some(MapGuide::new(params, self.camera()));
        self
    }

    /// The same policy with its goal input from `source` (e.g. the VO's for a policy trained
    /// with GPS+compass: the drop-in agent).
    pub fn with_goal_source(mut self, source: GoalSource, name: &str) -> Self {
        self.source = source;
        self.name = name.to_string();
        self
    }

    /// Room for `slots` slots' reset flags and action samplers.
    fn grow(&mut self, slots: usize) {
        if self.reset.len() < slots {
            self.reset.resize(slots, true);
            self.rngs.resize_with(slots, || Rng::new(0));
        }
    }
}

impl Agent for PolicyAgent {
    fn name(&self) -> String {
        match self.guide {
            Some(_) => format!("{}+map", self.name),
            None => self.name.clone(),
        }
    }

    fn camera(&self) -> CameraSpec {
        camera_of(&self.meta)
    }

    /// The policy reads depth alone.
    fn reads_rgb(&self) -> bool {
        false
    }

    fn extra_cameras(&self) -> Vec<CameraSpec> {
        match &self.source {
            GoalSource::GpsCompass => vec![],
            GoalSource::Vo(vo) => vec![vo.camera()],
        }
    }

    fn privileged(&self) -> bool {
        match &self.source {
            GoalSource::GpsCompass => true,
            GoalSource::Vo(_) => false,
        }
    }

    fn reset(&mut self, slot: usize, _index: usize, seed: u64) {
        self.grow(slot + 1);
        self.reset[slot] = true;
        self.rngs[slot] = Rng::derive(seed, 0xac7);
        if let Some(g) = &mut self.guide {
            g.reset(slot);
        }
        if let GoalSource::Vo(vo) = &mut self.source {
            vo.reset(slot);
        }
    }

    fn act(
        &mut self,
        obs: &[Observation],
        active: &[bool],
        envs: Option<&[NavEnv]>,
    ) -> Result<Vec<Action>> {
        let n = obs.len();
        self.grow(n);
        // One state row per slot; the batch keeps its size over an evaluation (a new size starts
        // from zeros, every slot then being reset by the loop anyway).
        if self.state.as_ref().is_none_or(|s| s.h[0].dims()[0] != n) {
            self.state = Some(RecurrentState::zeros(&self.meta.net, n, &self.dev)?);
        }
        let cam = self.camera();
        let px = cam.width * cam.height;
        let mut depth = vec![0f32; n * px];
        let mut goal = vec![0f32; n * 3];
        let mut prev = vec![0u32; n];
        let props: Vec<_> = obs.iter().map(|o| o.proprio).collect();
        let polar: Vec<[f32; 2]> = match &mut self.source {
            GoalSource::GpsCompass => {
                let envs = envs.context("the GPS+compass oracle needs the true pose")?;
                envs.iter()
                    .take(n)
                    .map(|e| e.oracle_pointgoal_with_gps_compass())
                    .collect()
            }
            GoalSource::Vo(vo) => {
                let frames: Vec<(&[u8], &[f32])> = obs
                    .iter()
                    .map(|o| {
                        let f = o.views.first().context("the VO camera's frame")?;
                        Ok((f.rgb, f.depth_m))
                    })
                    .collect::<Result<_>>()?;
                vo.goals(&frames, &props, active)?
            }
        };
        let polar = match self.guide.as_mut() {
            None => polar,
            Some(guide) => {
                // The pose in the start frame: the true one (GPS+compass) or the VO's.
                let poses: Vec<Pose2> = match &self.source {
                    GoalSource::GpsCompass => {
                        let envs = envs.context("the GPS+compass oracle needs the true pose")?;
                        envs.iter().take(n).map(start_frame_pose).collect()
                    }
                    GoalSource::Vo(vo) => (0..n).map(|i| vo.pose(i)).collect(),
                };
                let inputs: Vec<GuideInput> = (0..n)
                    .map(|i| GuideInput {
                        pose: poses[i],
                        goal: goal_point(props[i].pointgoal),
                        depth_m: obs[i].depth_m,
                    })
                    .collect();
                guide.goals(&inputs, active)
            }
        };
        for (i, o) in obs.iter().enumerate() {
            normalise_depth(o.depth_m, cam.width, &mut depth[i * px..(i + 1) * px]);
            goal[i * 3..i * 3 + 3].copy_from_slice(&goal_features(polar[i]));
            prev[i] = action_id(o.proprio.prev_action);
        }
        let resets: Vec<f32> = (0..n).map(|i| self.reset[i] as u8 as f32).collect();
        let x = StepTensors::new(
            depth,
            goal,
            prev,
            resets,
            (cam.height, cam.width),
            &self.dev,
        )?;
        let extra = ExtraTensors::new(&ExtraRows::of(&self.net, &props), n, &self.dev)?;
        let mut input = x.input();
        extra.fill(&mut input);
        let state = self.state.as_ref().expect("made above");
        let out = self.net.forward(&input, state)?;
        let logits = out.logits.reshape((n, ()))?.to_vec2::<f32>()?;
        self.state = Some(out.state.detach());
        let mut actions = Vec::with_capacity(n);
        for i in 0..n {
            self.reset[i] = false;
            if !active[i] {
                actions.push(Action::Stop);
                continue;
            }
            let u = self.rngs[i].uniform();
            let (a, _) = choose(&logits[i], self.deterministic, u);
            let turn = self.guide.as_ref().and_then(|g| g.turn(polar[i]));
            actions.push(turn.unwrap_or(Action::from_id(a as u8).expect("an action id")));
        }
        Ok(actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::split_episodes;
    use crate::eval::{evaluate, EpisodeSet, EvalSettings, RunOptions, Sensors};
    use crate::vo::odometry::Odometry;
    use sim::env::EnvConfig;
    use sim::scene::apartment::Split;

    /// Wraps an agent and fails the test if the evaluation ever hands it the environments (the
    /// only way to the true pose).
    struct NoTruePose(PolicyAgent, usize);

    impl Agent for NoTruePose {
        fn name(&self) -> String {
            self.0.name()
        }
        fn camera(&self) -> CameraSpec {
            self.0.camera()
        }
        fn reads_rgb(&self) -> bool {
            self.0.reads_rgb()
        }
        fn extra_cameras(&self) -> Vec<CameraSpec> {
            self.0.extra_cameras()
        }
        fn privileged(&self) -> bool {
            self.0.privileged()
        }
        fn reset(&mut self, slot: usize, index: usize, seed: u64) {
            self.0.reset(slot, index, seed)
        }
        fn act(
            &mut self,
            obs: &[Observation],
            active: &[bool],
            envs: Option<&[NavEnv]>,
        ) -> Result<Vec<Action>> {
            assert!(envs.is_none(), "a GPS-free agent was handed the true pose");
            assert!(obs.iter().all(|o| o.views.len() == 1), "the VO's view");
            self.1 += 1;
            self.0.act(obs, active, None)
        }
    }

    #[test]
    fn the_drop_in_agent_runs_on_the_vo_without_the_true_pose() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        // With the walls' heading and one refinement iteration: the pinned path runs too.
        // Without and with the map guide, which then maps with the VO's pose.
        for map in [false, true] {
            let vo = Odometry::load(&root.join("assets/vo/cpu/model.safetensors"), 1)
                .unwrap()
                .with_heading(Some(crate::vo::heading::HeadingConfig::default()));
            let mut policy =
                PolicyAgent::load(&root.join("assets/policy/oracle-cpu"), "oracle", true)
                    .unwrap()
                    .with_goal_source(GoalSource::Vo(Box::new(VoGoalSensor::new(vo))), "dropin");
            if map {
                policy = policy.with_map_guide(GuideParams::default());
                assert_eq!(policy.name(), "dropin+map");
            }
            drop_in_runs_without_the_true_pose(policy);
        }
    }

    fn drop_in_runs_without_the_true_pose(policy: PolicyAgent) {
        assert!(!policy.privileged());
        let eps = split_episodes(Split::Val, 2, 0, Some(1)).unwrap();
        let set = EpisodeSet::new(eps, false, "val").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let settings = EvalSettings {
            source: "test".into(),
            episodes: set.episodes.len(),
            agent: "dropin".into(),
            weights: None,
            vo: Some("shipped, 1 iteration, walls".into()),
            map: None,
            noise: Default::default(),
            denoise: None,
            deterministic: true,
            seed: 0,
            actuation: "default".into(),
        };
        let mut agent = NoTruePose(policy, 0);
        let results = evaluate(
            &mut agent,
            &set,
            &EnvConfig::default(),
            &Sensors::new(Default::default(), None).unwrap(),
            &settings,
            &RunOptions {
                out: dir.path().to_path_buf(),
                envs: 2,
                pictures: 0,
            },
        )
        .unwrap();
        assert_eq!(results.len(), 2);
        assert!(agent.1 > 0, "the agent acted");
    }
}
