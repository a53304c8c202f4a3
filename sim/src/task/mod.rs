//! The PointNav task: episodes (habitat PointNav-v1 files and their sampling) and the measures.

pub mod episode;
pub mod measures;
pub mod sample;
