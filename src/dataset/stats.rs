//! Motion statistics of a VO dataset (the paper's Fig. 2): per action, the true relative motion
//! between consecutive frames in the camera frame of the earlier one, against CP-Net's bin ranges.
//! It reads the true poses, so it is an analysis report: no training code calls it.

use super::format::{read_frame_table, read_poses, FrameInfo, PoseRecord};
use super::generate::read_manifest;
use anyhow::Result;
use sim::agent::{wrap_angle, Action, AgentState};
use std::path::Path;

/// Relative motion of one step in the camera frame at its start (habitat: x right, z back).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepMotion {
    pub action: Action,
    pub x_m: f32,
    pub z_m: f32,
    pub yaw_rad: f32,
}

/// Motion of the step from `a` to `b` expressed in `a`'s frame.
pub fn relative_motion(a: &PoseRecord, b: &PoseRecord) -> (f32, f32, f32) {
    let sa = AgentState::new(glam::Vec3::from_array(a.position), a.yaw_rad);
    let d = glam::Vec3::from_array(b.position) - sa.position;
    (
        d.dot(sa.right()),
        -d.dot(sa.forward()),
        wrap_angle(b.yaw_rad - a.yaw_rad),
    )
}

/// Every step of a frame table with its poses.
pub fn step_motions(frames: &[FrameInfo], poses: &[PoseRecord]) -> Vec<StepMotion> {
    (1..frames.len())
        .filter(|&i| frames[i].index > 0 && frames[i].trajectory == frames[i - 1].trajectory)
        .filter_map(|i| {
            let action = Action::from_id(frames[i].action)?;
            let (x_m, z_m, yaw_rad) = relative_motion(&poses[i - 1], &poses[i]);
            Some(StepMotion {
                action,
                x_m,
                z_m,
                yaw_rad,
            })
        })
        .collect()
}

/// All step motions of a finished dataset folder.
pub fn dataset_motions(dir: &Path) -> Result<Vec<StepMotion>> {
    let (m, paths) = read_manifest(dir)?;
    let mut out = Vec::new();
    for (c, path) in m.chunks.iter().zip(paths) {
        let (_, frames) = read_frame_table(&path)?;
        let poses = read_poses(&dir.join(&c.poses_file), frames.len())?;
        out.extend(step_motions(&frames, &poses));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_forward_step_is_minus_z_and_a_left_turn_is_positive_yaw() {
        let a = PoseRecord {
            position: [1.0, 0.0, 2.0],
            yaw_rad: 0.5,
        };
        let s = AgentState::new(glam::Vec3::from_array(a.position), a.yaw_rad);
        let p = s.position + s.forward() * 0.25 + s.right() * 0.02;
        let b = PoseRecord {
            position: p.to_array(),
            yaw_rad: 0.5 + 0.17,
        };
        let (x, z, yaw) = relative_motion(&a, &b);
        assert!(
            (x - 0.02).abs() < 1e-5 && (z + 0.25).abs() < 1e-5 && (yaw - 0.17).abs() < 1e-5,
            "{x} {z} {yaw}"
        );
    }
}
