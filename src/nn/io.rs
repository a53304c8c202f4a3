//! Parameters on disk: safetensors files read into and written from a candle `VarMap`, with
//! errors that name the file and the tensor that does not fit.

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use std::path::Path;

/// Sets every variable of `vm` from the safetensors file `weights` (f32, or f16 as shipped under
/// `assets/`: converted to each variable's dtype). `what` names the weights in errors.
pub fn load_into(vm: &VarMap, weights: &Path, what: &str, dev: &Device) -> Result<()> {
    let ctx = || format!("loading {what} {}", weights.display());
    let file = candle_core::safetensors::load(weights, dev).with_context(ctx)?;
    let vars = vm.data().lock().expect("var map lock");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let t = file.get(name).with_context(|| {
            format!("{}: no tensor '{name}' (another config's weights?)", ctx())
        })?;
        let var = &vars[name];
        if t.dims() != var.dims() {
            bail!(
                "{}: '{name}' is {:?}, the config's network wants {:?} (another config's weights?)",
                ctx(),
                t.dims(),
                var.dims()
            );
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// The parameters by name, for an optimiser (the map's order; optimisers sort if they need to).
pub fn named_vars(vm: &VarMap) -> Vec<(String, candle_core::Var)> {
    vm.data()
        .lock()
        .expect("var map lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// Writes the parameters as f16 safetensors: half the size of training's f32 checkpoints, for
/// the weights shipped under `assets/` ([`load_into`] reads both).
pub fn save_f16(vm: &VarMap, path: &Path) -> Result<()> {
    let vars = vm.data().lock().expect("var map lock");
    let mut map = std::collections::HashMap::new();
    for (name, var) in vars.iter() {
        map.insert(name.clone(), var.as_tensor().to_dtype(DType::F16)?);
    }
    candle_core::safetensors::save(&map, path)
        .with_context(|| format!("writing {}", path.display()))
}
