//! `uvonav train-policy`: trains a navigation policy from a TOML config (`configs/policy/`) into a
//! run folder that resumes when the command is run again; `uvonav export-policy` turns a run into
//! a compact folder to ship (f16 weights, config, curves).

use crate::policy::config::{GoalSensor, TrainPolicyConfig};
use anyhow::{Context, Result};
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
pub struct Args {
    /// The run config, e.g. configs/policy/oracle-cpu.toml.
    #[arg(long)]
    config: PathBuf,
    /// Run folder (default: out/policy/<config name>); an existing run there resumes.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<()> {
    let path = crate::paths::existing(&a.config, "policy config")?;
    let cfg = TrainPolicyConfig::load(&path)?;
    train(&path, &cfg, a.out, "train-policy")
}

#[derive(Parser)]
pub struct FinetuneArgs {
    /// The fine-tuning config (`goal_sensor = "vo"` and `train.init`).
    #[arg(long, default_value = "configs/policy/finetune-cpu.toml")]
    config: PathBuf,
    /// Run folder (default: out/policy/<config name>); an existing run there resumes.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `uvonav finetune`: a train-policy run that must be GPS-free and start from trained weights.
pub fn finetune(a: FinetuneArgs) -> Result<()> {
    let path = crate::paths::existing(&a.config, "fine-tuning config")?;
    let cfg = TrainPolicyConfig::load(&path)?;
    anyhow::ensure!(
        cfg.train.goal_sensor == GoalSensor::Vo,
        "{}: fine-tuning is GPS-free: set train.goal_sensor = \"vo\" (train-policy runs the others)",
        path.display()
    );
    anyhow::ensure!(
        cfg.train.init.is_some(),
        "{}: fine-tuning starts from trained weights: set train.init (e.g. the oracle's)",
        path.display()
    );
    train(&path, &cfg, a.out, "finetune")
}

fn train(
    path: &std::path::Path,
    cfg: &TrainPolicyConfig,
    out: Option<PathBuf>,
    what: &str,
) -> Result<()> {
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("policy")
        .to_string();
    let out = out.unwrap_or_else(|| PathBuf::from("out/policy").join(stem));
    let s = crate::rl::runner::train(cfg, &out)?;
    if crate::rl::dist::is_secondary() {
        return Ok(());
    }
    println!(
        "{what}: {} updates, {} frames, {} episodes in {:.0} s; weights in {}",
        s.updates,
        s.frames,
        s.episodes,
        s.elapsed_s,
        out.join("model.safetensors").display()
    );
    Ok(())
}

#[derive(Parser)]
pub struct ExportArgs {
    /// A train-policy run folder.
    #[arg(long)]
    run: PathBuf,
    /// The folder to write (e.g. assets/policy/oracle-cpu).
    #[arg(long)]
    out: PathBuf,
    /// A weights file of the run other than its last (e.g. phase-dagger.safetensors).
    #[arg(long)]
    weights: Option<PathBuf>,
}

pub fn export(a: ExportArgs) -> Result<()> {
    let dev = candle_core::Device::Cpu;
    let (vm, _, meta) = match &a.weights {
        Some(w) => crate::policy::agent::load_file(&a.run, &a.run.join(w), &dev)?,
        None => crate::policy::agent::load(&a.run, &dev)?,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    crate::nn::io::save_f16(&vm, &a.out.join("model.safetensors"))?;
    std::fs::write(
        a.out.join("policy.json"),
        serde_json::to_string_pretty(&meta)? + "\n",
    )?;
    for f in ["config.toml", "train.csv", "curves.png"] {
        let src = a.run.join(f);
        if src.exists() {
            std::fs::copy(&src, a.out.join(f))
                .with_context(|| format!("copying {}", src.display()))?;
        }
    }
    println!(
        "export-policy: {} ({} frames) -> {}",
        a.run.display(),
        meta.frames,
        a.out.display()
    );
    Ok(())
}
