//! The pinhole RGB-D camera: intrinsics from the horizontal field of view and the image size, and
//! the camera pose in the world (habitat: camera looks along its -Z, +Y up, +X right).

use crate::agent::AgentState;
use glam::{Mat3, Quat, Vec3};

/// What the camera is: image size, field of view, mounting on the agent.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSpec {
    pub width: usize,
    pub height: usize,
    /// Horizontal field of view in degrees (70 in the paper).
    pub hfov_deg: f32,
    /// Height of the optical centre above the agent's feet (0.88 m).
    pub height_m: f32,
    /// Tilt about the camera's +X axis; positive looks up. 0 in the paper.
    pub pitch_rad: f32,
}

impl CameraSpec {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            hfov_deg: 70.0,
            height_m: 0.88,
            pitch_rad: 0.0,
        }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_hfov(self.width, self.height, self.hfov_deg)
    }

    /// The camera pose of an agent standing at `state`.
    pub fn pose_of(&self, state: &AgentState) -> CameraPose {
        CameraPose {
            position: state.position + Vec3::Y * self.height_m,
            rotation: Quat::from_rotation_y(state.yaw_rad) * Quat::from_rotation_x(self.pitch_rad),
        }
    }
}

/// Pinhole intrinsics in pixels. Pixel (i, j) covers [i, i+1) x [j, j+1); its centre is (i+0.5, j+0.5).
/// A camera-frame point (x, y, z) with depth d = -z projects to u = cx + fx x/d, v = cy - fy y/d.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels; the principal point at the image centre.
    pub fn from_hfov(width: usize, height: usize, hfov_deg: f32) -> Self {
        let fx = 0.5 * width as f32 / (0.5 * hfov_deg.to_radians()).tan();
        Self {
            fx,
            fy: fx,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        }
    }

    /// Camera-frame direction through pixel coordinates (u, v) with unit depth (z = -1).
    pub fn ray(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, -(v - self.cy) / self.fy, -1.0)
    }
}

/// Where the camera is: the optical centre in world metres and the world-from-camera rotation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraPose {
    pub position: Vec3,
    pub rotation: Quat,
}

impl CameraPose {
    /// Rotation taking world vectors into the camera frame.
    pub fn camera_from_world(&self) -> Mat3 {
        Mat3::from_quat(self.rotation.inverse())
    }
}
