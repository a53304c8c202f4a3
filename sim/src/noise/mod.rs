//! Noise models: LoCoBot actuation (REFERENCE section 3) and sensor noise with denoisers (section 4).

pub mod actuation;
pub mod denoise;
pub mod npy;
pub mod sensor;
