//! The run folder of `uvonav train-policy`: the config it was started with, `state.json` (the
//! committed progress, written after the checkpoint files it names), the checkpoints,
//! `train.csv` (one row per update) and `curves.png`.

use super::update::UpdateStats;
use crate::policy::config::TrainPolicyConfig;
use crate::vo::optim::Optimizer;
use anyhow::{bail, Context, Result};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// The committed progress of a run (`state.json`, written after the checkpoint files).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainState {
    pub updates: u64,
    pub frames: u64,
    pub episodes: u64,
    pub elapsed_s: f64,
    pub model_file: String,
    pub optim_file: String,
}

/// The columns of `train.csv`, one row per update. `reward`, `success`, `spl`, `soft_spl` and
/// `distance_m` are means over the last 100 finished training episodes (the runner's window);
/// `place_ce` and `head_ce` are the AIM's two cross-entropies (NaN without an AIM). Runs of
/// earlier versions wrote the first 20 columns only; their rows still read.
pub const CSV_HEADER: &str = "update,frames,episodes,phase,expert_share,lr,reward,success,spl,\
soft_spl,distance_m,policy_loss,value_loss,entropy,imitation_loss,expert_agreement,grad_norm,\
frames_per_s,rollout_s,update_s,place_ce,head_ce";

/// The run folder: `config.toml`, `policy.json`, checkpoints, `train.csv`, `curves.png`.
pub struct Folder {
    pub dir: PathBuf,
}

impl Folder {
    pub fn open(dir: &Path, cfg: &TrainPolicyConfig) -> Result<(Self, Option<TrainState>)> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (cfg_path, state_path) = (dir.join("config.toml"), dir.join("state.json"));
        let folder = Self {
            dir: dir.to_path_buf(),
        };
        if !state_path.exists() {
            crate::dataset::format::write_atomic(&cfg_path, cfg.to_toml().as_bytes())?;
            return Ok((folder, None));
        }
        let old = TrainPolicyConfig::load(&cfg_path)?;
        if &old != cfg {
            bail!(
                "{} holds a run with a different config ({}); use another --out or delete the folder",
                dir.display(),
                cfg_path.display()
            );
        }
        let s = std::fs::read_to_string(&state_path)?;
        let state: TrainState = serde_json::from_str(&s)
            .with_context(|| format!("parsing {}", state_path.display()))?;
        Ok((folder, Some(state)))
    }

    pub fn checkpoint(&self, vm: &VarMap, opt: &Optimizer, state: &mut TrainState) -> Result<()> {
        let old = (state.model_file.clone(), state.optim_file.clone());
        let model_file = format!("model-{:06}.safetensors", state.updates);
        let optim_file = format!("optim-{:06}.safetensors", state.updates);
        if model_file == old.0 {
            return self.write_state(state);
        }
        let tmp = self.dir.join("tmp.safetensors");
        vm.save(&tmp)?;
        std::fs::rename(&tmp, self.dir.join(&model_file))?;
        opt.save(&tmp)?;
        std::fs::rename(&tmp, self.dir.join(&optim_file))?;
        state.model_file = model_file;
        state.optim_file = optim_file;
        self.write_state(state)?;
        for f in [old.0, old.1] {
            if !f.is_empty() {
                std::fs::remove_file(self.dir.join(f)).ok();
            }
        }
        Ok(())
    }

    pub fn write_state(&self, state: &TrainState) -> Result<()> {
        crate::dataset::format::write_atomic(
            &self.dir.join("state.json"),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )
    }
}

/// One row of `train.csv`, the columns the curves plot.
pub struct Row {
    pub line: String,
    pub updates: u64,
    pub frames: f32,
    pub reward: f32,
    pub success: f32,
    pub spl: f32,
    pub distance: f32,
}

impl Row {
    pub fn parse(line: &str) -> Result<Self> {
        let f: Vec<&str> = line.split(',').collect();
        anyhow::ensure!(
            f.len() == 20 || f.len() == 22,
            "train.csv row with {} fields: {line}",
            f.len()
        );
        let num = |i: usize| -> Result<f32> {
            f[i].parse::<f32>()
                .with_context(|| format!("train.csv field {i} in {line}"))
        };
        Ok(Self {
            line: line.to_string(),
            updates: f[0].parse()?,
            frames: num(1)?,
            reward: num(6)?,
            success: num(7)?,
            spl: num(8)?,
            distance: num(10)?,
        })
    }
}

/// The rows of `train.csv` up to update `upto` (a resumed run rewrites the file from them, so
/// rows logged after the last checkpoint are dropped and logged again).
pub fn read_rows(path: &Path, upto: u64) -> Result<Vec<Row>> {
    let Ok(s) = std::fs::read_to_string(path) else {
        return Ok(vec![]);
    };
    s.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(Row::parse)
        .filter(|r| r.as_ref().map_or(true, |r| r.updates <= upto))
        .collect()
}

/// The training curves (the paper's Fig. 5 panels): reward, success, SPL and distance to goal
/// against frames, one PNG of four charts.
pub fn plot_curves(rows: &[Row], window: usize, path: &Path) -> Result<()> {
    use crate::plot::{LineChart, Series};
    type Panel = (&'static str, &'static str, fn(&Row) -> f32);
    let panels: [Panel; 4] = [
        ("episode reward", "reward", |r| r.reward),
        ("success rate", "SR", |r| r.success),
        ("SPL", "SPL", |r| r.spl),
        ("distance to goal at the end", "metres", |r| r.distance),
    ];
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut images = vec![];
    for (k, (title, y, f)) in panels.iter().enumerate() {
        let pts: Vec<(f32, f32)> = rows.iter().map(|r| (r.frames, f(r))).collect();
        let tmp = dir.join(format!(".curve-{k}.png"));
        LineChart {
            title,
            x_label: "frames",
            y_label: y,
            series: vec![Series {
                name: &format!("mean of the last {window} training episodes"),
                points: &pts,
                color: crate::plot::PALETTE[0],
                faint: false,
            }],
            log_y: false,
        }
        .save(&tmp, 480, 320)?;
        images.push(image::open(&tmp)?.to_rgb8());
        std::fs::remove_file(&tmp).ok();
    }
    let (w, h) = (images[0].width(), images[0].height());
    let mut out = image::RgbImage::new(w * 2, h * 2);
    for (k, im) in images.iter().enumerate() {
        image::imageops::replace(
            &mut out,
            im,
            (k as u32 % 2 * w) as i64,
            (k as u32 / 2 * h) as i64,
        );
    }
    out.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// What one finished training episode scored.
#[derive(Clone, Copy)]
pub(crate) struct Finished {
    pub reward: f32,
    pub success: bool,
    pub spl: f32,
    pub soft_spl: f32,
    pub distance: f32,
}

#[allow(clippy::too_many_arguments)]
/// One `train.csv` row (the columns of [`CSV_HEADER`]): the update's progress, the means of the
/// finished episodes in `fin`, the update's statistics and its timings.
pub(crate) fn row_line(
    s: &TrainState,
    phase: &str,
    share: f64,
    lr: f64,
    fin: &VecDeque<Finished>,
    st: &UpdateStats,
    fps: f64,
    (rollout_s, update_s): (f64, f64),
) -> String {
    let k = fin.len().max(1) as f32;
    let mean = |f: &dyn Fn(&Finished) -> f32| {
        if fin.is_empty() {
            f32::NAN
        } else {
            fin.iter().map(f).sum::<f32>() / k
        }
    };
    format!(
        "{},{},{},{},{:.4},{:.3e},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.1},{:.3},{:.3},{:.4},{:.4}",
        s.updates,
        s.frames,
        s.episodes,
        phase,
        share,
        lr,
        mean(&|f| f.reward),
        mean(&|f| f.success as u8 as f32),
        mean(&|f| f.spl),
        mean(&|f| f.soft_spl),
        mean(&|f| f.distance),
        st.policy_loss,
        st.value_loss,
        st.entropy,
        st.imitation_loss,
        st.expert_agreement,
        st.grad_norm,
        fps,
        rollout_s,
        update_s,
        st.place_ce,
        st.head_ce
    )
}
