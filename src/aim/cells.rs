//! The place-cell and head-direction-cell codes the AIM predicts (paper section III-D; the
//! authors' `gc_model.py`, REFERENCE in `docs/reference.md#aim`):
//! - place cells: centres on a regular grid over [-extent, extent]^2 (20 x 20 = 400 over +-25 m,
//!   the grid's end points dropped: `linspace(-25, 25, 22)[1:-1]`), code
//!   `softmax(-|p - c_i|^2 / (2 sigma^2))` with sigma 0.5 m;
//! - head-direction cells: 12 preferred directions, code `softmax(kappa cos(theta - theta_i))`
//!   with kappa 20. The authors draw the directions at random and do not save them; here they
//!   are evenly spaced over (-pi, pi], so the config alone fixes them and they travel with it.

use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

/// The cell populations' parameters (saved with the policy's config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellsConfig {
    /// Place cells per axis (20: 400 cells).
    pub place_per_axis: usize,
    /// The grid spans [-extent, extent] metres on each axis (25).
    pub place_extent_m: f32,
    pub place_sigma_m: f32,
    /// Head-direction cells (12).
    pub head_cells: usize,
    pub head_kappa: f32,
}

impl Default for CellsConfig {
    /// The authors' populations.
    fn default() -> Self {
        Self {
            place_per_axis: 20,
            place_extent_m: 25.0,
            place_sigma_m: 0.5,
            head_cells: 12,
            head_kappa: 20.0,
        }
    }
}

/// The numerically stable softmax of `logits`, in place.
fn softmax(v: &mut [f32]) {
    let m = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let mut z = 0.0;
    for x in v.iter_mut() {
        *x = (*x - m).exp();
        z += *x;
    }
    for x in v.iter_mut() {
        *x /= z;
    }
}

/// Place cells over the floor plane (x right, z back, metres).
#[derive(Clone, Debug)]
pub struct PlaceCells {
    pub centres: Vec<[f32; 2]>,
    sigma: f32,
}

impl PlaceCells {
    pub fn new(c: &CellsConfig) -> Self {
        let n = c.place_per_axis;
        // linspace(-e, e, n + 2) without its two end points.
        let axis: Vec<f32> = (1..=n)
            .map(|k| -c.place_extent_m + 2.0 * c.place_extent_m * k as f32 / (n + 1) as f32)
            .collect();
        let centres = axis
            .iter()
            .flat_map(|&x| axis.iter().map(move |&z| [x, z]))
            .collect();
        Self {
            centres,
            sigma: c.place_sigma_m,
        }
    }

    pub fn len(&self) -> usize {
        self.centres.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// The code of the point (x, z): one activation per cell, summing to 1.
    pub fn code(&self, (x, z): (f32, f32)) -> Vec<f32> {
        let s2 = 2.0 * self.sigma * self.sigma;
        let mut v: Vec<f32> = self
            .centres
            .iter()
            .map(|c| -((x - c[0]).powi(2) + (z - c[1]).powi(2)) / s2)
            .collect();
        softmax(&mut v);
        v
    }

    /// The cell whose activation peaks at (x, z) (the nearest centre): the target class.
    pub fn cell(&self, (x, z): (f32, f32)) -> usize {
        nearest(
            self.centres
                .iter()
                .map(|c| (x - c[0]).powi(2) + (z - c[1]).powi(2)),
        )
    }
}

/// Head-direction cells over the yaw (radians).
#[derive(Clone, Debug)]
pub struct HeadDirectionCells {
    pub directions: Vec<f32>,
    kappa: f32,
}

impl HeadDirectionCells {
    pub fn new(c: &CellsConfig) -> Self {
        let n = c.head_cells;
        let directions = (0..n)
            .map(|k| -PI + 2.0 * PI * (k as f32 + 1.0) / n as f32)
            .collect();
        Self {
            directions,
            kappa: c.head_kappa,
        }
    }

    pub fn len(&self) -> usize {
        self.directions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.directions.is_empty()
    }

    /// The code of yaw `theta`: one activation per cell, summing to 1.
    pub fn code(&self, theta: f32) -> Vec<f32> {
        let mut v: Vec<f32> = self
            .directions
            .iter()
            .map(|&d| self.kappa * (theta - d).cos())
            .collect();
        softmax(&mut v);
        v
    }

    /// The cell whose activation peaks at `theta`: the target class.
    pub fn cell(&self, theta: f32) -> usize {
        nearest(self.directions.iter().map(|&d| -(theta - d).cos()))
    }
}

/// The index of the smallest value.
fn nearest(v: impl Iterator<Item = f32>) -> usize {
    v.enumerate()
        .fold(
            (0, f32::INFINITY),
            |(bi, bv), (i, x)| {
                if x < bv {
                    (i, x)
                } else {
                    (bi, bv)
                }
            },
        )
        .0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argmax(v: &[f32]) -> usize {
        v.iter()
            .enumerate()
            .fold((0, f32::MIN), |b, (i, &x)| if x > b.1 { (i, x) } else { b })
            .0
    }

    #[test]
    fn the_authors_grid_and_directions() {
        let c = CellsConfig::default();
        let p = PlaceCells::new(&c);
        assert_eq!(p.len(), 400);
        // linspace(-25, 25, 22)[1:-1]: first centre -25 + 50 / 21, spacing 50 / 21 (2.38 m).
        let first = -25.0 + 50.0 / 21.0;
        assert!((p.centres[0][0] - first).abs() < 1e-5 && (p.centres[0][1] - first).abs() < 1e-5);
        assert!((p.centres[399][0] + first).abs() < 1e-5);
        let h = HeadDirectionCells::new(&c);
        assert_eq!(h.len(), 12);
        assert!((h.directions[11] - PI).abs() < 1e-6);
        assert!((h.directions[1] - h.directions[0] - PI / 6.0).abs() < 1e-6);
    }

    #[test]
    fn codes_sum_to_one_and_peak_at_the_right_cell() {
        let c = CellsConfig::default();
        let (p, h) = (PlaceCells::new(&c), HeadDirectionCells::new(&c));
        for pt in [(0.3, -4.0), (12.0, 7.5), (-20.0, 20.0), (1.19, 1.19)] {
            let code = p.code(pt);
            assert!((code.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            let k = argmax(&code);
            assert_eq!(k, p.cell(pt), "{pt:?}");
            let cen = p.centres[k];
            // No centre is nearer than the peak's.
            let d = |c: [f32; 2]| (pt.0 - c[0]).hypot(pt.1 - c[1]);
            assert!(p.centres.iter().all(|&o| d(o) >= d(cen) - 1e-5), "{pt:?}");
        }
        // At a centre the code is nearly one-hot (sigma 0.5 m against a 2.38 m spacing).
        let at = p.centres[137];
        let code = p.code((at[0], at[1]));
        assert!(code[137] > 0.99, "{}", code[137]);
        for theta in [0.0, 1.0, -3.0, 3.1, 0.6] {
            let code = h.code(theta);
            assert!((code.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            let k = argmax(&code);
            assert_eq!(k, h.cell(theta), "{theta}");
            let off = (theta - h.directions[k])
                .sin()
                .atan2((theta - h.directions[k]).cos());
            assert!(off.abs() <= PI / 12.0 + 1e-5, "{theta}: cell {k}");
        }
        // Yaw wraps: -pi and pi are the same cell.
        assert_eq!(h.cell(-PI + 1e-4), h.cell(PI - 1e-4));
    }
}
