//! Where the agent can stand and how far it is from a goal: the navigation grid with its islands,
//! the geodesic distance field, and the shortest-path expert that follows it.

pub mod follower;
pub mod geodesic;
pub mod grid;
mod sight;
#[cfg(test)]
pub(crate) mod test_scenes;

pub use follower::ShortestPathFollower;
pub use geodesic::GeodesicField;
pub use grid::{NavGrid, NavGridParams};
