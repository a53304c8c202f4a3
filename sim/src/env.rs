//! The PointNav environment: one episode (`NavEnv`) or many stepped together (`BatchEnv`, which
//! renders all observations in one parallel call into one buffer, as stage II's PPO wants).
//!
//! What an agent observes: RGB, depth, the collision flag of its last step, its previous action and
//! the static start-relative polar goal. The true pose stays inside: it is reachable only through
//! [`NavEnv::true_state`] and the explicitly named oracle [`NavEnv::oracle_pointgoal_with_gps_compass`],
//! for rewards, metrics, experts and labelled baselines.

use crate::agent::{Action, AgentState};
use crate::collision::{AgentBody, CollisionWorld};
use crate::nav::{GeodesicField, NavGrid, NavGridParams};
use crate::noise::actuation::ActuationNoise;
use crate::render::{raster::with_scratch, CameraSpec, RenderOptions, Renderer};
use crate::rng::Rng;
use crate::scene::Scene;
use crate::task::episode::Episode;
use crate::task::measures::{
    polar_pointgoal, EpisodeMeasures, Metrics, MAX_EPISODE_STEPS, SUCCESS_DISTANCE_M,
};
use glam::Vec3;
use rayon::prelude::*;
use std::sync::Arc;

/// Everything built once per scene and shared by every episode in it.
pub struct SceneAssets {
    pub scene: Scene,
    pub renderer: Renderer,
    pub world: CollisionWorld,
    pub grid: NavGrid,
}

impl SceneAssets {
    pub fn new(
        scene: Scene,
        body: AgentBody,
        render: RenderOptions,
    ) -> Result<Self, crate::SimError> {
        let renderer = Renderer::new(&scene, render)?;
        let world = CollisionWorld::new(&scene, body)?;
        let grid =
            NavGrid::build(&world, scene.aabb(), &NavGridParams::default()).map_err(|e| {
                crate::SimError::InvalidScene {
                    scene: scene.name.clone(),
                    msg: e.to_string(),
                }
            })?;
        Ok(Self {
            scene,
            renderer,
            world,
            grid,
        })
    }
}

/// How the agent moves and what it sees.
#[derive(Clone, Debug)]
pub struct EnvConfig {
    pub camera: CameraSpec,
    pub actuation: ActuationNoise,
    pub forward_step_m: f32,
    pub turn_step_rad: f32,
    pub max_steps: usize,
    /// Success (and its reward) needs a stop closer than this: 0.36 m, the standard; only a
    /// training run sets another (`EpisodeMeasures::with_success_distance`).
    pub success_distance_m: f32,
    /// Reward taken per metre walked: 0, habitat's reward; only a training run sets another
    /// (`EpisodeMeasures::with_path_penalty`).
    pub path_penalty_per_m: f32,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            camera: CameraSpec::new(341, 192),
            actuation: ActuationNoise::default(),
            forward_step_m: 0.25,
            turn_step_rad: 10f32.to_radians(),
            max_steps: MAX_EPISODE_STEPS,
            success_distance_m: SUCCESS_DISTANCE_M,
            path_penalty_per_m: 0.0,
        }
    }
}

/// The non-image part of an observation (images live in the caller's buffers).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Proprio {
    /// Whether the previous step was cut short by an obstacle.
    pub collided: bool,
    /// The previous action, `None` at the first step of an episode.
    pub prev_action: Option<Action>,
    /// Static pointgoal: (rho m, phi rad) of the goal relative to the START pose; phi > 0 is left.
    pub pointgoal: [f32; 2],
}

/// What one step returned.
///
/// An episode ends in one of two ways that a learner must treat differently: `terminated` (the
/// agent called Stop: a true end, no value after it) or `truncated` (the step limit cut the
/// episode: the state still has a value, which PPO bootstraps from the critic).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// The agent called Stop on this step.
    pub terminated: bool,
    /// The step limit ended the episode on this step without a Stop.
    pub truncated: bool,
    /// Final metrics when the episode ended.
    pub metrics: Option<Metrics>,
}

impl StepOutcome {
    /// Whether the episode ended on this step, either way.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One PointNav episode in one scene.
pub struct NavEnv {
    assets: Arc<SceneAssets>,
    config: EnvConfig,
    state: AgentState,
    /// The true pose the episode started from.
    start: AgentState,
    goal: Vec3,
    field: GeodesicField,
    measures: EpisodeMeasures,
    proprio: Proprio,
    steps: usize,
    done: bool,
    rng: Rng,
}

impl NavEnv {
    /// Starts `episode`; `seed` drives the actuation noise of this episode.
    pub fn new(
        assets: Arc<SceneAssets>,
        config: EnvConfig,
        episode: &Episode,
        seed: u64,
    ) -> Result<Self, crate::SimError> {
        let start = Vec3::from_array(episode.start_position);
        let goal = Vec3::from_array(
            episode
                .goals
                .first()
                .ok_or_else(|| {
                    crate::SimError::Invalid(format!("episode {} has no goal", episode.episode_id))
                })?
                .position,
        );
        let state = AgentState::new(
            start,
            AgentState::yaw_from_quat_xyzw(episode.start_rotation),
        );
        let field = GeodesicField::compute(&assets.grid, goal);
        let d0 = field.distance(start);
        if !d0.is_finite() {
            return Err(crate::SimError::Invalid(format!(
                "episode {} in '{}': the goal {goal} cannot be reached from the start {start}",
                episode.episode_id, episode.scene_id
            )));
        }
        let proprio = Proprio {
            collided: false,
            prev_action: None,
            pointgoal: polar_pointgoal(&state, goal),
        };
        Ok(Self {
            measures: EpisodeMeasures::new(d0, start)
                .with_success_distance(config.success_distance_m)
                .with_path_penalty(config.path_penalty_per_m),
            assets,
            config,
            state,
            start: state,
            goal,
            field,
            proprio,
            steps: 0,
            done: false,
            rng: Rng::new(seed),
        })
    }

    pub fn proprio(&self) -> Proprio {
        self.proprio
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    pub fn assets(&self) -> &Arc<SceneAssets> {
        &self.assets
    }

    /// The true pose. For the simulator's own users only (metrics, experts, evaluation reports,
    /// labelled baselines): never an input of the VO, the AIM or the policy.
    pub fn true_state(&self) -> AgentState {
        self.state
    }

    /// The true pose the episode started from; the same restriction as [`true_state`](Self::true_state).
    pub fn start_state(&self) -> AgentState {
        self.start
    }

    /// ORACLE sensor `pointgoal_with_gps_compass`: the goal relative to the CURRENT true pose.
    /// Only the labelled GPS+compass baseline may use it.
    pub fn oracle_pointgoal_with_gps_compass(&self) -> [f32; 2] {
        polar_pointgoal(&self.state, self.goal)
    }

    /// Geodesic distance from the true position to the goal (metres).
    pub fn distance_to_goal(&self) -> f32 {
        self.field.distance(self.state.position)
    }

    pub fn geodesic_field(&self) -> &GeodesicField {
        &self.field
    }

    /// Applies one action: noisy actuation, the swept move without sliding, the measures.
    pub fn step(&mut self, action: Action) -> StepOutcome {
        assert!(!self.done, "step() on a finished episode");
        self.steps += 1;
        let collided = if action == Action::Stop {
            false
        } else {
            move_agent(
                &self.assets.world,
                &self.config,
                &mut self.state,
                action,
                &mut self.rng,
            )
        };
        let dist = self.distance_to_goal();
        let reward = self
            .measures
            .step(self.state.position, dist, action == Action::Stop);
        self.proprio.collided = collided;
        self.proprio.prev_action = Some(action);
        let terminated = action == Action::Stop;
        let truncated = !terminated && self.steps >= self.config.max_steps;
        self.done = terminated || truncated;
        StepOutcome {
            reward,
            terminated,
            truncated,
            metrics: self.done.then(|| self.measures.metrics()),
        }
    }
}

/// Moves `state` by one noisy `action` (not Stop) and returns the collision flag.
pub fn move_agent(
    world: &CollisionWorld,
    config: &EnvConfig,
    state: &mut AgentState,
    action: Action,
    rng: &mut Rng,
) -> bool {
    let motion = config.actuation.sample_motion(action, rng);
    let (target, yaw) = crate::noise::actuation::apply(state, &motion);
    let m = world.sweep(state.position, target);
    state.position = m.position;
    state.yaw_rad = crate::agent::wrap_angle(yaw);
    m.collided
}

/// N episodes stepped together; observations rendered in parallel into one contiguous buffer.
/// Besides the envs' own camera, a batch may render extra views (other sensors on the same
/// agent: another resolution or field of view from the same pose), each into its own buffers.
pub struct BatchEnv {
    pub envs: Vec<NavEnv>,
    camera: CameraSpec,
    /// `n * h * w * 3` bytes: frame after frame, each row-major RGB.
    pub rgb: Vec<u8>,
    /// `n * h * w` metres.
    pub depth_m: Vec<f32>,
    /// The extra views, rendered after the main one at every step.
    pub views: Vec<View>,
}

/// One extra view of a [`BatchEnv`]: its camera and the frames of every env.
pub struct View {
    pub camera: CameraSpec,
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
}

impl View {
    fn new(camera: CameraSpec, envs: usize) -> Self {
        let n = envs * camera.width * camera.height;
        Self {
            camera,
            rgb: vec![0; n * 3],
            depth_m: vec![0.0; n],
        }
    }

    fn render(&mut self, envs: &[NavEnv]) {
        render_all(&self.camera, envs, &mut self.rgb, &mut self.depth_m);
    }

    fn render_one(&mut self, i: usize, e: &NavEnv) {
        render_slot(&self.camera, i, e, &mut self.rgb, &mut self.depth_m);
    }
}

/// Renders env `i` of a batch into its place of `rgb` / `depth_m`.
fn render_slot(cam: &CameraSpec, i: usize, e: &NavEnv, rgb: &mut [u8], depth_m: &mut [f32]) {
    let px = cam.width * cam.height;
    let (rgb, depth) = (
        &mut rgb[i * px * 3..(i + 1) * px * 3],
        &mut depth_m[i * px..(i + 1) * px],
    );
    with_scratch(|s| {
        e.assets
            .renderer
            .render_into(cam, &cam.pose_of(&e.state), s, rgb, depth)
    });
}

/// Renders every env of a batch, in parallel.
fn render_all(cam: &CameraSpec, envs: &[NavEnv], rgb: &mut [u8], depth_m: &mut [f32]) {
    let px = cam.width * cam.height;
    rgb.par_chunks_mut(px * 3)
        .zip(depth_m.par_chunks_mut(px))
        .zip(envs.par_iter())
        .for_each(|((rgb, depth), e)| {
            with_scratch(|s| {
                e.assets
                    .renderer
                    .render_into(cam, &cam.pose_of(&e.state), s, rgb, depth)
            })
        });
}

impl BatchEnv {
    /// All envs must share one camera spec.
    pub fn new(envs: Vec<NavEnv>) -> Self {
        let camera = envs
            .first()
            .map(|e| e.config.camera.clone())
            .unwrap_or_else(|| CameraSpec::new(1, 1));
        let n = envs.len() * camera.width * camera.height;
        let mut b = Self {
            envs,
            camera,
            rgb: vec![0; n * 3],
            depth_m: vec![0.0; n],
            views: vec![],
        };
        b.render();
        b
    }

    /// The same batch with extra views from `cameras` (rendered at once and after every step).
    pub fn with_views(mut self, cameras: Vec<CameraSpec>) -> Self {
        self.views = cameras
            .into_iter()
            .map(|c| View::new(c, self.envs.len()))
            .collect();
        for v in &mut self.views {
            v.render(&self.envs);
        }
        self
    }

    /// Steps every env with its action (finished envs are left alone and keep their last frame),
    /// then renders the new observations.
    pub fn step(&mut self, actions: &[Action]) -> Vec<Option<StepOutcome>> {
        assert_eq!(actions.len(), self.envs.len(), "one action per env");
        let out = self
            .envs
            .par_iter_mut()
            .zip(actions.par_iter())
            .map(|(e, &a)| (!e.done).then(|| e.step(a)))
            .collect();
        self.render();
        out
    }

    /// Replaces env `i` (e.g. with the next episode) and renders its first observation.
    pub fn replace(&mut self, i: usize, env: NavEnv) {
        assert_eq!(
            env.config.camera, self.camera,
            "one camera spec for the whole batch"
        );
        self.envs[i] = env;
        let e = &self.envs[i];
        render_slot(&self.camera, i, e, &mut self.rgb, &mut self.depth_m);
        for v in &mut self.views {
            v.render_one(i, e);
        }
    }

    fn render(&mut self) {
        render_all(&self.camera, &self.envs, &mut self.rgb, &mut self.depth_m);
        for v in &mut self.views {
            v.render(&self.envs);
        }
    }
}

#[cfg(test)]
#[path = "env_tests.rs"]
mod tests;
