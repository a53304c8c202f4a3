//! The evaluation loop: episodes run in a batch of environments (rendered in one parallel call
//! per step), each with its own seeds, so results are byte-identical whatever the batch size;
//! each finished episode is appended to `partial.csv` at once, so a killed run resumes.

use super::agent::{Agent, Frame, Observation};
use super::episodes::EpisodeSet;
use super::report::{write_csv, EpisodeResult, CSV_HEADER};
use super::sensors::Sensors;
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use glam::Vec3;
use serde::{Deserialize, Serialize};
use sim::env::{BatchEnv, EnvConfig, NavEnv};
use sim::rng::Rng;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What makes two evaluations the same run (saved as `eval.json`; a resumed run must match).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSettings {
    /// Where the episodes come from (`val`, a file, a mesh) and how many were taken.
    pub source: String,
    pub episodes: usize,
    pub agent: String,
    /// The policy's weights folder (`--agent oracle` names the shipped one), when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    /// The VO a GPS-free agent dead-reckons with (weights and refinement), when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vo: Option<String>,
    /// The map guide's settings, for an agent guided by its own map (`--map`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::mapping::GuideParams>,
    pub noise: super::sensors::NoiseSpec,
    pub denoise: Option<super::sensors::Denoise>,
    pub deterministic: bool,
    pub seed: u64,
    pub actuation: String,
}

/// How to run it (none of this changes the results).
pub struct RunOptions {
    pub out: PathBuf,
    /// Environments stepped together.
    pub envs: usize,
    /// Top-down pictures of the first K episodes.
    pub pictures: usize,
}

/// The seed of everything random in episode `index` (actuation, sensor noise, sampled actions).
fn episode_seed(seed: u64, index: usize) -> u64 {
    Rng::derive(seed, 0x5eed_0000 + index as u64).next_u64()
}

/// One slot's running episode.
struct Running {
    index: usize,
    collisions: usize,
    noise_rng: Rng,
    /// One noise stream per extra view.
    view_rngs: Vec<Rng>,
    /// True positions, only for the episodes that get a picture.
    path: Option<Vec<Vec3>>,
}

/// Runs `agent` over `set` and returns every episode's result in episode order.
pub fn evaluate(
    agent: &mut dyn Agent,
    set: &EpisodeSet,
    env_config: &EnvConfig,
    sensors: &Sensors,
    settings: &EvalSettings,
    opts: &RunOptions,
) -> Result<Vec<EpisodeResult>> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let mut done = resume(&opts.out, settings)?;
    let partial = opts.out.join("partial.csv");
    let mut log = std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(&partial)
        .with_context(|| format!("opening {}", partial.display()))?;
    let pending: Vec<usize> = (0..set.episodes.len())
        .filter(|i| !done.contains_key(i))
        .collect();
    let mut todo = pending.into_iter();
    let cam = agent.camera();
    let extra = agent.extra_cameras();
    let reads_rgb = agent.reads_rgb();
    let config = EnvConfig {
        camera: cam.clone(),
        ..env_config.clone()
    };
    let start = |index: usize| -> Result<(NavEnv, Running)> {
        let ep = &set.episodes[index];
        let seed = episode_seed(settings.seed, index);
        let env = NavEnv::new(set.scenes[&ep.scene_id].clone(), config.clone(), ep, seed)?;
        let path = (index < opts.pictures).then(|| vec![env.true_state().position]);
        let running = Running {
            index,
            collisions: 0,
            noise_rng: Rng::derive(seed, 0x0b5e),
            view_rngs: (0..extra.len())
                .map(|k| Rng::derive(seed, 0x0b5f + k as u64))
                .collect(),
            path,
        };
        Ok((env, running))
    };
    let mut envs = vec![];
    let mut slots: Vec<Option<Running>> = vec![];
    for index in todo.by_ref().take(opts.envs.max(1)) {
        let (env, running) = start(index)?;
        agent.reset(envs.len(), index, episode_seed(settings.seed, index));
        envs.push(env);
        slots.push(Some(running));
    }
    let mut progress = Progress::resumed("episodes", set.episodes.len(), done.len());
    if envs.is_empty() {
        progress.finish(done.len());
        return finish(&opts.out, done);
    }
    let mut batch = BatchEnv::new(envs).with_views(extra.clone());
    // Noisy copies of the frames (the main camera's, then each extra view's), only when there
    // is sensor noise; else the agent reads the rendered buffers themselves.
    let mut noisy = (!sensors.is_clean()).then(|| {
        let mut frames = vec![(batch.rgb.clone(), batch.depth_m.clone())];
        frames.extend(
            batch
                .views
                .iter()
                .map(|v| (v.rgb.clone(), v.depth_m.clone())),
        );
        frames
    });
    // Running sums for the progress line (successes, SPL), not a pass over every result.
    let (mut successes, mut spl_sum) = (0usize, 0f64);
    for r in done.values() {
        (successes, spl_sum) = (successes + r.success as usize, spl_sum + r.spl as f64);
    }
    while slots.iter().any(Option::is_some) {
        if let Some(frames) = &mut noisy {
            // Each slot from its own episode's noise streams.
            for (k, (rgb, depth)) in frames.iter_mut().enumerate() {
                let (c, src_rgb, src_depth) = match k {
                    0 => (&cam, &batch.rgb, &batch.depth_m),
                    _ => {
                        let v = &batch.views[k - 1];
                        (&v.camera, &v.rgb, &v.depth_m)
                    }
                };
                rgb.copy_from_slice(src_rgb);
                depth.copy_from_slice(src_depth);
                let p = c.width * c.height;
                for (i, s) in slots.iter_mut().enumerate() {
                    if let Some(r) = s {
                        let rng = match k {
                            0 => &mut r.noise_rng,
                            _ => &mut r.view_rngs[k - 1],
                        };
                        sensors.apply_to(
                            (k > 0 || reads_rgb).then(|| &mut rgb[i * p * 3..(i + 1) * p * 3]),
                            &mut depth[i * p..(i + 1) * p],
                            c.width,
                            c.height,
                            rng,
                        );
                    }
                }
            }
        }
        // (camera, rgb, depth) of the main camera and of every extra view, as the agent sees them.
        let frames: Vec<(&sim::render::CameraSpec, &[u8], &[f32])> = match &noisy {
            Some(f) => std::iter::once(&cam)
                .chain(batch.views.iter().map(|v| &v.camera))
                .zip(f)
                .map(|(c, (r, d))| (c, &r[..], &d[..]))
                .collect(),
            None => std::iter::once((&cam, &batch.rgb[..], &batch.depth_m[..]))
                .chain(
                    batch
                        .views
                        .iter()
                        .map(|v| (&v.camera, &v.rgb[..], &v.depth_m[..])),
                )
                .collect(),
        };
        let frame = |k: usize, i: usize| {
            let (c, rgb, depth) = frames[k];
            let p = c.width * c.height;
            Frame {
                rgb: &rgb[i * p * 3..(i + 1) * p * 3],
                depth_m: &depth[i * p..(i + 1) * p],
            }
        };
        let obs: Vec<Observation> = batch
            .envs
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let main = frame(0, i);
                Observation {
                    rgb: main.rgb,
                    depth_m: main.depth_m,
                    views: (1..frames.len()).map(|k| frame(k, i)).collect(),
                    proprio: e.proprio(),
                }
            })
            .collect();
        let active: Vec<bool> = slots.iter().map(Option::is_some).collect();
        let privileged = agent.privileged().then_some(&batch.envs[..]);
        let actions = agent.act(&obs, &active, privileged)?;
        drop(obs);
        let outcomes = batch.step(&actions);
        for (i, o) in outcomes.into_iter().enumerate() {
            let (Some(o), Some(r)) = (o, slots[i].as_mut()) else {
                continue;
            };
            let e = &batch.envs[i];
            r.collisions += e.proprio().collided as usize;
            if let Some(p) = &mut r.path {
                p.push(e.true_state().position);
            }
            if !o.done() {
                continue;
            }
            let m = o.metrics.expect("metrics at the end of an episode");
            let ep = &set.episodes[r.index];
            let result = EpisodeResult {
                index: r.index,
                episode_id: ep.episode_id.clone(),
                scene: ep.scene_id.clone(),
                geodesic_start_m: ep.info.as_ref().map_or(f32::NAN, |i| i.geodesic_distance),
                steps: m.steps,
                collisions: r.collisions,
                success: m.success,
                spl: m.spl,
                soft_spl: m.soft_spl,
                final_distance_m: m.distance_to_goal_m,
            };
            writeln!(log, "{}", result.csv_row())?;
            log.flush()?;
            if let Some(p) = r.path.take() {
                super::pictures::episode_picture(&opts.out, e, ep, &p, &result)?;
            }
            (successes, spl_sum) = (successes + m.success as usize, spl_sum + m.spl as f64);
            done.insert(r.index, result);
            let n = done.len() as f64;
            progress.set_message(format!(
                "SR {:.1}% SPL {:.3}",
                100.0 * successes as f64 / n,
                spl_sum / n
            ));
            progress.update(done.len());
            match todo.next() {
                Some(index) => {
                    let (env, running) = start(index)?;
                    agent.reset(i, index, episode_seed(settings.seed, index));
                    batch.replace(i, env);
                    slots[i] = Some(running);
                }
                None => slots[i] = None,
            }
        }
    }
    progress.finish(done.len());
    finish(&opts.out, done)
}

/// Results already in `partial.csv` of a run with the same settings; writes `eval.json` for a
/// new run. Another run's folder is refused rather than mixed.
fn resume(out: &Path, settings: &EvalSettings) -> Result<BTreeMap<usize, EpisodeResult>> {
    let path = out.join("eval.json");
    let partial = out.join("partial.csv");
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let old: EvalSettings = serde_json::from_str(&text)
                .with_context(|| format!("reading {}", path.display()))?;
            if &old != settings {
                bail!(
                    "{} holds an evaluation with other settings ({text}); pass another --out or remove it",
                    out.display()
                );
            }
        }
        Err(_) => {
            std::fs::write(&path, serde_json::to_string_pretty(settings)? + "\n")
                .with_context(|| format!("writing {}", path.display()))?;
            std::fs::write(&partial, String::from(CSV_HEADER) + "\n")
                .with_context(|| format!("writing {}", partial.display()))?;
            return Ok(BTreeMap::new());
        }
    }
    let mut done = BTreeMap::new();
    let text = std::fs::read_to_string(&partial).unwrap_or_default();
    for line in text.lines().skip(1) {
        // A line cut by a kill is dropped: that episode runs again.
        if let Ok(r) = EpisodeResult::parse_csv(line) {
            done.insert(r.index, r);
        }
    }
    // Rewritten with the whole rows only, so appends start on a fresh line.
    let mut clean = String::from(CSV_HEADER) + "\n";
    for r in done.values() {
        clean += &(r.csv_row() + "\n");
    }
    std::fs::write(&partial, clean).with_context(|| format!("writing {}", partial.display()))?;
    Ok(done)
}

fn finish(out: &Path, done: BTreeMap<usize, EpisodeResult>) -> Result<Vec<EpisodeResult>> {
    let results: Vec<EpisodeResult> = done.into_values().collect();
    write_csv(&out.join("episodes.csv"), &results)?;
    Ok(results)
}
