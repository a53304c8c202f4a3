//! Stage II's recurrent navigation policy (paper section III-B; habitat-baselines' PointNav
//! ResNet policy): a depth encoder, the goal and the previous action embedded, a 2-layer LSTM,
//! an actor over the four actions and a critic ([`net`]); its inputs ([`obs`]); its run config
//! and saved facts ([`config`]); the evaluated agent around trained weights ([`agent`]), with the
//! true pose's goal (the oracle) or the VO's dead-reckoned one ([`vo_goal`], GPS-free).

pub mod agent;
pub mod config;
pub mod net;
pub mod obs;
pub mod vo_goal;

pub use net::{PolicyConfig, PolicyInput, PolicyNet, PolicyOutput, RecurrentState};
