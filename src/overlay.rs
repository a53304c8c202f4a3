//! Configs as a base plus overlays, for the VO's run configs and the policy's alike: a file may
//! say `base = "../cpu.toml"` (relative to the file) and give only the keys it changes; tables
//! merge recursively, other values (arrays of tables such as a policy's `[[phase]]` included)
//! replace. `unset = ["net.aim"]` removes inherited keys (dotted paths into the base's merged
//! table) before the file's own keys apply: a table the base has and the overlay must not.
//! `--set key=value` overrides apply after the chain.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The merged table of the config at `path` and its `base` chain; `chain` gets every file
/// read, the given one first.
pub fn resolve(path: &Path, chain: &mut Vec<PathBuf>) -> Result<toml::Table> {
    if chain.iter().any(|p| p == path) || chain.len() > 16 {
        bail!("config {}: its `base` chain loops", chain[0].display());
    }
    chain.push(path.to_path_buf());
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading config {}", path.display()))?;
    let mut table: toml::Table =
        toml::from_str(&text).with_context(|| format!("config {}", path.display()))?;
    let unset = table.remove("unset");
    let Some(base) = table.remove("base") else {
        if unset.is_some() {
            bail!("config {}: `unset` needs a `base`", path.display());
        }
        return Ok(table);
    };
    let Some(base) = base.as_str() else {
        bail!(
            "config {}: `base` must be a path (a string)",
            path.display()
        );
    };
    let dir = path.parent().unwrap_or(Path::new(""));
    let mut merged = resolve(&dir.join(base), chain)
        .with_context(|| format!("the base of config {}", path.display()))?;
    for key in unset_keys(unset).with_context(|| format!("config {}", path.display()))? {
        remove(&mut merged, &key)
            .with_context(|| format!("config {}: `unset` {key:?}", path.display()))?;
    }
    merge(&mut merged, table);
    Ok(merged)
}

/// The dotted keys of an `unset = [...]` value.
fn unset_keys(unset: Option<toml::Value>) -> Result<Vec<String>> {
    let Some(unset) = unset else {
        return Ok(Vec::new());
    };
    let Some(keys) = unset.as_array() else {
        bail!("`unset` must be an array of dotted keys, e.g. unset = [\"net.aim\"]");
    };
    keys.iter()
        .map(|k| {
            k.as_str()
                .map(str::to_string)
                .context("`unset` must be an array of dotted keys (strings)")
        })
        .collect()
}

/// Removes the dotted `key` from `table`; an error where the base has no such key.
fn remove(table: &mut toml::Table, key: &str) -> Result<()> {
    let (parts, leaf) = split_key(key)?;
    let mut t = table;
    for p in parts {
        t = t
            .get_mut(p)
            .and_then(toml::Value::as_table_mut)
            .with_context(|| format!("the base has no table `{p}`"))?;
    }
    t.remove(leaf)
        .map(drop)
        .with_context(|| format!("the base has no key `{leaf}` there"))
}

/// A dotted key's tables and its leaf (`train.lr`: `[train]`, `lr`); an error for an empty leaf.
fn split_key(key: &str) -> Result<(Vec<&str>, &str)> {
    let mut parts: Vec<&str> = key.split('.').collect();
    match parts.pop() {
        Some(leaf) if !leaf.is_empty() => Ok((parts, leaf)),
        _ => bail!("empty key"),
    }
}

/// Merges `over` into `base`: tables recursively, any other value replaces.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Sets the dotted `key` (e.g. `train.lr`) to `value`, creating tables on the way.
pub fn set(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let (parts, leaf) = split_key(key)?;
    let mut t = table;
    for p in parts {
        let next = t
            .entry(p)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let Some(inner) = next.as_table_mut() else {
            bail!("`{p}` is not a table");
        };
        t = inner;
    }
    t.insert(leaf.to_string(), value);
    Ok(())
}

/// Parses `key=value` of `--set`: the value as TOML (`1e-4`, `true`, `'adam'`), or as a
/// string when it is not TOML (`runs/x`).
pub fn parse_set(arg: &str) -> Result<(String, toml::Value), String> {
    let (k, v) = arg
        .split_once('=')
        .ok_or_else(|| format!("'{arg}': expected key=value, e.g. train.lr=1e-4"))?;
    let (k, v) = (k.trim(), v.trim());
    if k.is_empty() {
        return Err(format!("'{arg}': empty key"));
    }
    let value = toml::from_str::<toml::Table>(&format!("v = {v}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(v.to_string()));
    Ok((k.to_string(), value))
}
