//! Rollout storage: what T steps of N environments recorded, time-major (`t * N + env`), plus the
//! policy's recurrent state at the rollout's start, so an update can unroll the LSTM over whole
//! sequences from exactly where the rollout began (rsl_rl's `RolloutStorage`, habitat-baselines'
//! `RolloutStorage`). The update reads minibatches of environments out of it.

use crate::policy::RecurrentState;
use candle_core::{Device, Result, Tensor};

/// One rollout. Images are the policy's own depth input (already normalised), `pixels` floats
/// each. A rollout may end before `steps` (DD-PPO's pre-emption of a straggler, `rl::dist`):
/// the update then reads its first `len` steps.
pub struct RolloutStorage {
    /// The steps it has room for.
    pub steps: usize,
    pub envs: usize,
    pub pixels: usize,
    /// (T * N * pixels) depth inputs.
    pub depth: Vec<f32>,
    /// (T * N * 3) goal inputs [rho, cos phi, sin phi].
    pub goal: Vec<f32>,
    /// (T * N) previous-action ids (`policy::net::NO_ACTION` at an episode's start).
    pub prev_action: Vec<u32>,
    /// (T * N) the action taken, its log-probability under the acting policy, the critic's value.
    pub actions: Vec<u32>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    /// (T * N) the expert's action at the step (imitation label; DAgger).
    pub expert: Vec<u32>,
    /// (T * N) 1 where the previous step collided (read by an AIM or `collision_input`).
    pub collided: Vec<u32>,
    /// Place cells of the AIM (0: none, and the three fields below stay empty).
    pub place_cells: usize,
    /// (T * N * place_cells) the place code of each row's episode start (the AIM's h0).
    pub start_place: Vec<f32>,
    /// (T * N) the AIM's target cells from the VO-integrated pose (L_vc).
    pub place_target: Vec<u32>,
    pub head_target: Vec<u32>,
    /// `[t][env]`: reward, episode ended by Stop, by the time limit (with the critic's value of
    /// the cut-off observation, which GAE bootstraps from).
    pub rewards: Vec<Vec<f32>>,
    pub terminated: Vec<Vec<bool>>,
    pub truncated: Vec<Vec<bool>>,
    pub truncated_values: Vec<Vec<f32>>,
    /// Whether an episode started at step 0 of each environment (its state is reset there).
    pub done_before: Vec<bool>,
    /// The recurrent state every environment entered the rollout with.
    pub start_state: Option<RecurrentState>,
    /// Steps recorded so far.
    pub len: usize,
}

impl RolloutStorage {
    pub fn new(steps: usize, envs: usize, pixels: usize) -> Self {
        let n = steps * envs;
        Self {
            steps,
            envs,
            pixels,
            depth: vec![0.0; n * pixels],
            goal: vec![0.0; n * 3],
            prev_action: vec![0; n],
            actions: vec![0; n],
            log_probs: vec![0.0; n],
            values: vec![0.0; n],
            expert: vec![0; n],
            collided: vec![0; n],
            place_cells: 0,
            start_place: vec![],
            place_target: vec![],
            head_target: vec![],
            rewards: vec![vec![0.0; envs]; steps],
            terminated: vec![vec![false; envs]; steps],
            truncated: vec![vec![false; envs]; steps],
            truncated_values: vec![vec![0.0; envs]; steps],
            done_before: vec![true; envs],
            start_state: None,
            len: 0,
        }
    }

    /// The same storage with room for an AIM of `place_cells` place cells.
    pub fn with_aim(mut self, place_cells: usize) -> Self {
        let n = self.steps * self.envs;
        self.place_cells = place_cells;
        self.start_place = vec![0.0; n * place_cells];
        self.place_target = vec![0; n];
        self.head_target = vec![0; n];
        self
    }

    /// Starts a new rollout from `state`; `done_before[env]` says an episode starts at step 0.
    pub fn begin(&mut self, state: RecurrentState, done_before: Vec<bool>) {
        assert_eq!(done_before.len(), self.envs);
        self.start_state = Some(state);
        self.done_before = done_before;
        self.len = 0;
        for t in 0..self.steps {
            self.terminated[t].fill(false);
            self.truncated[t].fill(false);
            self.truncated_values[t].fill(0.0);
            self.rewards[t].fill(0.0);
        }
    }

    /// Whether episode ends of step t (a Stop or a time-limit cut), `[t][env]`, for the `len`
    /// steps recorded.
    pub fn dones(&self) -> Vec<Vec<bool>> {
        self.terminated[..self.len]
            .iter()
            .zip(&self.truncated[..self.len])
            .map(|(a, b)| a.iter().zip(b).map(|(x, y)| *x || *y).collect())
            .collect()
    }

    /// Rows `t * N + env` of the environments `envs` over the `len` steps recorded, in
    /// `t * envs.len() + k` order.
    fn rows(&self, envs: &[usize]) -> Vec<usize> {
        (0..self.len)
            .flat_map(|t| envs.iter().map(move |&e| t * self.envs + e))
            .collect()
    }

    /// Gathers per-row values of `envs` into a (T * n, ...) tensor.
    pub fn gather_f32(
        &self,
        data: &[f32],
        width: usize,
        envs: &[usize],
        dev: &Device,
    ) -> Result<Tensor> {
        let rows = self.rows(envs);
        let mut out = Vec::with_capacity(rows.len() * width);
        for r in &rows {
            out.extend_from_slice(&data[r * width..(r + 1) * width]);
        }
        Tensor::from_vec(out, (rows.len(), width), dev)
    }

    pub fn gather_u32(&self, data: &[u32], envs: &[usize], dev: &Device) -> Result<Tensor> {
        let rows = self.rows(envs);
        let out: Vec<u32> = rows.iter().map(|&r| data[r]).collect();
        Tensor::from_vec(out, rows.len(), dev)
    }

    /// `[t][env]` values of `envs` flattened in the same order as [`gather_f32`](Self::gather_f32).
    pub fn gather_grid(&self, grid: &[Vec<f32>], envs: &[usize], dev: &Device) -> Result<Tensor> {
        let out: Vec<f32> = grid
            .iter()
            .flat_map(|row| envs.iter().map(move |&e| row[e]))
            .collect();
        Tensor::from_vec(out, grid.len() * envs.len(), dev)
    }

    /// The start state of the environments `envs` only.
    pub fn start_state_of(&self, envs: &[usize]) -> Result<RecurrentState> {
        let s = self
            .start_state
            .as_ref()
            .expect("begin() sets the start state");
        let idx = Tensor::from_vec(
            envs.iter().map(|&e| e as u32).collect::<Vec<_>>(),
            envs.len(),
            s.h[0].device(),
        )?;
        Ok(RecurrentState {
            h: s.h
                .iter()
                .map(|h| h.index_select(&idx, 0))
                .collect::<Result<_>>()?,
            c: s.c
                .iter()
                .map(|c| c.index_select(&idx, 0))
                .collect::<Result<_>>()?,
            aim: s.aim.as_ref().map(|a| a.select(&idx)).transpose()?,
        })
    }
}
