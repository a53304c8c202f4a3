//! The occupancy grid of one episode, in the start frame (x right, z back, metres; the frame of
//! [`Pose2`]): every depth pixel is lifted to a 3-D point through the camera's pinhole model and
//! the agent's pose, and a point at a height the agent's body would hit marks its cell as an
//! obstacle. Around each obstacle the cells an agent's centre cannot or should not take get a
//! cost, so that a path on the grid keeps the body clear of what was seen.
//!
//! Unknown cells are free (an optimistic map: the planner tries the straight way first and
//! learns of a wall when it sees it). Obstacles are never erased: with a clean depth camera and
//! a known pose nothing seen is wrong; for noisy depth `min_frames` asks for the same cell in
//! several frames.

use crate::se2::{Motion, Pose2};
use glam::{Quat, Vec3};
use serde::{Deserialize, Serialize};
use sim::render::CameraSpec;

/// How the grid is built.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapParams {
    /// Cell side, metres.
    pub cell_m: f32,
    /// How far the grid reaches beyond the start and the goal, metres.
    pub margin_m: f32,
    /// Points from this height above the agent's feet count as obstacles: the body's clearance
    /// (`sim::collision::AgentBody`, 0.1 m: lower things are stepped over).
    pub min_height_m: f32,
    /// ... up to this height: the body's 0.88 m and a little more.
    pub max_height_m: f32,
    /// Depth readings farther than this are not mapped (a wall 5 m away is seen again later,
    /// and nearer, where a depth camera's noise is smaller).
    pub max_range_m: f32,
    /// A cell centre this close to an obstacle cell's centre costs `hard_cost` per metre more:
    /// the body (radius 0.18 m) would touch it. Not forbidden, so that an agent that is already
    /// there, or a goal there, still has a way out.
    pub hard_m: f32,
    pub hard_cost: f32,
    /// From `hard_m` out to `soft_m` the extra cost falls linearly from `soft_cost` to 0: paths
    /// keep off walls where there is room.
    pub soft_m: f32,
    pub soft_cost: f32,
    /// Frames in which a cell must be seen occupied before it is an obstacle.
    pub min_frames: u16,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            cell_m: 0.1,
            margin_m: 8.0,
            min_height_m: 0.1,
            max_height_m: 0.95,
            max_range_m: 5.0,
            hard_m: 0.15,
            hard_cost: 10.0,
            soft_m: 0.35,
            soft_cost: 1.0,
            min_frames: 1,
        }
    }
}

/// One episode's grid.
pub struct OccupancyMap {
    params: MapParams,
    /// Start-frame (x, z) of cell (0, 0)'s lower corner.
    origin: (f32, f32),
    nx: usize,
    nz: usize,
    /// Frames in which an obstacle point fell in the cell.
    hits: Vec<u16>,
    /// The last frame that counted for the cell (a frame counts once).
    last_frame: Vec<u32>,
    frame: u32,
    /// Extra cost per metre of entering the cell; infinite on an obstacle.
    extra: Vec<f32>,
    /// The cells around an obstacle and the extra cost each gets: (di, dj, cost).
    stencil: Vec<(i32, i32, f32)>,
}

impl OccupancyMap {
    /// An empty grid over the start (the origin) and `goal` (start frame), `margin_m` beyond both.
    pub fn new(params: MapParams, goal: (f32, f32)) -> Self {
        let c = params.cell_m;
        let (x0, x1) = (
            goal.0.min(0.0) - params.margin_m,
            goal.0.max(0.0) + params.margin_m,
        );
        let (z0, z1) = (
            goal.1.min(0.0) - params.margin_m,
            goal.1.max(0.0) + params.margin_m,
        );
        let nx = ((x1 - x0) / c).ceil() as usize;
        let nz = ((z1 - z0) / c).ceil() as usize;
        let r = (params.soft_m / c).ceil() as i32;
        let mut stencil = vec![];
        for dj in -r..=r {
            for di in -r..=r {
                let d = ((di * di + dj * dj) as f32).sqrt() * c;
                let cost = if d <= params.hard_m {
                    params.hard_cost
                } else if d < params.soft_m {
                    params.soft_cost * (params.soft_m - d) / (params.soft_m - params.hard_m)
                } else {
                    continue;
                };
                stencil.push((di, dj, cost));
            }
        }
        Self {
            params,
            origin: (x0, z0),
            nx,
            nz,
            hits: vec![0; nx * nz],
            last_frame: vec![u32::MAX; nx * nz],
            frame: 0,
            extra: vec![0.0; nx * nz],
            stencil,
        }
    }

    pub fn params(&self) -> &MapParams {
        &self.params
    }

    /// Cells along x and along z.
    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.nz)
    }

    pub fn index(&self, (i, j): (usize, usize)) -> usize {
        j * self.nx + i
    }

    /// The cell holding start-frame point (x, z), if the grid covers it.
    pub fn cell_of(&self, (x, z): (f32, f32)) -> Option<(usize, usize)> {
        let i = ((x - self.origin.0) / self.params.cell_m).floor();
        let j = ((z - self.origin.1) / self.params.cell_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.nz)
            .then_some((i as usize, j as usize))
    }

    /// A cell's centre in the start frame.
    pub fn center(&self, (i, j): (usize, usize)) -> (f32, f32) {
        let c = self.params.cell_m;
        (
            self.origin.0 + (i as f32 + 0.5) * c,
            self.origin.1 + (j as f32 + 0.5) * c,
        )
    }

    /// Extra cost per metre of entering cell `k` (by [`index`](Self::index)); infinite on an
    /// obstacle.
    pub fn extra(&self, k: usize) -> f32 {
        self.extra[k]
    }

    pub fn is_obstacle(&self, k: usize) -> bool {
        self.extra[k].is_infinite()
    }

    /// Adds one depth frame (z-depth in metres, row-major, 0 = no reading) taken by `cam` with
    /// the agent at `pose` (start frame).
    pub fn integrate(&mut self, pose: Pose2, cam: &CameraSpec, depth_m: &[f32]) {
        assert_eq!(depth_m.len(), cam.width * cam.height, "depth frame size");
        self.frame = self.frame.wrapping_add(1);
        let intr = cam.intrinsics();
        let tilt = Quat::from_rotation_x(cam.pitch_rad);
        let p = &self.params;
        let (lo, hi, range) = (p.min_height_m, p.max_height_m, p.max_range_m);
        for v in 0..cam.height {
            for u in 0..cam.width {
                let d = depth_m[v * cam.width + u];
                if !(d > 0.0 && d <= range) {
                    continue;
                }
                let r = intr.ray(u as f32 + 0.5, v as f32 + 0.5) * d;
                let q = tilt * Vec3::new(r.x, r.y, r.z);
                let h = cam.height_m + q.y;
                if h < lo || h > hi {
                    continue;
                }
                let w = pose.compose(Motion {
                    dx: q.x,
                    dz: q.z,
                    dyaw: 0.0,
                });
                if let Some(cell) = self.cell_of((w.x, w.z)) {
                    self.hit(cell);
                }
            }
        }
    }

    /// One frame's obstacle evidence in `cell`.
    fn hit(&mut self, cell: (usize, usize)) {
        let k = self.index(cell);
        if self.last_frame[k] == self.frame {
            return;
        }
        self.last_frame[k] = self.frame;
        self.hits[k] = self.hits[k].saturating_add(1);
        if self.hits[k] == self.params.min_frames.max(1) {
            self.mark_obstacle(cell);
        }
    }

    /// Makes `cell` an obstacle and raises the cost around it.
    pub fn mark_obstacle(&mut self, (i, j): (usize, usize)) {
        for &(di, dj, cost) in &self.stencil {
            let (a, b) = (i as i32 + di, j as i32 + dj);
            if a < 0 || b < 0 || a as usize >= self.nx || b as usize >= self.nz {
                continue;
            }
            let k = b as usize * self.nx + a as usize;
            self.extra[k] = self.extra[k].max(cost);
        }
        let k = self.index((i, j));
        self.extra[k] = f32::INFINITY;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wall_two_metres_ahead_is_mapped_two_metres_ahead_in_the_start_frame() {
        // A flat wall 2.05 m in front of the camera (mid-cell): every pixel reads z-depth 2.05.
        let cam = CameraSpec::new(32, 18);
        let depth = vec![2.05; 32 * 18];
        let mut map = OccupancyMap::new(MapParams::default(), (0.0, -5.0));
        // The agent stands at the start, turned 90 degrees left: it faces -X.
        map.integrate(
            Pose2::new(0.0, 0.0, std::f32::consts::FRAC_PI_2),
            &cam,
            &depth,
        );
        let (nx, nz) = map.dims();
        let mut obstacles = vec![];
        for j in 0..nz {
            for i in 0..nx {
                if map.is_obstacle(map.index((i, j))) {
                    obstacles.push(map.center((i, j)));
                }
            }
        }
        assert!(!obstacles.is_empty());
        for (x, z) in &obstacles {
            assert!((x + 2.05).abs() < 1e-3, "the wall is at x = -2.05: {x}");
            // 70 degrees of field of view: the wall spans z in +-2 tan 35 = +-1.4.
            assert!(z.abs() < 1.5, "{z}");
        }
        // Only the rows between 0.1 m and 0.95 m above the feet are mapped: the floor and the
        // ceiling are not obstacles, and a wall ahead is one cell thick.
        let at = |x: f32, z: f32| map.index(map.cell_of((x, z)).unwrap());
        assert!(map.is_obstacle(at(-2.05, 0.05)));
        assert!(!map.is_obstacle(at(-1.95, 0.05)));
        let hard = map.params().hard_cost;
        assert_eq!(map.extra(at(-1.95, 0.05)), hard, "within the body's reach");
        assert_eq!(map.extra(at(-1.0, 0.0)), 0.0, "far from the wall");
    }

    #[test]
    fn holes_and_far_readings_are_not_mapped_and_noisy_cells_wait_for_more_frames() {
        let cam = CameraSpec::new(16, 9);
        let mut depth = vec![0.0; 16 * 9];
        depth[5 * 16 + 8] = 1.0; // one reading, just below the optical centre
        depth[5 * 16 + 9] = 7.0; // beyond the 5 m range
        let params = MapParams {
            min_frames: 2,
            ..MapParams::default()
        };
        let mut map = OccupancyMap::new(params, (0.0, -3.0));
        map.integrate(Pose2::default(), &cam, &depth);
        let count = |m: &OccupancyMap| {
            (0..m.dims().0 * m.dims().1)
                .filter(|&k| m.is_obstacle(k))
                .count()
        };
        assert_eq!(count(&map), 0, "one frame is not enough");
        map.integrate(Pose2::default(), &cam, &depth);
        assert_eq!(count(&map), 1);
        let k = map.index(map.cell_of((0.05, -1.0)).unwrap());
        assert!(map.is_obstacle(k), "1 m ahead of the start");
    }
}
