//! Loading a user's mesh file (glTF 2.0 `.gltf`/`.glb` or Wavefront `.obj`) into a [`Scene`].
//! Every failure is a [`SimError`] naming the file and what is wrong; nothing here panics on input.

mod gltf_access;
mod gltf_scene;
mod obj;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_obj;

use std::path::Path;

use glam::Vec3;

use super::{Scene, Texture};
use crate::SimError;

/// Which axis of the file points up. The loaded scene is always habitat y-up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum UpAxis {
    /// The file is already y-up (habitat, glTF): positions are used as they are.
    #[default]
    Y,
    /// The file is z-up (Blender/Matterport style): (x, y, z) becomes (x, z, -y).
    Z,
}

impl UpAxis {
    /// Maps a file-frame point to habitat's y-up frame. The map is a proper rotation, so
    /// triangle winding (front faces) is preserved.
    pub fn to_y_up(self, p: Vec3) -> Vec3 {
        match self {
            UpAxis::Y => p,
            UpAxis::Z => Vec3::new(p.x, p.z, -p.y),
        }
    }
}

/// How to interpret a mesh file.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    pub up: UpAxis,
}

/// Loads a `.gltf`, `.glb` or `.obj` file (chosen by extension, case-insensitive) into a
/// validated scene whose `name` is the path string.
pub fn load_scene(path: &Path, opts: &LoadOptions) -> Result<Scene, SimError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let scene = match ext.as_deref() {
        Some("gltf") | Some("glb") => gltf_scene::load_gltf(path, opts.up)?,
        Some("obj") => obj::load_obj(path, opts.up)?,
        _ => {
            return Err(SimError::file(
                path,
                "unknown mesh file extension (expected .gltf, .glb or .obj)",
            ))
        }
    };
    if scene.triangle_count() == 0 {
        return Err(SimError::file(path, "the file contains no triangles"));
    }
    scene.validate()?;
    Ok(scene)
}

/// Decodes an encoded image (PNG or JPEG, any bit depth or channel layout) into RGB8.
/// `what` names the image in the error (a file path or "image 2 of x.glb").
fn decode_texture(bytes: &[u8], what: &Path) -> Result<Texture, SimError> {
    let img = image::load_from_memory(bytes)
        .map_err(|e| SimError::file(what, format!("cannot decode the texture image: {e}")))?;
    let rgb = img.to_rgb8();
    let (width, height) = rgb.dimensions();
    if width == 0 || height == 0 {
        return Err(SimError::file(what, "the texture image has no pixels"));
    }
    Ok(Texture {
        width,
        height,
        rgb: rgb.into_raw(),
    })
}

/// Reads a whole file, naming it in the error.
fn read_file(path: &Path) -> Result<Vec<u8>, SimError> {
    std::fs::read(path).map_err(|e| SimError::io(path, e))
}
