//! `uvonav eval`: an agent over PointNav episodes; prints
//! `eval <split> <agent>: SR <x>% SPL <y> SoftSPL <z> (<n> episodes)` and writes per-episode CSV,
//! a JSON report, a Markdown table row and (with `--pictures K`) top-down pictures.

use crate::eval::{
    evaluate, Agent, Denoise, EpisodeSet, EvalSettings, ExpertAgent, NoiseSpec, RunOptions,
    Sensors, Summary,
};
use crate::mapping::GuideParams;
use crate::policy::agent::{GoalSource, PolicyAgent};
use crate::policy::vo_goal::VoGoalSensor;
use crate::vo::odometry::Odometry;
use anyhow::{Context, Result};
use clap::Parser;
use sim::env::EnvConfig;
pub(super) use sim::scene::apartment::Split;
use std::path::PathBuf;

#[derive(Parser)]
pub struct Args {
    /// `gps-free` (the shipped GPS-free agent: the oracle fine-tuned with the VO's goal and the
    /// AIM), `dropin` (GPS-free: the Table II runs' GPS+compass policy, the oracle until
    /// 2026-12-24, with the VO's dead-reckoned goal, not fine-tuned: the paper's drop-in agent),
    /// `oracle` (BASELINE with the true pose: the shipped GPS+compass policy), `oracle-map`
    /// (BASELINE with the true pose, NOT the paper's design: the GPS+compass policy trained with
    /// the map guide, guided by its map), `expert`
    /// (BASELINE with the true pose: the shortest-path follower under the same actuation noise,
    /// the ceiling for any policy) or a policy weights folder.
    #[arg(long, default_value = "gps-free")]
    agent: String,
    /// Where a policy's goal input comes from: `vo` (GPS-free dead reckoning by `--vo`) or
    /// `gps-compass` (the true pose). Default: `vo` for `gps-free` and `dropin`, else what the
    /// policy was trained with.
    #[arg(long, value_enum)]
    goal: Option<GoalArg>,
    /// The frozen stage-I VO of the `vo` goal (weights file or folder). Default: the VO a
    /// GPS-free policy was fine-tuned with (its `policy.json`), else the shipped `assets/vo/cpu`.
    #[arg(long)]
    vo: Option<PathBuf>,
    /// Test-time refinement iterations of the VO per step (no labels); 0: the network alone.
    /// This, `--heading` and `--no-standing` are the evaluation's, the same for every agent
    /// (not what a policy's `policy.json` was fine-tuned with), so agents compare on one VO.
    #[arg(long, default_value_t = 10)]
    vo_refine: usize,
    /// What holds the `vo` goal's heading: `walls` (the VO's yaw pinned to the start frame's
    /// walls, the Manhattan-world prior read from the depth image; where pinned, the refinement
    /// solves the translation alone) or `vo` (the VO's yaw alone, as before).
    #[arg(long, value_enum, default_value = "walls")]
    heading: super::eval_vo_episodes::HeadingArg,
    /// With the walls' heading: no zero-motion test (by default a pinned step's translation is
    /// zeroed where standing still explains its two frames about as well: `vo::odometry::Standing`).
    #[arg(long)]
    no_standing: bool,
    /// The split whose episodes run (the episodes `uvonav gen-episodes --split` writes).
    #[arg(long, value_enum, default_value = "val")]
    split: super::SplitArg,
    /// A habitat PointNav-v1 episode file (json.gz) instead of a split.
    #[arg(long, conflicts_with = "scene")]
    episodes: Option<PathBuf>,
    /// A `.glb`/`.gltf`/`.obj` mesh: episodes are generated for it deterministically.
    #[arg(long)]
    scene: Option<String>,
    /// The mesh is z-up.
    #[arg(long)]
    z_up: bool,
    /// Run only the first N episodes.
    #[arg(long)]
    limit: Option<usize>,
    /// Episodes generated per scene for a split or a mesh (71: the 994 val episodes).
    #[arg(long, default_value_t = crate::eval::episodes::EPISODES_PER_SCENE)]
    per_scene: usize,
    /// Seed of the generated episodes (0: those `gen-episodes` writes by default).
    #[arg(long, default_value_t = 0)]
    episode_seed: u64,
    /// Sensor noise: none, rgb=SIGMA (RGB in [0, 1] units), redwood (depth) or rgb=SIGMA,redwood.
    #[arg(long, default_value = "none")]
    noise: NoiseSpec,
    /// Denoise the noisy RGB before the agent sees it.
    #[arg(long, value_enum)]
    denoise: Option<Denoise>,
    /// The policy's most likely action instead of a sampled one.
    #[arg(long)]
    deterministic: bool,
    /// Seed of the actuation noise, sensor noise and sampled actions (per episode).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// LoCoBot controller whose actuation noise is applied.
    #[arg(long, value_enum, default_value = "proportional")]
    actuation: super::ActuationArg,
    #[arg(long, default_value_t = 0.5)]
    noise_multiplier: f32,
    /// Environments stepped together. The products' layouts depend on the batch (the few-rows
    /// product up to 16 environments, the 5x8 maps by pixel pairs from
    /// `ops::AUTO_PAIRS_WIDE_MIN_BATCH`), so another count can round differently in the last
    /// bits and, rarely, change an action; the reported figures use the default.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Guide the policy by its own map (NOT the paper's design; `uvonav::mapping`): an
    /// occupancy grid from its depth frames and its pose (the true one for GPS+compass, the VO's
    /// for a VO goal), a path to the goal on it, and the policy given the way along that path in
    /// place of the goal vector. The agent is then named `<agent>+map`.
    #[arg(long)]
    map: bool,
    /// With `--map`: the map guide's settings from a TOML file (`configs/map/`; the keys of
    /// `uvonav::mapping::GuideParams`); default: `configs/map/default.toml`'s values.
    #[arg(long, requires = "map")]
    map_config: Option<PathBuf>,
    /// With `--map`: how far along the planned path the policy's goal points (metres; overrides
    /// the config's `lookahead_m`).
    #[arg(long, requires = "map")]
    map_lookahead: Option<f32>,
    /// With `--map`: frames in which a cell must be seen occupied before it is mapped (more for
    /// noisy depth; overrides the config's `grid.min_frames`).
    #[arg(long, requires = "map")]
    map_frames: Option<u16>,
    /// Top-down pictures of the first K episodes.
    #[arg(long, default_value_t = 0)]
    pictures: usize,
    /// Output folder (default: out/eval/<split>-<agent>[-<noise>][-deterministic]).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The shipped GPS+compass oracle's weights folder (`--agent oracle`): run 7, trained last with
/// success only within 0.2 m.
pub const ORACLE_WEIGHTS: &str = "assets/policy/oracle-cpu-tight";
/// The GPS+compass policy trained with the map guide (`--agent oracle-map`; run 19 of the
/// oracle, `configs/policy/oracle-cpu-map.toml`): a labelled baseline beyond the paper's design.
pub const ORACLE_MAP_WEIGHTS: &str = "assets/policy/oracle-cpu-map";
/// The GPS+compass policy of `--agent dropin` (the paper's drop-in agent: that policy on the
/// VO's goal, not fine-tuned): the oracle until 2026-12-24, which every Table II run (the
/// drop-in rows and the fine-tuning runs) started from. The shipped GPS-free agent starts from
/// the oracle's run 5 (`assets/policy/oracle-cpu-collision`) instead: its drop-in is
/// `--agent assets/policy/oracle-cpu-collision --goal vo`.
pub const DROPIN_WEIGHTS: &str = "assets/policy/oracle-cpu";
/// The shipped GPS-free agent's weights folder (the oracle fine-tuned with the VO and the AIM).
pub const GPS_FREE_WEIGHTS: &str = "assets/policy/gps-free-cpu";
/// The shipped stage-I VO: the `vo` goal's VO where neither `--vo` nor the policy names one.
pub const DEFAULT_VO: &str = "assets/vo/cpu/model.safetensors";

/// Where an evaluated policy's goal comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum GoalArg {
    /// GPS-free: the static start goal dead-reckoned by the frozen VO.
    Vo,
    /// BASELINE with the true pose.
    GpsCompass,
}

/// The agent `a` names, with what the evaluation's settings record of it.
struct MadeAgent {
    agent: Box<dyn Agent>,
    /// For a VO goal, the VO it dead-reckons with (weights and refinement).
    vo: Option<String>,
    /// The policy's weights folder (none for the expert).
    weights: Option<String>,
    /// The map guide's settings, for a policy guided by its map.
    map: Option<GuideParams>,
}

/// The agent `a` names.
fn make_agent(a: &Args) -> Result<MadeAgent> {
    let (dir, default_goal) = match a.agent.as_str() {
        "expert" => {
            anyhow::ensure!(
                a.goal.is_none() && !a.map,
                "--goal and --map apply to a policy, not the expert"
            );
            return Ok(MadeAgent {
                agent: Box::new(ExpertAgent::default()),
                vo: None,
                weights: None,
                map: None,
            });
        }
        "oracle" => (
            crate::paths::existing(std::path::Path::new(ORACLE_WEIGHTS), "oracle weights")?,
            Some(GoalArg::GpsCompass),
        ),
        "oracle-map" => (
            crate::paths::existing(
                std::path::Path::new(ORACLE_MAP_WEIGHTS),
                "oracle-map weights",
            )?,
            Some(GoalArg::GpsCompass),
        ),
        "dropin" => (
            crate::paths::existing(std::path::Path::new(DROPIN_WEIGHTS), "drop-in weights")?,
            Some(GoalArg::Vo),
        ),
        "gps-free" => (
            crate::paths::existing(std::path::Path::new(GPS_FREE_WEIGHTS), "GPS-free weights")?,
            Some(GoalArg::Vo),
        ),
        folder => {
            let dir = crate::paths::existing(std::path::Path::new(folder), "policy weights folder")
                .with_context(|| {
                    format!(
                        "--agent {folder}: not `gps-free`, `dropin`, `oracle`, `oracle-map`, `expert` or a folder"
                    )
                })?;
            (dir, None)
        }
    };
    // A folder's goal sensor and (for a VO goal) the VO it was fine-tuned with, from its
    // `policy.json`: a policy fine-tuned on one VO is evaluated on that VO unless `--vo` says
    // otherwise (the drop-in agent keeps the shipped VO).
    let meta = crate::policy::config::PolicyMeta::load(&dir.join("policy.json"))?;
    let default_goal = default_goal.unwrap_or(match meta.goal_sensor {
        crate::policy::config::GoalSensor::GpsCompass => GoalArg::GpsCompass,
        crate::policy::config::GoalSensor::Vo => GoalArg::Vo,
    });
    let vo_weights = match (&a.vo, meta.vo) {
        (Some(vo), _) => vo.clone(),
        (None, Some(trained)) if a.agent != "dropin" => trained.weights,
        (None, _) => PathBuf::from(DEFAULT_VO),
    };
    // `oracle` is the shipped GPS+compass baseline; another folder trained on the true pose is
    // named for its goal sensor, so an evaluation line never passes it off as the shipped one.
    let base_name = if ["oracle", "oracle-map", "dropin"].contains(&a.agent.as_str()) {
        "oracle"
    } else {
        "gps-compass"
    };
    let policy = PolicyAgent::load(&dir, base_name, a.deterministic)?;
    // `--map` guides any policy; one trained with the guide (`policy.json`) keeps its own.
    let policy = match guide_params(a)? {
        Some(p) => policy.with_map_guide(p),
        None => policy,
    };
    let map = policy.map_guide().cloned();
    let weights = Some(dir.display().to_string());
    let trained_on_vo = default_goal == GoalArg::Vo && a.agent != "dropin";
    match a.goal.unwrap_or(default_goal) {
        GoalArg::GpsCompass if default_goal == GoalArg::GpsCompass => Ok(MadeAgent {
            agent: Box::new(policy),
            vo: None,
            weights,
            map,
        }),
        // BASELINE: a GPS-free policy handed the true pose's goal.
        GoalArg::GpsCompass => Ok(MadeAgent {
            agent: Box::new(policy.with_goal_source(GoalSource::GpsCompass, "policy+gps-compass")),
            vo: None,
            weights,
            map,
        }),
        GoalArg::Vo => {
            let vo_file = crate::paths::existing(&vo_weights, "VO weights")?;
            let odometry = Odometry::load(&vo_file, a.vo_refine)?
                .with_heading(a.heading.config())
                .with_standing(a.heading.standing(a.no_standing));
            let name = if a.agent == "dropin" {
                "dropin"
            } else if trained_on_vo {
                "gps-free"
            } else {
                "policy+vo"
            };
            let vo = format!(
                "{} + {} refinement iterations{}",
                vo_file.display(),
                a.vo_refine,
                a.heading.describe(a.no_standing)
            );
            let sensor = Box::new(VoGoalSensor::new(odometry));
            Ok(MadeAgent {
                agent: Box::new(policy.with_goal_source(GoalSource::Vo(sensor), name)),
                vo: Some(vo),
                weights,
                map,
            })
        }
    }
}

/// The map guide's settings of `--map` (None without it).
fn guide_params(a: &Args) -> Result<Option<GuideParams>> {
    if !a.map {
        return Ok(None);
    }
    let mut p = match &a.map_config {
        Some(f) => GuideParams::load(f)?,
        None => GuideParams::default(),
    };
    if let Some(l) = a.map_lookahead {
        p.lookahead_m = l;
    }
    if let Some(f) = a.map_frames {
        p.grid.min_frames = f;
    }
    p.check()?;
    Ok(Some(p))
}

pub fn run(a: Args) -> Result<()> {
    let MadeAgent {
        mut agent,
        vo,
        weights,
        map,
    } = make_agent(&a)?;
    let sensors = Sensors::new(a.noise, a.denoise)?;
    let split = Split::from(a.split);
    let (set, source, label) = episode_set(
        split,
        a.episodes.as_deref(),
        a.scene.as_deref(),
        a.z_up,
        a.limit,
        a.per_scene,
        a.episode_seed,
    )?;
    let settings = EvalSettings {
        source,
        episodes: set.episodes.len(),
        agent: agent.name(),
        weights,
        vo,
        map,
        noise: a.noise,
        denoise: a.denoise,
        deterministic: a.deterministic,
        seed: a.seed,
        actuation: format!("{:?} x{}", a.actuation, a.noise_multiplier),
    };
    let noise_tag = match (a.noise.to_string().as_str(), a.denoise) {
        ("none", _) => String::new(),
        (n, None) => format!("-{n}"),
        (n, Some(d)) => format!("-{n}-{d:?}").to_lowercase(),
    };
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "out/eval/{label}-{}{}{}",
            agent.name(),
            noise_tag.replace([',', '='], "-"),
            if a.deterministic {
                "-deterministic"
            } else {
                ""
            }
        ))
    });
    let env_config = EnvConfig {
        actuation: a.actuation.noise(a.noise_multiplier)?,
        ..Default::default()
    };
    let opts = RunOptions {
        out: out.clone(),
        envs: a.envs,
        pictures: a.pictures,
    };
    let results = evaluate(
        agent.as_mut(),
        &set,
        &env_config,
        &sensors,
        &settings,
        &opts,
    )?;
    let summary = Summary::of(&results);
    let name = agent.name();
    println!("{}", summary.line(&label, &name));
    println!("{}", summary.spread_line());
    let args: Vec<String> = std::env::args().skip(1).collect();
    let command = format!("uvonav {}", args.join(" "));
    let noise = match a.denoise {
        Some(d) => format!("{} + {d:?} denoising", a.noise),
        None => a.noise.to_string(),
    };
    let row = summary.markdown_row(&name, &label, &noise, &command);
    std::fs::write(out.join("row.md"), row + "\n")
        .with_context(|| format!("writing {}", out.join("row.md").display()))?;
    let report = serde_json::json!({ "settings": settings, "summary": summary });
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )
    .with_context(|| format!("writing {}", out.join("report.json").display()))?;
    println!(
        "wrote episodes.csv, report.json, row.md{} to {}",
        if a.pictures > 0 { ", pictures/" } else { "" },
        out.display()
    );
    Ok(())
}

/// The episodes of a split, a PointNav-v1 file or a mesh, with a description of where they came
/// from and a short label for names; the first `limit` only.
pub(super) fn episode_set(
    split: Split,
    episodes: Option<&std::path::Path>,
    scene: Option<&str>,
    z_up: bool,
    limit: Option<usize>,
    per_scene: usize,
    episode_seed: u64,
) -> Result<(EpisodeSet, String, String)> {
    let (mut set, source, label) = if let Some(f) = episodes {
        let f = crate::paths::existing(f, "episode file")?;
        let set = EpisodeSet::from_file(&f, z_up)?;
        let stem = f.file_name().and_then(|s| s.to_str()).unwrap_or("episodes");
        let stem = stem
            .trim_end_matches(".gz")
            .trim_end_matches(".json")
            .to_string();
        (set, f.display().to_string(), stem)
    } else if let Some(s) = scene {
        let n = limit.unwrap_or(per_scene);
        let set = EpisodeSet::from_mesh(s, z_up, n, episode_seed)?;
        let stem = std::path::Path::new(s)
            .file_stem()
            .and_then(|x| x.to_str())
            .unwrap_or("scene")
            .to_string();
        (
            set,
            format!("{s} ({n} generated, seed {})", episode_seed),
            stem,
        )
    } else {
        // Only the scenes the limit reaches are built.
        let scenes = limit.map(|n| n.div_ceil(per_scene.max(1)));
        let eps = crate::eval::episodes::split_episodes(split, per_scene, episode_seed, scenes)?;
        let set = EpisodeSet::sampled(eps, false, split.name())?;
        (
            set,
            format!(
                "{} ({} per scene, seed {})",
                split.name(),
                per_scene,
                episode_seed
            ),
            split.name().to_string(),
        )
    };
    if let Some(n) = limit {
        anyhow::ensure!(n > 0, "--limit must be at least 1");
        set.episodes.truncate(n);
    }
    Ok((set, source, label))
}
