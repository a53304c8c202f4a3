//! `uvonav train-vo`: stage I training from a TOML config (see `uvonav::vo::train`), with
//! `--set` overrides of single keys and `--seed` for another seed of the same run.

use crate::overlay;
use crate::vo::config::VoConfig;
use crate::vo::train::{run as train, RunOptions};
use anyhow::Result;
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
pub struct Args {
    /// Run config (TOML; may be an overlay on a `base`): configs/cpu.toml is sized for this CPU,
    /// configs/paper.toml is the paper's. Found from the working directory, else the uvonav home.
    #[arg(long, default_value = "configs/cpu.toml")]
    config: PathBuf,
    /// Override one key of the config, after its base chain: a dotted key and a TOML value,
    /// e.g. `--set train.lr=1e-4` or `--set model.head='regression'` (a value that is not TOML
    /// is taken as a string). Repeatable; applied in order.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = overlay::parse_set)]
    set: Vec<(String, toml::Value)>,
    /// Another seed of the run: sets train.seed = N AND names the run folder `<out>-seed<N>`
    /// (a trailing `-seed<K>` of `out` is replaced), applied after every --set. E.g.
    /// configs/cpu.toml (out runs/vo-cpu-floor-seed0) with --seed 1 trains runs/vo-cpu-floor-seed1.
    #[arg(long, value_name = "N")]
    seed: Option<u64>,
    /// Stop after this many steps (the run folder stays resumable).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Use plain candle ops instead of the fast CPU kernels (for comparison).
    #[arg(long)]
    plain_ops: bool,
}

/// The config `train-vo` runs: the file (with its base chain), the `--set` overrides, then
/// `--seed`.
fn resolve_config(
    config: &std::path::Path,
    set: &[(String, toml::Value)],
    seed: Option<u64>,
) -> Result<VoConfig> {
    let path = crate::paths::existing(config, "VO config")?;
    let mut cfg = VoConfig::load_with(&path, set)?;
    if let Some(s) = seed {
        cfg.reseed(s);
    }
    Ok(cfg)
}

pub fn run(a: Args) -> Result<()> {
    let cfg = resolve_config(&a.config, &a.set, a.seed)?;
    let dataset = crate::paths::resolve(&cfg.dataset);
    if !dataset.join("manifest.json").exists() {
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
            quiet: crate::progress::is_quiet(),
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
