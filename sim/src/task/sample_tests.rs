//! Tests of episode sampling and checking on small scenes with real geodesics.
//! Part of `sample.rs` (`mod tests`), kept apart so that each file stays short.

use super::*;
use crate::agent::AgentState;
use crate::collision::{AgentBody, CollisionWorld};
use crate::nav::NavGridParams;
use crate::scene::{Material, Mesh, Scene};
use std::sync::OnceLock;

const SCENE: &str = "test/two_rooms";

fn scene(name: &str, floor_max_x: f32, floor_max_z: f32, walls: &[(Vec3, Vec3)]) -> Scene {
    let floor = Mesh {
        name: "floor".into(),
        positions: vec![
            Vec3::ZERO,
            Vec3::new(0.0, 0.0, floor_max_z),
            Vec3::new(floor_max_x, 0.0, floor_max_z),
            Vec3::new(floor_max_x, 0.0, 0.0),
        ],
        uvs: vec![],
        indices: vec![[0, 1, 2], [0, 2, 3]],
        material: 0,
    };
    let mut meshes = vec![floor];
    meshes.extend(walls.iter().map(|(a, b)| Mesh {
        name: "wall".into(),
        ..crate::nav::test_scenes::box_mesh(*a, *b)
    }));
    let materials = vec![Material {
        name: "grey".into(),
        base_color: [0.5; 3],
        texture: None,
    }];
    Scene {
        name: name.into(),
        meshes,
        materials,
        textures: vec![],
    }
}

fn grid_of(s: &Scene) -> NavGrid {
    let world = CollisionWorld::new(s, AgentBody::default()).unwrap();
    NavGrid::build(&world, s.aabb(), &NavGridParams::default()).unwrap()
}

/// A 10 x 8 m floor split by a wall from z = 0 to 5.5 at x = 5 (so crossing pairs detour), with
/// a closed 1 x 1 m closet at x 8.5-9.5, z 0.5-1.5 whose floor is a small island of its own.
fn two_rooms() -> &'static NavGrid {
    static GRID: OnceLock<NavGrid> = OnceLock::new();
    GRID.get_or_init(|| {
        let v = Vec3::new;
        let walls = [
            (v(4.9, 0.0, 0.0), v(5.1, 2.5, 5.5)),
            (v(8.4, 0.0, 0.4), v(9.6, 2.5, 0.5)),
            (v(8.4, 0.0, 1.5), v(9.6, 2.5, 1.6)),
            (v(8.4, 0.0, 0.4), v(8.5, 2.5, 1.6)),
            (v(9.5, 0.0, 0.4), v(9.6, 2.5, 1.6)),
        ];
        grid_of(&scene(SCENE, 10.0, 8.0, &walls))
    })
}

fn episode(start: Vec3, goal: Vec3) -> Episode {
    Episode {
        episode_id: "0".into(),
        scene_id: SCENE.into(),
        start_position: start.to_array(),
        start_rotation: [0.0, 0.0, 0.0, 1.0],
        goals: vec![Goal {
            position: goal.to_array(),
            radius: None,
        }],
        info: None,
        shortest_paths: None,
    }
}

#[test]
fn near_straight_pairs_are_kept_with_habitats_quadratic_probability() {
    let r = EpisodeRules::default();
    assert_eq!(r.keep_probability(1.1), 1.0);
    assert_eq!(r.keep_probability(2.0), 1.0);
    assert!((r.keep_probability(1.0) - 20.0 * 0.02f64.powi(2)).abs() < 1e-6);
    assert!((r.keep_probability(1.05) - 20.0 * 0.07f64.powi(2)).abs() < 1e-6);
    assert!(r.keep_probability(1.09) < 0.25);
}

#[test]
fn sampled_episodes_obey_every_rule_and_repeat_for_the_same_seed() {
    let grid = two_rooms();
    let rules = EpisodeRules::default();
    let eps = sample_episodes(grid, SCENE, 16, &rules, &mut Rng::new(7)).unwrap();
    assert_eq!(eps.len(), 16);
    for (i, e) in eps.iter().enumerate() {
        assert_eq!(e.episode_id, i.to_string());
        assert_eq!(e.scene_id, SCENE);
        e.validate().unwrap();
        let q = e.start_rotation;
        assert!(q[0] == 0.0 && q[2] == 0.0, "yaw-only rotation {q:?}");
        let yaw = AgentState::yaw_from_quat_xyzw(q);
        assert!((AgentState::new(Vec3::ZERO, yaw).quat_xyzw()[3].abs() - q[3].abs()).abs() < 1e-5);
        let (start, goal) = (e.start_position(), e.goal_position());
        assert!(grid.is_navigable(start) && grid.is_navigable(goal));
        assert!((start.y - goal.y).abs() <= rules.max_dy_m);
        for p in [start, goal] {
            assert!(
                grid.island_radius(grid.island_of(p).unwrap()) >= rules.min_island_radius_m,
                "{p}"
            );
        }
        let geo_m = GeodesicField::compute(grid, goal).distance(start);
        assert!((1.0..=30.0).contains(&geo_m), "geodesic {geo_m}");
        assert!((e.info.as_ref().unwrap().geodesic_distance - geo_m).abs() < 1e-4);
        assert_eq!(check_episode(grid, e), Ok(()), "episode {i}");
    }
    let again = sample_episodes(grid, SCENE, 16, &rules, &mut Rng::new(7)).unwrap();
    assert_eq!(eps, again, "same seed, same episodes");
    let other = sample_episodes(grid, SCENE, 16, &rules, &mut Rng::new(8)).unwrap();
    assert_ne!(eps, other);
}

#[test]
fn sampling_mostly_rejects_near_straight_pairs_and_spreads_start_yaws() {
    let grid = two_rooms();
    let eps =
        sample_episodes(grid, SCENE, 30, &EpisodeRules::default(), &mut Rng::new(11)).unwrap();
    let ratio = |s: Vec3, g: Vec3, geo_m: f32| geo_m / (s - g).length();
    // In this open scene most random pairs are near-straight (ratio < 1.1)...
    let mut rng = Rng::new(3);
    let (mut pairs, mut straight_pairs) = (0, 0);
    while pairs < 40 {
        let (s, g) = (
            grid.sample_navigable(&mut rng).unwrap(),
            grid.sample_navigable(&mut rng).unwrap(),
        );
        let geo_m = GeodesicField::compute(grid, g).distance(s);
        if geo_m.is_finite()
            && geo_m >= 1.0
            && grid.island_of(s) != grid.island_of(Vec3::new(9.0, 0.0, 1.0))
        {
            pairs += 1;
            straight_pairs += (ratio(s, g, geo_m) < 1.1) as usize;
        }
    }
    assert!(
        straight_pairs * 2 > pairs,
        "only {straight_pairs} of {pairs} random pairs are near-straight"
    );
    // ...and habitat's rule keeps each with probability <= 0.29, so among the accepted episodes
    // they must be a minority.
    let straight = eps
        .iter()
        .filter(|e| {
            e.info.as_ref().unwrap().geodesic_distance
                / (e.start_position() - e.goal_position()).length()
                < 1.1
        })
        .count();
    assert!(
        straight * 5 < eps.len() * 2,
        "{straight} of {} near-straight",
        eps.len()
    );
    let yaws: Vec<f32> = eps
        .iter()
        .map(|e| AgentState::yaw_from_quat_xyzw(e.start_rotation))
        .collect();
    assert!(
        yaws.iter().any(|y| *y > 1.5) && yaws.iter().any(|y| *y < -1.5),
        "{yaws:?}"
    );
}

#[test]
fn a_scene_with_only_small_islands_fails_naming_the_scene() {
    let grid = grid_of(&scene("tiny/closet", 1.0, 1.0, &[]));
    let err = sample_episodes(
        &grid,
        "tiny/closet",
        2,
        &EpisodeRules::default(),
        &mut Rng::new(1),
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("tiny/closet") && msg.contains("0 of 2"),
        "{msg}"
    );
}

#[test]
fn check_episode_names_the_rule_a_bad_episode_breaks() {
    let grid = two_rooms();
    let v = |x, z| Vec3::new(x, 0.0, z);
    let cases = [
        (episode(v(2.0, 4.0), v(9.0, 1.0)), "unreachable"),
        (
            episode(v(2.0, 4.0), v(20.0, 1.0)),
            "not on a navigable cell",
        ),
        (episode(v(2.0, 4.0), v(2.5, 4.0)), "outside [1, 30]"),
        (
            episode(Vec3::new(2.0, 2.0, 4.0), v(2.0, 7.0)),
            "floor level",
        ),
    ];
    for (e, needle) in cases {
        let msg = check_episode(grid, &e).unwrap_err();
        assert!(msg.contains(needle), "'{needle}' not in: {msg}");
    }
    assert_eq!(
        check_episode(grid, &episode(v(2.0, 2.0), v(8.0, 2.0))),
        Ok(())
    );
}
