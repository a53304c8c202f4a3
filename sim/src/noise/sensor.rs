//! Sensor noise: RGB Gaussian, Redwood depth noise (`docs/reference.md#sensor-noise`), and the Gaussian and
//! bilateral denoisers. RGB is interleaved u8 row-major; depth is f32 metres, 0 = no reading.

use super::npy;
use crate::error::SimError;
use crate::rng::Rng;
use std::path::Path;

pub use super::denoise::{bilateral_rgb, fill_depth_holes, gaussian_blur_rgb};

/// Adds N(0, sigma) to every channel in [0, 1] units, clips to [0, 1] and requantises to u8
/// (the paper's Table IV uses sigma = 0.01, 0.03, 0.05). `sigma <= 0` leaves the image untouched.
pub fn rgb_gaussian(rgb: &mut [u8], sigma: f32, rng: &mut Rng) {
    if sigma <= 0.0 {
        return;
    }
    for v in rgb.iter_mut() {
        let x = *v as f64 / 255.0 + sigma as f64 * rng.normal();
        *v = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    }
}

/// Redwood table layout: 80 x 80 cells over a 640 x 480 sensor, 5 depth bins centred at 1..9 m.
const CELLS: usize = 80;
const BINS: usize = 5;
/// The sensor returns nothing at or beyond this depth.
const MAX_DEPTH_M: f32 = 10.0;
/// Disparity constant and its 1/8-pixel quantisation (Kinect-style sensor of the Redwood model).
const DISPARITY_K: f32 = 35.130;
const DISPARITY_STEPS: f32 = 8.0;
const DISPARITY_NOISE: f32 = 0.027778;
const JITTER_PX: f32 = 0.25;

/// The Redwood depth distortion model (Choi, Zhou and Koltun 2015, as shipped with habitat-sim).
#[derive(Clone, Debug)]
pub struct RedwoodModel {
    /// `[row][col][bin]` flattened: depth scale factors, 80 x 80 x 5.
    table: Vec<f32>,
}

impl RedwoodModel {
    /// Reads habitat-sim's `redwood-depth-dist-model.npy` (float32, shape (80, 400) or (80, 80, 5)).
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let (shape, values) = npy::read_f32(path)?;
        if shape != [CELLS, CELLS * BINS] && shape != [CELLS, CELLS, BINS] {
            return Err(SimError::file(
                path,
                format!("shape {shape:?}, expected (80, 400) or (80, 80, 5)"),
            ));
        }
        Self::from_table(values).map_err(|msg| SimError::file(path, msg))
    }

    /// A model from an in-memory table of 80 * 80 * 5 finite values.
    pub fn from_table(table: Vec<f32>) -> Result<Self, String> {
        if table.len() != CELLS * CELLS * BINS {
            return Err(format!(
                "table has {} values, expected {}",
                table.len(),
                CELLS * CELLS * BINS
            ));
        }
        if let Some(i) = table.iter().position(|v| !v.is_finite()) {
            return Err(format!("table value {i} is not finite ({})", table[i]));
        }
        Ok(Self { table })
    }

    /// Scale factor f at sensor cell (row, col) for depth z: linear in z between the bins at
    /// 1, 3, 5, 7, 9 m, flat outside them.
    fn factor(&self, row: usize, col: usize, z: f32) -> f32 {
        let hi = ((z + 1.0) / 2.0) as i32; // truncation = floor for z >= 0
        let lo = hi - 1;
        let a = (z - (lo as f32 * 2.0 + 1.0)) / 2.0;
        let cell = &self.table[(row * CELLS + col) * BINS..][..BINS];
        (1.0 - a) * cell[lo.clamp(0, 4) as usize] + a * cell[hi.min(4) as usize]
    }

    /// A noisy copy of a `w` x `h` metric depth image. Per pixel it draws three normals (row jitter,
    /// column jitter, disparity noise) whatever the branch, so the stream stays aligned.
    /// `multiplier` scales the jitter and disparity noise; 0 keeps only the deterministic parts
    /// (2x2 subsampling, distortion, disparity quantisation, the 10 m cut-off).
    pub fn apply(
        &self,
        depth_m: &[f32],
        w: usize,
        h: usize,
        multiplier: f32,
        rng: &mut Rng,
    ) -> Vec<f32> {
        assert_eq!(depth_m.len(), w * h, "depth buffer must be w*h");
        let (xmax, ymax) = ((w.max(1) - 1) as f32, (h.max(1) - 1) as f32);
        let mut out = vec![0f32; w * h];
        for j in 0..h {
            for i in 0..w {
                let (nj, ni, nd) = (
                    rng.normal() as f32,
                    rng.normal() as f32,
                    rng.normal() as f32,
                );
                let y = ((j as f32 + nj * JITTER_PX * multiplier).clamp(0.0, ymax) + 0.5) as usize;
                let x = ((i as f32 + ni * JITTER_PX * multiplier).clamp(0.0, xmax) + 0.5) as usize;
                // The model's sensor resolves depth on a 2x2 grid.
                let z = depth_m[(y - y % 2) * w + (x - x % 2)];
                if !(z > 0.0 && z < MAX_DEPTH_M) {
                    continue; // no reading in, or out of range: no reading out
                }
                // The table was measured on a 640 x 480 sensor: map this pixel onto it.
                let sx = if xmax > 0.0 {
                    (x as f32 / xmax * 639.0 + 0.5) as usize
                } else {
                    0
                };
                let sy = if ymax > 0.0 {
                    (y as f32 / ymax * 479.0 + 0.5) as usize
                } else {
                    0
                };
                let f = self.factor(sy / 6, sx / 8, z);
                if f < 1e-5 {
                    continue;
                }
                let z_undistorted = z / f;
                // numpy/numba round half to even
                let q = ((DISPARITY_K / z_undistorted + nd * DISPARITY_NOISE * multiplier)
                    * DISPARITY_STEPS)
                    .round_ties_even();
                if q > 1e-5 {
                    out[j * w + i] = DISPARITY_K * DISPARITY_STEPS / q;
                }
            }
        }
        out
    }
}

#[cfg(test)]
#[path = "sensor_tests.rs"]
mod tests;
