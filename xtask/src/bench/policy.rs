//! `cargo xtask bench policy`: the navigation policy's rollout inference (one step for N
//! environments, no gradient) and the PPO update over a T x N rollout (the runner's own
//! `rl::update`: epochs x recurrent minibatches, backward, grad-norm clip, Adam), on random data of
//! the right shapes, as `../bench/policy_reference.py` times them in PyTorch. Then the per-op
//! table of one minibatch's forward + backward.

use super::op_table::op_table;
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::time::Instant;
use uvonav::nn::init::SeededVarMap;
use uvonav::policy::{PolicyConfig, PolicyInput, PolicyNet, RecurrentState};
use uvonav::rl::storage::RolloutStorage;
use uvonav::rl::update::{update, Targets, UpdateConfig};
use uvonav::vo::optim::{Optimizer, OptimizerKind};

#[derive(clap::Args)]
pub struct Args {
    /// Depth frame WxH fed to the policy (before its 2x2 pooling).
    #[arg(long, default_value = "128x72", value_parser = parse_res)]
    res: (usize, usize),
    /// ResNet18 base width (habitat: 32).
    #[arg(long, default_value_t = 32)]
    width: usize,
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Rollout length per update.
    #[arg(long, default_value_t = 64)]
    steps: usize,
    /// Timed repeats of each measurement (the best is printed, as the peer does).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Skip the per-op table.
    #[arg(long)]
    no_table: bool,
    /// Time the update alone (no inference line): for a profiler's view of the update.
    #[arg(long)]
    update_only: bool,
    /// Per-op table with every convolution shape and its three passes apart.
    #[arg(long)]
    detail: bool,
    /// The fast convolution's layout.
    #[arg(long, value_enum, default_value_t = uvonav::ops::ConvStrategy::Auto)]
    conv: uvonav::ops::ConvStrategy,
}

fn parse_res(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once('x').ok_or("expected WxH")?;
    Ok((
        w.parse().map_err(|e| format!("{e}"))?,
        h.parse().map_err(|e| format!("{e}"))?,
    ))
}

pub fn run(a: &Args) -> Result<()> {
    uvonav::ops::set_conv_strategy(a.conv);
    let dev = Device::Cpu;
    let ((w, h), n, t_len) = (a.res, a.envs, a.steps);
    let cfg = PolicyConfig {
        depth_width: w,
        depth_height: h,
        encoder_width: a.width,
        encoder_groups: a.width / 2,
        // The peer feeds a stand-in F_a of 32 where we feed the previous-action embedding (32).
        ..PolicyConfig::default()
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_backend(
        Box::new(SeededVarMap::new(vm.clone(), 0)),
        DType::F32,
        dev.clone(),
    );
    let net = PolicyNet::new(vb, &cfg)?;
    let mut opt = Optimizer::new(OptimizerKind::Adam, uvonav::nn::io::named_vars(&vm))?;
    opt.eps = 1e-5;

    // Rollout inference: one step for N environments.
    let depth = (Tensor::rand(0f32, 1.0, (n, 1, h, w), &dev)? * 10.0)?;
    let goal = Tensor::randn(0f32, 1.0, (n, 3), &dev)?;
    let prev = Tensor::from_vec(vec![1u32; n], n, &dev)?;
    let resets = Tensor::zeros((1, n), DType::F32, &dev)?;
    let x = PolicyInput {
        depth: &depth,
        goal: &goal,
        prev_action: &prev,
        resets: &resets,
        collided: None,
        aim: None,
    };
    if !a.update_only {
        let mut state = RecurrentState::zeros(&cfg, n, &dev)?;
        for _ in 0..3 {
            net.forward(&x, &state)?;
        }
        let mut best = 0f64;
        for _ in 0..a.repeats {
            let t0 = Instant::now();
            let mut k = 0;
            while t0.elapsed().as_secs_f64() < 2.0 {
                let o = net.forward(&x, &state)?;
                let _ = o.logits.to_vec3::<f32>()?;
                state = o.state.detach();
                k += 1;
            }
            best = best.max((k * n) as f64 / t0.elapsed().as_secs_f64());
        }
        println!(
            "policy-infer res={w}x{h} width={} envs={n}: {best:.1} steps/s",
            a.width
        );
    }

    // The PPO update over a T x N rollout of random data.
    let px = w * h;
    let mut rng = sim::rng::Rng::new(0);
    let mut st = RolloutStorage::new(t_len, n, px);
    st.begin(RecurrentState::zeros(&cfg, n, &dev)?, vec![false; n]);
    for v in st.depth.iter_mut() {
        *v = rng.uniform() as f32;
    }
    for v in st.goal.iter_mut() {
        *v = rng.normal() as f32;
    }
    for i in 0..t_len * n {
        st.actions[i] = rng.below(4) as u32;
        st.expert[i] = rng.below(4) as u32;
        st.prev_action[i] = rng.below(4) as u32;
        st.log_probs[i] = -1.386;
        st.values[i] = rng.normal() as f32;
    }
    st.len = t_len;
    let grid = |rng: &mut sim::rng::Rng| -> Vec<Vec<f32>> {
        (0..t_len)
            .map(|_| (0..n).map(|_| rng.normal() as f32).collect())
            .collect()
    };
    let targets = Targets {
        advantages: grid(&mut rng),
        returns: grid(&mut rng),
    };
    let ucfg = UpdateConfig::default();
    update(&net, &mut opt, 2.5e-4, &ucfg, &st, &targets, &mut rng, &dev)?;
    let mut best = 0f64;
    for _ in 0..a.repeats {
        let t0 = Instant::now();
        let s = update(&net, &mut opt, 2.5e-4, &ucfg, &st, &targets, &mut rng, &dev)?;
        best = best.max(s.samples as f64 / t0.elapsed().as_secs_f64());
    }
    println!(
        "policy-update res={w}x{h} width={} envs={n} steps={t_len}: {best:.1} samples/s",
        a.width
    );
    if a.no_table {
        return Ok(());
    }
    // Per-op table of one minibatch's forward + backward (half the environments).
    let m = n / ucfg.minibatches.max(1);
    let d = (Tensor::rand(0f32, 1.0, (t_len * m, 1, h, w), &dev)? * 10.0)?;
    let g = Tensor::randn(0f32, 1.0, (t_len * m, 3), &dev)?;
    let p = Tensor::from_vec(vec![1u32; t_len * m], t_len * m, &dev)?;
    let r = Tensor::zeros((t_len, m), DType::F32, &dev)?;
    let s0 = RecurrentState::zeros(&cfg, m, &dev)?;
    let (res, calls) = uvonav::ops::record_calls(|| -> Result<()> {
        let o = net.forward(
            &PolicyInput {
                depth: &d,
                goal: &g,
                prev_action: &p,
                resets: &r,
                collided: None,
                aim: None,
            },
            &s0,
        )?;
        (o.logits.sum_all()? + o.values.sum_all()?)?.backward()?;
        Ok(())
    });
    res?;
    op_table(&calls, 3.0, a.detail)
}
