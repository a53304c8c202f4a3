//! Stage I: unsupervised visual odometry. Geometry and warping, the visual cues, the reprojection
//! loss, CP-Net (and its regression and supervised baselines), training and evaluation.

pub mod checkpoint;
pub mod config;
pub mod cues;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod heading;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod net;
pub mod objective;
pub mod odometry;
pub mod optim;
pub mod refine;
pub mod teacher;
pub mod train;
pub mod traj;
pub mod tum;
