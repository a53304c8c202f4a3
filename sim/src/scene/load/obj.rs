//! Wavefront OBJ + MTL to [`Scene`] via `tobj` (triangulated, single index): Kd colours and
//! map_Kd textures relative to their MTL file; OBJ's bottom-left UV origin is flipped to ours.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{Vec2, Vec3};

use super::{decode_texture, read_file, UpAxis};
use crate::scene::{Material, Mesh, Scene};
use crate::SimError;

/// One loaded MTL library: its directory (textures resolve against it) and material count.
struct MtlLib {
    dir: PathBuf,
    file: PathBuf,
    count: usize,
}

pub(super) fn load_obj(path: &Path, up: UpAxis) -> Result<Scene, SimError> {
    // Lossy so stray Latin-1 comments do not reject a file; tobj then sees valid UTF-8.
    let text = String::from_utf8_lossy(&read_file(path)?).into_owned();
    prescan(&text).map_err(|m| SimError::file(path, m))?;
    let obj_dir = path.parent().unwrap_or(Path::new("")).to_path_buf();

    // tobj reports only an error kind for a bad MTL; remember which file failed and why.
    let mtl_error: RefCell<Option<SimError>> = RefCell::new(None);
    let libs: RefCell<Vec<MtlLib>> = RefCell::new(Vec::new());
    let load_mtl = |rel: &Path| {
        let file = obj_dir.join(rel);
        let fail = |e: SimError| {
            mtl_error.borrow_mut().get_or_insert(e);
            Err(tobj::LoadError::OpenFileFailed)
        };
        let bytes = match std::fs::read(&file) {
            Ok(b) => b,
            Err(e) => {
                let msg = format!(
                    "cannot read the material library referenced by {}: {e}",
                    path.display()
                );
                return fail(SimError::file(&file, msg));
            }
        };
        let mtl = String::from_utf8_lossy(&bytes).into_owned();
        if let Err(m) = prescan_mtl(&mtl) {
            return fail(SimError::file(&file, m));
        }
        match tobj::load_mtl_buf(&mut mtl.as_bytes()) {
            Ok(r) => {
                let dir = file.parent().unwrap_or(Path::new("")).to_path_buf();
                libs.borrow_mut().push(MtlLib {
                    dir,
                    file: file.clone(),
                    count: r.0.len(),
                });
                Ok(r)
            }
            Err(e) => fail(SimError::file(&file, format!("malformed MTL: {e}"))),
        }
    };
    // tobj's optional features (merging, reordering) add fields; keep their defaults.
    #[allow(clippy::needless_update)]
    let opts = tobj::LoadOptions {
        single_index: true,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let loaded = tobj::load_obj_buf(&mut text.as_bytes(), &opts, load_mtl);
    if let Some(e) = mtl_error.into_inner() {
        return Err(e);
    }
    let (models, materials) =
        loaded.map_err(|e| SimError::file(path, format!("malformed OBJ: {e}")))?;
    let materials =
        materials.map_err(|e| SimError::file(path, format!("material library: {e}")))?;

    let mut scene = Scene {
        name: path.display().to_string(),
        ..Default::default()
    };
    let libs = libs.into_inner();
    let mut mat_map: HashMap<Option<usize>, usize> = HashMap::new();
    let mut tex_map: HashMap<PathBuf, usize> = HashMap::new();
    for model in &models {
        let m = &model.mesh;
        if m.indices.is_empty() {
            continue;
        }
        let n = m.positions.len() / 3;
        let mut positions = Vec::with_capacity(n);
        for (i, p) in m.positions.chunks_exact(3).enumerate() {
            let p = Vec3::new(p[0], p[1], p[2]);
            if !p.is_finite() {
                return Err(SimError::file(
                    path,
                    format!(
                        "object '{}' vertex {i} has a non-finite position {p}",
                        model.name
                    ),
                ));
            }
            positions.push(up.to_y_up(p));
        }
        let uvs: Vec<Vec2> = if m.texcoords.is_empty() {
            Vec::new()
        } else if m.texcoords.len() == 2 * n {
            // OBJ puts v = 0 at the image bottom; ours is at the top.
            m.texcoords
                .chunks_exact(2)
                .map(|t| Vec2::new(t[0], 1.0 - t[1]))
                .collect()
        } else {
            let msg = format!(
                "object '{}' mixes faces with and without texture coordinates",
                model.name
            );
            return Err(SimError::file(path, msg));
        };
        if let Some(i) = uvs.iter().position(|t| !t.is_finite()) {
            return Err(SimError::file(
                path,
                format!("object '{}' vertex {i} has a non-finite UV", model.name),
            ));
        }
        let indices: Vec<[u32; 3]> = m
            .indices
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect();
        let material = match mat_map.get(&m.material_id) {
            Some(&i) => i,
            None => {
                let mat = make_material(
                    path,
                    m.material_id,
                    &materials,
                    &libs,
                    &mut scene,
                    &mut tex_map,
                )?;
                scene.materials.push(mat);
                mat_map.insert(m.material_id, scene.materials.len() - 1);
                scene.materials.len() - 1
            }
        };
        scene.meshes.push(Mesh {
            name: model.name.clone(),
            positions,
            uvs,
            indices,
            material,
        });
    }
    Ok(scene)
}

/// Builds a scene material from tobj's (None or an unknown `usemtl` name = plain white).
fn make_material(
    obj_path: &Path,
    id: Option<usize>,
    materials: &[tobj::Material],
    libs: &[MtlLib],
    scene: &mut Scene,
    tex_map: &mut HashMap<PathBuf, usize>,
) -> Result<Material, SimError> {
    let Some((id, mat)) = id.and_then(|i| materials.get(i).map(|m| (i, m))) else {
        return Ok(Material {
            name: "default".into(),
            base_color: [1.0; 3],
            texture: None,
        });
    };
    let kd = mat.diffuse.unwrap_or([1.0; 3]);
    if kd.iter().any(|c| !c.is_finite()) {
        return Err(SimError::file(
            obj_path,
            format!("material '{}' has a non-finite Kd {kd:?}", mat.name),
        ));
    }
    let base_color = kd.map(|c| c.clamp(0.0, 1.0));
    let mut texture = None;
    if let Some(spec) = &mat.diffuse_texture {
        // Materials are numbered in library order; find the library this one came from.
        let mut first = 0;
        let lib = libs.iter().find(|l| {
            first += l.count;
            id < first
        });
        let Some(lib) = lib else {
            let msg = format!("material '{}' comes from no known library", mat.name);
            return Err(SimError::file(obj_path, msg));
        };
        let file = lib.dir.join(texture_file_name(spec));
        texture = Some(match tex_map.get(&file) {
            Some(&t) => t,
            None => {
                let bytes = std::fs::read(&file).map_err(|e| {
                    let msg = format!(
                        "cannot read texture of material '{}' in {}: {e}",
                        mat.name,
                        lib.file.display()
                    );
                    SimError::file(&file, msg)
                })?;
                scene.textures.push(decode_texture(&bytes, &file)?);
                tex_map.insert(file, scene.textures.len() - 1);
                scene.textures.len() - 1
            }
        });
    }
    Ok(Material {
        name: mat.name.clone(),
        base_color,
        texture,
    })
}

/// The file part of a `map_Kd` statement: options such as `-s 1 1 1` precede the name, and
/// Windows exporters write backslashes.
fn texture_file_name(spec: &str) -> String {
    let name = if spec.starts_with('-') {
        spec.split_whitespace().last().unwrap_or(spec)
    } else {
        spec
    };
    name.replace('\\', "/")
}

/// Checks every face index before tobj sees it: tobj computes `index * 2` unchecked, which
/// overflows (panics in debug) on hostile values. Also rejects index 0, which OBJ forbids.
fn prescan(text: &str) -> Result<(), String> {
    let total = |key: &str| {
        text.lines()
            .filter(|l| l.split_whitespace().next() == Some(key))
            .count()
    };
    let totals = [total("v"), total("vt"), total("vn")];
    let mut seen = [0usize; 3];
    for (ln, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => seen[0] += 1,
            Some("vt") => seen[1] += 1,
            Some("vn") => seen[2] += 1,
            Some("f") | Some("l") => {
                for corner in words {
                    for (k, part) in corner.split('/').enumerate().take(3) {
                        if part.is_empty() {
                            continue;
                        }
                        let kind = ["vertex", "texture coordinate", "normal"][k];
                        let i: i64 = part
                            .parse()
                            .map_err(|_| format!("line {}: bad face index '{part}'", ln + 1))?;
                        let ok = if i > 0 {
                            i as u64 <= totals[k] as u64
                        } else {
                            i < 0 && i.unsigned_abs() <= seen[k] as u64
                        };
                        if !ok {
                            return Err(format!(
                                "line {}: face refers to {kind} {i} but the file has {} (indices out of range)",
                                ln + 1,
                                totals[k]
                            ));
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// tobj unwraps colour statements with fewer than three numbers; reject them with a message.
fn prescan_mtl(text: &str) -> Result<(), String> {
    for (ln, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        if let Some(key @ ("Ka" | "Kd" | "Ks" | "Ke")) = words.next() {
            if words.count() < 3 {
                return Err(format!("line {}: '{key}' needs three numbers", ln + 1));
            }
        }
    }
    Ok(())
}
