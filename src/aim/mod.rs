//! Stage II's action integration model (AIM): place- and head-direction-cell codes ([`cells`])
//! and the LSTM over actions and collisions that predicts them and gives the policy F_a
//! ([`net`]). Supervised only by the VO's integrated pose, never by the true pose.

pub mod cells;
pub mod net;

pub use net::{AimConfig, AimInput, AimNet, AimOutput, AimState};
