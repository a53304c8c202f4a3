//! Geodesic distance fields over the navigation grid: any-angle Dijkstra (lazy Theta*) over cell
//! centres and obstacle corners, exact in open space and taut around corners; shortest paths.

mod propagate;

use super::sight::CellMask;
use super::NavGrid;
use glam::{Vec2, Vec3};

/// Parent of an unreached cell.
const NONE: u32 = u32::MAX;
/// Parent of a cell that sees the goal point itself.
const GOAL: u32 = u32::MAX - 1;
/// A goal off the navigable cells snaps to the nearest one within this distance.
const GOAL_SNAP_M: f32 = 0.5;
/// A query point with no reached cell around it looks this many cells further out.
const QUERY_SNAP_CELLS: f32 = 2.0;
/// How far (cells) a query point on a blocked cell may look for free cells towards a vertex.
const BAND_ESCAPE_CELLS: f32 = 2.0;

/// Geodesic distance in metres from every navigable cell to one goal.
///
/// Vertex ids: `0..n` are cell centres, `n..2n` the corner at (+0.5, +0.5) cells from cell
/// `id - n` (used only at convex obstacle corners), plus GOAL and NONE.
#[derive(Clone)]
pub struct GeodesicField {
    pub goal: Vec3,
    origin: Vec2,
    cell_m: f32,
    floor_y: f32,
    mask: CellMask,
    height: Vec<f32>,
    /// Per vertex id: distance to the goal in metres (infinite where unreached).
    dist_m: Vec<f32>,
    /// Per vertex id: the next vertex towards the goal (in sight of it).
    parent: Vec<u32>,
    /// The goal (snapped onto a navigable cell when needed) in grid coordinates and its floor.
    source: Option<(Vec2, f32)>,
}

impl std::fmt::Debug for GeodesicField {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let reached = self
            .cell_distances_m()
            .iter()
            .filter(|d| d.is_finite())
            .count();
        f.debug_struct("GeodesicField")
            .field("goal", &self.goal)
            .field("cells", &(self.mask.nx, self.mask.nz))
            .field("reached", &reached)
            .finish()
    }
}

impl GeodesicField {
    pub fn compute(grid: &NavGrid, goal: Vec3) -> GeodesicField {
        let n = grid.nx * grid.nz;
        let mut f = GeodesicField {
            goal,
            origin: Vec2::new(grid.origin_x, grid.origin_z),
            cell_m: grid.cell_m,
            floor_y: grid.floor_y,
            mask: CellMask::from_heights(grid.nx, grid.nz, &grid.height),
            height: grid.height.clone(),
            dist_m: vec![f32::INFINITY; 2 * n],
            parent: vec![NONE; 2 * n],
            source: None,
        };
        let q = f.to_grid(goal);
        let own = (q.x.round() as i64, q.y.round() as i64);
        let start = if q.is_finite() && f.mask.free(own.0, own.1) {
            Some((f.cell_index(own.0, own.1), q))
        } else {
            f.nearest_free(q, GOAL_SNAP_M / f.cell_m, |_| true)
                .map(|c| (c, f.cell_pos(c)))
        };
        if let Some((cell, at)) = start {
            f.source = Some((at, f.height[cell]));
            f.propagate(cell);
        }
        f
    }

    /// Geodesic distance from `p` to the goal in metres; `f32::INFINITY` if unreachable.
    pub fn distance(&self, p: Vec3) -> f32 {
        self.best_vertex(self.to_grid(p))
            .map_or(f32::INFINITY, |b| b.0)
    }

    /// Distance to the goal and the unit x/z direction (`Vec2(x, z)`) in which it falls fastest:
    /// towards the next vertex of the shortest path. None when unreachable; no direction at the goal.
    pub fn descent(&self, p: Vec3) -> Option<(f32, Option<Vec2>)> {
        let q = self.to_grid(p);
        let (d, mut v) = self.best_vertex(q)?;
        while v != GOAL && self.vertex_pos(v).distance(q) < 1e-3 {
            v = self.parent[v as usize];
        }
        let dir = (self.vertex_pos(v) - q).normalize_or_zero();
        Some((d, (dir != Vec2::ZERO).then_some(dir)))
    }

    /// Unit x/z direction (`Vec2(x, z)`) that reduces the distance to the goal fastest.
    pub fn descent_direction(&self, p: Vec3) -> Option<Vec2> {
        self.descent(p).and_then(|(_, dir)| dir)
    }

    /// The shortest path from `start` to the goal as world points (feet height), for maps and tests.
    /// Starts with `start` and ends at the (snapped) goal; empty when the goal is unreachable.
    pub fn path(&self, start: Vec3) -> Vec<Vec3> {
        let q = self.to_grid(start);
        let Some((_, mut v)) = self.best_vertex(q) else {
            return Vec::new();
        };
        let n = self.height.len();
        let mut points = vec![start];
        for _ in 0..=self.parent.len() {
            let p = self.vertex_pos(v);
            if p.distance(q) >= 1e-3 || v == GOAL {
                let y = match v {
                    GOAL => self.source.map_or(start.y, |s| s.1),
                    v if (v as usize) < n => self.height[v as usize],
                    _ => self.floor_y,
                };
                points.push(Vec3::new(
                    self.origin.x + p.x * self.cell_m,
                    y,
                    self.origin.y + p.y * self.cell_m,
                ));
            }
            if v == GOAL {
                break;
            }
            v = self.parent[v as usize];
        }
        points
    }

    /// True when some cell reaches the goal.
    pub fn is_reachable(&self) -> bool {
        self.source.is_some()
    }

    /// Row-major (`nz * nx`, as the grid) distance of each cell centre in metres; infinite if unreached.
    pub fn cell_distances_m(&self) -> &[f32] {
        &self.dist_m[..self.height.len()]
    }

    fn to_grid(&self, p: Vec3) -> Vec2 {
        (Vec2::new(p.x, p.z) - self.origin) / self.cell_m
    }

    fn cell_index(&self, i: i64, j: i64) -> usize {
        j as usize * self.mask.nx + i as usize
    }

    fn cell_pos(&self, c: usize) -> Vec2 {
        Vec2::new((c % self.mask.nx) as f32, (c / self.mask.nx) as f32)
    }

    fn vertex_pos(&self, v: u32) -> Vec2 {
        let n = self.height.len();
        match v {
            GOAL | NONE => self.source.map_or(Vec2::ZERO, |s| s.0),
            v if (v as usize) < n => self.cell_pos(v as usize),
            v => self.cell_pos(v as usize - n) + 0.5,
        }
    }

    fn vertex_dist(&self, v: u32) -> f32 {
        match v {
            GOAL => 0.0,
            NONE => f32::INFINITY,
            v => self.dist_m[v as usize],
        }
    }

    /// The free cell nearest to `q` within `radius` cells that passes `ok`.
    fn nearest_free(&self, q: Vec2, radius: f32, ok: impl Fn(usize) -> bool) -> Option<usize> {
        if !q.is_finite() {
            return None;
        }
        let (nx, nz) = (self.mask.nx as i64, self.mask.nz as i64);
        let lo = |v: f32| ((v - radius).floor() as i64).max(0);
        let (i1, j1) = (
            ((q.x + radius).ceil() as i64).min(nx - 1),
            ((q.y + radius).ceil() as i64).min(nz - 1),
        );
        let mut best = None;
        let mut best_d = radius;
        for j in lo(q.y)..=j1 {
            for i in lo(q.x)..=i1 {
                let d = Vec2::new(i as f32, j as f32).distance(q);
                if d <= best_d && self.mask.free(i, j) && ok(self.cell_index(i, j)) {
                    best_d = d;
                    best = Some(self.cell_index(i, j));
                }
            }
        }
        best
    }

    /// Sight from a query point to a vertex. A point on a blocked cell (an agent pressed against an
    /// obstacle stands a little inside the grid's inflated band) sees from where the segment first
    /// reaches a free cell, within `BAND_ESCAPE_CELLS`; otherwise it would only see its neighbours.
    fn sees_from(&self, q: Vec2, v: Vec2) -> bool {
        if self.mask.free(q.x.round() as i64, q.y.round() as i64) {
            return self.mask.line_of_sight(q, v, false);
        }
        let len = q.distance(v);
        let dir = (v - q) / len.max(1e-6);
        let mut t = 0.0;
        while t < len.min(BAND_ESCAPE_CELLS) {
            t += 0.25;
            let p = q + dir * t.min(len);
            if self.mask.free(p.x.round() as i64, p.y.round() as i64) {
                return self.mask.line_of_sight(p, v, true);
            }
        }
        false
    }

    /// Distance at grid point `q` and the vertex it goes through: the best, over the reached cells
    /// around `q`, of that cell's vertex (when in sight of `q`) or the cell centre itself.
    fn best_vertex(&self, q: Vec2) -> Option<(f32, u32)> {
        self.source?;
        // Outside the grid (with a cell of margin) nothing is reachable; this also keeps the cell
        // arithmetic below far from integer overflow for absurd inputs.
        let (nx, nz) = (self.mask.nx as f32, self.mask.nz as f32);
        if !q.is_finite() || q.x < -1.0 || q.y < -1.0 || q.x > nx + 1.0 || q.y > nz + 1.0 {
            return None;
        }
        let (i0, j0) = (q.x.floor() as i64, q.y.floor() as i64);
        let mut best: Option<(f32, u32)> = None;
        let better = |best: &Option<(f32, u32)>, d: f32| best.is_none_or(|b| d < b.0);
        for (i, j) in [(i0, j0), (i0 + 1, j0), (i0, j0 + 1), (i0 + 1, j0 + 1)] {
            if !self.mask.free(i, j) {
                continue;
            }
            let c = self.cell_index(i, j);
            if !self.dist_m[c].is_finite() {
                continue;
            }
            let v = self.parent[c];
            let vp = self.vertex_pos(v);
            let via = self.vertex_dist(v) + vp.distance(q) * self.cell_m;
            if better(&best, via) && self.sees_from(q, vp) {
                best = Some((via, v));
            }
            let direct = self.dist_m[c] + self.cell_pos(c).distance(q) * self.cell_m;
            if better(&best, direct) {
                best = Some((direct, c as u32));
            }
        }
        if best.is_none() {
            let c = self.nearest_free(q, QUERY_SNAP_CELLS + 1.5, |c| self.dist_m[c].is_finite())?;
            best = Some((
                self.dist_m[c] + self.cell_pos(c).distance(q) * self.cell_m,
                c as u32,
            ));
        }
        best
    }
}

#[cfg(test)]
mod tests;
