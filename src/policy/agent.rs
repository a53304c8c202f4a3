//! A trained policy as an evaluated agent: the weights folder `train-policy` writes (or the one
//! shipped under `assets/policy/`), its goal sensor, one recurrent state per slot, actions
//! sampled from the policy (the authors' evaluation) or its most likely one (`--deterministic`).

use super::config::{GoalSensor, PolicyMeta};
use super::obs::{action_id, choose, goal_features, normalise_depth, StepTensors};
use super::{PolicyNet, RecurrentState};
use crate::eval::agent::{Agent, Observation};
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

pub struct PolicyAgent {
    net: PolicyNet,
    meta: PolicyMeta,
    name: String,
    deterministic: bool,
    dev: Device,
    /// One row per slot.
    state: Option<RecurrentState>,
    reset: Vec<bool>,
    rngs: Vec<Rng>,
}

impl PolicyAgent {
    /// The policy in `dir`; `name` is what reports call it.
    pub fn load(dir: &Path, name: &str, deterministic: bool) -> Result<Self> {
        let dev = Device::Cpu;
        let (_, net, meta) = load(dir, &dev)?;
        Ok(Self {
            net,
            meta,
            name: name.to_string(),
            deterministic,
            dev,
            state: None,
            reset: vec![],
            rngs: vec![],
        })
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
        self.name.clone()
    }

    fn camera(&self) -> CameraSpec {
        let mut c = CameraSpec::new(self.meta.net.depth_width, self.meta.net.depth_height);
        c.hfov_deg = self.meta.hfov_deg;
        c
    }

    fn privileged(&self) -> bool {
        match self.meta.goal_sensor {
            GoalSensor::GpsCompass => true,
        }
    }

    fn reset(&mut self, slot: usize, _index: usize, seed: u64) {
        self.grow(slot + 1);
        self.reset[slot] = true;
        self.rngs[slot] = Rng::derive(seed, 0xac7);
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
        for (i, o) in obs.iter().enumerate() {
            normalise_depth(o.depth_m, &mut depth[i * px..(i + 1) * px]);
            let g = match self.meta.goal_sensor {
                GoalSensor::GpsCompass => {
                    let envs = envs.context("the GPS+compass oracle needs the true pose")?;
                    goal_features(envs[i].oracle_pointgoal_with_gps_compass())
                }
            };
            goal[i * 3..i * 3 + 3].copy_from_slice(&g);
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
        let state = self.state.as_ref().expect("made above");
        let out = self.net.forward(&x.input(), state)?;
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
            actions.push(Action::from_id(a as u8).expect("an action id"));
        }
        Ok(actions)
    }
}
