//! What the policy's inputs are made of: depth normalised as habitat does (clipped to
//! [0, `MAX_DEPTH_M`], divided by it) after its holes are filled, the goal as
//! [rho, cos phi, sin phi], the previous action.

use super::net::{AimInputs, PolicyInput, PolicyNet, NO_ACTION};
use crate::eval::drift::goal_point;
use candle_core::{Device, Result, Tensor};
use sim::agent::Action;
use sim::env::Proprio;

/// habitat's depth sensor range for PointNav (`max_depth` 10 m, `normalize_depth`).
pub const MAX_DEPTH_M: f32 = 10.0;

/// Writes the normalised depth of one frame, `width` pixels a row, into `out` (same length).
/// Holes (no reading: 0, as a depth camera and the Redwood noise model report it) first take
/// the nearest reading on their row (`sim::noise::sensor::fill_depth_holes`), so a missing
/// reading never looks like a wall at 0 m; a rendered frame has none, and is only normalised.
pub fn normalise_depth(depth_m: &[f32], width: usize, out: &mut [f32]) {
    out.copy_from_slice(depth_m);
    let height = depth_m.len() / width.max(1);
    sim::noise::sensor::fill_depth_holes(out, width, height);
    for o in out.iter_mut() {
        *o = if o.is_finite() {
            o.clamp(0.0, MAX_DEPTH_M) / MAX_DEPTH_M
        } else {
            0.0
        };
    }
}

/// The goal (rho m, phi rad, phi > 0 left) as the policy's three inputs.
pub fn goal_features(polar: [f32; 2]) -> [f32; 3] {
    [polar[0], polar[1].cos(), polar[1].sin()]
}

/// The previous-action id the embedding takes (`NO_ACTION` at an episode's start).
pub fn action_id(prev: Option<Action>) -> u32 {
    prev.map_or(NO_ACTION, |a| a.id() as u32)
}

/// One step of N environments as tensors: depth (N, 1, H, W), goal (N, 3), previous action (N,)
/// and resets (1, N).
pub struct StepTensors {
    pub depth: Tensor,
    pub goal: Tensor,
    pub prev_action: Tensor,
    pub resets: Tensor,
}

impl StepTensors {
    pub fn new(
        depth: Vec<f32>,
        goal: Vec<f32>,
        prev: Vec<u32>,
        resets: Vec<f32>,
        (h, w): (usize, usize),
        dev: &Device,
    ) -> Result<Self> {
        let n = prev.len();
        Ok(Self {
            depth: Tensor::from_vec(depth, (n, 1, h, w), dev)?,
            goal: Tensor::from_vec(goal, (n, 3), dev)?,
            prev_action: Tensor::from_vec(prev, n, dev)?,
            resets: Tensor::from_vec(resets, (1, n), dev)?,
        })
    }

    pub fn input(&self) -> super::PolicyInput<'_> {
        super::PolicyInput {
            depth: &self.depth,
            goal: &self.goal,
            prev_action: &self.prev_action,
            resets: &self.resets,
            collided: None,
            aim: None,
        }
    }
}

/// What a policy reads beyond depth, goal and previous action, as rows of a batch end to end:
/// the collision flags of the previous steps (where the policy reads them: an AIM or
/// `collision_input`) and the AIM's place codes of the static start-relative goal (the agent's
/// own inputs, no true pose).
pub struct ExtraRows {
    pub collided: Option<Vec<u32>>,
    pub place: Option<Vec<f32>>,
}

impl ExtraRows {
    /// The rows of a batch from each environment's proprioception.
    pub fn of(net: &PolicyNet, props: &[Proprio]) -> Self {
        Self {
            collided: net
                .reads_collisions()
                .then(|| props.iter().map(|p| p.collided as u32).collect()),
            place: net.aim.as_ref().map(|aim| {
                props
                    .iter()
                    .flat_map(|p| aim.place.code(goal_point(p.pointgoal)))
                    .collect()
            }),
        }
    }
}

/// [`ExtraRows`] as the tensors the policy takes.
pub struct ExtraTensors {
    collided: Option<Tensor>,
    place: Option<Tensor>,
}

impl ExtraTensors {
    /// The tensors of `n` rows.
    pub fn new(rows: &ExtraRows, n: usize, dev: &Device) -> Result<Self> {
        Ok(Self {
            collided: match &rows.collided {
                Some(c) => Some(Tensor::from_vec(c.clone(), n, dev)?),
                None => None,
            },
            place: match &rows.place {
                Some(p) => Some(Tensor::from_vec(p.clone(), (n, p.len() / n.max(1)), dev)?),
                None => None,
            },
        })
    }

    /// Sets the collision flags and the AIM's inputs of `input`.
    pub fn fill<'a>(&'a self, input: &mut PolicyInput<'a>) {
        input.collided = self.collided.as_ref();
        input.aim = self.place.as_ref().map(|p| AimInputs { start_place: p });
    }
}

/// Picks an action from logits: the argmax (`deterministic`) or a sample with `u` in [0, 1).
pub fn choose(logits: &[f32], deterministic: bool, u: f64) -> (u32, f32) {
    let m = logits.iter().cloned().fold(f32::MIN, f32::max);
    let e: Vec<f64> = logits.iter().map(|&l| ((l - m) as f64).exp()).collect();
    let z: f64 = e.iter().sum();
    let pick = if deterministic {
        let mut best = 0;
        for (i, &l) in logits.iter().enumerate() {
            if l > logits[best] {
                best = i;
            }
        }
        best
    } else {
        let mut acc = 0.0;
        let mut k = e.len() - 1;
        for (i, &p) in e.iter().enumerate() {
            acc += p / z;
            if u < acc {
                k = i;
                break;
            }
        }
        k
    };
    (pick as u32, ((e[pick] / z).ln()) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choose_samples_by_probability_and_argmax_is_the_largest() {
        let logits = [0.0f32, (3f32).ln(), f32::NEG_INFINITY.max(-50.0), 0.0];
        // Probabilities about 0.2, 0.6, 0, 0.2.
        assert_eq!(choose(&logits, true, 0.0).0, 1);
        assert_eq!(choose(&logits, false, 0.1).0, 0);
        assert_eq!(choose(&logits, false, 0.5).0, 1);
        assert_eq!(choose(&logits, false, 0.9).0, 3);
        let (_, lp) = choose(&logits, false, 0.5);
        assert!((lp - 0.6f32.ln()).abs() < 1e-4);
        let mut d = vec![0.0; 4];
        normalise_depth(&[2.0, 5.0, 20.0, 7.5], 4, &mut d);
        assert_eq!(d, vec![0.2, 0.5, 1.0, 0.75]);
        // A hole takes its row's nearest reading; a row of holes copies its neighbour.
        normalise_depth(&[-1.0, 5.0, 0.0, 0.0], 2, &mut d);
        assert_eq!(d, vec![0.5, 0.5, 0.5, 0.5]);
    }
}
