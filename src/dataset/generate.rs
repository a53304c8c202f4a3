//! `uvonav gen-dataset`: plans expert trajectories in the scenes of a split (physics only, cheap),
//! then renders them chunk by chunk in parallel. Every random draw derives from (seed, goal group),
//! so the same seed gives the same bytes; finished chunks are kept, so a killed run resumes.

use super::format::{self, ChunkEntry, FrameInfo, PoseRecord, NO_ACTION};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::agent::{Action, AgentState};
use sim::env::{move_agent, EnvConfig, SceneAssets};
use sim::nav::{GeodesicField, ShortestPathFollower};
use sim::noise::actuation::ActuationNoise;
use sim::render::{raster::with_scratch, CameraSpec};
use sim::rng::Rng;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What the generator was asked for; saved in the manifest so a dataset documents itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenConfig {
    /// Total recorded steps (actions), 100,000 in the paper.
    pub steps: usize,
    pub seed: u64,
    /// `train`, `val` or `test`.
    pub split: String,
    pub width: usize,
    pub height: usize,
    pub hfov_deg: f32,
    pub actuation: ActuationNoise,
    /// Recorded steps per trajectory are drawn uniformly in [min_len, max_len] (about 13k
    /// trajectories per 100k steps, as in the paper).
    pub min_len: usize,
    pub max_len: usize,
    /// Unrecorded expert steps before recording starts, uniform in [0, max_skip), so recordings
    /// cover every phase of a path and not only its start.
    pub max_skip: usize,
    /// Starts (trajectories) sharing one goal and its geodesic field.
    pub starts_per_goal: usize,
    pub trajectories_per_chunk: usize,
}

impl Default for GenConfig {
    fn default() -> Self {
        Self {
            steps: 100_000,
            seed: 0,
            split: "train".into(),
            width: 256,
            height: 256,
            hfov_deg: 70.0,
            actuation: ActuationNoise::default(),
            min_len: 4,
            max_len: 12,
            max_skip: 40,
            starts_per_goal: 4,
            trajectories_per_chunk: 128,
        }
    }
}

/// The dataset's table of contents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub config: GenConfig,
    pub scenes: Vec<String>,
    pub frames: usize,
    pub steps: usize,
    pub trajectories: usize,
    pub chunks: Vec<ChunkEntry>,
}

/// One planned trajectory: the true pose of every frame and the step that led to it.
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub scene: usize,
    pub poses: Vec<AgentState>,
    /// `(action, collided)` of the step into frame i+1.
    pub steps: Vec<(Action, bool)>,
}

/// Plans the trajectories of one goal group.
fn plan_group(
    assets: &SceneAssets,
    scene: usize,
    cfg: &GenConfig,
    env: &EnvConfig,
    group: u64,
) -> Vec<Trajectory> {
    let mut rng = Rng::derive(cfg.seed, group);
    let grid = &assets.grid;
    let expert = ShortestPathFollower::default();
    for _attempt in 0..20 {
        let Some(goal) = grid.sample_navigable(&mut rng) else {
            return vec![];
        };
        let field = GeodesicField::compute(grid, goal);
        let mut out = Vec::new();
        for _ in 0..cfg.starts_per_goal * 10 {
            if out.len() == cfg.starts_per_goal {
                break;
            }
            let Some(start) = grid.sample_navigable(&mut rng) else {
                break;
            };
            let d = field.distance(start);
            if !(1.0..=30.0).contains(&d) {
                continue;
            }
            let yaw = rng.range(0.0, std::f64::consts::TAU) as f32;
            out.push(run_expert(
                assets,
                &field,
                &expert,
                env,
                cfg,
                scene,
                AgentState::new(start, yaw),
                &mut rng,
            ));
        }
        if !out.is_empty() {
            return out;
        }
    }
    vec![]
}

#[allow(clippy::too_many_arguments)]
fn run_expert(
    assets: &SceneAssets,
    field: &GeodesicField,
    expert: &ShortestPathFollower,
    env: &EnvConfig,
    cfg: &GenConfig,
    scene: usize,
    mut state: AgentState,
    rng: &mut Rng,
) -> Trajectory {
    let skip = rng.below(cfg.max_skip.max(1));
    let len = cfg.min_len + rng.below(cfg.max_len + 1 - cfg.min_len);
    let mut t = Trajectory {
        scene,
        poses: vec![],
        steps: vec![],
    };
    for k in 0..skip + len {
        if k == skip {
            t.poses.push(state);
        }
        let action = expert.next_action(field, &assets.world, &state);
        if action == Action::Stop {
            break;
        }
        let collided = move_agent(&assets.world, env, &mut state, action, rng);
        if k >= skip {
            t.steps.push((action, collided));
            t.poses.push(state);
        }
    }
    t
}

/// Plans trajectories until `cfg.steps` steps; the last one is cut to land exactly on the count.
pub fn plan(scenes: &[Arc<SceneAssets>], cfg: &GenConfig) -> Result<Vec<Trajectory>> {
    let env = EnvConfig {
        actuation: cfg.actuation,
        ..Default::default()
    };
    let mut out: Vec<Trajectory> = Vec::new();
    let mut steps = 0;
    let mut next_group = 0u64;
    let batch = 64u64;
    while steps < cfg.steps {
        let groups: Vec<Vec<Trajectory>> = (next_group..next_group + batch)
            .into_par_iter()
            .map(|g| {
                let s = (g % scenes.len() as u64) as usize;
                plan_group(&scenes[s], s, cfg, &env, g)
            })
            .collect();
        next_group += batch;
        if groups.iter().all(|g| g.is_empty()) && out.is_empty() && next_group > 10 * batch {
            bail!(
                "no trajectory could be planned in split '{}': are its scenes navigable?",
                cfg.split
            );
        }
        for t in groups.into_iter().flatten().filter(|t| !t.steps.is_empty()) {
            if steps >= cfg.steps {
                break;
            }
            let mut t = t;
            let keep = t.steps.len().min(cfg.steps - steps);
            t.steps.truncate(keep);
            t.poses.truncate(keep + 1);
            steps += keep;
            out.push(t);
        }
    }
    Ok(out)
}

fn chunk_name(c: usize) -> (String, String) {
    (format!("chunk-{c:05}.uvd"), format!("poses-{c:05}.bin"))
}

/// Renders and writes chunk `c` (trajectories `trajs`, whose global ids start at `first_id`).
fn write_chunk(
    dir: &Path,
    c: usize,
    first_id: usize,
    trajs: &[Trajectory],
    scenes: &[Arc<SceneAssets>],
    cam: &CameraSpec,
) -> Result<ChunkEntry> {
    let (w, h) = (cam.width, cam.height);
    let mut frames = Vec::new();
    let mut poses = Vec::new();
    let mut jobs = Vec::new();
    for (k, t) in trajs.iter().enumerate() {
        for (i, p) in t.poses.iter().enumerate() {
            let (action, collided) = if i == 0 {
                (NO_ACTION, false)
            } else {
                (t.steps[i - 1].0.id(), t.steps[i - 1].1)
            };
            frames.push(FrameInfo {
                trajectory: (first_id + k) as u32,
                index: i as u16,
                action,
                collided,
            });
            poses.push(PoseRecord {
                position: p.position.to_array(),
                yaw_rad: p.yaw_rad,
            });
            jobs.push((t.scene, cam.pose_of(p)));
        }
    }
    let n = frames.len();
    let bytes = format::build_chunk(w, h, &frames, |rgb, depth| {
        rgb.par_chunks_mut(w * h * 3)
            .zip(depth.par_chunks_mut(w * h))
            .zip(jobs.par_iter())
            .for_each(|((rgb, d), (scene, pose))| {
                with_scratch(|s| scenes[*scene].renderer.render_into(cam, pose, s, rgb, d))
            })
    });
    let pose_bytes = format::encode_poses(&poses);
    let (file, poses_file) = chunk_name(c);
    let entry = ChunkEntry {
        file: file.clone(),
        poses_file: poses_file.clone(),
        frames: n,
        steps: n - trajs.len(),
        trajectories: trajs.len(),
        crc32: format::crc32(&bytes),
        poses_crc32: format::crc32(&pose_bytes),
    };
    format::write_atomic(&dir.join(&poses_file), &pose_bytes)?;
    format::write_atomic(&dir.join(&file), &bytes)?;
    // The entry is written last: its presence marks the chunk complete for a resumed run.
    format::write_atomic(
        &dir.join(format!("{file}.json")),
        serde_json::to_string(&entry)?.as_bytes(),
    )?;
    Ok(entry)
}

/// Which part of the chunks this process renders: `index` of `count` (chunks c with c % count == index).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let (i, n) = s.split_once('/').context("expected I/N, e.g. 0/4")?;
        let (index, count): (usize, usize) = (i.trim().parse()?, n.trim().parse()?);
        if count == 0 || index >= count {
            bail!("shard {index}/{count}: need 0 <= I < N");
        }
        Ok(Shard { index, count })
    }
}

/// Generates (or resumes) the dataset in `dir`. Returns the manifest once every chunk exists.
pub fn generate(
    dir: &Path,
    cfg: &GenConfig,
    shard: Shard,
    scene_loader: impl Fn(usize) -> Result<sim::scene::Scene> + Sync,
    n_scenes: usize,
) -> Result<Option<Manifest>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let cfg_path = dir.join("config.json");
    let cfg_json = serde_json::to_string_pretty(cfg)?;
    match std::fs::read_to_string(&cfg_path) {
        Ok(old) if old != cfg_json => bail!(
            "{} holds a dataset of another configuration; choose another --out or delete it",
            dir.display()
        ),
        Ok(_) => {}
        Err(_) => format::write_atomic(&cfg_path, cfg_json.as_bytes())?,
    }
    let manifest_path = dir.join("manifest.json");
    if let Ok(m) = std::fs::read_to_string(&manifest_path) {
        let m: Manifest = serde_json::from_str(&m)
            .with_context(|| format!("parsing {}", manifest_path.display()))?;
        eprintln!(
            "{} is complete ({} steps); nothing to do",
            dir.display(),
            m.steps
        );
        return Ok(Some(m));
    }
    let mut progress = Progress::new("scenes", n_scenes);
    let scenes: Vec<Arc<SceneAssets>> = (0..n_scenes)
        .into_par_iter()
        .map(|i| -> Result<Arc<SceneAssets>> {
            let scene = scene_loader(i)?;
            Ok(Arc::new(SceneAssets::new(
                scene,
                Default::default(),
                Default::default(),
            )?))
        })
        .collect::<Result<_>>()?;
    progress.finish(n_scenes);
    let trajs = plan(&scenes, cfg)?;
    let cam = CameraSpec {
        hfov_deg: cfg.hfov_deg,
        ..CameraSpec::new(cfg.width, cfg.height)
    };
    let per = cfg.trajectories_per_chunk.max(1);
    let n_chunks = trajs.len().div_ceil(per);
    let entry_path = |c: usize| dir.join(format!("{}.json", chunk_name(c).0));
    let todo: Vec<usize> = (0..n_chunks)
        .filter(|c| c % shard.count == shard.index && !entry_path(*c).exists())
        .collect();
    let total_steps: usize = todo
        .iter()
        .map(|&c| {
            trajs[c * per..((c + 1) * per).min(trajs.len())]
                .iter()
                .map(|t| t.steps.len())
                .sum::<usize>()
        })
        .sum();
    let mut progress = Progress::new("steps", total_steps);
    let mut done = 0;
    for &c in &todo {
        let range = c * per..((c + 1) * per).min(trajs.len());
        let e = write_chunk(dir, c, range.start, &trajs[range], &scenes, &cam)?;
        done += e.steps;
        progress.update(done);
    }
    progress.finish(done);
    // The manifest is written by whichever run finds every chunk present.
    let mut chunks = Vec::new();
    for c in 0..n_chunks {
        let Ok(s) = std::fs::read_to_string(entry_path(c)) else {
            return Ok(None);
        };
        chunks.push(
            serde_json::from_str::<ChunkEntry>(&s)
                .with_context(|| format!("parsing {}", entry_path(c).display()))?,
        );
    }
    let m = Manifest {
        format: "uvonav-vo-dataset".into(),
        version: format::VERSION,
        config: cfg.clone(),
        scenes: scenes.iter().map(|s| s.scene.name.clone()).collect(),
        frames: chunks.iter().map(|c| c.frames).sum(),
        steps: chunks.iter().map(|c| c.steps).sum(),
        trajectories: chunks.iter().map(|c| c.trajectories).sum(),
        chunks,
    };
    format::write_atomic(&manifest_path, serde_json::to_string_pretty(&m)?.as_bytes())?;
    Ok(Some(m))
}

/// Opens a finished dataset: its manifest and chunk paths.
pub fn read_manifest(dir: &Path) -> Result<(Manifest, Vec<PathBuf>)> {
    let p = dir.join("manifest.json");
    let s = std::fs::read_to_string(&p)
        .with_context(|| format!("reading {} (is the dataset complete?)", p.display()))?;
    let m: Manifest =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", p.display()))?;
    let paths = m.chunks.iter().map(|c| dir.join(&c.file)).collect();
    Ok((m, paths))
}
