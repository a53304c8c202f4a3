//! The agent's pose and actions in habitat's frames (README "Conventions").

use glam::{Quat, Vec3};
use serde::{Deserialize, Serialize};

/// Discrete PointNav actions; the numeric ids are habitat's (0 stop, 1 forward, 2 left, 3 right).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Action {
    Stop = 0,
    MoveForward = 1,
    TurnLeft = 2,
    TurnRight = 3,
}

impl Action {
    pub const ALL: [Action; 4] = [
        Action::Stop,
        Action::MoveForward,
        Action::TurnLeft,
        Action::TurnRight,
    ];

    pub fn id(self) -> u8 {
        self as u8
    }

    pub fn from_id(id: u8) -> Option<Action> {
        Self::ALL.get(id as usize).copied()
    }
}

/// Where the agent stands: feet on the floor, heading as a yaw about +Y.
/// yaw 0 faces -Z; positive yaw turns left (counter-clockwise seen from above).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Feet position in world metres.
    pub position: Vec3,
    /// Heading in radians about +Y.
    pub yaw_rad: f32,
}

impl AgentState {
    pub fn new(position: Vec3, yaw_rad: f32) -> Self {
        Self { position, yaw_rad }
    }

    /// World rotation of the agent (and of its camera, which has no tilt by default).
    pub fn rotation(&self) -> Quat {
        Quat::from_rotation_y(self.yaw_rad)
    }

    /// Unit vector the agent faces, in the floor plane.
    pub fn forward(&self) -> Vec3 {
        Vec3::new(-self.yaw_rad.sin(), 0.0, -self.yaw_rad.cos())
    }

    /// Unit vector to the agent's right.
    pub fn right(&self) -> Vec3 {
        Vec3::new(self.yaw_rad.cos(), 0.0, -self.yaw_rad.sin())
    }

    /// Habitat's `[x, y, z, w]` start rotation (yaw only).
    pub fn quat_xyzw(&self) -> [f32; 4] {
        let h = 0.5 * self.yaw_rad;
        [0.0, h.sin(), 0.0, h.cos()]
    }

    /// Yaw of a habitat `[x, y, z, w]` rotation (its rotation about +Y).
    pub fn yaw_from_quat_xyzw(q: [f32; 4]) -> f32 {
        let q = Quat::from_xyzw(q[0], q[1], q[2], q[3]).normalize();
        let f = q * Vec3::NEG_Z;
        (-f.x).atan2(-f.z)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > std::f32::consts::PI {
        r -= t;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_zero_faces_minus_z_and_left_turn_is_positive() {
        let a = AgentState::new(Vec3::ZERO, 0.0);
        assert!((a.forward() - Vec3::NEG_Z).length() < 1e-6);
        assert!((a.right() - Vec3::X).length() < 1e-6);
        let l = AgentState::new(Vec3::ZERO, std::f32::consts::FRAC_PI_2);
        assert!(
            (l.forward() - Vec3::NEG_X).length() < 1e-6,
            "turning left from -Z faces -X"
        );
        assert!((l.rotation() * Vec3::NEG_Z - l.forward()).length() < 1e-6);
        for yaw in [-3.0f32, -1.0, 0.3, 2.5] {
            let s = AgentState::new(Vec3::ZERO, yaw);
            assert!((AgentState::yaw_from_quat_xyzw(s.quat_xyzw()) - yaw).abs() < 1e-5);
        }
    }
}
