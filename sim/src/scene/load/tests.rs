//! Tests for glTF loading (and shared helpers): hand-built files in a tempdir, and bad inputs.
//! Fixtures are generated here so the expected numbers sit next to the assertions.

use std::path::{Path, PathBuf};

use glam::{Vec2, Vec3};

use super::gltf_access::base64_decode;
use super::*;

pub(crate) fn png_bytes(w: u32, h: u32, rgb: &[u8]) -> Vec<u8> {
    let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn b64(data: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let byte = |i: usize| *c.get(i).unwrap_or(&0) as u32;
        let n = byte(0) << 16 | byte(1) << 8 | byte(2);
        for k in 0..4 {
            s.push(if k <= c.len() {
                ALPHABET[(n >> (18 - 6 * k)) as usize & 63] as char
            } else {
                '='
            });
        }
    }
    s
}

/// 2x2 texture: red, green / blue, white (top row first).
const TEX_RGB: [u8; 12] = [255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
const QUAD_POS: [[f32; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [1.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
];
const QUAD_UV: [[f32; 2]; 4] = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]];
const QUAD_IDX: [u16; 6] = [0, 1, 2, 0, 2, 3];

/// The quad's binary buffer: positions (48 bytes), UVs (32), u16 indices (12), then `extra`.
fn quad_bin(extra: &[u8]) -> Vec<u8> {
    let mut b: Vec<u8> = QUAD_POS
        .iter()
        .flatten()
        .flat_map(|f| f.to_le_bytes())
        .collect();
    b.extend(QUAD_UV.iter().flatten().flat_map(|f| f.to_le_bytes()));
    b.extend(QUAD_IDX.iter().flat_map(|i| i.to_le_bytes()));
    b.extend_from_slice(extra);
    b
}

/// glTF JSON for the textured quad under a parent (translation 1,0,0) and a child node
/// (translation 0,2,3), so the loaded quad must be offset by (1, 2, 3).
fn quad_json(buffer: &str, image: &str, extra_view: &str) -> String {
    format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "scene": 0,
  "scenes": [{{"nodes": [0]}}],
  "nodes": [{{"translation": [1, 0, 0], "children": [1]}}, {{"translation": [0, 2, 3], "mesh": 0}}],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0, "TEXCOORD_0": 1}}, "indices": 2, "material": 0}}]}}],
  "materials": [{{"pbrMetallicRoughness": {{"baseColorFactor": [0.5, 0.25, 1, 1], "baseColorTexture": {{"index": 0}}}}}}],
  "textures": [{{"source": 0}}],
  "images": [{image}],
  "buffers": [{buffer}],
  "bufferViews": [{{"buffer": 0, "byteOffset": 0, "byteLength": 48}}, {{"buffer": 0, "byteOffset": 48, "byteLength": 32}},
                  {{"buffer": 0, "byteOffset": 80, "byteLength": 12}}{extra_view}],
  "accessors": [{{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]}},
                {{"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"}},
                {{"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}}]
}}"#
    )
}

fn data_uri_gltf() -> String {
    data_uri_gltf_with(&quad_bin(&[]))
}

/// The quad's JSON with `bin` as a base64 buffer and the texture as a base64 PNG.
fn data_uri_gltf_with(bin: &[u8]) -> String {
    let buffer = format!(
        r#"{{"byteLength": {}, "uri": "data:application/octet-stream;base64,{}"}}"#,
        bin.len(),
        b64(bin)
    );
    let image = format!(
        r#"{{"uri": "data:image/png;base64,{}"}}"#,
        b64(&png_bytes(2, 2, &TEX_RGB))
    );
    quad_json(&buffer, &image, "")
}

/// A GLB container: 12-byte header, JSON chunk (space padded), BIN chunk (zero padded).
fn glb_bytes(json: &str, bin: &[u8]) -> Vec<u8> {
    let mut j = json.as_bytes().to_vec();
    j.resize(j.len().div_ceil(4) * 4, b' ');
    let mut b = bin.to_vec();
    b.resize(b.len().div_ceil(4) * 4, 0);
    let total = 12 + 8 + j.len() + 8 + b.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((j.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend(j);
    out.extend((b.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend(b);
    out
}

/// The quad as a GLB whose texture PNG sits in the BIN chunk after the geometry.
fn quad_glb() -> Vec<u8> {
    let png = png_bytes(2, 2, &TEX_RGB);
    let bin = quad_bin(&png);
    let json = quad_json(
        &format!(r#"{{"byteLength": {}}}"#, bin.len()),
        r#"{"bufferView": 3, "mimeType": "image/png"}"#,
        &format!(
            r#", {{"buffer": 0, "byteOffset": 92, "byteLength": {}}}"#,
            png.len()
        ),
    );
    glb_bytes(&json, &bin)
}

pub(super) fn write(dir: &Path, name: &str, data: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, data).unwrap();
    p
}

pub(super) fn load(p: &Path) -> Result<Scene, SimError> {
    load_scene(p, &LoadOptions::default())
}

/// Asserts loading fails and the message names the file `name` (and contains `what`).
pub(super) fn assert_fails(p: &Path, name: &str, what: &str) {
    let msg = match load(p) {
        Ok(_) => panic!("{} loaded but should fail", p.display()),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains(name), "message '{msg}' does not name {name}");
    assert!(
        msg.to_lowercase().contains(&what.to_lowercase()),
        "message '{msg}' does not say '{what}'"
    );
}

fn assert_is_translated_textured_quad(s: &Scene) {
    assert_eq!(s.triangle_count(), 2);
    let m = &s.meshes[0];
    let offset = Vec3::new(1.0, 2.0, 3.0);
    let corners: Vec<Vec3> = m
        .indices
        .iter()
        .flatten()
        .map(|&i| m.positions[i as usize])
        .collect();
    let want: Vec<Vec3> = QUAD_IDX
        .iter()
        .map(|&i| Vec3::from(QUAD_POS[i as usize]) + offset)
        .collect();
    assert_eq!(corners, want);
    let uvs: Vec<Vec2> = m
        .indices
        .iter()
        .flatten()
        .map(|&i| m.uvs[i as usize])
        .collect();
    assert_eq!(
        uvs,
        QUAD_IDX
            .iter()
            .map(|&i| Vec2::from(QUAD_UV[i as usize]))
            .collect::<Vec<_>>()
    );
    let mat = &s.materials[m.material];
    assert_eq!(mat.base_color, [0.5, 0.25, 1.0]);
    let t = &s.textures[mat.texture.unwrap()];
    assert_eq!((t.width, t.height, &t.rgb[..]), (2, 2, &TEX_RGB[..]));
}

#[test]
fn base64_decoder_inverts_the_encoder_for_every_padding_length() {
    for n in 0..10u8 {
        let data: Vec<u8> = (0..n)
            .map(|i| i.wrapping_mul(97).wrapping_add(13))
            .collect();
        assert_eq!(base64_decode(&b64(&data)).unwrap(), data);
    }
    assert!(base64_decode("ab$d").is_err());
}

#[test]
fn gltf_with_data_uris_loads_quad_with_node_translations_and_texture() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "quad.gltf", data_uri_gltf());
    let s = load(&p).unwrap();
    assert_eq!(s.name, p.display().to_string());
    assert_is_translated_textured_quad(&s);
}

#[test]
fn gltf_with_external_bin_and_png_files_loads_them_relative_to_the_gltf() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "quad data.bin", quad_bin(&[]));
    write(dir.path(), "tex.png", png_bytes(2, 2, &TEX_RGB));
    let json = quad_json(
        r#"{"byteLength": 92, "uri": "quad%20data.bin"}"#,
        r#"{"uri": "tex.png"}"#,
        "",
    );
    let p = write(dir.path(), "quad.gltf", json);
    assert_is_translated_textured_quad(&load(&p).unwrap());
}

#[test]
fn glb_built_by_hand_loads_with_its_embedded_texture() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "quad.glb", quad_glb());
    assert_is_translated_textured_quad(&load(&p).unwrap());
}

#[test]
fn mirroring_node_transform_keeps_triangles_counter_clockwise() {
    let dir = tempfile::tempdir().unwrap();
    let json = data_uri_gltf().replace(
        r#""translation": [0, 2, 3], "mesh""#,
        r#""scale": [-1, 1, 1], "mesh""#,
    );
    let s = load(&write(dir.path(), "mirror.gltf", json)).unwrap();
    let m = &s.meshes[0];
    for t in &m.indices {
        let [a, b, c] = t.map(|i| m.positions[i as usize]);
        assert!(
            (b - a).cross(c - a).z > 0.0,
            "triangle {t:?} faces away from +Z"
        );
    }
    assert_eq!(
        m.positions[1],
        Vec3::new(0.0, 0.0, 0.0),
        "x mirrored, then the parent's +1 x"
    );
}

#[test]
fn gltf_triangle_strips_and_fans_become_counter_clockwise_lists() {
    use gltf::mesh::Mode;
    let strip = gltf_scene_triangles(Mode::TriangleStrip, &[0, 1, 2, 3]);
    assert_eq!(strip, vec![[0, 1, 2], [2, 1, 3]]);
    let fan = gltf_scene_triangles(Mode::TriangleFan, &[0, 1, 2, 3]);
    assert_eq!(fan, vec![[1, 2, 0], [2, 3, 0]]);
}

fn gltf_scene_triangles(mode: gltf::mesh::Mode, v: &[u32]) -> Vec<[u32; 3]> {
    super::gltf_scene::triangles(mode, v).unwrap()
}

#[test]
fn missing_or_unknown_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    assert_fails(&dir.path().join("nothere.obj"), "nothere.obj", "");
    assert_fails(&dir.path().join("nothere.glb"), "nothere.glb", "");
    assert_fails(
        &write(dir.path(), "scene.ply", "ply\n"),
        "scene.ply",
        "unknown mesh file extension",
    );
    assert_fails(
        &write(dir.path(), "empty.obj", ""),
        "empty.obj",
        "no triangles",
    );
    assert_fails(
        &write(dir.path(), "empty.gltf", ""),
        "empty.gltf",
        "malformed",
    );
}

#[test]
fn broken_gltf_and_glb_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let glb = quad_glb();
    assert_fails(
        &write(dir.path(), "cut.glb", &glb[..glb.len() - 40]),
        "cut.glb",
        "truncated",
    );
    assert_fails(
        &write(dir.path(), "stub.glb", &glb[..10]),
        "stub.glb",
        "truncated",
    );
    assert_fails(
        &write(dir.path(), "bad.gltf", r#"{"asset": {"version": "2.0"}, "#),
        "bad.gltf",
        "malformed",
    );
    let no_tex = quad_json(
        r#"{"byteLength": 92, "uri": "q.bin"}"#,
        r#"{"uri": "gone.png"}"#,
        "",
    );
    write(dir.path(), "q.bin", quad_bin(&[]));
    assert_fails(
        &write(dir.path(), "notex.gltf", no_tex),
        "gone.png",
        "cannot read texture",
    );
    let short_bin = quad_json(
        r#"{"byteLength": 92, "uri": "short.bin"}"#,
        r#"{"uri": "x.png"}"#,
        "",
    );
    write(dir.path(), "short.bin", &quad_bin(&[])[..60]);
    assert_fails(
        &write(dir.path(), "short.gltf", short_bin),
        "short.gltf",
        "truncated data",
    );
}

#[test]
fn gltf_with_bad_indices_or_accessors_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let good = data_uri_gltf();
    let mut far_bin = quad_bin(&[]);
    far_bin[80..82].copy_from_slice(&7u16.to_le_bytes());
    let cases = [
        // An index past the 4 vertices.
        ("far.gltf", data_uri_gltf_with(&far_bin), "index 7"),
        // An accessor reading past the end of its buffer view.
        (
            "long.gltf",
            good.replace(
                r#""count": 4, "type": "VEC2""#,
                r#""count": 40, "type": "VEC2""#,
            ),
            "do not fit",
        ),
        // POSITION naming an accessor that does not exist (gltf-json would index out of bounds).
        (
            "ghost.gltf",
            good.replace(r#""POSITION": 0"#, r#""POSITION": 9"#),
            "accessor 9",
        ),
        // A zero-count accessor (gltf would compute count - 1).
        (
            "zero.gltf",
            good.replace(r#""count": 6"#, r#""count": 0"#),
            "no triangles",
        ),
    ];
    for (name, json, what) in cases {
        assert_fails(&write(dir.path(), name, json), name, what);
    }
}
