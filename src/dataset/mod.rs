//! The VO dataset of the paper (section IV-A): shortest-path trajectories in the train scenes with
//! noisy actuation, stored as checksummed chunks ([`format`]) by the generator ([`generate`]).

pub mod format;
pub mod generate;
pub mod stats;
