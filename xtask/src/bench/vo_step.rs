//! `cargo xtask bench vo-step`: the VO step an agent runs (CP-Net on its last two frames, the
//! walls' heading of the newest frame, then the label-free refinement: of the translation alone
//! where the walls pin the yaw), batched over environments, on rendered frames of a val
//! apartment. Prints `vo-step res=WxH envs=N: <x> steps/s` (one step = one environment's
//! motion estimate), with the network's and the refinement's shares.

use anyhow::Result;
use sim::agent::Action;
use sim::env::{BatchEnv, EnvConfig, NavEnv, SceneAssets};
use sim::rng::Rng;
use sim::scene::apartment::{split_scene, Split};
use sim::task::episode::{sample_episodes, EpisodeRules};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use uvonav::cli::HeadingArg;
use uvonav::vo::heading::WallDirection;
use uvonav::vo::odometry::{HeadingStep, Odometry};

/// `cargo xtask bench vo-step`'s flags.
#[derive(clap::Args)]
pub struct Args {
    /// The VO weights (file or folder).
    #[arg(long, default_value = "assets/vo/cpu")]
    weights: PathBuf,
    /// Environments estimated together.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Refinement iterations per step (0: the network alone).
    #[arg(long, default_value_t = 10)]
    refine: usize,
    /// `walls`: each step's yaw pinned to the walls (`vo::heading`) and the translation refined
    /// alone, as the agent's VO goal does by default; `vo`: the VO's own 3-parameter
    /// refinement (multi-start, three levels).
    #[arg(long, value_enum, default_value = "walls")]
    heading: HeadingArg,
    /// With the walls' heading: no zero-motion test (by default a pinned step's translation is
    /// zeroed where standing still explains its two frames about as well: `vo::odometry::Standing`).
    #[arg(long)]
    no_standing: bool,
    /// Seconds of timed steps (at least 3 batches).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
}

pub fn run(a: &Args) -> Result<()> {
    let heading = a.heading.config();
    let vo = Odometry::load(
        &uvonav::paths::existing(&a.weights, "VO weights")?,
        a.refine,
    )?
    .with_heading(heading)
    .with_standing(a.heading.standing(a.no_standing));
    let alone = Odometry::load(&uvonav::paths::existing(&a.weights, "VO weights")?, 0)?;
    let cam = vo.camera();
    let assets = Arc::new(SceneAssets::new(
        split_scene(Split::Val, 0)?,
        Default::default(),
        Default::default(),
    )?);
    let eps = sample_episodes(
        &assets.grid,
        "val/0",
        a.envs,
        &EpisodeRules::default(),
        &mut Rng::new(1),
    )?;
    let config = EnvConfig {
        camera: cam.clone(),
        ..Default::default()
    };
    let envs: Vec<NavEnv> = eps
        .iter()
        .enumerate()
        .map(|(i, e)| NavEnv::new(assets.clone(), config.clone(), e, i as u64))
        .collect::<Result<_, _>>()?;
    // Pairs of consecutive frames: the start view and one step forward (a left turn where a
    // forward step would end the episode's first move in a wall does not matter here).
    let mut batch = BatchEnv::new(envs);
    let px = cam.width * cam.height;
    // In parallel over environments, as the agent computes them.
    let cues = |b: &BatchEnv| -> Vec<Vec<f32>> {
        use rayon::prelude::*;
        (0..a.envs)
            .into_par_iter()
            .map(|i| {
                vo.cues(
                    &b.rgb[i * px * 3..(i + 1) * px * 3],
                    &b.depth_m[i * px..(i + 1) * px],
                )
            })
            .collect()
    };
    let walls = |b: &BatchEnv| -> Vec<Option<WallDirection>> {
        (0..a.envs)
            .map(|i| vo.wall(&b.depth_m[i * px..(i + 1) * px]))
            .collect()
    };
    let before = cues(&batch);
    let walls_before = walls(&batch);
    batch.step(&vec![Action::MoveForward; a.envs]);
    let collided: Vec<bool> = batch.envs.iter().map(|e| e.proprio().collided).collect();
    let after = cues(&batch);
    let pairs: Vec<(&[f32], &[f32])> = before
        .iter()
        .zip(&after)
        .map(|(x, y)| (x.as_slice(), y.as_slice()))
        .collect();
    // One step: the newest frame's cues (and walls), then the motion estimates of the whole
    // batch (with the walls: the network, each step's yaw pinned, the translation refined).
    let estimate = |o: &Odometry| -> Result<()> {
        if heading.is_none() {
            o.estimate(&pairs)?;
            return Ok(());
        }
        let walls_after: Vec<_> = {
            use rayon::prelude::*;
            (0..a.envs)
                .into_par_iter()
                .map(|i| o.wall(&batch.depth_m[i * px..(i + 1) * px]))
                .collect()
        };
        let mut headings: Vec<_> = (0..a.envs)
            .map(|i| {
                let mut h = o.episode_heading();
                h.start(walls_before[i]);
                h
            })
            .collect();
        let mut steps: Vec<HeadingStep> = headings
            .iter_mut()
            .enumerate()
            .map(|(i, h)| HeadingStep {
                heading: h,
                prev_yaw: 0.0,
                wall: walls_after[i],
                action: Some(Action::MoveForward),
                collided: collided[i],
            })
            .collect();
        std::hint::black_box(o.heading_motions(&pairs, &mut steps)?);
        Ok(())
    };
    let time = |o: &Odometry, with_cues: bool| -> Result<f64> {
        estimate(o)?; // warm-up
        let (start, mut n) = (Instant::now(), 0usize);
        while n < 3 || start.elapsed().as_secs_f64() < a.seconds {
            if with_cues {
                std::hint::black_box(cues(&batch));
            }
            estimate(o)?;
            n += 1;
        }
        Ok((n * a.envs) as f64 / start.elapsed().as_secs_f64())
    };
    let t = Instant::now();
    for _ in 0..20 {
        std::hint::black_box(cues(&batch));
    }
    let cue_s = t.elapsed().as_secs_f64() / (20 * a.envs) as f64;
    let (step, full, net) = (time(&vo, true)?, time(&vo, false)?, time(&alone, false)?);
    println!(
        "vo-step res={}x{} envs={}: {step:.1} steps/s",
        cam.width, cam.height, a.envs
    );
    if heading.is_some() {
        let pinned = walls_before.iter().filter(|w| w.is_some()).count();
        println!("  heading pinned to the walls ({pinned} of {} frames measured them): the translation refined alone", a.envs);
    }
    println!(
        "  without the cues: network alone {net:.1} steps/s, network + {} refinement iterations {full:.1} steps/s; cues {:.2} ms per frame",
        a.refine,
        cue_s * 1e3
    );
    Ok(())
}
