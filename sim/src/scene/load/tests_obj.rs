//! Tests for OBJ loading: hand-written files in a tempdir, the z-up option, and bad inputs.
//! Shared helpers (write, load, assert_fails) live in the glTF tests module.

use glam::{Vec2, Vec3};

use super::tests::{assert_fails, load, write};
use super::*;

#[test]
fn z_up_option_maps_plus_z_to_plus_y() {
    assert_eq!(UpAxis::Z.to_y_up(Vec3::Z), Vec3::Y);
    assert_eq!(UpAxis::Z.to_y_up(Vec3::Y), -Vec3::Z);
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "tri.obj",
        "v 0 0 0\nv 1 0 0\nv 0 0 2\nf 1 2 3\n",
    );
    let s = load_scene(&p, &LoadOptions { up: UpAxis::Z }).unwrap();
    assert_eq!(
        s.meshes[0].positions,
        vec![Vec3::ZERO, Vec3::X, Vec3::new(0.0, 2.0, 0.0)]
    );
    let y_up = load(&p).unwrap();
    assert_eq!(y_up.meshes[0].positions[2], Vec3::new(0.0, 0.0, 2.0));
}

#[test]
fn obj_uvs_are_flipped_to_top_left_origin_and_quads_triangulated() {
    let dir = tempfile::tempdir().unwrap();
    let obj =
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n";
    let s = load(&write(dir.path(), "q.obj", obj)).unwrap();
    assert_eq!(s.triangle_count(), 2);
    let m = &s.meshes[0];
    let v0 = m.positions.iter().position(|&p| p == Vec3::ZERO).unwrap();
    assert_eq!(m.uvs[v0], Vec2::new(0.0, 1.0));
    assert_eq!(s.materials[m.material].texture, None);
}

#[test]
fn broken_obj_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert_fails(
        &write(d, "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"),
        "nan.obj",
        "non-finite",
    );
    assert_fails(
        &write(d, "inf.obj", "v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n"),
        "inf.obj",
        "non-finite",
    );
    assert_fails(
        &write(d, "far.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 5\n"),
        "far.obj",
        "out of range",
    );
    assert_fails(
        &write(
            d,
            "huge.obj",
            "v 0 0 0\nvt 0 0\nf 1/9223372036854775807 1/1 1/1\n",
        ),
        "huge.obj",
        "out of range",
    );
    assert_fails(
        &write(d, "zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"),
        "zero.obj",
        "out of range",
    );
    assert_fails(
        &write(
            d,
            "nomtl.obj",
            "mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        ),
        "gone.mtl",
        "material library",
    );
    write(d, "tex.mtl", "newmtl wall\nKd 1 1 1\nmap_Kd missing.png\n");
    let obj = "mtllib tex.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl wall\nf 1/1 2/1 3/1\n";
    assert_fails(
        &write(d, "notex.obj", obj),
        "missing.png",
        "cannot read texture",
    );
    write(d, "short.mtl", "newmtl wall\nKd 0.5\n");
    assert_fails(
        &write(d, "shortkd.obj", obj.replace("tex.mtl", "short.mtl")),
        "short.mtl",
        "three numbers",
    );
    assert_fails(
        &write(d, "garbage.obj", "v 0 0 zero\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        "garbage.obj",
        "malformed",
    );
}
