//! Writes a [`Scene`] as Wavefront OBJ + MTL + one PNG per texture, so any mesh viewer
//! (Blender, MeshLab) opens it and [`load_scene`](super::load::load_scene) reads it back.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::Scene;
use crate::SimError;

/// Writes `x.obj`, `x.mtl` beside it and `x_tex{i}.png` for each texture. Positions are written
/// as they are (habitat y-up, which is also OBJ's usual convention); v is flipped because OBJ
/// puts v = 0 at the image bottom.
pub fn export_obj(scene: &Scene, obj_path: &Path) -> Result<(), SimError> {
    scene.validate()?;
    let stem = obj_path
        .file_stem()
        .and_then(|s| s.to_str())
        .ok_or_else(|| SimError::file(obj_path, "the output path needs a UTF-8 file name"))?;
    let dir = obj_path.parent().unwrap_or(Path::new("")).to_path_buf();
    let mtl_name = format!("{stem}.mtl");
    let tex_names: Vec<String> = (0..scene.textures.len())
        .map(|i| format!("{stem}_tex{i}.png"))
        .collect();

    for (t, name) in scene.textures.iter().zip(&tex_names) {
        let png = dir.join(name);
        let img = image::RgbImage::from_raw(t.width, t.height, t.rgb.clone())
            .ok_or_else(|| SimError::file(&png, "texture size does not match its pixel data"))?;
        img.save_with_format(&png, image::ImageFormat::Png)
            .map_err(|e| SimError::file(&png, format!("cannot write PNG: {e}")))?;
    }

    let mat_names = material_names(scene);
    let mtl_path = dir.join(&mtl_name);
    write_text(&mtl_path, |w| {
        writeln!(
            w,
            "# {} materials exported by uvonav",
            scene.materials.len()
        )?;
        for (m, name) in scene.materials.iter().zip(&mat_names) {
            let [r, g, b] = m.base_color;
            writeln!(
                w,
                "\nnewmtl {name}\nKa 0 0 0\nKd {r} {g} {b}\nKs 0 0 0\nd 1\nillum 1"
            )?;
            if let Some(t) = m.texture {
                writeln!(w, "map_Kd {}", tex_names[t])?;
            }
        }
        Ok(())
    })?;

    write_text(obj_path, |w| {
        writeln!(
            w,
            "# scene '{}' exported by uvonav: {} triangles",
            one_line(&scene.name),
            scene.triangle_count()
        )?;
        writeln!(w, "mtllib {mtl_name}")?;
        // OBJ indices are 1-based and global across the file.
        let (mut v_base, mut vt_base) = (1usize, 1usize);
        for (mi, mesh) in scene.meshes.iter().enumerate() {
            let name = one_line(&mesh.name);
            writeln!(
                w,
                "o {}",
                if name.trim().is_empty() {
                    format!("mesh{mi}")
                } else {
                    name
                }
            )?;
            writeln!(w, "usemtl {}", mat_names[mesh.material])?;
            for p in &mesh.positions {
                writeln!(w, "v {} {} {}", p.x, p.y, p.z)?;
            }
            let has_uv = !mesh.uvs.is_empty();
            for uv in &mesh.uvs {
                writeln!(w, "vt {} {}", uv.x, 1.0 - uv.y)?;
            }
            for t in &mesh.indices {
                let [a, b, c] = t.map(|i| i as usize);
                if has_uv {
                    let (va, vb, vc) = (a + v_base, b + v_base, c + v_base);
                    let (ta, tb, tc) = (a + vt_base, b + vt_base, c + vt_base);
                    writeln!(w, "f {va}/{ta} {vb}/{tb} {vc}/{tc}")?;
                } else {
                    writeln!(w, "f {} {} {}", a + v_base, b + v_base, c + v_base)?;
                }
            }
            v_base += mesh.positions.len();
            vt_base += mesh.uvs.len();
        }
        Ok(())
    })
}

/// MTL names must be single words and unique; keep the scene's name where it already is one.
fn material_names(scene: &Scene) -> Vec<String> {
    let mut used = HashSet::new();
    scene
        .materials
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let clean: String = m
                .name
                .chars()
                .map(|c| {
                    if c.is_whitespace() || c.is_control() {
                        '_'
                    } else {
                        c
                    }
                })
                .collect();
            let name = if clean.is_empty() || used.contains(&clean) {
                format!("material{i}")
            } else {
                clean
            };
            // A generated name can itself collide with a user's name; suffix until unique.
            let mut unique = name.clone();
            let mut k = 1;
            while !used.insert(unique.clone()) {
                unique = format!("{name}_{k}");
                k += 1;
            }
            unique
        })
        .collect()
}

/// Object names and comments must stay on one line.
fn one_line(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect()
}

fn write_text(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), SimError> {
    let io_err = |e| SimError::io(PathBuf::from(path), e);
    let mut w = BufWriter::new(File::create(path).map_err(io_err)?);
    body(&mut w).map_err(io_err)?;
    w.flush().map_err(io_err)
}

#[cfg(test)]
mod tests {
    use glam::{Vec2, Vec3};

    use super::*;
    use crate::scene::load::{load_scene, LoadOptions};
    use crate::scene::{Material, Mesh, Texture};

    /// Two meshes: a textured quad (3x2 texture) and an untextured triangle without UVs.
    fn small_scene() -> Scene {
        let quad = Mesh {
            name: "floor quad".into(),
            positions: vec![
                Vec3::ZERO,
                Vec3::new(1.5, 0.0, 0.0),
                Vec3::new(1.5, 0.0, -2.25),
                Vec3::new(0.0, 0.0, -2.25),
            ],
            uvs: vec![
                Vec2::new(0.0, 0.0),
                Vec2::new(3.0, 0.0),
                Vec2::new(3.0, 0.125),
                Vec2::new(0.0, 0.125),
            ],
            indices: vec![[0, 1, 2], [0, 2, 3]],
            material: 0,
        };
        let tri = Mesh {
            name: "wall".into(),
            positions: vec![
                Vec3::new(0.1, 0.2, 0.3),
                Vec3::new(-1.0, 2.5, 0.3),
                Vec3::new(0.1, 2.5, -1e-3),
            ],
            uvs: vec![],
            indices: vec![[0, 2, 1]],
            material: 1,
        };
        let rgb: Vec<u8> = (0..18).map(|i| (i * 14) as u8).collect();
        Scene {
            name: "hand built".into(),
            meshes: vec![quad, tri],
            materials: vec![
                Material {
                    name: "wood floor".into(),
                    base_color: [0.9, 0.8, 0.7],
                    texture: Some(0),
                },
                Material {
                    name: "paint".into(),
                    base_color: [0.2, 0.4, 0.6],
                    texture: None,
                },
            ],
            textures: vec![Texture {
                width: 3,
                height: 2,
                rgb,
            }],
        }
    }

    /// Every triangle corner as (position, uv, material), in file order.
    fn corners(s: &Scene) -> Vec<(Vec3, Vec2, usize)> {
        let mut out = Vec::new();
        for m in &s.meshes {
            for &i in m.indices.iter().flatten() {
                out.push((
                    m.positions[i as usize],
                    m.uvs.get(i as usize).copied().unwrap_or(Vec2::ZERO),
                    m.material,
                ));
            }
        }
        out
    }

    #[test]
    fn exported_obj_loads_back_with_same_triangles_uvs_and_texture_pixels() {
        let dir = tempfile::tempdir().unwrap();
        let obj = dir.path().join("x.obj");
        let scene = small_scene();
        export_obj(&scene, &obj).unwrap();
        assert!(dir.path().join("x.mtl").exists() && dir.path().join("x_tex0.png").exists());

        let back = load_scene(&obj, &LoadOptions::default()).unwrap();
        assert_eq!(back.triangle_count(), scene.triangle_count());
        let (want, got) = (corners(&scene), corners(&back));
        for ((p0, uv0, m0), (p1, uv1, m1)) in want.iter().zip(&got) {
            assert!(
                (*p0 - *p1).abs().max_element() < 1e-5,
                "position {p0} came back as {p1}"
            );
            assert!(
                (*uv0 - *uv1).abs().max_element() < 1e-6,
                "uv {uv0} came back as {uv1}"
            );
            let (a, b) = (&scene.materials[*m0], &back.materials[*m1]);
            assert_eq!(a.base_color, b.base_color);
            match (a.texture, b.texture) {
                (Some(ta), Some(tb)) => assert_eq!(scene.textures[ta], back.textures[tb]),
                (None, None) => {}
                other => panic!("texture references differ: {other:?}"),
            }
        }
        assert!(
            back.meshes[1].uvs.is_empty(),
            "a mesh without UVs stays without UVs"
        );
    }

    #[test]
    fn material_names_become_unique_single_words() {
        let mut s = small_scene();
        s.materials[1].name = "wood_floor".into();
        s.materials.push(Material {
            name: String::new(),
            base_color: [1.0; 3],
            texture: None,
        });
        assert_eq!(
            material_names(&s),
            vec!["wood_floor", "material1", "material2"]
        );
    }

    #[test]
    fn exporting_an_invalid_scene_is_an_error() {
        let mut s = small_scene();
        s.meshes[0].indices.push([0, 1, 9]);
        let dir = tempfile::tempdir().unwrap();
        assert!(export_obj(&s, &dir.path().join("bad.obj")).is_err());
    }
}
