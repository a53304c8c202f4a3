//! The run configuration of `uvonav train-vo` (TOML, unknown keys rejected). The resolved config
//! is written beside the checkpoints, so a run folder says exactly what produced it.

use super::loss::LossConfig;
use super::net::NetConfig;
use super::optim::OptimizerKind;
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
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let c: VoConfig = toml::from_str(text).with_context(|| format!("config {origin}"))?;
        c.check().with_context(|| format!("config {origin}"))?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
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
    fn shipped_configs_parse_and_round_trip() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut paths = vec![root.join("paper.toml"), root.join("cpu.toml")];
        let listing = |dir: &str| -> Vec<PathBuf> {
            let mut v: Vec<PathBuf> = std::fs::read_dir(root.join(dir))
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            v.sort();
            v
        };
        let table = listing("table3");
        assert_eq!(
            table.len(),
            7,
            "six Table III rows and the supervised baseline"
        );
        paths.extend(table);
        let baselines = listing("baselines");
        assert_eq!(
            baselines.len(),
            3,
            "the CPU profile's two baselines and the distilled profile's regression head"
        );
        paths.extend(baselines);
        // The second pass: distilled from the teacher file, the CPU profile's schedule.
        let distilled = VoConfig::load(&root.join("cpu-distilled.toml")).unwrap();
        let cpu = VoConfig::load(&root.join("cpu.toml")).unwrap();
        assert_eq!(distilled.train.supervision, Supervision::Distilled);
        assert!(distilled.train.teacher.is_some() && distilled.loss.distill > 0.0);
        assert_eq!(distilled.train.epochs, cpu.train.epochs);
        paths.push(root.join("cpu-distilled.toml"));
        // Second seeds: the same schedules as cpu.toml, cpu-distilled.toml and their regression
        // baselines, seed 1.
        let seeds = listing("seeds");
        assert_eq!(
            seeds.len(),
            4,
            "a second seed of each head of both CPU-profile passes"
        );
        for p in &seeds {
            let c = VoConfig::load(p).unwrap();
            assert_eq!(c.train.seed, 1, "{}", p.display());
            let cpu = VoConfig::load(&root.join("cpu.toml")).unwrap();
            assert_eq!(c.train.epochs, cpu.train.epochs, "{}", p.display());
        }
        paths.extend(seeds);
        // The CPU profile has the floor under the LM volumes' spread; the ablations are the same
        // schedule without it (seeds 0 and 1).
        assert!(cpu.loss.volume_std_weight > 0.0 && cpu.loss.volume_std_floor_bins > 0.0);
        let ablations = listing("ablations");
        assert_eq!(
            ablations.len(),
            2,
            "the CPU profile without the floor, two seeds"
        );
        for p in &ablations {
            let c = VoConfig::load(p).unwrap();
            assert_eq!(c.loss.volume_std_weight, 0.0, "{}", p.display());
            assert_eq!(c.train.epochs, cpu.train.epochs, "{}", p.display());
        }
        paths.extend(ablations);
        // Experiments: the CPU profile with one change each, parsed and round-tripped like the rest.
        let experiments = listing("experiments");
        assert!(!experiments.is_empty());
        for p in &experiments {
            let c = VoConfig::load(p).unwrap();
            // `-half`: half the schedule, said in the file's header.
            let half = p.to_string_lossy().ends_with("-half.toml");
            let epochs = if half {
                cpu.train.epochs / 2
            } else {
                cpu.train.epochs
            };
            assert_eq!(c.train.epochs, epochs, "{}", p.display());
            assert_ne!(
                c.out,
                cpu.out,
                "{} writes over the CPU profile's run",
                p.display()
            );
        }
        paths.extend(experiments);
        for p in paths {
            let c = VoConfig::load(&p).unwrap();
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            // Only the file named as the baseline may read true poses.
            let baseline = name.starts_with("supervised-baseline");
            assert_eq!(
                c.train.supervision == Supervision::SupervisedBaseline,
                baseline,
                "{name}"
            );
            let again = VoConfig::from_toml(&c.to_toml(), "round trip").unwrap();
            assert_eq!(c, again);
        }
        let paper =
            VoConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/paper.toml"))
                .unwrap();
        assert_eq!(
            (paper.model.width, paper.train.batch, paper.train.epochs),
            (64, 32, 20)
        );
    }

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
}
