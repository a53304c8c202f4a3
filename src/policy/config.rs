//! `train-policy`'s run config (`configs/policy/*.toml`) and the facts saved beside trained
//! weights (`policy.json`), which `uvonav eval --agent <folder>` reads back.

use super::net::PolicyConfig;
use crate::rl::replay::ReplayConfig;
use crate::rl::update::UpdateConfig;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Where the policy's goal input comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum GoalSensor {
    /// BASELINE with the true pose: habitat's `pointgoal_with_gps_compass`, the goal relative to
    /// the current true pose (the paper's Table II row 0).
    #[serde(rename = "gps-compass")]
    GpsCompass,
    /// GPS-free: the static start goal dead-reckoned by the frozen stage-I VO (`train.vo`).
    #[serde(rename = "vo")]
    Vo,
}

/// `[train.vo]`: the frozen stage-I VO of a GPS-free run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoSection {
    /// Weights file or folder (`assets/vo/cpu/model.safetensors`).
    pub weights: std::path::PathBuf,
    /// Test-time refinement iterations per step (0: the network alone, the fast choice).
    pub refine: usize,
    /// Pin the dead-reckoned yaw to the start frame's walls (`vo::heading`, the Manhattan-world
    /// prior; false: the VO's yaw alone, as the runs before it).
    #[serde(default)]
    pub walls: bool,
    /// With the walls: the zero-motion test of the pinned steps (`vo::odometry::Standing`;
    /// false: none, as the runs before it).
    #[serde(default)]
    pub standing: bool,
    /// EXPERIMENT, with the walls: the walls weighed by their measured precision against the
    /// refined VO step (`HeadingConfig::filtered`, for noisy depth; `eval --heading filtered`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub filtered: bool,
}

impl VoSection {
    /// What holds the dead-reckoned heading (None: the VO's own yaw).
    pub fn heading(&self) -> Option<crate::vo::heading::HeadingConfig> {
        use crate::vo::heading::HeadingConfig;
        match (self.walls, self.filtered) {
            (false, _) => None,
            (true, false) => Some(HeadingConfig::default()),
            (true, true) => Some(HeadingConfig::filtered()),
        }
    }

    /// The frozen VO this section names, with its heading prior.
    pub fn odometry(&self) -> anyhow::Result<crate::vo::odometry::Odometry> {
        let weights = crate::paths::existing(&self.weights, "the policy's VO weights")?;
        let heading = self.heading();
        let standing = (self.walls && self.standing).then(crate::vo::odometry::Standing::default);
        Ok(crate::vo::odometry::Odometry::load(&weights, self.refine)?
            .with_heading(heading)
            .with_standing(standing))
    }
}

/// The environments a run trains in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// Split of the procedural apartments (`train`).
    pub split: String,
    /// Episodes sampled per scene (deterministic in the seed); episodes are drawn from all of
    /// them at random.
    pub episodes_per_scene: usize,
    /// Only the first N scenes of the split (all when absent): for tiny test runs.
    pub scenes: Option<usize>,
    /// The camera's horizontal field of view, degrees.
    pub hfov_deg: f32,
    /// Training only: success (and its reward) needs a stop closer than this (default 0.36 m,
    /// the standard, which evaluation always uses). A tighter radius teaches a GPS-free agent,
    /// whose goal estimate drifts, to stop nearer its estimate.
    #[serde(default = "default_success_distance")]
    pub success_distance_m: f32,
    /// Training only: reward taken per metre the agent walks (default 0, habitat's reward; why:
    /// `sim::task::measures::EpisodeMeasures::with_path_penalty`). Written out only when set,
    /// so a run without it writes the `config.toml` of builds from before the key (whose
    /// sections refuse unknown keys).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub path_penalty_per_m: f32,
    /// Training only: sensor noise on what the agent sees, written as `uvonav eval --noise`
    /// takes it (`none`, `rgb=SIGMA`, `redwood`, `rgb=SIGMA,redwood`): the paper's Table IV
    /// agents meet their noise in training. Each environment draws its own noise stream.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<String>,
    /// The map guide (NOT the paper's design: `crate::mapping`): with it the policy's goal input
    /// is the way along the agent's own map, in training and (recorded in `policy.json`) at
    /// evaluation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::mapping::GuideParams>,
}

impl EnvSection {
    /// The training noise ([`EnvSection::noise`]; none when absent).
    pub fn noise_spec(&self) -> Result<crate::eval::NoiseSpec> {
        match &self.noise {
            None => Ok(Default::default()),
            Some(s) => s.parse().map_err(|e| anyhow::anyhow!("env.noise: {e}")),
        }
    }
}

fn default_success_distance() -> f32 {
    sim::task::measures::SUCCESS_DISTANCE_M
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

/// One phase of a run. Phases follow each other; each sets how the acting policy is mixed with
/// the expert and what the update learns.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phase {
    pub name: String,
    /// Frames (environment steps) this phase lasts.
    pub frames: u64,
    /// Probability that a step executes the expert's action instead of the policy's, linear
    /// from `expert_share_start` to `expert_share_end` over the phase (DAgger's beta; 1 is
    /// behaviour cloning on the expert's own trajectories, 0 is the policy alone).
    pub expert_share_start: f64,
    pub expert_share_end: f64,
    /// Learning rate, linear from `lr` to `lr_end` over the phase.
    pub lr: f64,
    pub lr_end: f64,
    pub update: UpdateConfig,
    /// DAgger's aggregated dataset (`rl::replay`): past rollouts learned from again by
    /// imitation after each update. Absent: the update learns from the latest rollout only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayConfig>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    pub goal_sensor: GoalSensor,
    /// Environments stepped together.
    pub envs: usize,
    /// Steps per rollout (each update learns from envs x rollout_steps frames).
    pub rollout_steps: usize,
    pub gamma: f32,
    pub gae_lambda: f32,
    pub adam_eps: f64,
    pub seed: u64,
    /// A checkpoint every this many updates (and at the end).
    pub checkpoint_every: usize,
    /// Start from these weights (a safetensors file of the same network, e.g. another run's
    /// `phase-dagger.safetensors`) instead of the seeded initialisation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<std::path::PathBuf>,
    /// The VO of `goal_sensor = "vo"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vo: Option<VoSection>,
    /// DD-PPO's pre-emption of stragglers: with several workers, one cuts its rollout short
    /// once it has done a quarter of `rollout_steps` and at least this share of all the workers
    /// have finished theirs (habitat-baselines' `sync_frac`, 0.6). 1.0 never cuts: every
    /// worker collects its whole rollout. One worker alone never cuts.
    #[serde(default = "default_sync_frac")]
    pub sync_frac: f64,
    /// The factor on the learning rate of the collision vector (`net.collision_input`), a
    /// parameter group as in PyTorch. Adam moves each element by at most about the learning
    /// rate per step, so a vector that starts at zero grows slowly beside embeddings trained
    /// for millions of frames (run 5: norm 0.36 after 327k frames against about 6); a larger
    /// factor lets it reach their scale sooner. 1 leaves it as every other parameter.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub collision_lr_scale: f64,
}

fn default_sync_frac() -> f64 {
    0.6
}

fn one() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainPolicyConfig {
    pub net: PolicyConfig,
    pub env: EnvSection,
    pub train: TrainSection,
    pub phase: Vec<Phase>,
}

impl TrainPolicyConfig {
    /// Loads a policy config file, resolving its `base` chain ([`crate::overlay`]: an overlay
    /// names its base and the keys it changes; `[[phase]]`, an array, replaces as a whole).
    pub fn load(path: &Path) -> Result<Self> {
        let mut chain = Vec::new();
        let table = crate::overlay::resolve(path, &mut chain)
            .with_context(|| format!("policy config {}", path.display()))?;
        let origin = chain
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" on base ");
        let c = Self::deserialize(toml::Value::Table(table))
            .with_context(|| format!("parsing policy config {origin}"))?;
        c.validate()
            .with_context(|| format!("policy config {origin}"))?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(!self.phase.is_empty(), "no [[phase]]");
        anyhow::ensure!(self.train.envs >= 1, "train.envs must be at least 1");
        anyhow::ensure!(
            self.train.collision_lr_scale > 0.0 && self.train.collision_lr_scale.is_finite(),
            "train.collision_lr_scale must be a positive number, not {}",
            self.train.collision_lr_scale
        );
        anyhow::ensure!(
            self.train.collision_lr_scale == 1.0 || self.net.collision_input,
            "train.collision_lr_scale is {} but the network has no collision input (net.collision_input = false)",
            self.train.collision_lr_scale
        );
        anyhow::ensure!(
            self.train.rollout_steps >= 1,
            "train.rollout_steps must be at least 1"
        );
        anyhow::ensure!(
            self.env.success_distance_m > 0.0
                && self.env.success_distance_m <= sim::task::measures::SUCCESS_DISTANCE_M,
            "env.success_distance_m must be in (0, 0.36], not {}",
            self.env.success_distance_m
        );
        anyhow::ensure!(
            self.env.path_penalty_per_m.is_finite() && self.env.path_penalty_per_m >= 0.0,
            "env.path_penalty_per_m must be finite and at least 0, not {}",
            self.env.path_penalty_per_m
        );
        self.env.noise_spec()?;
        anyhow::ensure!(
            self.train.sync_frac > 0.0 && self.train.sync_frac <= 1.0,
            "train.sync_frac must be in (0, 1], not {}",
            self.train.sync_frac
        );
        anyhow::ensure!(
            self.train.checkpoint_every >= 1,
            "train.checkpoint_every must be at least 1"
        );
        anyhow::ensure!(
            self.net.aim.is_none() || self.train.goal_sensor == GoalSensor::Vo,
            "an AIM learns from the VO's integrated pose: it needs goal_sensor = \"vo\""
        );
        anyhow::ensure!(
            self.net.aim.is_none() || self.phase.iter().all(|p| p.replay.is_none()),
            "[phase.replay] does not keep the AIM's inputs: not with an AIM"
        );
        if let Some(map) = &self.env.map {
            map.check().context("[env.map]")?;
        }
        match (self.train.goal_sensor, &self.train.vo) {
            (GoalSensor::Vo, None) => {
                anyhow::bail!("goal_sensor = \"vo\" needs a [train.vo] section")
            }
            (GoalSensor::GpsCompass, Some(_)) => {
                anyhow::bail!("[train.vo] is for goal_sensor = \"vo\" only")
            }
            (_, Some(v)) if v.filtered && !v.walls => {
                anyhow::bail!(
                    "[train.vo] filtered = true filters the walls' heading: it needs walls = true"
                )
            }
            _ => {}
        }
        for p in &self.phase {
            for (k, v) in [
                ("expert_share_start", p.expert_share_start),
                ("expert_share_end", p.expert_share_end),
            ] {
                anyhow::ensure!(
                    (0.0..=1.0).contains(&v),
                    "phase '{}': {k} = {v} is not in [0, 1]",
                    p.name
                );
            }
            anyhow::ensure!(
                p.update.minibatches >= 1 && p.update.minibatches <= self.train.envs,
                "phase '{}': minibatches must be in 1..=envs (sequences are split by environment)",
                p.name
            );
            if let Some(r) = &p.replay {
                let rollout = self.train.envs * self.train.rollout_steps;
                anyhow::ensure!(
                    r.capacity_frames >= rollout,
                    "phase '{}': replay.capacity_frames = {} holds less than one rollout ({rollout} frames)",
                    p.name,
                    r.capacity_frames
                );
                anyhow::ensure!(
                    p.update.imitation_weight > 0.0,
                    "phase '{}': a replay is learned from by imitation; set update.imitation_weight > 0",
                    p.name
                );
            }
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a policy config serialises")
    }

    /// Frames of all phases together.
    pub fn total_frames(&self) -> u64 {
        self.phase.iter().map(|p| p.frames).sum()
    }

    /// The phase at `frames` done, and how far into it (0..1).
    pub fn phase_at(&self, frames: u64) -> (&Phase, f64) {
        let mut start = 0;
        for p in &self.phase {
            if frames < start + p.frames {
                return (p, (frames - start) as f64 / p.frames.max(1) as f64);
            }
            start += p.frames;
        }
        (
            self.phase.last().expect("validated: one phase at least"),
            1.0,
        )
    }
}

/// What a trained policy's folder says of it (`policy.json` beside the weights).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub net: PolicyConfig,
    pub goal_sensor: GoalSensor,
    pub hfov_deg: f32,
    /// Frames trained on, those of the run its `train.init` weights came from included.
    pub frames: u64,
    /// The VO a GPS-free policy was trained with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vo: Option<VoSection>,
    /// The map guide it was trained with (`[env.map]`), which its evaluation then uses too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::mapping::GuideParams>,
}

impl PolicyMeta {
    pub fn load(path: &Path) -> Result<Self> {
        let s =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&s).with_context(|| format!("parsing {}", path.display()))
    }
}
