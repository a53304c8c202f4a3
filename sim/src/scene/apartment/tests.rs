//! Tests of the procedural apartments: determinism, the split seeds, floor plans, closed walls
//! and free space for the agent (doorways, floor, door-to-door reachability).

use super::*;
use crate::collision::{AgentBody, CollisionWorld};

fn same_scene(a: &Scene, b: &Scene) -> bool {
    a.meshes == b.meshes && a.materials == b.materials && a.textures == b.textures
}

#[test]
fn same_seed_gives_identical_scenes_and_different_seeds_differ() {
    let a = generate_apartment(42, "a");
    assert!(same_scene(&a, &generate_apartment(42, "b")));
    assert!(!same_scene(&a, &generate_apartment(43, "a")));
    assert_eq!(layout(7), layout(7));
    assert_ne!(layout(7), layout(8));
}

#[test]
fn apartments_validate_and_stay_small() {
    for seed in [1, 2, 3] {
        let s = generate_apartment(seed, "t");
        s.validate().unwrap();
        assert!(
            (1000..15_000).contains(&s.triangle_count()),
            "seed {seed}: {} triangles",
            s.triangle_count()
        );
        assert!(s.textures.len() <= 15 && s.meshes.len() <= 20);
        let bytes: usize = s.textures.iter().map(|t| t.rgb.len()).sum();
        assert!(bytes < 3 << 20, "{bytes} texture bytes");
        let b = s.aabb();
        let size = b.max - b.min;
        assert!(size.x <= 18.5 && size.z <= 18.5, "footprint {size}");
        assert!(
            b.min.y >= -0.06 && b.max.y <= 2.9,
            "heights {} {}",
            b.min.y,
            b.max.y
        );
    }
}

#[test]
fn floor_area_and_room_count_are_those_of_real_flats() {
    for seed in 0..60 {
        let l = layout(seed);
        let area = l.floor_area_m2();
        assert!((40.0..=150.0).contains(&area), "seed {seed}: {area} m^2");
        assert!(
            (3..=7).contains(&l.rooms.len()),
            "seed {seed}: {} rooms",
            l.rooms.len()
        );
        assert!((2.5..=2.8).contains(&l.ceiling_height_m));
        let (lo, hi) = l.rooms.iter().fold(
            (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN)),
            |(lo, hi), r| (lo.min(r.min), hi.max(r.max)),
        );
        assert!(
            (hi - lo).max_element() <= 18.0 && (hi - lo).min_element() >= 5.0,
            "seed {seed}: {lo} {hi}"
        );
        // The rooms tile the footprint: no overlaps, so their areas add up to it at most.
        for (i, a) in l.rooms.iter().enumerate() {
            for b in &l.rooms[i + 1..] {
                let ov = (a.max.min(b.max) - a.min.max(b.min)).max(Vec2::ZERO);
                assert!(ov.x * ov.y < 1e-4, "seed {seed}: rooms overlap");
            }
        }
        assert!(area <= (hi - lo).x * (hi - lo).y + 1e-3);
    }
}

#[test]
fn every_room_is_reachable_and_every_door_sits_on_a_shared_wall() {
    for seed in 0..60 {
        let l = layout(seed);
        let mut seen = vec![false; l.rooms.len()];
        let mut stack = vec![0];
        while let Some(i) = stack.pop() {
            if std::mem::replace(&mut seen[i], true) {
                continue;
            }
            stack.extend(
                l.doors
                    .iter()
                    .filter(|d| d.rooms.contains(&i))
                    .flat_map(|d| d.rooms),
            );
        }
        assert!(seen.iter().all(|s| *s), "seed {seed}: unreachable rooms");
        for d in &l.doors {
            assert!((0.85..=1.7).contains(&d.width_m) && (2.0..=2.1).contains(&d.height_m));
            let [a, b] = [&l.rooms[d.rooms[0]], &l.rooms[d.rooms[1]]];
            // Both rooms reach the door's wall line, and the opening lies inside both edges.
            let c = Vec2::new(d.center.x, d.center.z);
            let t = Vec2::new(d.normal.z.abs(), d.normal.x.abs()) * (d.width_m * 0.5 + 0.1);
            for r in [a, b] {
                for p in [c - t, c + t] {
                    assert!(
                        p.cmpge(r.min - 1e-4).all() && p.cmple(r.max + 1e-4).all(),
                        "seed {seed}: door {d:?}"
                    );
                }
            }
            let into_b = (b.center() - a.center()).dot(d.normal);
            assert!(into_b > 0.0, "seed {seed}: normal points the wrong way");
        }
    }
}

#[test]
fn split_seeds_are_distinct_and_scenes_are_named_by_split() {
    let mut seeds = std::collections::HashSet::new();
    for split in Split::ALL {
        assert_eq!(Split::parse(split.name()).unwrap(), split);
        for i in 0..split.scene_count() {
            assert!(
                seeds.insert(scene_seed(split, i)),
                "{split:?} {i} repeats a seed"
            );
        }
    }
    assert_eq!(seeds.len(), 72 + 14 + 14);
    assert!(Split::parse("training").is_err());
    assert!(split_scene(Split::Val, 14).is_err());
    assert!(split_scene(Split::Train, 72).is_err());
    let s = split_scene(Split::Val, 3).unwrap();
    assert_eq!(s.name, "val/3");
    assert!(same_scene(
        &s,
        &generate_apartment(scene_seed(Split::Val, 3), "x")
    ));
}

#[test]
fn doorways_are_free_and_most_of_the_floor_is_navigable() {
    for seed in [scene_seed(Split::Train, 0), scene_seed(Split::Val, 0), 5] {
        let (scene, l) = (generate_apartment(seed, "t"), layout(seed));
        let world = CollisionWorld::new(&scene, AgentBody::default()).unwrap();
        for d in &l.doors {
            for off in [0.0, 0.45, -0.45] {
                let p = d.center + d.normal * off;
                assert!(
                    world.is_free(p),
                    "seed {seed}: door at {} blocked at offset {off}",
                    d.center
                );
            }
            // The floor is under the doorway, at y = 0.
            let y = world.floor_below(d.center + Vec3::Y * 0.5, 1.0).unwrap();
            assert!(y.abs() < 1e-4);
        }
        let (mut free, mut total) = (0, 0);
        for r in &l.rooms {
            let (lo, hi) = r.interior(l.wall_thickness_m);
            let (nx, nz) = (
                ((hi.x - lo.x) / 0.25) as usize,
                ((hi.y - lo.y) / 0.25) as usize,
            );
            for i in 0..nx {
                for j in 0..nz {
                    let p = Vec3::new(
                        lo.x + (i as f32 + 0.5) * 0.25,
                        0.0,
                        lo.y + (j as f32 + 0.5) * 0.25,
                    );
                    total += 1;
                    free += world.is_free(p) as usize;
                }
            }
        }
        let frac = free as f32 / total as f32;
        assert!(
            frac > 0.45,
            "seed {seed}: only {frac} of floor samples free"
        );
    }
}

#[test]
fn walls_close_every_room_above_the_doors() {
    // Above door height nothing opens: a ray from a room's centre must stop at its own walls.
    for seed in [11, 12] {
        let (scene, l) = (generate_apartment(seed, "t"), layout(seed));
        let world = CollisionWorld::new(&scene, AgentBody::default()).unwrap();
        let y = l.ceiling_height_m - 0.1;
        for r in &l.rooms {
            let (lo, hi) = r.interior(l.wall_thickness_m);
            let c = r.center();
            for k in 0..16 {
                let a = k as f32 * std::f32::consts::TAU / 16.0;
                let dir = Vec3::new(a.cos(), 0.0, a.sin());
                let tx = if dir.x > 1e-6 {
                    (hi.x - c.x) / dir.x
                } else if dir.x < -1e-6 {
                    (lo.x - c.x) / dir.x
                } else {
                    f32::MAX
                };
                let tz = if dir.z > 1e-6 {
                    (hi.y - c.z) / dir.z
                } else if dir.z < -1e-6 {
                    (lo.y - c.z) / dir.z
                } else {
                    f32::MAX
                };
                let t = world
                    .raycast(Vec3::new(c.x, y, c.z), dir, 30.0)
                    .expect("a ray escaped the apartment");
                assert!(
                    (t - tx.min(tz)).abs() < 1e-3,
                    "seed {seed} room {:?}: hit at {t}, wall at {}",
                    r.kind,
                    tx.min(tz)
                );
            }
        }
    }
}

#[test]
fn the_agent_can_walk_from_any_door_to_every_other_door() {
    for seed in [scene_seed(Split::Test, 0), 21] {
        let (scene, l) = (generate_apartment(seed, "t"), layout(seed));
        let world = CollisionWorld::new(&scene, AgentBody::default()).unwrap();
        let cell = 0.05;
        let (lo, hi) = l.rooms.iter().fold(
            (Vec2::splat(f32::MAX), Vec2::splat(f32::MIN)),
            |(lo, hi), r| (lo.min(r.min), hi.max(r.max)),
        );
        let (nx, nz) = (
            ((hi.x - lo.x) / cell) as usize,
            ((hi.y - lo.y) / cell) as usize,
        );
        let at = |k: usize| {
            Vec3::new(
                lo.x + ((k % nx) as f32 + 0.5) * cell,
                0.0,
                lo.y + ((k / nx) as f32 + 0.5) * cell,
            )
        };
        let index = |p: Vec3| ((p.z - lo.y) / cell) as usize * nx + ((p.x - lo.x) / cell) as usize;
        let mut seen = vec![false; nx * nz];
        let mut stack = vec![index(l.doors[0].center)];
        while let Some(k) = stack.pop() {
            if seen[k] || !world.is_free(at(k)) {
                continue;
            }
            seen[k] = true;
            let (i, j) = (k % nx, k / nx);
            stack.extend(
                [
                    (i > 0).then(|| k - 1),
                    (i + 1 < nx).then(|| k + 1),
                    (j > 0).then(|| k - nx),
                    (j + 1 < nz).then(|| k + nx),
                ]
                .into_iter()
                .flatten(),
            );
        }
        for d in &l.doors {
            assert!(
                seen[index(d.center)],
                "seed {seed}: door at {} is cut off",
                d.center
            );
        }
    }
}
