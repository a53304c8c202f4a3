//! What an evaluated agent is: something that maps each environment's observation to an action.
//! Only agents that say they are labelled baselines (`privileged`) are handed the simulator's
//! environments, and with them the true pose; every other agent sees images, its previous
//! action, the collision flag and the static start-relative goal, nothing more.

use sim::agent::Action;
use sim::env::{NavEnv, Proprio};
use sim::nav::ShortestPathFollower;
use sim::render::CameraSpec;

/// One environment's observation at one step (images row-major, RGB interleaved).
pub struct Observation<'a> {
    pub rgb: &'a [u8],
    pub depth_m: &'a [f32],
    /// The frames of the agent's [`extra_cameras`](Agent::extra_cameras), in their order.
    pub views: Vec<Frame<'a>>,
    pub proprio: Proprio,
}

/// One camera's frame.
#[derive(Clone, Copy)]
pub struct Frame<'a> {
    pub rgb: &'a [u8],
    pub depth_m: &'a [f32],
}

/// An agent run by [`evaluate`](super::run::evaluate) over a batch of environments ("slots").
pub trait Agent {
    /// The name reports use (`expert`, `oracle`, `gps-free`).
    fn name(&self) -> String;
    /// The camera it needs (resolution and field of view).
    fn camera(&self) -> CameraSpec;
    /// Whether it reads the main camera's RGB (else sensor noise and denoising are applied to
    /// its depth only: the RGB it never reads is left as rendered).
    fn reads_rgb(&self) -> bool {
        true
    }
    /// Further cameras on the same body (another resolution or field of view, e.g. the VO's),
    /// rendered from the same pose at every step; their frames are read whole (RGB and depth)
    /// and get the same sensor noise.
    fn extra_cameras(&self) -> Vec<CameraSpec> {
        vec![]
    }
    /// True only for labelled baselines that read the true pose (the expert, the GPS+compass
    /// oracle): `act` then gets the environments.
    fn privileged(&self) -> bool;
    /// Episode `index` (of the evaluated list) starts in `slot`; `seed` is that episode's own
    /// (for sampled actions).
    fn reset(&mut self, slot: usize, index: usize, seed: u64);
    /// One action per slot. `active[i]` is false for slots whose episode is over (their action
    /// is ignored). `envs` is `Some` exactly when [`privileged`](Agent::privileged) is true.
    fn act(
        &mut self,
        obs: &[Observation],
        active: &[bool],
        envs: Option<&[NavEnv]>,
    ) -> anyhow::Result<Vec<Action>>;
}

/// BASELINE with the true pose: habitat's shortest-path follower on the geodesic field, under
/// the same actuation noise as any agent. The ceiling a policy is measured against.
#[derive(Default)]
pub struct ExpertAgent {
    follower: ShortestPathFollower,
}

impl Agent for ExpertAgent {
    fn name(&self) -> String {
        "expert".into()
    }

    /// The expert does not look; a small camera keeps the rendering cheap.
    fn camera(&self) -> CameraSpec {
        CameraSpec::new(64, 36)
    }

    fn reads_rgb(&self) -> bool {
        false
    }

    fn privileged(&self) -> bool {
        true
    }

    fn reset(&mut self, _slot: usize, _index: usize, _seed: u64) {}

    fn act(
        &mut self,
        obs: &[Observation],
        active: &[bool],
        envs: Option<&[NavEnv]>,
    ) -> anyhow::Result<Vec<Action>> {
        let envs = envs.ok_or_else(|| anyhow::anyhow!("the expert needs the true pose"))?;
        Ok(envs
            .iter()
            .zip(active)
            .take(obs.len())
            .map(|(e, &on)| {
                if !on {
                    return Action::Stop;
                }
                self.follower
                    .next_action(e.geodesic_field(), &e.assets().world, &e.true_state())
            })
            .collect())
    }
}
