//! The run configuration of `uvonav train-vo` (TOML, unknown keys rejected; a file may be an
//! overlay on a `base`). The resolved config is written beside the checkpoints, so a run folder
//! says exactly what produced it.

use super::loss::LossConfig;
use super::net::NetConfig;
use super::optim::OptimizerKind;
use crate::overlay;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Supervision {
    /// The method: the reprojection loss only, no pose label anywhere.
    #[serde(rename = "photometric")]
    Photometric,
    /// Not in the paper, still no label: the reprojection loss plus `loss.distill` times the
    /// error against a teacher's motions (`train.teacher`, written by `uvonav vo-teacher`: the
    /// test-time refinement seeded by photometrically trained weights).
    #[serde(rename = "distilled")]
    Distilled,
    /// BASELINE ONLY: L1 on the true relative poses (the supervised-VO comparison). Reads the
    /// dataset's pose files; never the default.
    #[serde(rename = "supervised-baseline")]
    SupervisedBaseline,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub supervision: Supervision,
    pub optimizer: OptimizerKind,
    pub lr: f64,
    pub batch: usize,
    pub epochs: usize,
    /// The learning rate is multiplied by `lr_decay` for the last `lr_decay_last_epochs` epochs.
    pub lr_decay_last_epochs: usize,
    pub lr_decay: f64,
    /// Not in the paper: a factor on the learning rate of the pose head's last layer (the
    /// `head_*` parameters: CP-Net's three bin layers, or the regression head's). Under Adam every
    /// weight moves by about lr per step, and CP-Net's expectation turns a coordinated move of
    /// its 51-81 logits into a pose change about |v - E| / 0.01 (~12x) larger than the regression
    /// head's 0.01-scaled output does, so the same lr drives the LM head much harder.
    pub head_lr_scale: f64,
    pub seed: u64,
    /// Steps between checkpoints (and at every epoch end).
    pub checkpoint_every: usize,
    /// Triples per epoch at most (a shorter schedule); all of them when absent.
    #[serde(default)]
    pub samples_per_epoch: Option<usize>,
    /// Only the dataset's first chunks (tiny runs and tests).
    #[serde(default)]
    pub max_chunks: Option<usize>,
    /// The teacher motions of a distilled run (`uvonav vo-teacher`), labelling the dataset.
    #[serde(default)]
    pub teacher: Option<PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            supervision: Supervision::Photometric,
            optimizer: OptimizerKind::RmsProp,
            lr: 1e-4,
            batch: 32,
            epochs: 20,
            lr_decay_last_epochs: 5,
            lr_decay: 0.1,
            head_lr_scale: 1.0,
            seed: 0,
            checkpoint_every: 200,
            samples_per_epoch: None,
            max_chunks: None,
            teacher: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoConfig {
    /// The training dataset folder (`uvonav gen-dataset`); its resolution is the network's.
    pub dataset: PathBuf,
    /// The run folder: checkpoints, resolved config, loss CSV and plot.
    pub out: PathBuf,
    #[serde(default)]
    pub model: NetConfig,
    #[serde(default)]
    pub loss: LossConfig,
    #[serde(default)]
    pub train: TrainConfig,
}

impl VoConfig {
    /// Parses a whole config (no `base`: see [`VoConfig::load`] for overlays); `origin` names
    /// it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let table: toml::Table =
            toml::from_str(text).with_context(|| format!("config {origin}"))?;
        anyhow::ensure!(
            !table.contains_key("base"),
            "config {origin}: `base` is read only from a config file (VoConfig::load)"
        );
        Self::from_table(table, origin)
    }

    /// Loads a config file, resolving its `base` chain (see [`crate::overlay`]).
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with(path, &[])
    }

    /// Loads a config file with `--set` style overrides applied after its `base` chain:
    /// `(dotted key, value)`, e.g. `("train.lr", 1e-4)`.
    pub fn load_with(path: &Path, overrides: &[(String, toml::Value)]) -> Result<Self> {
        let mut chain = Vec::new();
        let mut table = overlay::resolve(path, &mut chain)?;
        let mut origin = chain
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" on base ");
        for (key, value) in overrides {
            overlay::set(&mut table, key, value.clone())
                .with_context(|| format!("config {origin}: --set {key}"))?;
            origin += &format!(" with --set {key}={value}");
        }
        Self::from_table(table, &origin)
    }

    /// Another seed of this run (`train-vo --seed N`): `train.seed = N`, and the run folder
    /// `out` gets the suffix `-seed<N>` (replacing a trailing `-seed<K>`), so the runs of
    /// different seeds never share a folder.
    pub fn reseed(&mut self, seed: u64) {
        self.train.seed = seed;
        let name = self.out.file_name().unwrap_or_default().to_string_lossy();
        let stem = match name.rsplit_once("-seed") {
            Some((stem, k)) if !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()) => stem,
            _ => &name,
        };
        let renamed = format!("{stem}-seed{seed}");
        self.out.set_file_name(renamed);
    }

    fn from_table(table: toml::Table, origin: &str) -> Result<Self> {
        let c = VoConfig::deserialize(toml::Value::Table(table))
            .with_context(|| format!("config {origin}"))?;
        c.check().with_context(|| format!("config {origin}"))?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a VoConfig always serialises")
    }

    fn check(&self) -> Result<()> {
        let t = &self.train;
        anyhow::ensure!(t.batch >= 1, "train.batch must be at least 1");
        anyhow::ensure!(t.epochs >= 1, "train.epochs must be at least 1");
        anyhow::ensure!(t.lr > 0.0 && t.lr.is_finite(), "train.lr must be positive");
        anyhow::ensure!(
            t.head_lr_scale > 0.0 && t.head_lr_scale.is_finite(),
            "train.head_lr_scale must be positive"
        );
        anyhow::ensure!(
            t.checkpoint_every >= 1,
            "train.checkpoint_every must be at least 1"
        );
        anyhow::ensure!(self.model.width >= 1, "model.width must be at least 1");
        for (name, w) in [
            ("loss.distill", self.loss.distill),
            ("loss.label_l1", self.loss.label_l1),
        ] {
            anyhow::ensure!(
                w >= 0.0 && w.is_finite(),
                "{name} must be a finite weight >= 0 (got {w})"
            );
        }
        for (name, b) in [
            ("lateral", self.model.bins.lateral),
            ("forward", self.model.bins.forward),
            ("yaw", self.model.bins.yaw),
        ] {
            anyhow::ensure!(
                b.n >= 2 && b.hi > b.lo,
                "model.bins.{name}: need n >= 2 and hi > lo (got n {}, [{}, {}])",
                b.n,
                b.lo,
                b.hi
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_and_bad_values_are_rejected() {
        let e = VoConfig::from_toml("dataset = 'd'\nout = 'o'\nbatchsize = 3\n", "t").unwrap_err();
        assert!(format!("{e:#}").contains("batchsize"), "{e:#}");
        let e =
            VoConfig::from_toml("dataset = 'd'\nout = 'o'\n[train]\nbatch = 0\n", "t").unwrap_err();
        assert!(format!("{e:#}").contains("batch"), "{e:#}");
        let e = VoConfig::from_toml("dataset = 'd'\nout = 'o'\n[model]\ninput = 'rgbx'\n", "t")
            .unwrap_err();
        assert!(format!("{e:#}").contains("rgbx"), "{e:#}");
        let e = VoConfig::from_toml("dataset = 'd'\nout = 'o'\n[loss]\nlabel_l1 = -1.0\n", "t")
            .unwrap_err();
        assert!(format!("{e:#}").contains("label_l1"), "{e:#}");
    }

    /// An overlay changes only its keys (tables merge), its base is found relative to it, and
    /// an unknown key in the overlay or a `--set` is refused naming the key and the files.
    #[test]
    fn overlays_merge_on_their_base_and_unknown_keys_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, text).unwrap();
            p
        };
        write(
            "base.toml",
            "dataset = 'd'\nout = 'runs/a-seed0'\n[model]\nwidth = 8\n[train]\nlr = 0.5\nbatch = 4\n",
        );
        let over = write(
            "sub/over.toml",
            "base = '../base.toml'\n[train]\nbatch = 2\n",
        );
        let c = VoConfig::load(&over).unwrap();
        assert_eq!((c.model.width, c.train.lr, c.train.batch), (8, 0.5, 2));
        let set = |a: &str| overlay::parse_set(a).unwrap();
        let c = VoConfig::load_with(&over, &[set("train.lr=1e-4"), set("out=runs/b")]).unwrap();
        assert_eq!((c.train.lr, c.out.clone()), (1e-4, PathBuf::from("runs/b")));
        let bad = write(
            "sub/bad.toml",
            "base = '../base.toml'\n[train]\nbatchsize = 2\n",
        );
        let e = format!("{:#}", VoConfig::load(&bad).unwrap_err());
        assert!(e.contains("batchsize") && e.contains("bad.toml"), "{e}");
        let e = format!(
            "{:#}",
            VoConfig::load_with(&over, &[set("train.lrr=1")]).unwrap_err()
        );
        assert!(e.contains("lrr"), "{e}");
        assert!(overlay::parse_set("train.lr").is_err());
        let looped = write("loop.toml", "base = 'loop.toml'\n");
        assert!(format!("{:#}", VoConfig::load(&looped).unwrap_err()).contains("loops"));
    }

    /// `--seed N` renames the run folder: a trailing `-seed<K>` is replaced, else appended.
    #[test]
    fn reseed_names_the_run_folder_after_the_seed() {
        let mut c =
            VoConfig::from_toml("dataset = 'd'\nout = 'runs/vo-cpu-floor-seed0'\n", "t").unwrap();
        c.reseed(1);
        assert_eq!(
            (c.train.seed, c.out.clone()),
            (1, PathBuf::from("runs/vo-cpu-floor-seed1"))
        );
        let mut c = VoConfig::from_toml("dataset = 'd'\nout = 'runs/vo-cpu'\n", "t").unwrap();
        c.reseed(12);
        assert_eq!(c.out, PathBuf::from("runs/vo-cpu-seed12"));
    }
}
