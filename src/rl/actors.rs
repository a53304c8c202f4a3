//! The acting side of a `train-policy` run: the batch of environments stepped with the policy
//! (and, DAgger's beta, the geodesic expert), one rollout at a time into the rollout storage,
//! and the window of finished episodes the log reports.

use super::envs::{extra_rows, observe, step_values, vo_yaw, Envs};
use super::run_folder::Finished;
use super::storage::RolloutStorage;
use crate::eval::drift::goal_point;
use crate::policy::config::GoalSensor;
use crate::policy::obs::{choose, ExtraTensors, StepTensors};
use crate::policy::{PolicyNet, RecurrentState};
use anyhow::Result;
use candle_core::{Device, Tensor};
use sim::agent::Action;
use sim::env::StepOutcome;
use sim::nav::ShortestPathFollower;
use sim::rng::Rng;
use std::collections::VecDeque;

/// Episodes the logged means run over (habitat-baselines' window of 50 per worker, about).
pub(super) const WINDOW: usize = 100;

/// The acting side of a run: the environments, the policy's recurrent state carried from step
/// to step, the expert that labels every step, and the window of finished episodes.
pub(super) struct Actors<'a> {
    pub(super) envs: Envs<'a>,
    pub(super) expert: ShortestPathFollower,
    pub(super) sensor: GoalSensor,
    pub(super) rec: RecurrentState,
    /// Whether each environment's last step ended its episode (its state resets at the next).
    pub(super) done_before: Vec<bool>,
    pub(super) finished: VecDeque<Finished>,
    /// The policy's depth image, (height, width).
    pub(super) hw: (usize, usize),
    pub(super) dev: Device,
}

impl Actors<'_> {
    /// One rollout into `storage` (begun by the caller): each step the policy acts (or, with
    /// probability `share`, the expert: DAgger's beta) and every step stores the expert's
    /// label, the action's log-probability, the critic's value, the reward and how the step
    /// ended (a truncation keeps the critic's value of its cut-off observation). Stops early
    /// where `cut(len)` says so. Returns the episodes finished.
    pub(super) fn collect(
        &mut self,
        net: &PolicyNet,
        storage: &mut RolloutStorage,
        share: f64,
        rng: &mut Rng,
        mut cut: impl FnMut(usize) -> Result<bool>,
    ) -> Result<u64> {
        let n = self.done_before.len();
        let px = self.hw.0 * self.hw.1;
        let all: Vec<usize> = (0..n).collect();
        let mut episodes = 0;
        for t in 0..storage.steps {
            let row = t * n;
            {
                let (d, g, p) = (
                    &mut storage.depth[row * px..(row + n) * px],
                    &mut storage.goal[row * 3..(row + n) * 3],
                    &mut storage.prev_action[row..row + n],
                );
                observe(&self.envs, self.sensor, &all, d, g, p);
            }
            let resets: Vec<f32> = self.done_before.iter().map(|&b| b as u8 as f32).collect();
            let x = StepTensors::new(
                storage.depth[row * px..(row + n) * px].to_vec(),
                storage.goal[row * 3..(row + n) * 3].to_vec(),
                storage.prev_action[row..row + n].to_vec(),
                resets,
                self.hw,
                &self.dev,
            )?;
            let rows = extra_rows(net, &self.envs, &all);
            if let Some(c) = &rows.collided {
                storage.collided[row..row + n].copy_from_slice(c);
            }
            if let (Some(p), Some(a)) = (&rows.place, &net.aim) {
                let cells = a.place.len();
                storage.start_place[row * cells..(row + n) * cells].copy_from_slice(p);
                for i in 0..n {
                    // L_vc's targets: the VO-integrated pose, never the true one.
                    let (pc, hc) =
                        a.targets(goal_point(self.envs.vo_goal[i]), vo_yaw(&self.envs, i));
                    storage.place_target[row + i] = pc;
                    storage.head_target[row + i] = hc;
                }
            }
            let extra = ExtraTensors::new(&rows, n, &self.dev)?;
            let mut input = x.input();
            extra.fill(&mut input);
            let o = net.forward(&input, &self.rec)?;
            self.rec = o.state.detach();
            let logits = o.logits.reshape((n, ()))?.to_vec2::<f32>()?;
            let values = o.values.flatten_all()?.to_vec1::<f32>()?;
            let mut actions = Vec::with_capacity(n);
            for i in 0..n {
                let e = &self.envs.batch.envs[i];
                let label =
                    self.expert
                        .next_action(e.geodesic_field(), &e.assets().world, &e.true_state());
                let (mine, _) = choose(&logits[i], false, rng.uniform());
                let act = if rng.bernoulli(share) {
                    label.id() as u32
                } else {
                    mine
                };
                storage.actions[row + i] = act;
                storage.log_probs[row + i] = log_prob(&logits[i], act);
                storage.values[row + i] = values[i];
                storage.expert[row + i] = label.id() as u32;
                actions.push(Action::from_id(act as u8).expect("an action id"));
            }
            let outs = self.envs.step(&actions)?;
            let mut truncated = vec![];
            for (i, o) in outs.iter().enumerate() {
                let o: &StepOutcome = o.as_ref().expect("every slot runs an episode");
                storage.rewards[t][i] = o.reward;
                storage.terminated[t][i] = o.terminated;
                storage.truncated[t][i] = o.truncated;
                self.envs.reward_sum[i] += o.reward;
                if o.truncated {
                    truncated.push(i);
                }
                self.done_before[i] = o.done();
            }
            if !truncated.is_empty() {
                // The value of the cut-off observation, before the environment restarts.
                let v = step_values(
                    net,
                    &self.envs,
                    self.sensor,
                    &truncated,
                    &self.rec,
                    &self.dev,
                )?;
                for (k, &i) in truncated.iter().enumerate() {
                    storage.truncated_values[t][i] = v[k];
                }
            }
            for (i, o) in outs.iter().enumerate() {
                let o = o.as_ref().expect("every slot runs an episode");
                if let Some(m) = o.metrics {
                    self.finished.push_back(Finished {
                        reward: self.envs.reward_sum[i],
                        success: m.success,
                        spl: m.spl,
                        soft_spl: m.soft_spl,
                        distance: m.distance_to_goal_m,
                    });
                    if self.finished.len() > WINDOW {
                        self.finished.pop_front();
                    }
                    episodes += 1;
                    self.envs.restart(i)?;
                }
            }
            storage.len += 1;
            if cut(storage.len)? {
                break;
            }
        }
        Ok(episodes)
    }

    /// The bootstrap: the critic's value of the observation after the rollout (the state of
    /// environments that just restarted is reset inside the forward).
    pub(super) fn bootstrap(&self, net: &PolicyNet) -> Result<Vec<f32>> {
        let n = self.done_before.len();
        let all: Vec<usize> = (0..n).collect();
        let keep: Vec<f32> = self
            .done_before
            .iter()
            .map(|&b| 1.0 - b as u8 as f32)
            .collect();
        let keep = Tensor::from_vec(keep, (n, 1), &self.dev)?;
        let masked = self.rec.map(|t| t.broadcast_mul(&keep))?;
        step_values(net, &self.envs, self.sensor, &all, &masked, &self.dev)
    }
}

/// The log-probability of action `a` under `logits`.
fn log_prob(logits: &[f32], a: u32) -> f32 {
    let m = logits.iter().cloned().fold(f32::MIN, f32::max);
    let z: f32 = logits.iter().map(|&l| (l - m).exp()).sum();
    logits[a as usize] - m - z.ln()
}
