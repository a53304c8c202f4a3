//! uvonav's simulator: indoor scenes (procedural apartments, glTF and OBJ meshes), a CPU RGB-D
//! rasterizer, LoCoBot actuation with collisions, the navigation grid and the PointNav task.
//! It knows nothing of learning. Frames and units: README "Conventions".

pub mod agent;
pub mod collision;
pub mod error;
pub mod nav;
pub mod noise;
pub mod render;
pub mod rng;
pub mod scene;
pub mod task;

pub use error::SimError;
pub mod env;
