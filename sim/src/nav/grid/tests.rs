//! Navigation grid tests on hand-built rooms: the wall band, the floor level among tables and
//! ceiling slabs, islands and their radii, sampling.

use super::*;
use crate::nav::test_scenes::{box_mesh, quad_y, room, scene_of, world};

fn grid_of(scene: &crate::scene::Scene) -> NavGrid {
    NavGrid::build(&world(scene), scene.aabb(), &NavGridParams::default()).unwrap()
}

#[test]
fn empty_room_is_navigable_except_a_band_of_the_agent_radius_at_walls() {
    let g = grid_of(&room(0.0, 0.0, 6.0, 6.0, &[]));
    assert!(g.floor_y.abs() < 1e-4, "floor {}", g.floor_y);
    // Bounds start at the walls' outside (-0.1), so centres sit at 0.025 + 0.05 k inside the
    // room: 0.175 m from a wall is blocked, 0.225 m is free; 112 free centres per side.
    for iz in 0..g.nz {
        for ix in 0..g.nx {
            let c = g.cell_center(ix, iz);
            let inside = |v: f32| v > 0.18 && v < 6.0 - 0.18;
            assert_eq!(
                g.is_cell_navigable(ix, iz),
                inside(c.x) && inside(c.z),
                "cell at {c}"
            );
        }
    }
    assert_eq!(g.navigable_count(), 112 * 112);
    assert_eq!(g.island_count(), 1);
    let r = g.island_radius(g.island_of(Vec3::new(3.0, 0.0, 3.0)).unwrap());
    assert!((r - 0.5 * 5.55 * 2f32.sqrt()).abs() < 1e-3, "radius {r}");
}

#[test]
fn floor_level_is_the_largest_roomy_surface_not_a_table_or_the_ceiling_slab() {
    let (y0, h) = (0.5, 2.5);
    let mut meshes = vec![quad_y(-0.1, -0.1, 4.1, 4.1, y0, true)];
    // A thick ceiling slab (its top is horizontal and as large as the floor, but has no room above).
    meshes.push(box_mesh(
        Vec3::new(-0.1, y0 + h, -0.1),
        Vec3::new(4.1, y0 + h + 0.2, 4.1),
    ));
    for (a, b) in [
        ((-0.1, -0.1), (0.0, 4.1)),
        ((4.0, -0.1), (4.1, 4.1)),
        ((0.0, -0.1), (4.0, 0.0)),
        ((0.0, 4.0), (4.0, 4.1)),
    ] {
        meshes.push(box_mesh(
            Vec3::new(a.0, y0, a.1),
            Vec3::new(b.0, y0 + h, b.1),
        ));
    }
    // A table on legs (a slab at 0.75 m): there is floor under it, but the agent does not fit.
    meshes.push(box_mesh(
        Vec3::new(1.0, y0 + 0.7, 1.0),
        Vec3::new(3.0, y0 + 0.75, 2.0),
    ));
    let g = grid_of(&scene_of(meshes));
    assert!((g.floor_y - y0).abs() < 1e-3, "floor {}", g.floor_y);
    assert!(!g.is_navigable(Vec3::new(2.0, y0, 1.5)), "under the table");
    assert!(g.is_navigable(Vec3::new(2.0, y0, 3.0)));
    let (ix, iz) = g.cell_of(Vec3::new(2.0, y0, 3.0)).unwrap();
    assert!((g.height[g.index(ix, iz)] - y0).abs() < 1e-4);
    assert!((g.cell_center(ix, iz) - Vec3::new(2.0, y0, 3.0)).length() < 0.036);
}

#[test]
fn a_full_wall_makes_two_islands_with_their_own_radii() {
    let wall = (Vec3::new(-0.05, 0.0, -3.0), Vec3::new(0.05, 2.5, 3.0));
    let g = grid_of(&room(-3.0, -3.0, 3.0, 3.0, &[wall]));
    assert_eq!(g.island_count(), 2);
    let left = g.island_of(Vec3::new(-1.5, 0.0, 0.0)).unwrap();
    let right = g.island_of(Vec3::new(1.5, 0.0, 0.0)).unwrap();
    assert_ne!(left, right);
    assert_eq!(
        g.island_of(Vec3::new(0.0, 0.0, 0.0)),
        None,
        "inside the wall"
    );
    // Free centres of the left room span x -2.775..-0.275 and z -2.775..2.775.
    let expected = 0.5 * 2.5f32.hypot(5.55);
    for id in [left, right] {
        assert!(
            (g.island_radius(id) - expected).abs() < 1e-3,
            "radius {}",
            g.island_radius(id)
        );
    }
}

#[test]
fn samples_are_navigable_on_the_floor_and_reproducible() {
    let obstacle = (Vec3::new(2.0, 0.0, 2.0), Vec3::new(3.0, 1.0, 3.5));
    let g = grid_of(&room(0.0, 0.0, 5.0, 5.0, &[obstacle]));
    let w = world(&room(0.0, 0.0, 5.0, 5.0, &[obstacle]));
    let (mut a, mut b) = (Rng::new(3), Rng::new(3));
    for _ in 0..500 {
        let p = g.sample_navigable(&mut a).unwrap();
        assert_eq!(Some(p), g.sample_navigable(&mut b));
        assert!(g.is_navigable(p) && w.is_free(p), "{p}");
        assert!(p.y.abs() < 1e-4);
    }
}
