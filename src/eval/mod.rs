//! Navigation evaluation (`uvonav eval`): agents run over PointNav episodes under LoCoBot
//! actuation noise and optional sensor noise; success rate, SPL and SoftSPL per episode and on
//! average (definitions in `docs/reference.md#metrics`).

pub mod agent;
pub mod compare;
pub mod drift;
pub mod drift_report;
pub mod episodes;
pub mod pictures;
pub mod report;
pub mod run;
pub mod sensors;

pub use agent::{Agent, ExpertAgent, Observation};
pub use episodes::EpisodeSet;
pub use report::{EpisodeResult, Summary};
pub use run::{evaluate, EvalSettings, RunOptions};
pub use sensors::{Denoise, NoiseSpec, Sensors};
