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

/// As [`load_into`], for weights of a smaller network: parameters under `new_prefix` that the
/// file lacks keep their initialisation, and a matrix whose file version has fewer columns gets
/// those as its leading columns and zeros after them (a layer that now reads more inputs, e.g.
/// the policy's LSTM once it reads the AIM's F_a: zero weights on the new inputs leave the
/// loaded network's function unchanged). Returns the names initialised or widened.
pub fn load_into_widening(
    vm: &VarMap,
    weights: &Path,
    what: &str,
    new_prefix: &str,
    dev: &Device,
) -> Result<Vec<String>> {
    let ctx = || format!("loading {what} {}", weights.display());
    let file = candle_core::safetensors::load(weights, dev).with_context(ctx)?;
    let vars = vm.data().lock().expect("var map lock");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut changed = vec![];
    for name in names {
        let var = &vars[name];
        let Some(t) = file.get(name) else {
            if name.starts_with(new_prefix) {
                changed.push(name.clone());
                continue;
            }
            bail!("{}: no tensor '{name}' (another config's weights?)", ctx());
        };
        let (have, want) = (t.dims(), var.dims());
        if have == want {
            var.set(&t.to_dtype(var.dtype())?)?;
            continue;
        }
        let widens = have.len() == 2 && want.len() == 2 && have[0] == want[0] && have[1] < want[1];
        if !widens {
            bail!(
                "{}: '{name}' is {have:?}, the config's network wants {want:?} (another config's weights?)",
                ctx()
            );
        }
        let pad = candle_core::Tensor::zeros((want[0], want[1] - have[1]), var.dtype(), dev)?;
        var.set(&candle_core::Tensor::cat(
            &[&t.to_dtype(var.dtype())?, &pad],
            1,
        )?)?;
        changed.push(name.clone());
    }
    Ok(changed)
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
