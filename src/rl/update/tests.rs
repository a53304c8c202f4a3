//! `rl::update`'s tests: imitation learns the expert, the clip, a frozen encoder, and the
//! workers' all-reduced update against one update over their union.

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
        collision_input: false,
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
    fn announce_done(&self, _round: u64) -> Result<()> {
        unimplemented!("not used here")
    }
    fn others_done(&self, _round: u64) -> Result<usize> {
        unimplemented!("not used here")
    }
    fn finish_round(&self, _round: u64) -> Result<()> {
        unimplemented!("not used here")
    }
}

/// A tiny net, a rollout of it with its targets, and Adam over its parameters.
fn net_rollout_adam() -> (VarMap, PolicyNet, RolloutStorage, Targets, Optimizer) {
    let (vm, net) = tiny_net();
    let (st, tg) = rollout(&net);
    let opt = adam(&vm);
    (vm, net, st, tg, opt)
}

/// Every parameter by name, flattened.
fn named_params(vm: &VarMap) -> std::collections::BTreeMap<String, Vec<f32>> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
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
    let (vm, net, st, tg, mut opt) = net_rollout_adam();
    let snapshot = || named_params(&vm);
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
                collided: None,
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

/// A rollout cut short (DD-PPO's pre-emption: `len` < `steps`) is learnt from as the rollout of
/// its first `len` steps: the update equals one over a storage of exactly those steps.
#[test]
fn a_cut_rollout_updates_as_its_first_steps() {
    let cfg = UpdateConfig {
        epochs: 2,
        minibatches: 2,
        imitation_weight: 0.5,
        ..UpdateConfig::default()
    };
    let (_, probe) = tiny_net();
    let (full, tg) = rollout(&probe);
    let cut_at = 4;
    let mut cut = rollout(&probe).0;
    cut.len = cut_at;
    let mut short = RolloutStorage::new(cut_at, full.envs, full.pixels);
    short.begin(full.start_state.clone().unwrap(), full.done_before.clone());
    let (n, px) = (full.envs, full.pixels);
    let rows = cut_at * n;
    short.depth.copy_from_slice(&full.depth[..rows * px]);
    short.goal.copy_from_slice(&full.goal[..rows * 3]);
    short.prev_action.copy_from_slice(&full.prev_action[..rows]);
    short.actions.copy_from_slice(&full.actions[..rows]);
    short.log_probs.copy_from_slice(&full.log_probs[..rows]);
    short.values.copy_from_slice(&full.values[..rows]);
    short.expert.copy_from_slice(&full.expert[..rows]);
    for t in 0..cut_at {
        short.terminated[t].clone_from(&full.terminated[t]);
        short.truncated[t].clone_from(&full.truncated[t]);
    }
    short.len = cut_at;
    // Targets that differ per step, so a misaligned row would show.
    let grid = |k: f32| -> Vec<Vec<f32>> {
        (0..cut_at)
            .map(|t| (0..n).map(|e| k * (t as f32 - e as f32 * 0.5)).collect())
            .collect()
    };
    let tg_short = Targets {
        advantages: grid(0.3),
        returns: grid(-0.2),
    };
    drop(tg);
    let run = |st: &RolloutStorage| {
        let (vm, net) = tiny_net();
        let mut opt = adam(&vm);
        let s = update(
            &net,
            &mut opt,
            1e-2,
            &cfg,
            st,
            &tg_short,
            &mut Rng::new(4),
            &Device::Cpu,
        )
        .unwrap();
        (params(&vm), s.samples)
    };
    let (a, na) = run(&cut);
    let (b, nb) = run(&short);
    assert_eq!(na, 2 * cut_at * n, "two epochs over the cut rollout's rows");
    assert_eq!(na, nb);
    assert_eq!(a, b, "the cut rollout and its first steps update alike");
    assert_ne!(a, params(&tiny_net().0), "the update moved the weights");
    // Targets of the full length do not fit a cut rollout.
    let (vm, net) = tiny_net();
    let full_tg = Targets {
        advantages: vec![vec![0.0; n]; full.steps],
        returns: vec![vec![0.0; n]; full.steps],
    };
    assert!(update(
        &net,
        &mut adam(&vm),
        1e-2,
        &cfg,
        &cut,
        &full_tg,
        &mut Rng::new(4),
        &Device::Cpu
    )
    .is_err());
}

#[test]
fn a_value_head_only_warm_up_leaves_the_actor_unchanged() {
    let (vm, net, st, tg, mut opt) = net_rollout_adam();
    let snapshot = || named_params(&vm);
    let before = snapshot();
    // A critic warm-up: the value loss alone.
    let cfg = UpdateConfig {
        ppo_weight: 0.0,
        value_head_only: true,
        ..UpdateConfig::default()
    };
    let step = |opt: &mut _, cfg: &UpdateConfig| {
        update(
            &net,
            opt,
            1e-2,
            cfg,
            &st,
            &tg,
            &mut Rng::new(3),
            &Device::Cpu,
        )
        .unwrap()
    };
    step(&mut opt, &cfg);
    let after = snapshot();
    for (k, v) in &before {
        let same = v == &after[k];
        if k.starts_with("critic.") {
            assert!(!same, "{k}: the critic head did not learn");
        } else {
            assert!(same, "{k} changed under value_head_only");
        }
    }
    // Without it the same warm-up moves the trunk the actor reads.
    let cfg = UpdateConfig {
        value_head_only: false,
        ..cfg
    };
    step(&mut opt, &cfg);
    let moved = snapshot();
    assert!(
        after
            .iter()
            .any(|(k, v)| k.starts_with("lstm.") && v != &moved[k]),
        "the value loss reached no LSTM weight"
    );
}
