//! `uvonav vo-teacher`: labels every step of a training dataset with the test-time refinement
//! seeded by unsupervised VO weights (see `uvonav::vo::teacher`): the targets of a
//! `supervision = "distilled"` run. No pose file is opened. Resumes where a killed run stopped.

use crate::vo::config::VoConfig;
use crate::vo::data::VoData;
use crate::vo::eval::WeightsMeta;
use crate::vo::teacher::{label_dataset, load_teacher};
use crate::vo::train::load_net;
use anyhow::{bail, Result};
use candle_core::Device;
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
pub struct Args {
    /// Unsupervised VO weights that seed the refinement; `config.toml` and `meta.json` beside them.
    #[arg(long, default_value = "assets/vo/cpu-photometric/model.safetensors")]
    weights: PathBuf,
    /// The training dataset to label (`uvonav gen-dataset`).
    #[arg(long)]
    dataset: PathBuf,
    /// The teacher file to write or complete (CSV `frame,dx,dz,dyaw`).
    #[arg(long)]
    out: PathBuf,
    /// Refinement iterations per pyramid level (as `uvonav eval-vo --refine`).
    #[arg(long, default_value_t = 10)]
    refine: usize,
    /// After labelling, report the labels' error against the dataset's true poses (evaluation
    /// only: the poses are read after the file is written, and never reach it).
    #[arg(long)]
    check_truth: bool,
    #[arg(long)]
    quiet: bool,
}

pub fn run(a: Args) -> Result<()> {
    let dir = super::weights_folder(&a.weights)?;
    let cfg = VoConfig::load(&dir.join("config.toml"))?;
    if cfg.train.supervision != crate::vo::config::Supervision::Photometric {
        bail!(
            "{}: the teacher must be seeded by weights trained without labels (supervision = \"photometric\"), not {:?}",
            a.weights.display(),
            cfg.train.supervision
        );
    }
    let meta = WeightsMeta::load(&dir.join("meta.json"))?;
    let data = VoData::load(&a.dataset, false, None)?;
    anyhow::ensure!(
        data.width == meta.width && data.height == meta.height,
        "dataset {} is {}x{}, the weights were trained at {}x{}",
        a.dataset.display(),
        data.width,
        data.height,
        meta.width,
        meta.height
    );
    let (_vm, net) = load_net(&cfg.model, &a.weights, &Device::Cpu)?;
    let provenance = format!(
        "uvonav vo-teacher: weights {}, dataset {} ({} frames), {} refinement iterations, multi-start; no pose labels",
        a.weights.display(),
        a.dataset.display(),
        data.frames.len(),
        a.refine
    );
    let n = label_dataset(&net, &cfg, &data, a.refine, &provenance, &a.out, a.quiet)?;
    println!("vo-teacher: {n} steps labelled in {}", a.out.display());
    if a.check_truth {
        drop(data);
        let truth = VoData::load(&a.dataset, true, None)?;
        let labels = load_teacher(&a.out, truth.frames.len())?;
        let (mut t, mut r, mut k) = (0f64, 0f64, 0usize);
        for (f, m) in labels.iter().enumerate() {
            let Some(m) = m else { continue };
            let g = truth
                .true_motion(f)
                .expect("the dataset was loaded with its poses");
            t += ((m[0] - g[0]) as f64).hypot((m[1] - g[1]) as f64);
            r += ((m[2] - g[2]) as f64).abs();
            k += 1;
        }
        anyhow::ensure!(k > 0, "no labelled steps to check");
        println!(
            "vo-teacher check against the TRUE poses (evaluation only): per-step MAE translation {:.3} cm, rotation {:.5} rad ({k} steps)",
            100.0 * t / k as f64,
            r / k as f64
        );
    }
    Ok(())
}
