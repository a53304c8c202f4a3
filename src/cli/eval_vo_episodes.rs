//! `uvonav eval-vo --episodes val|FILE` / `--scene MESH`: the VO's drift over whole episodes.
//! Prints `vo episode drift: final error mean <m> m, median <m> m, within 0.36 m on <x>% of <n>
//! episodes`, the table by episode length, and writes `drift.csv`, `by_length.md`,
//! `report.json`, TUM files and pictures of the 10 worst episodes.

use super::eval::{episode_set, Split};
use crate::eval::drift::{DeadReckoning, Estimator};
use crate::eval::drift_report::{self, DriftSummary};
use crate::eval::{evaluate, Denoise, EvalSettings, NoiseSpec, RunOptions, Sensors, Summary};
use crate::vo::heading::HeadingConfig;
use crate::vo::odometry::{Odometry, Standing};
use anyhow::{Context, Result};
use sim::env::EnvConfig;
use std::path::PathBuf;

/// What dead-reckons the goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EstimatorArg {
    /// The stage-I VO (network + refinement, `--refine`).
    Vo,
    /// The commanded motions, blind to actuation noise and collisions (a floor).
    Nominal,
}

/// What holds the dead-reckoned heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum HeadingArg {
    /// The estimator's integrated yaw alone.
    Vo,
    /// The integrated yaw pinned to the start frame's walls (`vo::heading`: the Manhattan-world
    /// prior of indoor scenes, from the depth image; no pose label).
    Walls,
    /// EXPERIMENT: the walls weighed by their measured precision against the refined VO step
    /// (`HeadingConfig::filtered`, for noisy depth; on rendered depth the same as `walls`).
    Filtered,
}

impl HeadingArg {
    pub fn config(self) -> Option<HeadingConfig> {
        match self {
            HeadingArg::Vo => None,
            HeadingArg::Walls => Some(HeadingConfig::default()),
            HeadingArg::Filtered => Some(HeadingConfig::filtered()),
        }
    }

    /// The zero-motion test of the pinned steps (only with the walls, and unless `off`).
    pub fn standing(self, off: bool) -> Option<Standing> {
        (self != HeadingArg::Vo && !off).then(Standing::default)
    }

    /// What holds the heading (and whether the zero-motion test runs), for reports.
    pub fn describe(self, no_standing: bool) -> &'static str {
        crate::vo::heading::describe(self.config().as_ref(), self.standing(no_standing).is_some())
    }
}

pub struct Options {
    pub weights: PathBuf,
    pub refine: usize,
    pub episodes: Option<String>,
    pub scene: Option<String>,
    pub limit: Option<usize>,
    pub estimator: EstimatorArg,
    pub heading: HeadingArg,
    /// No zero-motion test of the pinned steps.
    pub no_standing: bool,
    /// Who drives: `expert`, `oracle` (the shipped GPS+compass policy) or a policy folder
    /// (deterministic actions).
    pub driver: String,
    /// Sensor noise on the frames the VO (and the walls) read, and the RGB denoising.
    pub noise: NoiseSpec,
    pub denoise: Option<Denoise>,
    pub envs: usize,
    pub seed: u64,
    pub out: PathBuf,
}

/// Pictures and TUM files of this many worst episodes.
const WORST: usize = 10;

pub fn run(o: Options) -> Result<()> {
    let (split, file) = match o.episodes.as_deref() {
        Some("train") => (Split::Train, None),
        Some("val") | None => (Split::Val, None),
        Some("test") => (Split::Test, None),
        Some(f) => (Split::Val, Some(PathBuf::from(f))),
    };
    let per_scene = crate::eval::episodes::EPISODES_PER_SCENE;
    let (set, source, label) = episode_set(
        split,
        file.as_deref(),
        o.scene.as_deref(),
        false,
        o.limit,
        per_scene,
        0,
    )?;
    let vo = match o.estimator {
        EstimatorArg::Vo => Some(
            Odometry::load(&o.weights, o.refine)?.with_standing(o.heading.standing(o.no_standing)),
        ),
        EstimatorArg::Nominal => None,
    };
    let (estimator, what) = match &vo {
        Some(v) => (
            Estimator::Vo(v),
            format!(
                "VO {} + {} refinement iterations",
                o.weights.display(),
                o.refine
            ),
        ),
        None => (
            Estimator::Nominal,
            "the commanded motions (nominal)".to_string(),
        ),
    };
    let what = what
        + o.heading
            .describe(o.no_standing || o.estimator != EstimatorArg::Vo);
    let mut agent = DeadReckoning::new(estimator).with_heading(o.heading.config());
    let mut weights = None;
    if o.driver != "expert" {
        let dir = match o.driver.as_str() {
            "oracle" => std::path::Path::new(super::eval::ORACLE_WEIGHTS),
            folder => std::path::Path::new(folder),
        };
        let dir = crate::paths::existing(dir, "--driver policy folder")?;
        let policy = crate::policy::agent::PolicyAgent::load(&dir, &o.driver, true)?;
        agent = agent.with_driver(Box::new(policy))?;
        weights = Some(dir.display().to_string());
    }
    let out = o.out.join(format!("episodes-{label}"));
    // The dead-reckoned tracks live in memory, so a run starts afresh rather than resuming.
    let run_dir = out.join("run");
    if run_dir.exists() {
        std::fs::remove_dir_all(&run_dir)
            .with_context(|| format!("clearing {}", run_dir.display()))?;
    }
    let settings = EvalSettings {
        source: source.clone(),
        episodes: set.episodes.len(),
        agent: format!("{} driving, dead reckoning by {what}", o.driver),
        weights,
        vo: None,
        map: None,
        noise: o.noise,
        denoise: o.denoise,
        deterministic: true,
        seed: o.seed,
        actuation: "Proportional x0.5".into(),
    };
    let opts = RunOptions {
        out: run_dir,
        envs: o.envs,
        pictures: 0,
    };
    let sensors = Sensors::new(o.noise, o.denoise)?;
    let results = evaluate(
        &mut agent,
        &set,
        &EnvConfig::default(),
        &sensors,
        &settings,
        &opts,
    )?;
    let tracks = agent.into_tracks();
    let errors: Vec<(f32, f32)> = tracks.values().map(|t| t.final_error()).collect();
    let summary = DriftSummary::of(&errors);
    println!(
        "vo episode drift over {source}: {} driving, dead reckoning by {what}",
        o.driver
    );
    println!("{}", summary.line());
    let table = drift_report::length_table(&tracks);
    print!("{table}");
    let by_action = drift_report::action_table(&tracks);
    println!("per-step errors by action (estimate minus truth, in the earlier pose's frame):");
    print!("{by_action}");
    let expert = Summary::of(&results);
    println!("(the driver: {})", expert.line(&label, &o.driver));
    drift_report::write(&out, &tracks, &set.episodes, WORST)?;
    let report = serde_json::json!({
        "source": source, "estimator": what, "summary": summary, "by_length": table,
        "by_action": by_action,
        "expert": expert,
    });
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    println!(
        "wrote drift.csv, by_length.md, by_action.md, report.json, tum/ and worst/ ({WORST} worst episodes) to {}",
        out.display()
    );
    Ok(())
}
