//! Geodesic field tests on hand-built rooms whose shortest paths are known in closed form
//! (straight lines, taut strings around inflated wall ends, sealed rooms).

use super::*;
use crate::nav::sight::CellMask;
use crate::nav::test_scenes::{room, world};
use crate::nav::NavGridParams;

fn grid_of(scene: &crate::scene::Scene) -> NavGrid {
    NavGrid::build(&world(scene), scene.aabb(), &NavGridParams::default()).unwrap()
}

fn polyline_m(points: &[Vec3]) -> f32 {
    points.windows(2).map(|w| (w[1] - w[0]).length()).sum()
}

#[test]
fn geodesic_across_open_floor_equals_euclidean_in_every_direction() {
    let g = grid_of(&room(0.0, 0.0, 6.0, 6.0, &[]));
    let goal = Vec3::new(1.01, 0.0, 0.97);
    let f = GeodesicField::compute(&g, goal);
    for deg in [0.0f32, 30.0, 45.0, 60.0, 90.0, 17.0] {
        let a = deg.to_radians();
        let p = goal + Vec3::new(a.cos(), 0.0, a.sin()) * 4.1;
        let d = f.distance(p);
        assert!((d / 4.1 - 1.0).abs() < 0.01, "{deg} deg: {d}");
        let dir = f.descent_direction(p).unwrap();
        assert!(
            dir.dot(-Vec2::new(a.cos(), a.sin())) > 0.999,
            "{deg} deg: direction {dir}"
        );
    }
    assert!(f.distance(goal) < 1e-4);
    assert!(
        (f.distance(goal + Vec3::new(0.013, 0.0, -0.021)) - 0.0247).abs() < 1e-3,
        "exact near the goal"
    );
    assert_eq!(f.descent_direction(goal), None);
}

#[test]
fn geodesic_around_a_wall_matches_the_taut_string_around_its_inflated_end() {
    // A 0.1 m wall from the left wall to x = 0; start and goal on either side of it.
    let wall = (Vec3::new(-3.0, 0.0, -0.05), Vec3::new(0.0, 2.5, 0.05));
    let g = grid_of(&room(-3.0, -3.0, 3.0, 3.0, &[wall]));
    let (start, goal) = (Vec3::new(-1.0, 0.0, -1.5), Vec3::new(-1.0, 0.0, 1.5));
    // The agent's centre must keep 0.18 m from the wall: the string wraps two quarter-rounded
    // corners of radius r around (0, -+0.05) and runs 0.1 m straight between them.
    let r = 0.18f32;
    let c1 = Vec2::new(0.0, -0.05);
    let a = Vec2::new(start.x, start.z) - c1;
    let tangent = (a.length_squared() - r * r).sqrt();
    let arc_rad = -(a.y.atan2(a.x) + (r / a.length()).acos());
    assert!(arc_rad > 0.0 && arc_rad < 1.0);
    let expected = 2.0 * (tangent + r * arc_rad) + 0.1;
    let f = GeodesicField::compute(&g, goal);
    let d = f.distance(start);
    assert!(
        (d / expected - 1.0).abs() < 0.02,
        "geodesic {d}, taut string {expected}"
    );
    let path = f.path(start);
    assert_eq!(path[0], start);
    assert!((*path.last().unwrap() - goal).length() < 1e-4);
    assert!(
        (polyline_m(&path) / d - 1.0).abs() < 0.005,
        "path {} vs {d}",
        polyline_m(&path)
    );
    assert!(path.iter().all(|p| g.is_navigable(*p)));
    assert!(
        path.iter().any(|p| p.x > 0.1),
        "the path goes round the wall's end"
    );
    let dir = f.descent_direction(start).unwrap();
    let to_corner = (Vec2::new(0.18, -0.05) - Vec2::new(start.x, start.z)).normalize();
    assert!(dir.dot(to_corner) > 0.99, "heads for the wall's end: {dir}");
}

#[test]
fn sealed_rooms_are_unreachable_and_goals_in_walls_snap_to_the_nearest_side() {
    let wall = (Vec3::new(-0.05, 0.0, -3.0), Vec3::new(0.05, 2.5, 3.0));
    let g = grid_of(&room(-3.0, -3.0, 3.0, 3.0, &[wall]));
    let f = GeodesicField::compute(&g, Vec3::new(1.5, 0.0, 0.0));
    assert!(f.distance(Vec3::new(-1.5, 0.0, 0.0)).is_infinite());
    assert!(f.path(Vec3::new(-1.5, 0.0, 0.0)).is_empty());
    assert_eq!(f.descent_direction(Vec3::new(-1.5, 0.0, 0.0)), None);
    assert!((f.distance(Vec3::new(1.5, 0.0, 2.0)) - 2.0).abs() < 1e-3);
    // In the wall at x = -0.03: the nearest free centre is on the left, at x = -0.275 and
    // z = 1.0 -+ 0.025 (free centres sit at 0.275 m from the wall's middle on either side).
    let snapped = GeodesicField::compute(&g, Vec3::new(-0.03, 0.0, 1.0));
    assert!(snapped.is_reachable());
    let d = snapped.distance(Vec3::new(-1.225, 0.0, 1.0));
    assert!((d - 0.95f32.hypot(0.025)).abs() < 1e-3, "{d}");
    assert!(snapped.distance(Vec3::new(1.5, 0.0, 1.0)).is_infinite());
    let far = GeodesicField::compute(&g, Vec3::new(10.0, 0.0, 0.0));
    assert!(!far.is_reachable() && f32::is_infinite(far.distance(Vec3::new(1.5, 0.0, 0.0))));
}

/// Shortest path lengths (in cells) from `verts[0]` over the visibility graph of `verts`.
fn visibility_dijkstra(m: &CellMask, verts: &[Vec2]) -> Vec<f32> {
    let nv = verts.len();
    let mut dist = vec![f32::INFINITY; nv];
    let mut done = vec![false; nv];
    dist[0] = 0.0;
    while let Some(u) = (0..nv)
        .filter(|&i| !done[i] && dist[i].is_finite())
        .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
    {
        done[u] = true;
        for v in 0..nv {
            let c = dist[u] + verts[u].distance(verts[v]);
            if !done[v] && c < dist[v] && m.line_of_sight(verts[u], verts[v], true) {
                dist[v] = c;
            }
        }
    }
    dist
}

#[test]
fn geodesic_matches_a_corner_visibility_graph_on_random_clutter() {
    for seed in 0..3u64 {
        let mut rng = crate::rng::Rng::new(seed);
        let boxes: Vec<(Vec3, Vec3)> = (0..10)
            .map(|_| {
                let (x, z) = (rng.range(0.0, 7.0) as f32, rng.range(0.0, 7.0) as f32);
                let (w, d) = (rng.range(0.1, 1.5) as f32, rng.range(0.1, 1.5) as f32);
                (Vec3::new(x, 0.0, z), Vec3::new(x + w, 1.0, z + d))
            })
            .collect();
        let g = grid_of(&room(0.0, 0.0, 8.0, 8.0, &boxes));
        let goal = g.sample_navigable(&mut rng).unwrap();
        let f = GeodesicField::compute(&g, goal);
        // Reference: exact shortest paths among the blocked squares through their convex corners.
        let mut verts = vec![f.to_grid(goal)];
        for cj in 0..g.nz as i64 {
            for ci in 0..g.nx as i64 {
                let cells = [(ci, cj), (ci + 1, cj), (ci, cj + 1), (ci + 1, cj + 1)];
                if cells.iter().filter(|c| !f.mask.free(c.0, c.1)).count() == 1 {
                    verts.push(Vec2::new(ci as f32 + 0.5, cj as f32 + 0.5));
                }
            }
        }
        let vd = visibility_dijkstra(&f.mask, &verts);
        for _ in 0..200 {
            let p = g.sample_navigable(&mut rng).unwrap();
            let d = f.distance(p);
            assert_eq!(
                d.is_finite(),
                g.island_of(p) == g.island_of(goal),
                "reachability at {p}"
            );
            let q = f.to_grid(p);
            let reference = (0..verts.len())
                .filter(|&i| vd[i].is_finite() && f.mask.line_of_sight(verts[i], q, true))
                .map(|i| (vd[i] + verts[i].distance(q)) * g.cell_m)
                .fold(f32::INFINITY, f32::min);
            if reference.is_finite() && reference > 0.5 {
                assert!(
                    d <= reference * 1.01,
                    "seed {seed} at {p}: field {d}, reference {reference}"
                );
            }
            if d.is_finite() && d < reference * 0.99 {
                // Shorter than the corner graph only through diagonal gaps it cannot thread: the
                // field's own path must then stay on free cells and be as long as claimed.
                let path = f.path(p);
                assert!((polyline_m(&path) - d).abs() < 1e-3 * d.max(1.0));
                for w in path.windows(2) {
                    let (a, b) = (f.to_grid(w[0]), f.to_grid(w[1]));
                    let k = (a.distance(b) * 20.0) as usize + 1;
                    for s in 1..k {
                        let x = a + (b - a) * (s as f32 / k as f32);
                        assert!(
                            f.mask.free(x.x.round() as i64, x.y.round() as i64),
                            "path leaves the free cells at {x}"
                        );
                    }
                }
            }
        }
    }
}
