//! The rasterizer's depth agrees with parry3d ray casts through the same pixel centres, on the
//! procedural apartments: the two views of the scene (rendering and collisions) are one geometry.

use sim::agent::AgentState;
use sim::collision::{AgentBody, CollisionWorld};
use sim::nav::{NavGrid, NavGridParams};
use sim::render::{CameraSpec, RenderOptions, Renderer, MAX_DEPTH_M, MIN_DEPTH_M};
use sim::rng::Rng;
use sim::scene::apartment::{split_scene, Split};

#[test]
fn rasterized_depth_matches_ray_casts_within_a_millimetre() {
    let cam = CameraSpec::new(64, 48);
    let k = cam.intrinsics();
    let (w, h) = (cam.width, cam.height);
    let (mut good, mut total) = (0usize, 0usize);
    let mut rng = Rng::new(42);
    for index in 0..5 {
        let scene = split_scene(Split::Val, index).unwrap();
        let renderer = Renderer::new(&scene, RenderOptions::default()).unwrap();
        let world = CollisionWorld::new(&scene, AgentBody::default()).unwrap();
        let grid = NavGrid::build(&world, scene.aabb(), &NavGridParams::default()).unwrap();
        for _ in 0..20 {
            let p = grid.sample_navigable(&mut rng).unwrap();
            let state = AgentState::new(p, rng.range(0.0, std::f64::consts::TAU) as f32);
            let pose = cam.pose_of(&state);
            let frame = renderer.render(&cam, &pose);
            // Ray-cast z-depth of every pixel centre: the ray has unit depth, so its parameter is z-depth.
            let cast: Vec<f32> = (0..w * h)
                .map(|idx| {
                    let (i, j) = (idx % w, idx / w);
                    let dir = pose.rotation * k.ray(i as f32 + 0.5, j as f32 + 0.5);
                    world
                        .raycast(pose.position, dir, 2.0 * MAX_DEPTH_M)
                        .unwrap_or(f32::INFINITY)
                })
                .collect();
            for j in 1..h - 1 {
                for i in 1..w - 1 {
                    let c = cast[j * w + i];
                    if !(MIN_DEPTH_M..=MAX_DEPTH_M).contains(&c) {
                        continue;
                    }
                    // Non-edge: no depth discontinuity to the four neighbours.
                    let smooth = [
                        cast[j * w + i - 1],
                        cast[j * w + i + 1],
                        cast[(j - 1) * w + i],
                        cast[(j + 1) * w + i],
                    ]
                    .iter()
                    .all(|n| (n - c).abs() < 0.05 * c);
                    if !smooth {
                        continue;
                    }
                    total += 1;
                    if (frame.depth_m[j * w + i] - c).abs() <= 1e-3 {
                        good += 1;
                    }
                }
            }
        }
    }
    let frac = good as f64 / total as f64;
    println!(
        "{good} of {total} non-edge pixels within 1 mm ({:.3}%)",
        100.0 * frac
    );
    assert!(total > 100_000, "enough pixels compared ({total})");
    assert!(
        frac >= 0.99,
        "only {:.3}% of non-edge pixels within 1 mm",
        100.0 * frac
    );
}
