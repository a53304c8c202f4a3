//! The shortest-path expert: the action that best reduces the geodesic distance to the goal.
//! Used to generate the VO dataset and as a reference agent.

use super::GeodesicField;
use crate::agent::{wrap_angle, Action, AgentState};
use crate::collision::CollisionWorld;
use glam::{Vec2, Vec3};

/// Greedy expert over a geodesic field; used to generate the VO dataset and as a reference agent.
///
/// It is stateless and does not oscillate: for every heading reachable by `k` turns it simulates
/// one forward step (collision sweep included) and estimates the actions still needed
/// (`|k|` turns + the step + remaining distance in steps + the turns then needed to face the path).
/// Those estimates belong to absolute headings, so after a turn the same heading stays the best.
/// In open space this walks once the heading is within about 1.5 turn steps of the path and
/// turns otherwise; steps cut short below half a step are never taken, shorter cuts rarely.
#[derive(Clone, Debug)]
pub struct ShortestPathFollower {
    /// Stop once the geodesic distance is below this (success radius 0.36 m minus a margin).
    pub stop_radius_m: f32,
    pub forward_step_m: f32,
    pub turn_step_rad: f32,
}

impl Default for ShortestPathFollower {
    fn default() -> Self {
        Self {
            stop_radius_m: 0.2,
            forward_step_m: 0.25,
            turn_step_rad: 10f32.to_radians(),
        }
    }
}

/// Heading errors up to half a turn step plus this are good enough to move forward.
const HEADING_SLACK_RAD: f32 = 0.01;

/// Extra cost (in actions) of a step that ends against an obstacle: such steps are taken only
/// when they save about that much, since the expert should rarely bump into things.
const CONTACT_PENALTY: f32 = 1.0;

/// The yaw that faces the x/z direction `dir` (yaw 0 faces -Z, positive turns left).
fn yaw_of(dir: Vec2) -> f32 {
    (-dir.x).atan2(-dir.y)
}

impl ShortestPathFollower {
    pub fn next_action(
        &self,
        field: &GeodesicField,
        world: &CollisionWorld,
        state: &AgentState,
    ) -> Action {
        let Some((d, _)) = field.descent(state.position) else {
            return Action::Stop;
        };
        if d < self.stop_radius_m {
            return Action::Stop;
        }
        let (step, turn) = self.steps();
        let max_k = (std::f32::consts::PI / turn - 1e-4).ceil() as i64;
        let mut best: Option<(f32, i64)> = None;
        for m in 0..=max_k {
            // No heading m turns away can cost less than m turns plus a full unhindered step.
            let bound = m as f32 + 1.0 + ((d - step) / step).max(0.0);
            if best.is_some_and(|b| bound >= b.0) {
                break;
            }
            for k in if m == 0 { vec![0] } else { vec![m, -m] } {
                if k == -max_k && (2.0 * max_k as f32 * turn - std::f32::consts::TAU).abs() < 1e-4 {
                    continue; // the same heading as +max_k
                }
                let Some(cost) = self.heading_cost(
                    field,
                    world,
                    state.position,
                    state.yaw_rad + k as f32 * turn,
                ) else {
                    continue;
                };
                let total = k.abs() as f32 + cost;
                if best.is_none_or(|b| total < b.0 - 1e-4) {
                    best = Some((total, k));
                }
            }
        }
        if let Some((_, k)) = best {
            return match k.signum() {
                0 => Action::MoveForward,
                1 => Action::TurnLeft,
                _ => Action::TurnRight,
            };
        }
        // Boxed in: every step would be cut short. Rotate one way (never back and forth).
        Action::TurnLeft
    }

    /// Forward step (m) and turn step (rad), kept away from zero.
    fn steps(&self) -> (f32, f32) {
        (self.forward_step_m.max(1e-3), self.turn_step_rad.max(1e-3))
    }

    /// Estimated actions after facing `yaw`: one forward step plus what remains from where it ends.
    /// None when the step would be cut short to under half a step; a shorter cut costs extra.
    fn heading_cost(
        &self,
        field: &GeodesicField,
        world: &CollisionWorld,
        from: Vec3,
        yaw: f32,
    ) -> Option<f32> {
        let (step, turn) = self.steps();
        let facing = AgentState::new(from, yaw).forward();
        let moved = world.sweep(from, from + facing * step);
        let travelled = (moved.position - from).length();
        if moved.collided && travelled < 0.5 * step {
            return None;
        }
        let penalty = if moved.collided { CONTACT_PENALTY } else { 0.0 };
        let (d, dir) = field.descent(moved.position)?;
        if d < self.stop_radius_m {
            return Some(1.0 + penalty);
        }
        let turns = dir.map_or(0.0, |dir| {
            let err = wrap_angle(yaw_of(dir) - yaw).abs();
            let tol = 0.5 * turn + HEADING_SLACK_RAD;
            // Fractional on purpose: the heading error only grows while walking off the bearing, so
            // a whole-turn estimate makes the expert zig-zag (turn every other step) around a
            // bearing halfway between two headings; this one turns once the debt nears a turn.
            (err - tol).max(0.0) / turn
        });
        Some(1.0 + penalty + d / step + turns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nav::test_scenes::{room, world};
    use crate::nav::{NavGrid, NavGridParams};

    /// Drives the expert without noise; returns the actions taken and the final state.
    fn drive(
        field: &GeodesicField,
        world: &CollisionWorld,
        mut s: AgentState,
    ) -> (Vec<Action>, AgentState) {
        let f = ShortestPathFollower::default();
        let mut actions = Vec::new();
        while actions.len() < 500 {
            let a = f.next_action(field, world, &s);
            actions.push(a);
            match a {
                Action::Stop => break,
                Action::MoveForward => {
                    let m = world.sweep(s.position, s.position + s.forward() * f.forward_step_m);
                    assert!(
                        !m.collided,
                        "the expert walked into something at {}",
                        s.position
                    );
                    s.position = m.position;
                }
                Action::TurnLeft => s.yaw_rad += f.turn_step_rad,
                Action::TurnRight => s.yaw_rad -= f.turn_step_rad,
            }
        }
        (actions, s)
    }

    #[test]
    fn follower_reaches_the_goal_behind_an_obstacle_in_few_steps_and_stops() {
        let obstacle = (Vec3::new(1.5, 0.0, 2.5), Vec3::new(4.5, 1.0, 3.5));
        let scene = room(0.0, 0.0, 6.0, 6.0, &[obstacle]);
        let w = world(&scene);
        let grid = NavGrid::build(&w, scene.aabb(), &NavGridParams::default()).unwrap();
        let goal = Vec3::new(3.0, 0.0, 5.0);
        let field = GeodesicField::compute(&grid, goal);
        let f = ShortestPathFollower::default();
        for (start, yaw) in [
            (Vec3::new(3.0, 0.0, 1.0), -std::f32::consts::FRAC_PI_2),
            (Vec3::new(2.6, 0.0, 0.8), 0.3),
        ] {
            let s0 = AgentState::new(start, yaw);
            let (actions, end) = drive(&field, &w, s0);
            assert_eq!(actions.last(), Some(&Action::Stop), "{actions:?}");
            assert!((end.position - goal).length() < 0.36 && field.distance(end.position) < 0.36);
            // A lower bound of the optimum: the forward steps, the first turns and the stop.
            let d0 = field.distance(start);
            let dir = field.descent_direction(start).unwrap();
            let err = wrap_angle(yaw_of(dir) - yaw).abs();
            let turns = ((err - 0.5 * f.turn_step_rad) / f.turn_step_rad)
                .ceil()
                .max(0.0);
            let optimum = ((d0 - 0.36) / f.forward_step_m).ceil() + turns + 1.0;
            assert!(
                (actions.len() as f32) < 2.0 * optimum,
                "{} actions, optimum >= {optimum}",
                actions.len()
            );
            let flips = actions
                .windows(2)
                .filter(|p| {
                    matches!(
                        p,
                        [Action::TurnLeft, Action::TurnRight]
                            | [Action::TurnRight, Action::TurnLeft]
                    )
                })
                .count();
            assert_eq!(flips, 0, "left-right oscillation: {actions:?}");
        }
    }

    #[test]
    fn follower_stops_at_the_goal_and_on_unreachable_goals() {
        let scene = room(0.0, 0.0, 4.0, 4.0, &[]);
        let w = world(&scene);
        let grid = NavGrid::build(&w, scene.aabb(), &NavGridParams::default()).unwrap();
        let f = ShortestPathFollower::default();
        let field = GeodesicField::compute(&grid, Vec3::new(2.0, 0.0, 2.0));
        assert_eq!(
            f.next_action(&field, &w, &AgentState::new(Vec3::new(2.1, 0.0, 2.05), 1.0)),
            Action::Stop
        );
        // Facing the goal 1 m ahead (-Z): forward; goal to the left (-X): turn left.
        assert_eq!(
            f.next_action(&field, &w, &AgentState::new(Vec3::new(2.0, 0.0, 3.0), 0.0)),
            Action::MoveForward
        );
        assert_eq!(
            f.next_action(&field, &w, &AgentState::new(Vec3::new(3.0, 0.0, 2.0), 0.0)),
            Action::TurnLeft
        );
        assert_eq!(
            f.next_action(&field, &w, &AgentState::new(Vec3::new(1.0, 0.0, 2.0), 0.0)),
            Action::TurnRight
        );
        let nowhere = GeodesicField::compute(&grid, Vec3::new(20.0, 0.0, 2.0));
        assert_eq!(
            f.next_action(
                &nowhere,
                &w,
                &AgentState::new(Vec3::new(2.0, 0.0, 3.0), 0.0)
            ),
            Action::Stop
        );
    }
}
