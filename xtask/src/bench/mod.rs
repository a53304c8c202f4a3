//! `cargo xtask bench NAME`: the benchmarks, one module each with its own flags; their results
//! go to BENCHMARKS.md.

mod conv2d;
mod lstm;
mod op_table;
mod policy;
mod render;
mod train_step;
mod vo_step;

use anyhow::Result;
use clap::Subcommand;

/// The benchmarks.
#[derive(Subcommand)]
pub enum Bench {
    /// Rasterizer throughput: RGB-D frames per second over random navigable poses of a scene, in
    /// batches of 64 on all cores.
    Render(render::Args),
    /// One VO training step (CP-Net, the reprojection loss, backward, Adam) on synthetic frames,
    /// the same step as the PyTorch reference `torch_reference.py`, with a per-op table.
    TrainStep(train_step::Args),
    /// The fast CPU conv2d against plain candle on one shape (16x64x32x32, 3x3, 64 -> 64).
    #[command(name = "conv2d")]
    Conv2d(conv2d::Args),
    /// The fused LSTM cell and sequence op (the AIM's recurrence, unrolled, forward + backward)
    /// against plain candle; `xtask/peers/lstm_torch.py` times torch's LSTMCell on the same.
    Lstm(lstm::Args),
    /// The VO step an agent runs (network + test-time refinement, batched over environments)
    /// on rendered frames: `vo-step res=WxH envs=N: <x> steps/s`.
    VoStep(vo_step::Args),
    /// The navigation policy: rollout inference and the PPO update, as
    /// `policy_reference.py` times them in PyTorch, with a per-op table.
    Policy(policy::Args),
}

impl Bench {
    /// Runs the benchmark on the calling thread.
    pub fn run(&self) -> Result<()> {
        match self {
            Bench::Render(a) => render::run(a),
            Bench::TrainStep(a) => train_step::run(a),
            Bench::Conv2d(a) => conv2d::run(a),
            Bench::Lstm(a) => lstm::run(a),
            Bench::VoStep(a) => vo_step::run(a),
            Bench::Policy(a) => policy::run(a),
        }
    }
}
