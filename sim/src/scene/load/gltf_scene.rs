//! glTF 2.0 (`.gltf` JSON or `.glb` binary) to [`Scene`]: the default scene's node tree with
//! transforms applied, triangle primitives (strips and fans converted), base colour and texture.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{Mat4, Vec2, Vec3};
use gltf::mesh::Mode;
use gltf::{Document, Semantic};

use super::gltf_access::{
    check_attribute_indices, check_glb_header, load_buffers, read_accessor, resolve_uri,
    view_bytes, UriSource,
};
use super::{decode_texture, read_file, UpAxis};
use crate::scene::{Material, Mesh, Scene, Texture};
use crate::SimError;

/// Node trees deeper than this are treated as cyclic (the JSON validation does not check cycles).
const MAX_NODE_DEPTH: usize = 256;
/// Node visits allowed in total; the spec forbids shared children, so only a hostile file that
/// shares them (exponential instancing) reaches this.
const MAX_NODE_VISITS: usize = 1 << 20;

pub(super) fn load_gltf(path: &Path, up: UpAxis) -> Result<Scene, SimError> {
    let bytes = read_file(path)?;
    check_glb_header(&bytes).map_err(|m| SimError::file(path, m))?;
    let malformed = |e: gltf::Error| SimError::file(path, format!("malformed glTF: {e}"));
    let raw = gltf::Gltf::from_slice_without_validation(&bytes).map_err(malformed)?;
    check_attribute_indices(raw.document.as_json()).map_err(|m| SimError::file(path, m))?;
    let doc = Document::from_json(raw.document.into_json()).map_err(malformed)?;
    let base_dir = path.parent().unwrap_or(Path::new("")).to_path_buf();
    let buffers = load_buffers(&doc, raw.blob.as_deref(), path, &base_dir)?;
    let mut b = Builder {
        doc: &doc,
        buffers: &buffers,
        path,
        base_dir,
        up,
        scene: Scene {
            name: path.display().to_string(),
            ..Default::default()
        },
        materials: HashMap::new(),
        textures: HashMap::new(),
        visits: 0,
    };
    for root in root_nodes(&doc) {
        b.visit(root, Mat4::IDENTITY, 0)?;
    }
    Ok(b.scene)
}

/// The default scene's roots, else the first scene's, else every node that is nobody's child.
fn root_nodes(doc: &Document) -> Vec<gltf::Node<'_>> {
    if let Some(scene) = doc.default_scene().or_else(|| doc.scenes().next()) {
        return scene.nodes().collect();
    }
    let mut is_child = vec![false; doc.nodes().len()];
    for n in doc.nodes() {
        for c in n.children() {
            is_child[c.index()] = true;
        }
    }
    doc.nodes().filter(|n| !is_child[n.index()]).collect()
}

struct Builder<'a> {
    doc: &'a Document,
    buffers: &'a [Vec<u8>],
    path: &'a Path,
    base_dir: PathBuf,
    up: UpAxis,
    scene: Scene,
    /// glTF material index (None = the spec's default material) -> scene material.
    materials: HashMap<Option<usize>, usize>,
    /// glTF image index -> scene texture.
    textures: HashMap<usize, usize>,
    visits: usize,
}

impl Builder<'_> {
    fn err(&self, msg: String) -> SimError {
        SimError::file(self.path, msg)
    }

    fn visit(&mut self, node: gltf::Node, parent: Mat4, depth: usize) -> Result<(), SimError> {
        if depth > MAX_NODE_DEPTH {
            return Err(self.err(format!(
                "node {} is nested deeper than {MAX_NODE_DEPTH} (a cycle?)",
                node.index()
            )));
        }
        self.visits += 1;
        if self.visits > MAX_NODE_VISITS {
            return Err(self.err(format!(
                "more than {MAX_NODE_VISITS} node instances (shared children?)"
            )));
        }
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        if let Some(mesh) = node.mesh() {
            for prim in mesh.primitives() {
                self.add_primitive(&node, &mesh, &prim, &world)?;
            }
        }
        for child in node.children() {
            self.visit(child, world, depth + 1)?;
        }
        Ok(())
    }

    fn add_primitive(
        &mut self,
        node: &gltf::Node,
        mesh: &gltf::Mesh,
        prim: &gltf::Primitive,
        world: &Mat4,
    ) -> Result<(), SimError> {
        let what = format!("mesh {} primitive {}", mesh.index(), prim.index());
        let mode = prim.mode();
        if matches!(
            mode,
            Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip
        ) {
            // Points and lines have no area: they can neither be seen nor collided with.
            return Ok(());
        }
        let pos_acc = prim
            .get(&Semantic::Positions)
            .ok_or_else(|| self.err(format!("{what} has no POSITION")))?;
        let (pos, dims) = read_accessor(&pos_acc, self.buffers)
            .map_err(|m| self.err(format!("{what} POSITION: {m}")))?;
        if dims != 3 {
            return Err(self.err(format!("{what} POSITION has {dims} components, expected 3")));
        }
        let mut positions = Vec::with_capacity(pos.len() / 3);
        for (i, p) in pos.chunks_exact(3).enumerate() {
            let p = Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32);
            if !p.is_finite() {
                return Err(self.err(format!("{what} vertex {i} has a non-finite position {p}")));
            }
            positions.push(self.up.to_y_up(world.transform_point3(p)));
        }
        let n = positions.len();

        let material = prim.material();
        let tex_set = material
            .pbr_metallic_roughness()
            .base_color_texture()
            .map_or(0, |t| t.tex_coord());
        let uvs = match prim.get(&Semantic::TexCoords(tex_set)) {
            None => Vec::new(),
            Some(acc) => {
                let (uv, dims) = read_accessor(&acc, self.buffers)
                    .map_err(|m| self.err(format!("{what} TEXCOORD_{tex_set}: {m}")))?;
                if dims != 2 || uv.len() != 2 * n {
                    return Err(self.err(format!(
                        "{what} TEXCOORD_{tex_set} has {} values for {n} vertices",
                        uv.len()
                    )));
                }
                // glTF UVs already have v = 0 at the image top, as our textures do.
                let uvs: Vec<Vec2> = uv
                    .chunks_exact(2)
                    .map(|c| Vec2::new(c[0] as f32, c[1] as f32))
                    .collect();
                if let Some(i) = uvs.iter().position(|t| !t.is_finite()) {
                    return Err(
                        self.err(format!("{what} vertex {i} has a non-finite UV {}", uvs[i]))
                    );
                }
                uvs
            }
        };

        let order: Vec<u32> = match prim.indices() {
            None => (0..n as u32).collect(),
            Some(acc) => {
                if !matches!(
                    acc.data_type(),
                    gltf::accessor::DataType::U8
                        | gltf::accessor::DataType::U16
                        | gltf::accessor::DataType::U32
                ) {
                    return Err(self.err(format!(
                        "{what} indices must be unsigned integers, not {:?}",
                        acc.data_type()
                    )));
                }
                let (idx, _) = read_accessor(&acc, self.buffers)
                    .map_err(|m| self.err(format!("{what} indices: {m}")))?;
                idx.into_iter().map(|v| v as u32).collect()
            }
        };
        if let Some(&bad) = order.iter().find(|&&i| i as usize >= n) {
            return Err(self.err(format!("{what} has index {bad} but only {n} vertices")));
        }
        let mut indices = triangles(mode, &order).map_err(|m| self.err(format!("{what}: {m}")))?;
        if world.determinant() < 0.0 {
            // A mirroring transform turns counter-clockwise triangles clockwise; restore them.
            indices.iter_mut().for_each(|t| t.swap(1, 2));
        }
        let material = self.material(&material)?;
        let name = node
            .name()
            .or(mesh.name())
            .map_or_else(|| format!("node{}", node.index()), str::to_string);
        self.scene.meshes.push(Mesh {
            name: format!("{name}/{}", prim.index()),
            positions,
            uvs,
            indices,
            material,
        });
        Ok(())
    }

    fn material(&mut self, m: &gltf::Material) -> Result<usize, SimError> {
        if let Some(&i) = self.materials.get(&m.index()) {
            return Ok(i);
        }
        let pbr = m.pbr_metallic_roughness();
        let [r, g, b, _alpha] = pbr.base_color_factor();
        let texture = match pbr.base_color_texture() {
            Some(info) => Some(self.texture(info.texture().index())?),
            None => None,
        };
        let name = m.name().map_or_else(
            || format!("material{}", m.index().map_or(-1, |i| i as i64)),
            str::to_string,
        );
        let base_color = [r, g, b].map(|c| c.clamp(0.0, 1.0));
        self.scene.materials.push(Material {
            name,
            base_color,
            texture,
        });
        let i = self.scene.materials.len() - 1;
        self.materials.insert(m.index(), i);
        Ok(i)
    }

    /// Loads the image behind glTF texture `tex` (once per image).
    fn texture(&mut self, tex: usize) -> Result<usize, SimError> {
        // Go through the JSON so a texture without a source is an error, not a panic.
        let image_index = self
            .doc
            .as_json()
            .textures
            .get(tex)
            .map(|t| t.source.value());
        let image = image_index
            .and_then(|i| self.doc.images().nth(i))
            .ok_or_else(|| self.err(format!("texture {tex} has no valid image source")))?;
        if let Some(&t) = self.textures.get(&image.index()) {
            return Ok(t);
        }
        let texture = self.decode_image(&image)?;
        self.scene.textures.push(texture);
        let t = self.scene.textures.len() - 1;
        self.textures.insert(image.index(), t);
        Ok(t)
    }

    fn decode_image(&self, image: &gltf::Image) -> Result<Texture, SimError> {
        let embedded_name =
            PathBuf::from(format!("{} (image {})", self.path.display(), image.index()));
        match image.source() {
            gltf::image::Source::View { view, .. } => {
                let bytes = view_bytes(&view, self.buffers)
                    .map_err(|m| self.err(format!("image {}: {m}", image.index())))?;
                decode_texture(bytes, &embedded_name)
            }
            gltf::image::Source::Uri { uri, .. } => match resolve_uri(uri, &self.base_dir) {
                Ok(UriSource::Embedded(bytes)) => decode_texture(&bytes, &embedded_name),
                Ok(UriSource::File(p)) => {
                    let bytes = std::fs::read(&p).map_err(|e| {
                        SimError::file(
                            &p,
                            format!(
                                "cannot read texture referenced by {}: {e}",
                                self.path.display()
                            ),
                        )
                    })?;
                    decode_texture(&bytes, &p)
                }
                Err(m) => Err(self.err(format!("image {}: {m}", image.index()))),
            },
        }
    }
}

/// Turns a primitive's vertex order into counter-clockwise triangles (glTF spec section 3.7.2.1).
pub(super) fn triangles(mode: Mode, v: &[u32]) -> Result<Vec<[u32; 3]>, String> {
    Ok(match mode {
        Mode::Triangles => {
            if !v.len().is_multiple_of(3) {
                return Err(format!(
                    "a triangle list of {} indices is not a multiple of 3",
                    v.len()
                ));
            }
            v.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect()
        }
        // Every other strip triangle is listed clockwise; swap its first two to keep CCW.
        Mode::TriangleStrip => (0..v.len().saturating_sub(2))
            .map(|i| {
                if i % 2 == 0 {
                    [v[i], v[i + 1], v[i + 2]]
                } else {
                    [v[i + 1], v[i], v[i + 2]]
                }
            })
            .collect(),
        Mode::TriangleFan => (1..v.len().saturating_sub(1))
            .map(|i| [v[i], v[i + 1], v[0]])
            .collect(),
        other => return Err(format!("unsupported primitive mode {other:?}")),
    })
}
