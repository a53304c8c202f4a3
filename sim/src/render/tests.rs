//! Analytic checks of the rasterizer: exact depth of planes, silhouettes of a box, and
//! perspective-correct texturing of a slanted checkerboard.

use super::*;
use crate::scene::{Material, Mesh, Texture};
use glam::{Quat, Vec2};

fn unlit() -> RenderOptions {
    RenderOptions {
        ambient: 1.0,
        diffuse: 0.0,
        cull_backfaces: true,
        ..Default::default()
    }
}

fn one_mesh_scene(mesh: Mesh, texture: Option<Texture>) -> Scene {
    let has = texture.is_some();
    Scene {
        name: "test".into(),
        meshes: vec![mesh],
        materials: vec![Material {
            name: "m".into(),
            base_color: [1.0; 3],
            texture: has.then_some(0),
        }],
        textures: texture.into_iter().collect(),
    }
}

/// A quad with corners `o`, `o + a`, `o + a + b`, `o + b` (front face counter-clockwise) and UVs 0..1.
fn quad(o: Vec3, a: Vec3, b: Vec3) -> Mesh {
    Mesh {
        name: "quad".into(),
        positions: vec![o, o + a, o + a + b, o + b],
        uvs: vec![
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(1.0, 1.0),
            Vec2::new(0.0, 1.0),
        ],
        indices: vec![[0, 1, 2], [0, 2, 3]],
        material: 0,
    }
}

fn at_origin() -> CameraPose {
    CameraPose {
        position: Vec3::ZERO,
        rotation: Quat::IDENTITY,
    }
}

#[test]
fn depth_of_fronto_parallel_plane_at_known_distance_is_exact() {
    // A wall at z = -2 facing the camera (+Z), much larger than the view.
    let scene = one_mesh_scene(
        quad(
            Vec3::new(-10.0, -10.0, -2.0),
            Vec3::X * 20.0,
            Vec3::Y * 20.0,
        ),
        None,
    );
    let r = Renderer::new(&scene, unlit()).unwrap();
    for (w, h) in [(64, 48), (33, 17), (341, 192)] {
        let f = r.render(&CameraSpec::new(w, h), &at_origin());
        assert!(
            f.depth_m.iter().all(|d| (d - 2.0).abs() < 1e-5),
            "{w}x{h}: depth not 2 m everywhere"
        );
        assert!(f.rgb.iter().all(|&c| c == 255), "unlit white wall");
    }
}

#[test]
fn floor_depth_follows_the_pinhole_model_row_by_row() {
    // Floor 0.88 m below the camera: the ray through centred pixel y (> 0, below centre) meets it
    // at z-depth d = 0.88 fy / y.
    let scene = one_mesh_scene(
        quad(
            Vec3::new(-20.0, -0.88, 20.0),
            Vec3::X * 40.0,
            Vec3::Z * -40.0,
        ),
        None,
    );
    let r = Renderer::new(&scene, unlit()).unwrap();
    let cam = CameraSpec::new(128, 96);
    let k = cam.intrinsics();
    let f = r.render(&cam, &at_origin());
    for j in 0..cam.height {
        let y = j as f32 + 0.5 - k.cy;
        let expect = if y > 0.0 { 0.88 * k.fy / y } else { 0.0 };
        let expect = if (MIN_DEPTH_M..=MAX_DEPTH_M).contains(&expect) {
            expect
        } else {
            0.0
        };
        for i in 0..cam.width {
            let d = f.depth_m[j * cam.width + i];
            assert!(
                (d - expect).abs() <= 1e-5 * expect.max(1.0),
                "row {j} col {i}: {d} vs {expect}"
            );
        }
    }
}

#[test]
fn box_silhouette_covers_exactly_the_projected_corners() {
    // Front face of a unit cube at depth 3 (z = -3): it projects to a square of known pixel bounds.
    let (lo, hi) = (Vec3::new(-0.5, -0.5, -4.0), Vec3::new(0.5, 0.5, -3.0));
    let mut m = quad(Vec3::new(lo.x, lo.y, hi.z), Vec3::X, Vec3::Y);
    m.append(&quad(Vec3::new(hi.x, lo.y, lo.z), -Vec3::X, Vec3::Y)); // back face, culled
    let scene = one_mesh_scene(m, None);
    let r = Renderer::new(&scene, unlit()).unwrap();
    let cam = CameraSpec::new(100, 80);
    let k = cam.intrinsics();
    let f = r.render(&cam, &at_origin());
    let (u0, u1) = (k.cx - k.fx * 0.5 / 3.0, k.cx + k.fx * 0.5 / 3.0);
    let (v0, v1) = (k.cy - k.fy * 0.5 / 3.0, k.cy + k.fy * 0.5 / 3.0);
    for j in 0..cam.height {
        for i in 0..cam.width {
            let (u, v) = (i as f32 + 0.5, j as f32 + 0.5);
            let inside = u > u0 && u < u1 && v > v0 && v < v1;
            let outside = u < u0 || u > u1 || v < v0 || v > v1;
            let d = f.depth_m[j * cam.width + i];
            if inside {
                assert!(
                    (d - 3.0).abs() < 1e-5,
                    "pixel ({i},{j}) inside the square: depth {d}"
                );
            } else if outside {
                assert_eq!(d, 0.0, "pixel ({i},{j}) outside the square");
            }
        }
    }
}

#[test]
fn slanted_checkerboard_is_textured_perspective_correctly() {
    // A 4 m x 4 m plane turned 60 degrees about +Y, 3 m away; texture 8 x 8 squares of 32 texels.
    let n = 256u32;
    let mut rgb = Vec::with_capacity((n * n * 3) as usize);
    for y in 0..n {
        for x in 0..n {
            let c = if ((x / 32) + (y / 32)) % 2 == 0 {
                255
            } else {
                0
            };
            rgb.extend([c, c, c]);
        }
    }
    let tex = Texture {
        width: n,
        height: n,
        rgb,
    };
    let rot = Quat::from_rotation_y(60f32.to_radians());
    let (a, b) = (rot * Vec3::X * 4.0, Vec3::Y * 4.0);
    let o = Vec3::new(0.0, 0.0, -3.0) - 0.5 * (a + b);
    let scene = one_mesh_scene(quad(o, a, b), Some(tex));
    let r = Renderer::new(&scene, unlit()).unwrap();
    let cam = CameraSpec::new(160, 160);
    let k = cam.intrinsics();
    let f = r.render(&cam, &at_origin());
    let normal = a.cross(b).normalize();
    let (mut agree, mut total) = (0, 0);
    for j in 0..cam.height {
        for i in 0..cam.width {
            let ray = k.ray(i as f32 + 0.5, j as f32 + 0.5);
            let t = normal.dot(o) / normal.dot(ray);
            let rel = ray * t - o;
            let (u, v) = (
                rel.dot(a) / a.length_squared(),
                rel.dot(b) / b.length_squared(),
            );
            if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
                continue;
            }
            let (su, sv) = (u * 8.0, v * 8.0);
            // Skip pixels within 0.15 squares of a square edge: the filter blends there.
            if (su - su.round()).abs() < 0.15 || (sv - sv.round()).abs() < 0.15 {
                continue;
            }
            // v runs up the quad here while texture rows run down: both flip together per square.
            let white = ((su as u32) + (sv as u32)).is_multiple_of(2);
            let c = f.rgb[(j * cam.width + i) * 3];
            total += 1;
            if (c > 128) == white {
                agree += 1;
            }
        }
    }
    assert!(total > 3000, "the plane covers enough pixels ({total})");
    assert!(
        agree as f32 >= 0.99 * total as f32,
        "{agree} of {total} pixels match the analytic checkerboard"
    );
}

#[test]
fn batch_rendering_equals_frame_by_frame_rendering() {
    let scene = one_mesh_scene(
        quad(Vec3::new(-2.0, -1.0, -3.0), Vec3::X * 4.0, Vec3::Y * 2.0),
        None,
    );
    let r = Renderer::new(&scene, RenderOptions::default()).unwrap();
    let cam = CameraSpec::new(40, 30);
    let poses: Vec<CameraPose> = (0..5)
        .map(|i| CameraPose {
            position: Vec3::new(0.1 * i as f32, 0.0, 0.0),
            rotation: Quat::from_rotation_y(0.05 * i as f32),
        })
        .collect();
    let mut rgb = vec![0; 5 * 40 * 30 * 3];
    let mut depth = vec![0.0; 5 * 40 * 30];
    r.render_batch(&cam, &poses, &mut rgb, &mut depth);
    for (i, p) in poses.iter().enumerate() {
        let f = r.render(&cam, p);
        assert_eq!(&rgb[i * 3600..(i + 1) * 3600], &f.rgb[..]);
        assert_eq!(&depth[i * 1200..(i + 1) * 1200], &f.depth_m[..]);
    }
}
