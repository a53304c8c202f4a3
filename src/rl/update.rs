//! The update step on one rollout (the "algorithm" part of rsl_rl / cleanrl's split): epochs x
//! recurrent minibatches, each a whole-sequence unroll of the policy from the rollout's stored
//! start state, the loss, backward, the gradient-norm clip and one Adam step.
//!
//! The loss mixes two objectives with weights from the config:
//! - PPO ([`ppo_loss`](super::ppo_loss)): clipped surrogate, clipped value loss, entropy bonus;
//! - imitation (behaviour cloning / DAgger): the cross-entropy of the policy against the expert's
//!   action recorded at every step, plus the same value loss so the critic is ready when PPO
//!   takes over.

use super::dist::{Comm, Single};
use super::minibatch::recurrent_minibatches;
use super::ppo_loss::{ppo_loss, PpoCoefficients, PpoTargets};
use super::storage::RolloutStorage;
use crate::policy::net::{AimInputs, Detach};
use crate::policy::{PolicyInput, PolicyNet};
use crate::vo::optim::Optimizer;
use anyhow::Result;
use candle_core::{Device, Tensor, D};
use candle_nn::ops::log_softmax;
use sim::rng::Rng;

/// How one rollout is learned from.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateConfig {
    pub epochs: usize,
    pub minibatches: usize,
    /// Largest global L2 norm of the gradient (habitat's DD-PPO: 0.2).
    pub max_grad_norm: f64,
    pub clip: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    /// Weight of the PPO surrogate and entropy terms (0: pure imitation).
    pub ppo_weight: f64,
    /// Weight of the cross-entropy against the expert's actions (0: pure PPO).
    pub imitation_weight: f64,
    /// The visual encoder (up to F_v) gets no gradient: stage II of the authors' code, where
    /// fine-tuning trains the recurrent part and the heads only.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub freeze_visual: bool,
    /// The value loss trains the critic head alone: the recurrent trunk's output reaches it
    /// detached. Without it, a critic warm-up (`ppo_weight = 0`) still moves the LSTM and the
    /// goal and action embeddings the actor reads, so the actor's function changes although
    /// no policy loss is applied.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub value_head_only: bool,
}

impl Default for UpdateConfig {
    /// habitat-baselines' DD-PPO (`docs/reference.md#dd-ppo`).
    fn default() -> Self {
        Self {
            epochs: 2,
            minibatches: 2,
            max_grad_norm: 0.2,
            clip: 0.2,
            value_coef: 0.5,
            entropy_coef: 0.01,
            ppo_weight: 1.0,
            imitation_weight: 0.0,
            freeze_visual: false,
            value_head_only: false,
        }
    }
}

/// Means over the update's minibatches.
#[derive(Clone, Debug, Default)]
pub struct UpdateStats {
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    pub imitation_loss: f32,
    /// Share of steps where the policy's most likely action is the expert's.
    pub expert_agreement: f32,
    /// The gradient's norm before the clip.
    pub grad_norm: f32,
    /// The AIM's place-cell and head-direction cross-entropies (NaN without an AIM).
    pub place_ce: f32,
    pub head_ce: f32,
    /// Samples passed through forward and backward (steps x envs x epochs).
    pub samples: usize,
}

/// The rollout's advantages and returns, `[t][env]`.
pub struct Targets {
    pub advantages: Vec<Vec<f32>>,
    pub returns: Vec<Vec<f32>>,
}

/// Runs the update on `rollout` and returns its statistics.
#[allow(clippy::too_many_arguments)]
pub fn update(
    net: &PolicyNet,
    opt: &mut Optimizer,
    lr: f64,
    cfg: &UpdateConfig,
    rollout: &RolloutStorage,
    targets: &Targets,
    rng: &mut Rng,
    dev: &Device,
) -> Result<UpdateStats> {
    update_dist(net, opt, lr, cfg, rollout, targets, rng, dev, &Single)
}

/// [`update`] as one worker of `comm` (DD-PPO): each minibatch's gradient is averaged over the
/// workers (an all-reduce) before the clip and the step, so every worker takes the same step.
/// The statistics are this worker's.
#[allow(clippy::too_many_arguments)]
pub fn update_dist(
    net: &PolicyNet,
    opt: &mut Optimizer,
    lr: f64,
    cfg: &UpdateConfig,
    rollout: &RolloutStorage,
    targets: &Targets,
    rng: &mut Rng,
    dev: &Device,
    comm: &dyn Comm,
) -> Result<UpdateStats> {
    // A straggler's rollout may have been cut short (`rl::dist::preempt`): learn from what it
    // recorded.
    let t_len = rollout.len;
    anyhow::ensure!(t_len > 0, "the rollout is empty");
    anyhow::ensure!(
        targets.advantages.len() == t_len && targets.returns.len() == t_len,
        "targets for {} steps, the rollout has {t_len}",
        targets.advantages.len()
    );
    let dones = rollout.dones();
    let (h, w) = (net.cfg.depth_height, net.cfg.depth_width);
    let k = PpoCoefficients {
        clip: cfg.clip,
        value: cfg.value_coef,
        entropy: cfg.entropy_coef,
    };
    let mut stats = UpdateStats::default();
    let mut count = 0usize;
    for _ in 0..cfg.epochs {
        for mb in recurrent_minibatches(&dones, &rollout.done_before, cfg.minibatches, rng) {
            let envs = &mb.envs;
            let m = envs.len();
            let depth = rollout
                .gather_f32(&rollout.depth, rollout.pixels, envs, dev)?
                .reshape((t_len * m, 1, h, w))?;
            let goal = rollout.gather_f32(&rollout.goal, 3, envs, dev)?;
            let prev = rollout.gather_u32(&rollout.prev_action, envs, dev)?;
            let resets: Vec<f32> = mb
                .resets
                .iter()
                .flat_map(|r| r.iter().map(|&b| b as u8 as f32))
                .collect();
            let resets = Tensor::from_vec(resets, (t_len, m), dev)?;
            let state = rollout.start_state_of(envs)?;
            let collided = match net.reads_collisions() {
                true => Some(rollout.gather_u32(&rollout.collided, envs, dev)?),
                false => None,
            };
            let aim_in = match net.aim {
                Some(_) => Some((
                    rollout.gather_f32(&rollout.start_place, rollout.place_cells, envs, dev)?,
                    rollout.gather_u32(&rollout.place_target, envs, dev)?,
                    rollout.gather_u32(&rollout.head_target, envs, dev)?,
                )),
                None => None,
            };
            let out = net.forward_with(
                &PolicyInput {
                    depth: &depth,
                    goal: &goal,
                    prev_action: &prev,
                    resets: &resets,
                    collided: collided.as_ref(),
                    aim: aim_in
                        .as_ref()
                        .map(|(p, _, _)| AimInputs { start_place: p }),
                },
                &state,
                Detach {
                    visual: cfg.freeze_visual,
                    critic_input: cfg.value_head_only,
                },
            )?;
            let logits = out.logits.reshape((t_len * m, ()))?;
            let values = out.values.reshape(t_len * m)?;
            let actions = rollout.gather_u32(&rollout.actions, envs, dev)?;
            let old_lp = rollout
                .gather_f32(&rollout.log_probs, 1, envs, dev)?
                .flatten_all()?;
            let old_v = rollout
                .gather_f32(&rollout.values, 1, envs, dev)?
                .flatten_all()?;
            let adv = rollout.gather_grid(&targets.advantages, envs, dev)?;
            let ret = rollout.gather_grid(&targets.returns, envs, dev)?;
            let (_, policy, value, entropy) = ppo_loss(
                &logits,
                &values,
                &PpoTargets {
                    actions: &actions,
                    old_log_probs: &old_lp,
                    advantages: &adv,
                    returns: &ret,
                    old_values: &old_v,
                },
                &k,
            )?;
            let expert = rollout.gather_u32(&rollout.expert, envs, dev)?;
            let logp = log_softmax(&logits, D::Minus1)?;
            let ce = logp
                .gather(&expert.unsqueeze(1)?, 1)?
                .squeeze(1)?
                .mean_all()?
                .neg()?;
            let mut loss = (&value * cfg.value_coef)?;
            if cfg.ppo_weight != 0.0 {
                let ppo = (&policy - (&entropy * cfg.entropy_coef)?)?;
                loss = (loss + (ppo * cfg.ppo_weight)?)?;
            }
            if cfg.imitation_weight != 0.0 {
                loss = (loss + (&ce * cfg.imitation_weight)?)?;
            }
            // L_vc: the AIM against the cells of the VO-integrated pose.
            if let (Some(aim), Some(o), Some((_, pt, ht))) = (&net.aim, &out.aim, &aim_in) {
                let (vc, place, head) = aim.loss(o, pt, ht)?;
                loss = (loss + vc)?;
                stats.place_ce += place.to_scalar::<f32>()?;
                stats.head_ce += head.to_scalar::<f32>()?;
            }
            let mut grads = loss.backward()?;
            if comm.size() > 1 {
                opt.reduce_grads(&mut grads, |g| comm.all_reduce_mean(g))?;
            }
            let norm = opt.clip_grad_norm(&mut grads, cfg.max_grad_norm)?;
            opt.step(&grads, lr)?;
            let agree = logits
                .argmax(D::Minus1)?
                .eq(&expert)?
                .to_dtype(candle_core::DType::F32)?
                .mean_all()?;
            stats.policy_loss += policy.to_scalar::<f32>()?;
            stats.value_loss += value.to_scalar::<f32>()?;
            stats.entropy += entropy.to_scalar::<f32>()?;
            stats.imitation_loss += ce.to_scalar::<f32>()?;
            stats.expert_agreement += agree.to_scalar::<f32>()?;
            stats.grad_norm += norm as f32;
            stats.samples += t_len * m;
            count += 1;
        }
    }
    let c = count.max(1) as f32;
    stats.policy_loss /= c;
    stats.value_loss /= c;
    stats.entropy /= c;
    stats.imitation_loss /= c;
    stats.expert_agreement /= c;
    stats.grad_norm /= c;
    if net.aim.is_some() {
        stats.place_ce /= c;
        stats.head_ce /= c;
    } else {
        (stats.place_ce, stats.head_ce) = (f32::NAN, f32::NAN);
    }
    Ok(stats)
}

#[cfg(test)]
mod tests;
