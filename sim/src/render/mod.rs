//! The in-repo CPU rasterizer: a pinhole RGB-D camera rendering a [`Scene`] into RGB (u8) and
//! metric z-depth (f32), one frame or many frames in parallel. Frames and layout: README "Conventions".
//!
//! Pipeline (one file per stage): [`camera`] (intrinsics and view), [`raster`] (mesh culling,
//! near-plane clipping and scan conversion into a visibility buffer of inverse depth and triangle
//! ids), [`shade`] (one pass over the pixels: perspective-correct UVs, mip level, bilinear texel
//! fetch, flat ambient + directional light), [`texture`] (mip chains in power-of-two sizes).

pub mod camera;
pub mod raster;
pub mod shade;
pub mod texture;

pub use camera::{CameraPose, CameraSpec, Intrinsics};

use crate::scene::{Aabb, Scene};
use glam::Vec3;
use rayon::prelude::*;
use texture::MipTexture;

/// Depth readings outside this range are reported as 0 (no reading), like a real RGB-D sensor.
pub const MIN_DEPTH_M: f32 = 0.1;
pub const MAX_DEPTH_M: f32 = 10.0;

/// One rendered observation: RGB interleaved `h * w * 3` and z-depth `h * w`, both row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RgbdFrame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
}

/// Lighting and culling choices.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Light added to every surface, in [0, 1].
    pub ambient: f32,
    /// Strength of the directional light, in [0, 1].
    pub diffuse: f32,
    /// Direction towards the light (world frame); normalised on use.
    pub light_dir: Vec3,
    /// Skip triangles seen from behind. Valid for closed meshes (the procedural apartments); turn it
    /// off for single-sided scans.
    pub cull_backfaces: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            ambient: 0.55,
            diffuse: 0.45,
            light_dir: Vec3::new(0.35, 1.0, 0.55),
            cull_backfaces: true,
        }
    }
}

/// Meshes are cut into pieces of about this size (metres, in x and z) so that frustum culling
/// works whatever the scene's own grouping (one mesh per material spans a whole apartment).
const CULL_CELL_M: f32 = 2.0;

/// Splits a mesh by the x/z cell of each triangle's centroid, keeping only the vertices each piece uses.
fn split_spatially(m: &crate::scene::Mesh, cell_m: f32) -> Vec<crate::scene::Mesh> {
    use std::collections::BTreeMap;
    let mut cells: BTreeMap<(i32, i32), Vec<[u32; 3]>> = BTreeMap::new();
    for t in &m.indices {
        let c =
            (m.positions[t[0] as usize] + m.positions[t[1] as usize] + m.positions[t[2] as usize])
                / 3.0;
        cells
            .entry(((c.x / cell_m).floor() as i32, (c.z / cell_m).floor() as i32))
            .or_default()
            .push(*t);
    }
    cells
        .into_values()
        .map(|tris| {
            let mut remap = vec![u32::MAX; m.positions.len()];
            let mut part = crate::scene::Mesh {
                name: m.name.clone(),
                material: m.material,
                ..Default::default()
            };
            let has_uv = m.uvs.len() == m.positions.len();
            for t in tris {
                let t = t.map(|i| {
                    if remap[i as usize] == u32::MAX {
                        remap[i as usize] = part.positions.len() as u32;
                        part.positions.push(m.positions[i as usize]);
                        if has_uv {
                            part.uvs.push(m.uvs[i as usize]);
                        }
                    }
                    remap[i as usize]
                });
                part.indices.push(t);
            }
            part
        })
        .collect()
}

/// A mesh as the rasterizer keeps it: world positions, UVs and per-triangle constants.
pub(crate) struct RenderMesh {
    pub aabb: Aabb,
    pub positions: Vec<Vec3>,
    pub uvs: Vec<[f32; 2]>,
    pub indices: Vec<[u32; 3]>,
    /// Per triangle: colour multiplier (base colour times light) in 8.8 fixed point.
    pub tint: Vec<[u16; 3]>,
    pub texture: u32,
}

/// A scene prepared for rendering; cheap to share between threads.
pub struct Renderer {
    pub(crate) meshes: Vec<RenderMesh>,
    pub(crate) textures: Vec<MipTexture>,
    pub options: RenderOptions,
}

impl Renderer {
    pub fn new(scene: &Scene, options: RenderOptions) -> Result<Self, crate::SimError> {
        scene.validate()?;
        let mut textures: Vec<MipTexture> = scene.textures.iter().map(MipTexture::new).collect();
        let white = textures.len() as u32;
        textures.push(MipTexture::new(&crate::scene::Texture::solid([
            255, 255, 255,
        ])));
        let light = options.light_dir.normalize();
        let mut meshes = Vec::new();
        for m in scene.meshes.iter().filter(|m| !m.indices.is_empty()) {
            let mat = &scene.materials[m.material];
            let texture = mat.texture.map(|t| t as u32).unwrap_or(white);
            for part in split_spatially(m, CULL_CELL_M) {
                let tint = part
                    .indices
                    .iter()
                    .map(|t| {
                        let [a, b, c] = t.map(|i| part.positions[i as usize]);
                        let n = (b - a).cross(c - a).normalize_or_zero();
                        let light = options.ambient + options.diffuse * n.dot(light).abs();
                        mat.base_color
                            .map(|c| ((c * light).clamp(0.0, 1.0) * 256.0).round() as u16)
                    })
                    .collect();
                let uvs = if part.uvs.len() == part.positions.len() {
                    part.uvs.iter().map(|u| [u.x, u.y]).collect()
                } else {
                    vec![[0.0, 0.0]; part.positions.len()]
                };
                meshes.push(RenderMesh {
                    aabb: part.aabb(),
                    positions: part.positions,
                    uvs,
                    indices: part.indices,
                    tint,
                    texture,
                });
            }
        }
        Ok(Self {
            meshes,
            textures,
            options,
        })
    }

    pub fn triangle_count(&self) -> usize {
        self.meshes.iter().map(|m| m.indices.len()).sum()
    }

    /// Renders one frame into `frame` (resized as needed), reusing `scratch` between calls.
    pub fn render_into(
        &self,
        cam: &CameraSpec,
        pose: &CameraPose,
        scratch: &mut raster::Scratch,
        rgb: &mut [u8],
        depth_m: &mut [f32],
    ) {
        let (w, h) = (cam.width, cam.height);
        assert_eq!(rgb.len(), w * h * 3, "rgb buffer size");
        assert_eq!(depth_m.len(), w * h, "depth buffer size");
        raster::rasterize(self, cam, pose, scratch);
        shade::shade(self, cam, scratch, rgb, depth_m);
    }

    /// Renders one frame.
    pub fn render(&self, cam: &CameraSpec, pose: &CameraPose) -> RgbdFrame {
        let (w, h) = (cam.width, cam.height);
        let mut f = RgbdFrame {
            width: w,
            height: h,
            rgb: vec![0; w * h * 3],
            depth_m: vec![0.0; w * h],
        };
        raster::with_scratch(|s| self.render_into(cam, pose, s, &mut f.rgb, &mut f.depth_m));
        f
    }

    /// Renders one frame per pose in parallel into contiguous buffers: `rgb` holds
    /// `poses.len() * h * w * 3` bytes and `depth_m` `poses.len() * h * w` values, frame after frame.
    pub fn render_batch(
        &self,
        cam: &CameraSpec,
        poses: &[CameraPose],
        rgb: &mut [u8],
        depth_m: &mut [f32],
    ) {
        let (w, h) = (cam.width, cam.height);
        assert_eq!(rgb.len(), poses.len() * w * h * 3, "rgb batch buffer size");
        assert_eq!(
            depth_m.len(),
            poses.len() * w * h,
            "depth batch buffer size"
        );
        rgb.par_chunks_mut(w * h * 3)
            .zip(depth_m.par_chunks_mut(w * h))
            .zip(poses.par_iter())
            .for_each(|((rgb, depth), pose)| {
                raster::with_scratch(|scratch| self.render_into(cam, pose, scratch, rgb, depth))
            });
    }
}

#[cfg(test)]
mod tests;
