//! `uvonav train-vo`: stage I training from a TOML config (see `uvonav::vo::train`).

use crate::vo::config::VoConfig;
use crate::vo::train::{run as train, RunOptions};
use anyhow::Result;
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
pub struct Args {
    /// Run config (TOML): configs/cpu.toml is sized for this CPU, configs/paper.toml is the paper's.
    #[arg(long, default_value = "configs/cpu.toml")]
    config: PathBuf,
    /// Stop after this many steps (the run folder stays resumable).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Use plain candle ops instead of the fast CPU kernels (for comparison).
    #[arg(long)]
    plain_ops: bool,
    #[arg(long)]
    quiet: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = VoConfig::load(&a.config)?;
    if !cfg.dataset.join("manifest.json").exists() {
        anyhow::bail!(
            "dataset {} not found (or unfinished): generate it with `uvonav gen-dataset --res WxH` \
             (the folder name gives the resolution and seed)",
            cfg.dataset.display()
        );
    }
    crate::ops::set_fast_ops(!a.plain_ops);
    let s = train(
        &cfg,
        &RunOptions {
            max_steps: a.max_steps,
            quiet: a.quiet,
        },
    )?;
    println!(
        "train-vo {}: {} at epoch {} step {} (global step {}, {} samples, {:.0} s trained), last loss {:.5}; weights {}",
        s.out.display(),
        if s.finished { "finished" } else { "stopped" },
        s.state.epoch,
        s.state.step_in_epoch,
        s.state.global_step,
        s.state.samples,
        s.state.elapsed_s,
        s.state.last_loss,
        s.out.join(&s.state.model_file).display()
    );
    Ok(())
}
