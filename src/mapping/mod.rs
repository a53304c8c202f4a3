//! The agent's own top-down map and a planner on it: a map-guided goal for the policy.
//!
//! The policy alone has no map: it sees one depth frame, the goal vector and its LSTM's memory,
//! and in an unseen apartment it often goes round the wrong side of a wall before it turns back.
//! Here the agent builds an occupancy grid from its own depth frames and its pose in the
//! episode's start frame ([`occupancy`]), plans a path to the goal on it with unknown space taken
//! as free ([`plan`]), and hands the policy, in place of the goal vector, a point a little way
//! along that path ([`guide`]): the policy still drives (turns, obstacle avoidance, the stop),
//! the map only chooses the way. Each new frame can close a way and the plan changes with it.
//!
//! This is NOT part of the paper's design (its policy reads the goal vector directly); it is an
//! addition of the classical map-and-plan kind (Mishkin et al. 2019, "Benchmarking classic and
//! learned navigation in complex 3D environments"; the planner of Chaplot et al. 2020, "Learning
//! to explore using active neural SLAM"), and every result that uses it is labelled `+map`.
//!
//! Nothing here reads the simulator: the map's inputs are depth images, the camera's spec and a
//! pose. With the GPS+compass oracle the pose is the true one (a labelled baseline); a GPS-free
//! agent would pass its dead-reckoned pose.

pub mod guide;
pub mod occupancy;
pub mod plan;

pub use guide::{GuideParams, MapGuide};
pub use occupancy::{MapParams, OccupancyMap};
