//! uvonav: GPS-free PointGoal navigation. The `sim` crate simulates; this crate holds the learning
//! and the tools around it: the VO dataset, scenes by name, pictures, and the CLI's commands.

pub mod aim;
pub mod cli;
pub mod dataset;
pub mod eval;
pub mod mapping;
pub mod nn;
pub mod ops;
pub mod overlay;
pub mod paths;
pub mod plot;
pub mod policy;
pub mod progress;
pub mod rl;
pub mod scenes;
pub mod se2;
pub mod viz;
pub mod vo;
