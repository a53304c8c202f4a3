//! Scenes by name: `train/5`, `val/3`, `test/0` for the procedural apartments, or a path to a
//! user's `.glb`/`.gltf`/`.obj` mesh.

use anyhow::{Context, Result};
use sim::scene::apartment::{split_scene, Split};
use sim::scene::load::{load_scene, LoadOptions, UpAxis};
use sim::scene::Scene;
use std::path::Path;

/// Loads a scene from a split/index name or a mesh path (`z_up` for meshes authored z-up).
pub fn load(spec: &str, z_up: bool) -> Result<Scene> {
    if let Some((split, index)) = spec.split_once('/') {
        if let (Ok(split), Ok(index)) = (Split::parse(split), index.parse::<usize>()) {
            return split_scene(split, index).with_context(|| format!("scene '{spec}'"));
        }
    }
    let path = Path::new(spec);
    if !path.exists() {
        anyhow::bail!(
            "scene '{spec}': neither a split/index such as val/3 nor an existing mesh file"
        );
    }
    let opts = LoadOptions {
        up: if z_up { UpAxis::Z } else { UpAxis::Y },
    };
    Ok(load_scene(path, &opts)?)
}
