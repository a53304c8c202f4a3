//! `uvonav eval-vo`: the VO's per-step errors and drift on validation trajectories (see
//! `uvonav::vo::eval`). With no arguments: the shipped CPU-profile weights on the val split,
//! whose trajectories are generated deterministically and cached under `datasets/` when missing.

use crate::dataset::generate::{generate, GenConfig, Shard};
use crate::paths;
use crate::vo::data::VoData;
use crate::vo::eval::{evaluate, EvalOptions};
use crate::vo::model::Weights;
use crate::vo::net::Decode;
use anyhow::{Context, Result};
use clap::{Parser, ValueEnum};
use sim::scene::apartment::{split_scene, Split};
use std::path::PathBuf;

/// How CP-Net's LM volumes become a pose (`--decode`).
#[derive(Clone, Copy, Debug, ValueEnum)]
enum DecodeArg {
    /// The expectation over the bins (the paper's).
    Mean,
    /// Each volume's median.
    Median,
}

impl From<DecodeArg> for Decode {
    fn from(d: DecodeArg) -> Self {
        match d {
            DecodeArg::Mean => Decode::Mean,
            DecodeArg::Median => Decode::Median,
        }
    }
}

#[derive(Parser)]
pub struct Args {
    /// Trained weights (safetensors, or their folder); `config.toml` and `meta.json` must sit
    /// beside them. Relative paths are found from the working directory, else the uvonav home.
    #[arg(long, default_value = "assets/vo/cpu/model.safetensors")]
    weights: PathBuf,
    /// Evaluation dataset (default: the val split at the weights' resolution, generated when missing).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Steps of the generated val dataset.
    #[arg(long, default_value_t = 4000)]
    val_steps: usize,
    /// Folder for the TUM trajectories, the picture and report.json.
    #[arg(long, default_value = "out/eval-vo")]
    out: PathBuf,
    /// Test-time refinement (Levenberg-Marquardt on the loss's cues, no labels) iterations per
    /// step, seeded by the network; 0 reports the network alone.
    #[arg(long, default_value_t = 10)]
    refine: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// CP-Net: how the LM volumes become a pose (`mean`, the paper's, or `median`); default the
    /// weights' config (`model.decode`).
    #[arg(long, value_enum)]
    decode: Option<DecodeArg>,
    /// Drift over whole episodes instead of per step: `val`, `test`, `train` or a PointNav-v1
    /// file. The shortest-path expert drives each episode under LoCoBot noise; the VO
    /// dead-reckons the goal from the static start-relative goal.
    #[arg(long, conflicts_with_all = ["dataset", "scene"])]
    episodes: Option<String>,
    /// Drift over episodes generated for a `.glb`/`.gltf`/`.obj` mesh (as `--episodes`).
    #[arg(long)]
    scene: Option<String>,
    /// With --episodes / --scene: the first N episodes only.
    #[arg(long)]
    limit: Option<usize>,
    /// With --episodes / --scene: what dead-reckons (`nominal`: the commanded motions, the floor
    /// any VO must beat).
    #[arg(long, value_enum, default_value = "vo")]
    estimator: super::eval_vo_episodes::EstimatorArg,
    /// With --episodes / --scene: what holds the heading (`walls`: the integrated yaw pinned to
    /// the start frame's walls, the Manhattan-world prior; `vo`: the estimator's yaw alone).
    #[arg(long, value_enum, default_value = "walls")]
    heading: super::eval_vo_episodes::HeadingArg,
    /// With --episodes / --scene and the walls' heading: no zero-motion test (by default a pinned step's translation is
    /// zeroed where standing still explains its two frames about as well: `vo::odometry::Standing`).
    #[arg(long)]
    no_standing: bool,
    /// With --episodes / --scene: who drives: `expert` (the shortest-path follower), `oracle`
    /// (the shipped GPS+compass policy: the VO under a policy's own, collision-heavier
    /// trajectories) or a policy folder; policies act deterministically.
    #[arg(long, default_value = "expert")]
    driver: String,
    /// With --episodes / --scene: sensor noise on the VO's frames (none, rgb=SIGMA, redwood or
    /// rgb=SIGMA,redwood), as `uvonav eval --noise`.
    #[arg(long, default_value = "none")]
    noise: crate::eval::NoiseSpec,
    /// With --episodes / --scene: denoise the noisy RGB before the VO reads it.
    #[arg(long, value_enum)]
    denoise: Option<crate::eval::Denoise>,
    /// With --episodes / --scene: environments stepped together.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// With --episodes / --scene: seed of the actuation noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(a: Args) -> Result<()> {
    if a.episodes.is_some() || a.scene.is_some() {
        return super::eval_vo_episodes::run(super::eval_vo_episodes::Options {
            weights: a.weights,
            refine: a.refine,
            episodes: a.episodes,
            scene: a.scene,
            limit: a.limit,
            estimator: a.estimator,
            heading: a.heading,
            no_standing: a.no_standing,
            driver: a.driver,
            noise: a.noise,
            denoise: a.denoise,
            envs: a.envs,
            seed: a.seed,
            out: a.out,
        });
    }
    let weights = Weights::load_with(&a.weights, |cfg| {
        if let Some(d) = a.decode {
            cfg.model.decode = d.into();
        }
    })?;
    let (cfg, meta) = (&weights.config, &weights.meta);
    let ds = match &a.dataset {
        Some(d) => paths::resolve(d),
        None => {
            let d = paths::resolve(&PathBuf::from(format!(
                "datasets/vo-val-long-{}x{}-s0-{}",
                meta.width, meta.height, a.val_steps
            )));
            if !d.join("manifest.json").exists() {
                // Longer trajectories than training's, so drift over a path is measurable.
                let g = GenConfig {
                    steps: a.val_steps,
                    seed: 0,
                    split: "val".into(),
                    width: meta.width,
                    height: meta.height,
                    hfov_deg: meta.hfov_deg,
                    min_len: 20,
                    max_len: 60,
                    ..Default::default()
                };
                eprintln!(
                    "eval-vo: generating the val trajectories into {}",
                    d.display()
                );
                generate(
                    &d,
                    &g,
                    Shard { index: 0, count: 1 },
                    |i| Ok(split_scene(Split::Val, i)?),
                    Split::Val.scene_count(),
                )?;
            }
            d
        }
    };
    let data = VoData::load(&ds, true, None)?;
    anyhow::ensure!(
        data.width == meta.width && data.height == meta.height,
        "dataset {} is {}x{}, the weights were trained at {}x{}",
        ds.display(),
        data.width,
        data.height,
        meta.width,
        meta.height
    );
    let report = evaluate(
        &weights.net,
        cfg,
        &data,
        &EvalOptions {
            batch: a.batch,
            refine_iters: a.refine,
            out: Some(a.out.clone()),
            quiet: crate::progress::is_quiet(),
            ..Default::default()
        },
    )?;
    let lines = report.lines();
    println!(
        "vo estimate: {} {}, {} {} steps",
        match (cfg.model.head, cfg.train.supervision) {
            (_, crate::vo::config::Supervision::SupervisedBaseline) => {
                "SUPERVISED BASELINE (trained with true poses)"
            }
            (crate::vo::net::HeadKind::CpNet, crate::vo::config::Supervision::Distilled) => {
                "CP-Net (distilled from its refinement teacher, no labels)"
            }
            (crate::vo::net::HeadKind::Regression, crate::vo::config::Supervision::Distilled) => {
                "regression-head net (baseline; distilled from the refinement teacher, no labels)"
            }
            (crate::vo::net::HeadKind::CpNet, _) => "CP-Net",
            (crate::vo::net::HeadKind::Regression, _) => "regression-head net (baseline)",
        },
        if cfg.model.decode == crate::vo::net::Decode::Median
            && cfg.model.head == crate::vo::net::HeadKind::CpNet
        {
            "(volumes' medians) "
        } else {
            ""
        }
        .to_string()
            + &if a.refine > 0 {
                format!("+ {} test-time refinement iterations (no labels)", a.refine)
            } else {
                "alone (no refinement)".into()
            },
        report.steps,
        data.manifest.config.split
    );
    for l in &lines {
        println!("{l}");
    }
    std::fs::create_dir_all(&a.out)?;
    let json = serde_json::json!({
        "weights": a.weights.display().to_string(),
        "dataset": ds.display().to_string(),
        "refine_iters": a.refine,
        "lines": lines,
        "translation_cm": {"mean": report.translation_cm.mean, "std": report.translation_cm.std},
        "rotation_rad": {"mean": report.rotation_rad.mean, "std": report.rotation_rad.std},
        "ate_m": report.ate_m, "ate_aligned_m": report.ate_aligned_m,
        "rpe_translation_m": report.rpe_translation_m, "rpe_rotation_rad": report.rpe_rotation_rad,
    });
    let p = a.out.join("report.json");
    std::fs::write(&p, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", p.display()))?;
    println!(
        "eval-vo: TUM trajectories in {}, picture {}, per-step errors {}, per-trajectory drift {}",
        a.out.join("tum").display(),
        a.out.join("trajectories.png").display(),
        a.out.join("steps.csv").display(),
        a.out.join("trajectories.csv").display()
    );
    Ok(())
}
