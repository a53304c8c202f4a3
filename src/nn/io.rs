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
    refuse_unknown(&file, &vars, &ctx())?;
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

/// As [`load_into`], for weights of a smaller network: parameters under one of `new_prefixes`
/// that the file lacks keep their initialisation, and a matrix whose file version has fewer
/// columns gets those as its leading columns and zeros after them (a layer that now reads more inputs, e.g.
/// the policy's LSTM once it reads the AIM's F_a: zero weights on the new inputs leave the
/// loaded network's function unchanged). Returns the names initialised or widened.
pub fn load_into_widening(
    vm: &VarMap,
    weights: &Path,
    what: &str,
    new_prefixes: &[&str],
    dev: &Device,
) -> Result<Vec<String>> {
    let ctx = || format!("loading {what} {}", weights.display());
    let file = candle_core::safetensors::load(weights, dev).with_context(ctx)?;
    let vars = vm.data().lock().expect("var map lock");
    refuse_unknown(&file, &vars, &ctx())?;
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut changed = vec![];
    for name in names {
        let var = &vars[name];
        let Some(t) = file.get(name) else {
            if new_prefixes.iter().any(|p| name.starts_with(p)) {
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

/// Fails where the file holds a tensor the network has no variable for: weights of another
/// config (e.g. a policy that reads the collision bit loaded into one that does not) would
/// otherwise lose part of their function without a word.
fn refuse_unknown(
    file: &std::collections::HashMap<String, candle_core::Tensor>,
    vars: &std::collections::HashMap<String, candle_core::Var>,
    ctx: &str,
) -> Result<()> {
    let mut extra: Vec<&String> = file.keys().filter(|k| !vars.contains_key(*k)).collect();
    if extra.is_empty() {
        return Ok(());
    }
    extra.sort();
    bail!(
        "{ctx}: the file has tensors the config's network lacks: {} (another config's weights?)",
        extra
            .iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    )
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Tensor;

    fn map(vars: &[(&str, Vec<usize>)]) -> VarMap {
        let vm = VarMap::new();
        for (name, dims) in vars {
            vm.get(
                dims.as_slice(),
                name,
                candle_nn::Init::Const(7.0),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
        }
        vm
    }

    fn value(vm: &VarMap, name: &str) -> Vec<f32> {
        vm.data().lock().unwrap()[name]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// The same network loads; a network missing one of the file's tensors, or with one the
    /// file lacks, is refused with the tensor named; widening keeps the fresh tensors under
    /// the named prefixes and pads the widened matrix with zero columns.
    #[test]
    fn loading_names_what_does_not_fit_and_widening_pads_with_zeros() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("w.safetensors");
        let saved = map(&[("a", vec![2, 2]), ("b", vec![3])]);
        saved.data().lock().unwrap()["a"]
            .set(&Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap())
            .unwrap();
        saved.save(&file).unwrap();

        let same = map(&[("a", vec![2, 2]), ("b", vec![3])]);
        load_into(&same, &file, "w", &Device::Cpu).unwrap();
        assert_eq!(value(&same, "a"), vec![1.0, 2.0, 3.0, 4.0]);

        let fewer = map(&[("a", vec![2, 2])]);
        let e = load_into(&fewer, &file, "w", &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("lacks: b"), "{e:#}");
        let more = map(&[("a", vec![2, 2]), ("b", vec![3]), ("c", vec![1])]);
        let e = load_into(&more, &file, "w", &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("no tensor 'c'"), "{e:#}");

        let wider = map(&[("a", vec![2, 3]), ("b", vec![3]), ("new.x", vec![1])]);
        let changed = load_into_widening(&wider, &file, "w", &["new."], &Device::Cpu).unwrap();
        assert_eq!(changed, vec!["a".to_string(), "new.x".to_string()]);
        assert_eq!(value(&wider, "a"), vec![1.0, 2.0, 0.0, 3.0, 4.0, 0.0]);
        assert_eq!(
            value(&wider, "new.x"),
            vec![7.0],
            "keeps its initialisation"
        );
        let e = load_into_widening(&more, &file, "w", &["new."], &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("no tensor 'c'"), "{e:#}");
        let e = load_into_widening(&fewer, &file, "w", &["new."], &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("lacks: b"), "{e:#}");
    }
}
