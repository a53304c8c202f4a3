//! Scene geometry shared by the rasterizer, the collision world and the navigation grid.
//! Frames and units follow habitat (README "Conventions"): metres, +Y up, -Z forward, +X right.

pub mod apartment;
pub mod export;
pub mod furniture;
pub mod load;
pub mod texture;

use glam::{Vec2, Vec3};

/// An RGB8 texture, row-major, top row first, repeated (wrap) outside [0, 1] UVs.
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes, row-major, row 0 at v = 0 (the top of the image).
    pub rgb: Vec<u8>,
}

impl Texture {
    /// A texture filled with one colour.
    pub fn solid(rgb: [u8; 3]) -> Self {
        Self {
            width: 1,
            height: 1,
            rgb: rgb.to_vec(),
        }
    }
}

/// Surface appearance: base colour times an optional texture.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    /// Linear multiplier applied to the texture (or the colour itself without one), each in [0, 1].
    pub base_color: [f32; 3],
    /// Index into [`Scene::textures`].
    pub texture: Option<usize>,
}

/// One triangle mesh with a single material. Positions are in world metres.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub name: String,
    pub positions: Vec<Vec3>,
    /// One UV per position (texture repeats; u to the right, v down the image). Empty means all zero.
    pub uvs: Vec<Vec2>,
    /// Counter-clockwise seen from the front (outside) face.
    pub indices: Vec<[u32; 3]>,
    /// Index into [`Scene::materials`].
    pub material: usize,
}

/// Axis-aligned box in world metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    pub fn from_points<'a>(points: impl IntoIterator<Item = &'a Vec3>) -> Self {
        points.into_iter().fold(Self::EMPTY, |b, p| Aabb {
            min: b.min.min(*p),
            max: b.max.max(*p),
        })
    }

    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.min.x > self.max.x
    }
}

impl Mesh {
    pub fn aabb(&self) -> Aabb {
        Aabb::from_points(&self.positions)
    }

    /// Appends another mesh's triangles (same material assumed).
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        if other.uvs.len() == other.positions.len() {
            self.uvs.resize(base as usize, Vec2::ZERO);
            self.uvs.extend_from_slice(&other.uvs);
        }
        self.indices.extend(
            other
                .indices
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }
}

/// A whole indoor scene: meshes, their materials and textures.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    /// Human-readable identifier, e.g. `val/3` or a file path; written into episodes as `scene_id`.
    pub name: String,
    pub meshes: Vec<Mesh>,
    pub materials: Vec<Material>,
    pub textures: Vec<Texture>,
}

impl Scene {
    pub fn aabb(&self) -> Aabb {
        self.meshes
            .iter()
            .fold(Aabb::EMPTY, |b, m| b.union(&m.aabb()))
    }

    pub fn triangle_count(&self) -> usize {
        self.meshes.iter().map(|m| m.indices.len()).sum()
    }

    /// Checks the invariants every consumer relies on: indices in range, finite positions, valid
    /// material and texture references, and at least one triangle.
    pub fn validate(&self) -> Result<(), crate::SimError> {
        let bad = |msg: String| {
            Err(crate::SimError::InvalidScene {
                scene: self.name.clone(),
                msg,
            })
        };
        if self.triangle_count() == 0 {
            return bad("the scene has no triangles".into());
        }
        for (ti, t) in self.textures.iter().enumerate() {
            if t.width == 0 || t.height == 0 || t.rgb.len() != (t.width * t.height * 3) as usize {
                return bad(format!(
                    "texture {ti} has {}x{} pixels but {} bytes",
                    t.width,
                    t.height,
                    t.rgb.len()
                ));
            }
        }
        for m in &self.materials {
            if let Some(t) = m.texture {
                if t >= self.textures.len() {
                    return bad(format!(
                        "material '{}' refers to texture {t} of {}",
                        m.name,
                        self.textures.len()
                    ));
                }
            }
        }
        for m in &self.meshes {
            if m.material >= self.materials.len() {
                return bad(format!(
                    "mesh '{}' refers to material {} of {}",
                    m.name,
                    m.material,
                    self.materials.len()
                ));
            }
            if !m.uvs.is_empty() && m.uvs.len() != m.positions.len() {
                return bad(format!(
                    "mesh '{}' has {} UVs for {} positions",
                    m.name,
                    m.uvs.len(),
                    m.positions.len()
                ));
            }
            if let Some(p) = m.positions.iter().find(|p| !p.is_finite()) {
                return bad(format!("mesh '{}' has a non-finite position {p}", m.name));
            }
            if let Some(uv) = m.uvs.iter().find(|p| !p.is_finite()) {
                return bad(format!("mesh '{}' has a non-finite UV {uv}", m.name));
            }
            let n = m.positions.len() as u32;
            if let Some(t) = m.indices.iter().find(|t| t.iter().any(|&i| i >= n)) {
                return bad(format!(
                    "mesh '{}' has triangle {t:?} but only {n} vertices",
                    m.name
                ));
            }
        }
        Ok(())
    }
}
