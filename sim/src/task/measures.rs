//! PointNav measures and reward (`docs/reference.md#metrics`, `#reward`): success, SPL, SoftSPL,
//! distance to goal, and the polar goal sensor (`docs/reference.md#frames-and-goal-sensor`) that
//! tells the agent where the goal is.

use crate::agent::AgentState;
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Success needs `stop` with the geodesic distance to the goal strictly below this.
pub const SUCCESS_DISTANCE_M: f32 = 0.36;
/// An episode ends after this many actions (the stop action included).
pub const MAX_EPISODE_STEPS: usize = 500;
/// Reward paid every step, so that dawdling costs.
pub const SLACK_REWARD: f32 = -0.01;
/// Reward added on the successful stop.
pub const SUCCESS_REWARD: f32 = 2.5;

/// The final measures of one episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub success: bool,
    pub spl: f32,
    pub soft_spl: f32,
    /// Geodesic distance to the goal at the end.
    pub distance_to_goal_m: f32,
    /// Summed Euclidean length of the path actually taken.
    pub path_length_m: f32,
    pub steps: usize,
}

/// Means of [`Metrics`] over episodes (success as a rate in [0, 1]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanMetrics {
    pub episodes: usize,
    pub success_rate: f32,
    pub spl: f32,
    pub soft_spl: f32,
    pub distance_to_goal_m: f32,
    pub path_length_m: f32,
    pub steps: f32,
}

impl MeanMetrics {
    /// The mean over `metrics`; None when there are none. Summed in f64 so that thousands of
    /// episodes lose no precision.
    pub fn of(metrics: &[Metrics]) -> Option<MeanMetrics> {
        if metrics.is_empty() {
            return None;
        }
        let n = metrics.len() as f64;
        let mean = |f: &dyn Fn(&Metrics) -> f64| (metrics.iter().map(f).sum::<f64>() / n) as f32;
        Some(MeanMetrics {
            episodes: metrics.len(),
            success_rate: mean(&|m| m.success as u8 as f64),
            spl: mean(&|m| m.spl as f64),
            soft_spl: mean(&|m| m.soft_spl as f64),
            distance_to_goal_m: mean(&|m| m.distance_to_goal_m as f64),
            path_length_m: mean(&|m| m.path_length_m as f64),
            steps: mean(&|m| m.steps as f64),
        })
    }
}

/// Tracks one episode: distance to goal, path length, success and the per-step reward.
#[derive(Clone, Debug)]
pub struct EpisodeMeasures {
    d0_m: f32,
    /// Success needs `stop` strictly closer than this ([`SUCCESS_DISTANCE_M`] unless a training
    /// run asks for a tighter one).
    success_distance_m: f32,
    /// Reward taken per metre the agent's feet move (0 unless a training run asks for it).
    path_penalty_per_m: f32,
    prev_pos: Vec3,
    distance_m: f32,
    path_length_m: f32,
    steps: usize,
    stopped: bool,
    success: bool,
}

impl EpisodeMeasures {
    /// `d0_geodesic_m` is the start's geodesic distance to the goal (positive for any valid episode).
    pub fn new(d0_geodesic_m: f32, start_pos: Vec3) -> Self {
        Self {
            d0_m: d0_geodesic_m,
            success_distance_m: SUCCESS_DISTANCE_M,
            path_penalty_per_m: 0.0,
            prev_pos: start_pos,
            distance_m: d0_geodesic_m,
            path_length_m: 0.0,
            steps: 0,
            stopped: false,
            success: false,
        }
    }

    /// The same measures with success (and its reward) needing a stop closer than `d` m.
    /// Evaluation keeps [`SUCCESS_DISTANCE_M`]; a training run may ask for a tighter radius so
    /// that an agent whose goal estimate drifts learns to stop nearer its estimate (habitat's
    /// first PointNav task used 0.2 m).
    pub fn with_success_distance(mut self, d: f32) -> Self {
        self.success_distance_m = d;
        self
    }

    /// The same measures with `c` of reward taken per metre of path: a training-only shaping
    /// that SPL rewards and habitat's reward does not. habitat's progress term telescopes to
    /// `d0 - dT` whatever the path, so a detour costs only its steps' slack; with `c` it also
    /// costs `c` per metre walked, and an episode's rewards add up to
    /// `-0.01 * steps + (d0 - dT) - c * path length + 2.5 * success`. Evaluation keeps 0.
    pub fn with_path_penalty(mut self, c: f32) -> Self {
        self.path_penalty_per_m = c;
        self
    }

    /// Records one action that left the agent's feet at `pos`, `geodesic_now_m` from the goal, and
    /// returns its reward `-0.01 + (d_prev - d_now) + 2.5 * success` (less the path penalty of
    /// [`with_path_penalty`](Self::with_path_penalty), where set). A step after the episode is
    /// done changes nothing and pays 0.
    pub fn step(&mut self, pos: Vec3, geodesic_now_m: f32, called_stop: bool) -> f32 {
        if self.is_done() {
            return 0.0;
        }
        self.steps += 1;
        let moved_m = (pos - self.prev_pos).length();
        self.path_length_m += moved_m;
        self.prev_pos = pos;
        // An unreachable reading (a pose off the grid) would make the progress term infinite or
        // NaN and poison the return: it pays no progress instead.
        let progress_m = if geodesic_now_m.is_finite() && self.distance_m.is_finite() {
            self.distance_m - geodesic_now_m
        } else {
            0.0
        };
        self.distance_m = geodesic_now_m;
        self.stopped = called_stop;
        self.success = called_stop && geodesic_now_m < self.success_distance_m;
        let path_cost = self.path_penalty_per_m * moved_m;
        SLACK_REWARD + progress_m - path_cost + if self.success { SUCCESS_REWARD } else { 0.0 }
    }

    /// True once `stop` was called or the step limit reached.
    pub fn is_done(&self) -> bool {
        self.stopped || self.steps >= MAX_EPISODE_STEPS
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The measures so far (final once [`is_done`](Self::is_done)).
    pub fn metrics(&self) -> Metrics {
        let (d0, l, dt) = (self.d0_m, self.path_length_m, self.distance_m);
        // d0 / max(d0, L); a zero-length episode (d0 = L = 0) took the best possible path.
        let efficiency = if d0.max(l) > 0.0 { d0 / d0.max(l) } else { 1.0 };
        let soft_success = if d0 > 0.0 {
            (1.0 - dt / d0).max(0.0)
        } else {
            (dt <= 0.0) as u8 as f32
        };
        Metrics {
            success: self.success,
            spl: if self.success { efficiency } else { 0.0 },
            soft_spl: soft_success * efficiency,
            distance_to_goal_m: dt,
            path_length_m: l,
            steps: self.steps,
        }
    }
}

/// The polar goal `[rho, phi]` seen from `agent`: rho in metres in the floor plane, phi in radians,
/// positive when the goal is to the left (habitat's `PointGoalSensor`, polar format). Give it the
/// START pose for the GPS-free static pointgoal; only the oracle `pointgoal_with_gps_compass`
/// sensor passes the current true pose.
pub fn polar_pointgoal(agent: &AgentState, goal: Vec3) -> [f32; 2] {
    let d = agent.rotation().inverse() * (goal - agent.position);
    let rho = (d.z * d.z + d.x * d.x).sqrt();
    let phi = -(d.x.atan2(-d.z));
    [rho, phi]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::{FRAC_PI_2, PI};

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn goal_two_ahead_five_left_is_sqrt29_at_atan_5_over_2_for_any_start_yaw() {
        for yaw in [0.0f32, 0.4, FRAC_PI_2, -2.0, PI, 3.0] {
            let pos = Vec3::new(1.5, 0.1, -2.0);
            let a = AgentState::new(pos, yaw);
            // Left of the agent is minus its right vector.
            let goal = pos + 2.0 * a.forward() - 5.0 * a.right() + Vec3::Y * 0.3;
            let [rho, phi] = polar_pointgoal(&a, goal);
            assert!(close(rho, 29f32.sqrt()), "yaw {yaw}: rho {rho}");
            assert!(
                close(phi, 5f32.atan2(2.0)) && phi > 0.0,
                "yaw {yaw}: phi {phi}"
            );
        }
    }

    #[test]
    fn polar_goal_straight_ahead_behind_and_right() {
        let a = AgentState::new(Vec3::ZERO, 0.0);
        let [rho, phi] = polar_pointgoal(&a, Vec3::new(0.0, 0.0, -3.0));
        assert!(close(rho, 3.0) && close(phi, 0.0));
        let [_, phi] = polar_pointgoal(&a, Vec3::new(2.0, 0.0, 0.0));
        assert!(
            close(phi, -FRAC_PI_2),
            "goal to the right is negative: {phi}"
        );
        let [_, phi] = polar_pointgoal(&a, Vec3::new(0.0, 0.0, 4.0));
        assert!(close(phi.abs(), PI), "behind: {phi}");
        // Turned left by 90 degrees the agent faces -X, so a goal at -X is straight ahead.
        let l = AgentState::new(Vec3::ZERO, FRAC_PI_2);
        let [rho, phi] = polar_pointgoal(&l, Vec3::new(-2.0, 0.0, 0.0));
        assert!(close(rho, 2.0) && close(phi, 0.0), "phi {phi}");
    }

    #[test]
    fn successful_detour_gives_hand_computed_spl_softspl_and_rewards() {
        // d0 = 5 m geodesic; the agent walks 3 + 4 = 7 m of path and stops 0.2 m from the goal.
        let mut m = EpisodeMeasures::new(5.0, Vec3::ZERO);
        let r1 = m.step(Vec3::new(3.0, 0.0, 0.0), 3.0, false);
        assert!(close(r1, -0.01 + 2.0));
        let r2 = m.step(Vec3::new(3.0, 0.0, 4.0), 0.2, false);
        assert!(close(r2, -0.01 + 2.8));
        assert!(!m.is_done());
        let r3 = m.step(Vec3::new(3.0, 0.0, 4.0), 0.2, true);
        assert!(close(r3, -0.01 + 2.5), "stop pays the success bonus: {r3}");
        assert!(m.is_done());
        let x = m.metrics();
        assert!(x.success);
        assert_eq!(x.steps, 3);
        assert!(close(x.path_length_m, 7.0));
        assert!(close(x.spl, 5.0 / 7.0), "spl {}", x.spl);
        assert!(
            close(x.soft_spl, (1.0 - 0.2 / 5.0) * 5.0 / 7.0),
            "soft {}",
            x.soft_spl
        );
        assert!(close(x.distance_to_goal_m, 0.2));
        // A later step is ignored.
        assert_eq!(m.step(Vec3::new(9.0, 0.0, 9.0), 9.0, false), 0.0);
        assert_eq!(m.metrics(), x);
    }

    #[test]
    fn a_tighter_success_distance_fails_a_stop_the_standard_one_counts() {
        let run = |m: EpisodeMeasures| {
            let mut m = m;
            let r = m.step(Vec3::new(0.0, 0.0, -3.7), 0.3, true);
            (m.metrics().success, r)
        };
        let (ok, r_ok) = run(EpisodeMeasures::new(4.0, Vec3::ZERO));
        let (tight, r_tight) =
            run(EpisodeMeasures::new(4.0, Vec3::ZERO).with_success_distance(0.2));
        assert!(ok && !tight);
        assert!((r_ok - r_tight - SUCCESS_REWARD).abs() < 1e-6);
    }

    #[test]
    fn the_path_penalty_charges_each_metre_walked_and_nothing_for_a_blocked_step() {
        // The detour of the test above (3 + 4 m of path for d0 = 5 m) at 0.25 per metre, with a
        // step against a wall (the feet stay put) between its two legs.
        let mut m = EpisodeMeasures::new(5.0, Vec3::ZERO).with_path_penalty(0.25);
        let r1 = m.step(Vec3::new(3.0, 0.0, 0.0), 3.0, false);
        assert!(close(r1, -0.01 + 2.0 - 0.75), "{r1}");
        let blocked = m.step(Vec3::new(3.0, 0.0, 0.0), 3.0, false);
        assert!(close(blocked, -0.01), "{blocked}");
        let r2 = m.step(Vec3::new(3.0, 0.0, 4.0), 0.2, false);
        assert!(close(r2, -0.01 + 2.8 - 1.0), "{r2}");
        let r3 = m.step(Vec3::new(3.0, 0.0, 4.0), 0.2, true);
        assert!(close(r3, -0.01 + 2.5), "{r3}");
        // The episode's rewards: slack, d0 - dT, minus 0.25 of the 7 m walked, and the bonus.
        let total = r1 + blocked + r2 + r3;
        assert!(close(total, -0.04 + 4.8 - 1.75 + 2.5), "total {total}");
        // The measures themselves do not change with the penalty.
        let x = m.metrics();
        assert!(x.success && close(x.spl, 5.0 / 7.0) && close(x.path_length_m, 7.0));
    }

    #[test]
    fn stop_at_exactly_the_success_distance_fails_and_shorter_than_d0_path_caps_spl() {
        let mut m = EpisodeMeasures::new(4.0, Vec3::ZERO);
        m.step(Vec3::new(0.0, 0.0, -2.0), SUCCESS_DISTANCE_M, true);
        let x = m.metrics();
        assert!(!x.success, "success needs strictly less than 0.36 m");
        assert_eq!(x.spl, 0.0);
        // L = 2 < d0 = 4: efficiency is capped at 1, so SoftSPL is just the progress.
        assert!(close(x.soft_spl, 1.0 - 0.36 / 4.0), "soft {}", x.soft_spl);
        let mut m = EpisodeMeasures::new(4.0, Vec3::ZERO);
        m.step(Vec3::new(0.0, 0.0, -2.0), 0.359, true);
        assert!(m.metrics().success && close(m.metrics().spl, 1.0));
    }

    #[test]
    fn episode_without_stop_ends_at_the_step_limit_unsuccessful_and_moving_away_gives_zero_softspl()
    {
        let mut m = EpisodeMeasures::new(2.0, Vec3::ZERO);
        let mut total = 0.0;
        for i in 0..MAX_EPISODE_STEPS {
            assert!(!m.is_done());
            total += m.step(
                Vec3::new(0.0, 0.0, (i + 1) as f32 * 0.01),
                2.0 + (i + 1) as f32 * 0.01,
                false,
            );
        }
        assert!(m.is_done());
        let x = m.metrics();
        assert!(!x.success && x.spl == 0.0 && x.soft_spl == 0.0);
        assert_eq!(x.steps, MAX_EPISODE_STEPS);
        assert!(close(x.path_length_m, 5.0));
        // Rewards telescope: slack per step plus d0 - dT.
        assert!(
            (total - (-0.01 * 500.0 + (2.0 - 7.0))).abs() < 1e-3,
            "total {total}"
        );
    }

    #[test]
    fn unreachable_reading_pays_no_progress() {
        let mut m = EpisodeMeasures::new(3.0, Vec3::ZERO);
        assert!(close(m.step(Vec3::X, f32::INFINITY, false), SLACK_REWARD));
        assert!(close(m.step(Vec3::X, 2.0, false), SLACK_REWARD));
        assert!(close(m.step(Vec3::X, 1.5, false), SLACK_REWARD + 0.5));
    }

    #[test]
    fn mean_metrics_average_each_field() {
        let a = Metrics {
            success: true,
            spl: 0.8,
            soft_spl: 0.9,
            distance_to_goal_m: 0.2,
            path_length_m: 6.0,
            steps: 40,
        };
        let b = Metrics {
            success: false,
            spl: 0.0,
            soft_spl: 0.5,
            distance_to_goal_m: 2.0,
            path_length_m: 10.0,
            steps: 500,
        };
        let m = MeanMetrics::of(&[a, b]).unwrap();
        assert_eq!(m.episodes, 2);
        assert!(close(m.success_rate, 0.5) && close(m.spl, 0.4) && close(m.soft_spl, 0.7));
        assert!(
            close(m.distance_to_goal_m, 1.1)
                && close(m.path_length_m, 8.0)
                && close(m.steps, 270.0)
        );
        assert_eq!(MeanMetrics::of(&[]), None);
    }
}
