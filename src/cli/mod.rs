//! The command line: one subcommand per job, each in its own file; this module only parses and
//! dispatches.

mod compare_evals;
mod dataset;
mod episodes;
mod eval;
mod eval_vo;
mod eval_vo_episodes;
mod export_vo;
mod gen_dataset;
mod render;
mod scene;
mod train_policy;
mod train_vo;
mod vo_teacher;

use anyhow::Result;
use clap::{Parser, Subcommand};

pub use eval_vo_episodes::HeadingArg;

#[derive(Parser)]
#[command(
    name = "uvonav",
    version,
    about = "GPS-free PointGoal navigation: simulator, unsupervised VO, action integration, policy"
)]
struct Cli {
    /// No progress reports on stderr (results and errors are still printed).
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render RGB, depth and a top-down map of a scene at a pose or an episode start.
    Render(render::Args),
    /// Generate the VO dataset: expert trajectories with noisy actuation, chunked and checksummed.
    GenDataset(gen_dataset::Args),
    /// Generate PointNav-v1 episode files (habitat json.gz) for a split.
    GenEpisodes(episodes::Args),
    /// Reports on a VO dataset: motion statistics against CP-Net's bins (paper Fig. 2).
    Dataset(dataset::Args),
    /// Inspect or export scenes.
    Scene(scene::Args),
    /// Stage I: train the visual odometry (CP-Net) without pose labels, from a TOML config.
    TrainVo(train_vo::Args),
    /// Navigation: train a policy from a TOML config (imitation of the expert, then PPO);
    /// resumes a run found in its folder.
    TrainPolicy(train_policy::Args),
    /// Stage II: fine-tune a GPS+compass policy GPS-free (the frozen VO's dead-reckoned goal,
    /// PPO) from a TOML config (`configs/policy/finetune-cpu.toml`); resumes a run found in
    /// its folder.
    Finetune(train_policy::FinetuneArgs),
    /// Navigation: a train-policy run as a compact folder to ship (f16 weights, config, curves).
    ExportPolicy(train_policy::ExportArgs),
    /// Navigation: an agent over PointNav episodes; success rate, SPL, SoftSPL, pictures.
    Eval(eval::Args),
    /// Navigation: two `eval` runs of the same episodes compared episode by episode (won, lost,
    /// sign test, paired SPL differences).
    CompareEvals(compare_evals::Args),
    /// Stage I: per-step errors, drift, TUM trajectories and a picture of trained VO weights.
    EvalVo(eval_vo::Args),
    /// Stage I: a run's weights as a compact folder to ship (f16 parameters, config, meta, losses).
    ExportVo(export_vo::Args),
    /// Stage I: label a dataset's steps with the refinement seeded by unsupervised VO (no labels),
    /// the targets of a distilled run.
    VoTeacher(vo_teacher::Args),
}

pub fn run() -> Result<()> {
    let cli = Cli::parse();
    crate::progress::set_quiet(cli.quiet);
    match cli.command {
        Command::Render(a) => render::run(a),
        Command::GenDataset(a) => gen_dataset::run(a),
        Command::GenEpisodes(a) => episodes::run(a),
        Command::Dataset(a) => dataset::run(a),
        Command::Scene(a) => scene::run(a),
        Command::TrainVo(a) => train_vo::run(a),
        Command::TrainPolicy(a) => train_policy::run(a),
        Command::CompareEvals(a) => compare_evals::run(a),
        Command::ExportPolicy(a) => train_policy::export(a),
        Command::Finetune(a) => train_policy::finetune(a),
        Command::Eval(a) => eval::run(a),
        Command::EvalVo(a) => eval_vo::run(a),
        Command::ExportVo(a) => export_vo::run(a),
        Command::VoTeacher(a) => vo_teacher::run(a),
    }
}

/// Parses `WxH`, e.g. `256x256`.
pub(crate) fn parse_res(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}': expected WxH, e.g. 341x192"))?;
    let (w, h): (usize, usize) = (
        w.parse().map_err(|e| format!("width '{w}': {e}"))?,
        h.parse().map_err(|e| format!("height '{h}': {e}"))?,
    );
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        return Err(format!("'{s}': width and height must be in 1..=4096"));
    }
    Ok((w, h))
}

/// A split of the procedural scenes, as `--split` takes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum SplitArg {
    Train,
    Val,
    Test,
}

impl From<SplitArg> for sim::scene::apartment::Split {
    fn from(s: SplitArg) -> Self {
        use sim::scene::apartment::Split;
        match s {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
            SplitArg::Test => Split::Test,
        }
    }
}

/// The LoCoBot controller whose measured actuation noise is applied (`--actuation`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum ActuationArg {
    Proportional,
    Ilqr,
    Movebase,
    /// Noiseless actuation.
    None,
}

impl ActuationArg {
    /// The noise model with `multiplier` (habitat's `noise_multiplier`; 0.5 in the paper).
    pub(crate) fn noise(self, multiplier: f32) -> Result<sim::noise::actuation::ActuationNoise> {
        use clap::ValueEnum;
        let value = self.to_possible_value().expect("no variant is skipped");
        Ok(sim::noise::actuation::ActuationNoise::from_cli(
            value.get_name(),
            multiplier,
        )?)
    }
}
