//! Developer tasks. `cargo xtask bench render` measures the rasterizer; results go to BENCHMARKS.md.

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use sim::env::SceneAssets;
use sim::render::{CameraPose, CameraSpec};
use sim::rng::Rng;
use sim::scene::apartment::{split_scene, Split};
use std::time::Instant;

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Benchmarks: `render`.
    Bench {
        name: String,
        /// Scene of the render benchmark.
        #[arg(long, default_value = "val/0")]
        scene: String,
        /// Seconds per resolution.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
}

fn main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Bench {
            name,
            scene,
            seconds,
        } => match name.as_str() {
            "render" => bench_render(&scene, seconds),
            other => bail!("unknown benchmark '{other}' (known: render)"),
        },
    }
}

/// RGB-D frames per second over random navigable poses of a scene, rendered in batches of 64
/// (as the batched environment does) on all cores.
fn bench_render(scene: &str, seconds: f64) -> Result<()> {
    let (split, index) = scene
        .split_once('/')
        .ok_or_else(|| anyhow::anyhow!("--scene: expected split/index"))?;
    let s = split_scene(Split::parse(split)?, index.parse()?)?;
    let assets = SceneAssets::new(s, Default::default(), Default::default())?;
    println!(
        "scene {scene}: {} triangles, {} textures, {} threads",
        assets.renderer.triangle_count(),
        assets.scene.textures.len(),
        rayon::current_num_threads()
    );
    let mut rng = Rng::new(1);
    let batch = 64;
    for (w, h) in [(128, 128), (256, 256), (341, 192)] {
        let cam = CameraSpec::new(w, h);
        let poses: Vec<CameraPose> = (0..batch * 16)
            .map(|_| {
                let p = assets
                    .grid
                    .sample_navigable(&mut rng)
                    .expect("navigable cell");
                let yaw = rng.range(0.0, std::f64::consts::TAU) as f32;
                cam.pose_of(&sim::agent::AgentState::new(p, yaw))
            })
            .collect();
        let mut rgb = vec![0u8; batch * w * h * 3];
        let mut depth = vec![0f32; batch * w * h];
        assets
            .renderer
            .render_batch(&cam, &poses[..batch], &mut rgb, &mut depth); // warm-up
        let t = Instant::now();
        let mut frames = 0;
        let mut k = 0;
        while t.elapsed().as_secs_f64() < seconds {
            let b = &poses[(k % 16) * batch..][..batch];
            assets.renderer.render_batch(&cam, b, &mut rgb, &mut depth);
            frames += batch;
            k += 1;
        }
        println!(
            "render {w}x{h} rgbd: {:.0} frames/s",
            frames as f64 / t.elapsed().as_secs_f64()
        );
        // Where the time goes, on one thread: scan conversion vs shading.
        let mut scratch = sim::render::raster::Scratch::default();
        let (mut t_raster, mut t_shade) = (0.0, 0.0);
        let mut cover = 0usize;
        for p in &poses {
            let t0 = Instant::now();
            sim::render::raster::rasterize(&assets.renderer, &cam, p, &mut scratch);
            let t1 = Instant::now();
            sim::render::shade::shade(
                &assets.renderer,
                &cam,
                &scratch,
                &mut rgb[..w * h * 3],
                &mut depth[..w * h],
            );
            t_shade += t1.elapsed().as_secs_f64();
            t_raster += (t1 - t0).as_secs_f64();
            cover += scratch.setups.len();
        }
        let n = poses.len() as f64;
        println!(
            "  one thread: raster {:.3} ms, shade {:.3} ms per frame ({:.0} ns/pixel), {:.0} visible triangles",
            1e3 * t_raster / n,
            1e3 * t_shade / n,
            1e9 * t_shade / n / (w * h) as f64,
            cover as f64 / n
        );
    }
    Ok(())
}
