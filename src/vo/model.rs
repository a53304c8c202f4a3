//! CP-Net's weights on disk: building a seeded network, loading and saving its parameters, and
//! [`Weights`], the one loader of a weights file with the run's config and meta beside it.

use super::config::VoConfig;
use super::net::{CpNet, NetConfig};
use crate::nn::init::SeededVarMap;
use anyhow::{bail, Result};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::path::{Path, PathBuf};

/// A fresh network and its parameters, every one drawn from the project's RNG seeded by `seed`
/// and the parameter's name (see [`crate::nn::init`]): the same seed gives the same weights.
pub fn build_net(cfg: &NetConfig, seed: u64, dev: &Device) -> Result<(VarMap, CpNet)> {
    let vm = VarMap::new();
    let backend = SeededVarMap::new(vm.clone(), seed);
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, dev.clone());
    let net = CpNet::new(vb, cfg)?;
    Ok((vm, net))
}

/// Loads weights saved by training (safetensors, f32; or f16 as shipped under `assets/`) into a
/// network built from `cfg`.
pub fn load_net(cfg: &NetConfig, weights: &Path, dev: &Device) -> Result<(VarMap, CpNet)> {
    let (vm, net) = build_net(cfg, 0, dev)?;
    crate::nn::io::load_into(&vm, weights, "VO weights", dev)?;
    Ok((vm, net))
}

pub use crate::nn::io::{named_vars, save_f16};

/// Facts about trained weights that evaluation needs: the frame size and field of view
/// (`meta.json` beside the weights).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct WeightsMeta {
    pub width: usize,
    pub height: usize,
    pub hfov_deg: f32,
}

impl WeightsMeta {
    /// Reads a `meta.json`.
    pub fn load(path: &Path) -> Result<Self> {
        let s = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        serde_json::from_str(&s).map_err(|e| anyhow::anyhow!("parsing {}: {e}", path.display()))
    }
}

/// Trained VO weights with what a command needs to use them: the run's resolved config, its
/// meta, and the network built from them.
pub struct Weights {
    /// The weights file (resolved: absolute or found from the working directory).
    pub file: PathBuf,
    /// The run folder the file sits in (`config.toml`, `meta.json`).
    pub dir: PathBuf,
    pub config: VoConfig,
    pub meta: WeightsMeta,
    pub vars: VarMap,
    pub net: CpNet,
}

impl Weights {
    /// Loads `path` (a weights file, or a run folder holding `model.safetensors`), found from
    /// the working directory or the uvonav home, with the `config.toml` and `meta.json` beside it.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with(path, |_| {})
    }

    /// As [`Weights::load`], with `adjust` applied to the config before the network is built
    /// (e.g. a decoding chosen on the command line).
    pub fn load_with(path: &Path, adjust: impl FnOnce(&mut VoConfig)) -> Result<Self> {
        let found = crate::paths::existing(path, "VO weights").map_err(|e| {
            anyhow::anyhow!("{e} (train them with `uvonav train-vo`, or pass --weights)")
        })?;
        let file = if found.is_dir() {
            found.join("model.safetensors")
        } else {
            found
        };
        let dir = file
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        for need in ["model.safetensors", "config.toml", "meta.json"] {
            let p = if need == "model.safetensors" {
                file.clone()
            } else {
                dir.join(need)
            };
            if !p.exists() {
                bail!(
                    "{}: no {need} (VO weights are a folder written by `uvonav train-vo` or `uvonav export-vo`)",
                    dir.display()
                );
            }
        }
        let mut config = VoConfig::load(&dir.join("config.toml"))?;
        adjust(&mut config);
        let meta = WeightsMeta::load(&dir.join("meta.json"))?;
        let (vars, net) = load_net(&config.model, &file, &Device::Cpu)?;
        Ok(Self {
            file,
            dir,
            config,
            meta,
            vars,
            net,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> NetConfig {
        NetConfig {
            width: 8,
            head_channels: 16,
            ..NetConfig::default()
        }
    }

    /// f16 export: `load_net` reads it back into the same network to f16 precision, and weights
    /// of another config (another width) are refused with the parameter's name.
    #[test]
    fn f16_weights_load_back_and_other_configs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = tiny();
        let (vm, _) = build_net(&cfg, 0, &Device::Cpu).unwrap();
        let path = dir.path().join("m.safetensors");
        save_f16(&vm, &path).unwrap();
        let (back, _) = load_net(&cfg, &path, &Device::Cpu).unwrap();
        let (a, b) = (vm.data().lock().unwrap(), back.data().lock().unwrap());
        assert_eq!(a.len(), b.len());
        for (name, v) in a.iter() {
            let w = &b[name];
            assert_eq!(w.dtype(), DType::F32, "{name}");
            let err = crate::ops::max_abs_diff(v.as_tensor(), w.as_tensor());
            let scale = v.as_tensor().abs().unwrap().max_all().unwrap();
            let scale = scale.to_scalar::<f32>().unwrap();
            assert!(err <= scale * 1e-3, "{name}: f16 round trip off by {err}");
        }
        let wider = NetConfig { width: 16, ..cfg };
        let e = load_net(&wider, &path, &Device::Cpu).err().unwrap();
        assert!(format!("{e:#}").contains("another config"), "{e:#}");
    }

    /// The same seed builds the same parameters; another seed other ones.
    #[test]
    fn build_net_is_seeded() {
        let params = |seed| {
            let (vm, _) = build_net(&tiny(), seed, &Device::Cpu).unwrap();
            let vars = vm.data().lock().unwrap();
            let mut names: Vec<_> = vars.keys().cloned().collect();
            names.sort();
            names
                .iter()
                .flat_map(|n| {
                    let t = vars[n].as_tensor().flatten_all().unwrap();
                    t.to_vec1::<f32>().unwrap()
                })
                .collect::<Vec<f32>>()
        };
        let (a, b, c) = (params(3), params(3), params(4));
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    /// The shipped weights load from their folder or their file, with config and meta.
    #[test]
    fn shipped_weights_load_from_folder_or_file() {
        let w = Weights::load(Path::new("assets/vo/cpu")).unwrap();
        assert!(w.file.ends_with("assets/vo/cpu/model.safetensors"));
        assert_eq!((w.meta.width, w.meta.height), (64, 64));
        let f = Weights::load(Path::new("assets/vo/cpu/model.safetensors")).unwrap();
        assert_eq!(f.config, w.config);
        let e = Weights::load(Path::new("no/such/weights")).err().unwrap();
        assert!(format!("{e:#}").contains("VO weights"), "{e:#}");
    }
}
