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
use crate::policy::net::AimInputs;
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
    let t_len = rollout.steps;
    anyhow::ensure!(rollout.len == t_len, "the rollout is not full");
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
            let aim_in = match net.aim {
                Some(_) => Some((
                    rollout.gather_u32(&rollout.collided, envs, dev)?,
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
                    aim: aim_in.as_ref().map(|(c, p, _, _)| AimInputs {
                        collided: c,
                        start_place: p,
                    }),
                },
                &state,
                cfg.freeze_visual,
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
            if let (Some(aim), Some(o), Some((_, _, pt, ht))) = (&net.aim, &out.aim, &aim_in) {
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
mod tests {
    use super::*;
    use crate::nn::init::SeededVarMap;
    use crate::policy::{PolicyConfig, RecurrentState};
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};

    /// Adam over every parameter of `vm`.
    fn adam(vm: &VarMap) -> Optimizer {
        Optimizer::new(
            crate::vo::optim::OptimizerKind::Adam,
            crate::nn::io::named_vars(vm),
        )
        .unwrap()
    }

    fn tiny_net() -> (VarMap, PolicyNet) {
        let cfg = PolicyConfig {
            depth_width: 16,
            depth_height: 12,
            encoder_width: 8,
            encoder_groups: 4,
            compressed_features: 32,
            visual_features: 16,
            goal_features: 8,
            action_features: 8,
            aim_features: 0,
            hidden: 16,
            layers: 1,
            aim: None,
        };
        let vm = VarMap::new();
        let vb = VarBuilder::from_backend(
            Box::new(SeededVarMap::new(vm.clone(), 2)),
            DType::F32,
            Device::Cpu,
        );
        let net = PolicyNet::new(vb, &cfg).unwrap();
        (vm, net)
    }

    /// A rollout whose expert turns left when the goal lies left (sin phi > 0) and right
    /// otherwise, with an episode ending inside it.
    fn rollout(net: &PolicyNet) -> (RolloutStorage, Targets) {
        let (t, n) = (6, 4);
        let px = net.cfg.depth_width * net.cfg.depth_height;
        let mut st = RolloutStorage::new(t, n, px);
        st.begin(
            RecurrentState::zeros(&net.cfg, n, &Device::Cpu).unwrap(),
            vec![true; n],
        );
        let mut rng = Rng::new(9);
        for v in st.depth.iter_mut() {
            *v = rng.uniform() as f32;
        }
        for i in 0..t * n {
            let phi = rng.range(-3.0, 3.0) as f32;
            st.goal[i * 3..i * 3 + 3].copy_from_slice(&[2.0, phi.cos(), phi.sin()]);
            st.expert[i] = if phi > 0.0 { 2 } else { 3 };
            st.actions[i] = st.expert[i];
            st.log_probs[i] = -(4f32).ln();
            st.prev_action[i] = 1;
        }
        st.terminated[2][1] = true;
        st.len = t;
        let zeros = vec![vec![0.0; n]; t];
        (
            st,
            Targets {
                advantages: zeros.clone(),
                returns: zeros,
            },
        )
    }

    /// Imitation updates learn the expert: the cross-entropy falls and agreement rises; the
    /// gradient norm is reported before the clip, which keeps every step bounded.
    #[test]
    fn imitation_updates_learn_the_experts_actions() {
        let (vm, net) = tiny_net();
        let (st, tg) = rollout(&net);
        let mut opt = adam(&vm);
        let cfg = UpdateConfig {
            epochs: 1,
            minibatches: 2,
            max_grad_norm: 0.5,
            ppo_weight: 0.0,
            imitation_weight: 1.0,
            ..UpdateConfig::default()
        };
        let mut rng = Rng::new(1);
        let first = update(&net, &mut opt, 3e-3, &cfg, &st, &tg, &mut rng, &Device::Cpu).unwrap();
        let mut last = first.clone();
        for _ in 0..60 {
            last = update(&net, &mut opt, 3e-3, &cfg, &st, &tg, &mut rng, &Device::Cpu).unwrap();
        }
        assert!(
            last.imitation_loss < 0.5 * first.imitation_loss,
            "cross-entropy {} -> {}",
            first.imitation_loss,
            last.imitation_loss
        );
        assert!(
            last.expert_agreement > 0.9,
            "agreement {}",
            last.expert_agreement
        );
        assert_eq!(first.samples, 24);
        assert!(first.grad_norm > 0.0);
    }

    /// The clip: after `clip_grad_norm` the gradient's global norm is the limit.
    /// Environments `envs` of a rollout and its targets.
    fn subset(st: &RolloutStorage, tg: &Targets, envs: &[usize]) -> (RolloutStorage, Targets) {
        let (t, px) = (st.steps, st.pixels);
        let mut out = RolloutStorage::new(t, envs.len(), px);
        let idx = Tensor::from_vec(
            envs.iter().map(|&e| e as u32).collect::<Vec<_>>(),
            envs.len(),
            &Device::Cpu,
        )
        .unwrap();
        out.begin(
            st.start_state.as_ref().unwrap().select(&idx).unwrap(),
            envs.iter().map(|&e| st.done_before[e]).collect(),
        );
        for s in 0..t {
            for (k, &e) in envs.iter().enumerate() {
                let (a, b) = (s * st.envs + e, s * envs.len() + k);
                out.depth[b * px..(b + 1) * px].copy_from_slice(&st.depth[a * px..(a + 1) * px]);
                out.goal[b * 3..b * 3 + 3].copy_from_slice(&st.goal[a * 3..a * 3 + 3]);
                out.prev_action[b] = st.prev_action[a];
                out.actions[b] = st.actions[a];
                out.log_probs[b] = st.log_probs[a];
                out.values[b] = st.values[a];
                out.expert[b] = st.expert[a];
                out.rewards[s][k] = st.rewards[s][e];
                out.terminated[s][k] = st.terminated[s][e];
                out.truncated[s][k] = st.truncated[s][e];
            }
        }
        out.len = t;
        let pick = |g: &Vec<Vec<f32>>| -> Vec<Vec<f32>> {
            g.iter()
                .map(|row| envs.iter().map(|&e| row[e]).collect())
                .collect()
        };
        let tg = Targets {
            advantages: pick(&tg.advantages),
            returns: pick(&tg.returns),
        };
        (out, tg)
    }

    /// Workers as threads of one process: the all-reduce through shared slots and a barrier.
    struct Threads {
        rank: usize,
        slots: std::sync::Arc<(std::sync::Mutex<Vec<Vec<f32>>>, std::sync::Barrier)>,
    }

    impl Comm for Threads {
        fn rank(&self) -> usize {
            self.rank
        }
        fn size(&self) -> usize {
            2
        }
        fn all_reduce_mean(&self, buf: &mut [f32]) -> Result<()> {
            let (slots, barrier) = &*self.slots;
            slots.lock().unwrap()[self.rank] = buf.to_vec();
            barrier.wait();
            {
                let all = slots.lock().unwrap();
                for (i, b) in buf.iter_mut().enumerate() {
                    *b = (all[0][i] + all[1][i]) / 2.0;
                }
            }
            barrier.wait();
            Ok(())
        }
        fn broadcast_from_first(&self, _buf: &mut [f32]) -> Result<()> {
            unimplemented!("not used here")
        }
        fn sum_u64(&self, _x: u64) -> Result<u64> {
            unimplemented!("not used here")
        }
    }

    fn params(vm: &VarMap) -> Vec<f32> {
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names
            .iter()
            .flat_map(|k| data[*k].flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn data_parallel_updates_equal_one_update_over_the_union() {
        // PPO and imitation, gradient clip included: two workers with two environments each,
        // gradients all-reduced, against one worker with all four (one minibatch, so each
        // step's loss over the union is the mean of the two workers' losses).
        let cfg = UpdateConfig {
            epochs: 3,
            minibatches: 1,
            max_grad_norm: 0.05,
            imitation_weight: 0.5,
            ..UpdateConfig::default()
        };
        let (vm, net) = tiny_net();
        let (st, tg) = rollout(&net);
        let mut opt = adam(&vm);
        update(
            &net,
            &mut opt,
            1e-2,
            &cfg,
            &st,
            &tg,
            &mut Rng::new(5),
            &Device::Cpu,
        )
        .unwrap();
        let union = params(&vm);

        let slots = std::sync::Arc::new((
            std::sync::Mutex::new(vec![vec![]; 2]),
            std::sync::Barrier::new(2),
        ));
        let workers: Vec<Vec<f32>> = std::thread::scope(|s| {
            let handles: Vec<_> = [[0usize, 1], [2, 3]]
                .into_iter()
                .enumerate()
                .map(|(rank, envs)| {
                    let slots = slots.clone();
                    let (st, tg, cfg) = (&st, &tg, &cfg);
                    s.spawn(move || {
                        let (vm, net) = tiny_net();
                        let (part, ptg) = subset(st, tg, &envs);
                        let mut opt = adam(&vm);
                        let comm = Threads { rank, slots };
                        update_dist(
                            &net,
                            &mut opt,
                            1e-2,
                            cfg,
                            &part,
                            &ptg,
                            &mut Rng::new(5),
                            &Device::Cpu,
                            &comm,
                        )
                        .unwrap();
                        params(&vm)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(workers[0], workers[1], "the workers' weights agree exactly");
        let max_abs = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        let moved = max_abs(&union, &params(&tiny_net().0));
        assert!(moved > 1e-3, "the update moved the weights ({moved})");
        // Equal up to the summation order's rounding (Adam divides by the gradients' own
        // size, so rounding in tiny gradients shows at about 1e-4 of the step).
        let diff = max_abs(&union, &workers[0]);
        assert!(
            diff < 1e-3 * moved,
            "data-parallel differs from the union by {diff} (the update moved {moved})"
        );
    }

    #[test]
    fn a_frozen_visual_encoder_keeps_its_weights_while_the_rest_learns() {
        let (vm, net) = tiny_net();
        let (st, tg) = rollout(&net);
        let mut opt = adam(&vm);
        let snapshot = || -> std::collections::BTreeMap<String, Vec<f32>> {
            vm.data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap()))
                .collect()
        };
        let before = snapshot();
        let cfg = UpdateConfig {
            freeze_visual: true,
            imitation_weight: 1.0,
            ..UpdateConfig::default()
        };
        update(
            &net,
            &mut opt,
            1e-2,
            &cfg,
            &st,
            &tg,
            &mut Rng::new(3),
            &Device::Cpu,
        )
        .unwrap();
        let after = snapshot();
        let (mut frozen, mut moved) = (0, 0);
        for (k, v) in &before {
            let same = v == &after[k];
            if k.starts_with("visual.") {
                assert!(same, "{k} changed under freeze_visual");
                frozen += 1;
            } else if !same {
                moved += 1;
            }
        }
        assert!(frozen > 0 && moved > 0, "{frozen} frozen, {moved} moved");
    }

    #[test]
    fn the_gradient_norm_clip_scales_to_the_limit() {
        let (vm, net) = tiny_net();
        let (st, _) = rollout(&net);
        let opt = adam(&vm);
        let dev = Device::Cpu;
        let envs: Vec<usize> = (0..st.envs).collect();
        let (h, w) = (net.cfg.depth_height, net.cfg.depth_width);
        let depth = st
            .gather_f32(&st.depth, st.pixels, &envs, &dev)
            .unwrap()
            .reshape((st.steps * st.envs, 1, h, w))
            .unwrap();
        let goal = st.gather_f32(&st.goal, 3, &envs, &dev).unwrap();
        let prev = st.gather_u32(&st.prev_action, &envs, &dev).unwrap();
        let resets = Tensor::zeros((st.steps, st.envs), DType::F32, &dev).unwrap();
        let out = net
            .forward(
                &PolicyInput {
                    depth: &depth,
                    goal: &goal,
                    prev_action: &prev,
                    resets: &resets,
                    aim: None,
                },
                &st.start_state_of(&envs).unwrap(),
            )
            .unwrap();
        let loss = (out.logits.sqr().unwrap().sum_all().unwrap() * 100.0).unwrap();
        let mut g = loss.backward().unwrap();
        let before = opt.clip_grad_norm(&mut g, 0.25).unwrap();
        assert!(before > 0.25);
        let after = opt.clip_grad_norm(&mut g, 1e9).unwrap();
        assert!((after - 0.25).abs() < 1e-4, "norm after the clip {after}");
    }
}
