//! Hand-built scenes for the navigation tests: floor quads, wall boxes and rooms whose free space
//! (and hence shortest paths) can be worked out by hand.

use crate::collision::{AgentBody, CollisionWorld};
use crate::scene::{Material, Mesh, Scene};
use glam::Vec3;

/// A closed box (outward faces) spanning `min`..`max`: the scenes' own box builder.
pub fn box_mesh(min: Vec3, max: Vec3) -> Mesh {
    let mut m = Mesh {
        name: "box".into(),
        ..Default::default()
    };
    crate::scene::furniture::push_box(&mut m, min, max, 1.0);
    m
}

/// A horizontal quad at height `y` over `x0..x1` x `z0..z1`, facing up or down.
pub fn quad_y(x0: f32, z0: f32, x1: f32, z1: f32, y: f32, up: bool) -> Mesh {
    let positions = vec![
        Vec3::new(x0, y, z0),
        Vec3::new(x1, y, z0),
        Vec3::new(x1, y, z1),
        Vec3::new(x0, y, z1),
    ];
    let indices = if up {
        vec![[0, 3, 2], [0, 2, 1]]
    } else {
        vec![[0, 1, 2], [0, 2, 3]]
    };
    Mesh {
        name: "quad".into(),
        positions,
        uvs: Vec::new(),
        indices,
        material: 0,
    }
}

pub fn scene_of(meshes: Vec<Mesh>) -> Scene {
    let material = Material {
        name: "grey".into(),
        base_color: [0.5; 3],
        texture: None,
    };
    Scene {
        name: "test".into(),
        meshes,
        materials: vec![material],
        textures: Vec::new(),
    }
}

/// A room with floor at y = 0 over `x0..x1` x `z0..z1`, a ceiling at 2.5 m and 0.1 m thick walls
/// outside that rectangle; `extra` boxes (min, max) are added inside.
pub fn room(x0: f32, z0: f32, x1: f32, z1: f32, extra: &[(Vec3, Vec3)]) -> Scene {
    let (h, t) = (2.5, 0.1);
    let mut meshes = vec![
        quad_y(x0 - t, z0 - t, x1 + t, z1 + t, 0.0, true),
        quad_y(x0, z0, x1, z1, h, false),
    ];
    meshes.push(box_mesh(
        Vec3::new(x0 - t, 0.0, z0 - t),
        Vec3::new(x0, h, z1 + t),
    ));
    meshes.push(box_mesh(
        Vec3::new(x1, 0.0, z0 - t),
        Vec3::new(x1 + t, h, z1 + t),
    ));
    meshes.push(box_mesh(Vec3::new(x0, 0.0, z0 - t), Vec3::new(x1, h, z0)));
    meshes.push(box_mesh(Vec3::new(x0, 0.0, z1), Vec3::new(x1, h, z1 + t)));
    meshes.extend(extra.iter().map(|(a, b)| box_mesh(*a, *b)));
    scene_of(meshes)
}

pub fn world(scene: &Scene) -> CollisionWorld {
    CollisionWorld::new(scene, AgentBody::default()).expect("valid test scene")
}
