//! The lazy Theta* sweep that fills a geodesic field: Dijkstra over cells whose inherited vertex
//! is checked for sight once, when the cell settles, with convex obstacle corners as extra vertices.

use super::{GeodesicField, GOAL, NONE};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Heap key: non-negative f32 bits order like the floats, so (distance, cell) packs into one u64.
fn key(d: f32, cell: usize) -> Reverse<u64> {
    Reverse(((d.to_bits() as u64) << 32) | cell as u64)
}

impl GeodesicField {
    /// Free 8-neighbours of cell `c` (and how many); diagonal steps need both side cells free.
    fn neighbours(&self, c: usize) -> ([usize; 8], usize) {
        let (i, j) = ((c % self.mask.nx) as i64, (c / self.mask.nx) as i64);
        const STEPS: [(i64, i64); 8] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
        ];
        let m = &self.mask;
        let mut out = [0; 8];
        let mut k = 0;
        for (di, dj) in STEPS {
            if m.free(i + di, j + dj)
                && (di == 0 || dj == 0 || (m.free(i + di, j) && m.free(i, j + dj)))
            {
                out[k] = self.cell_index(i + di, j + dj);
                k += 1;
            }
        }
        (out, k)
    }

    /// Lazy Theta*: a cell is offered its neighbour's vertex without a sight check; the check runs
    /// once when the cell is settled, and on failure the cell falls back to the best vertex around
    /// it that it does see (settled neighbours, their vertices, nearby obstacle corners).
    pub(super) fn propagate(&mut self, start: usize) {
        let n = self.height.len();
        let mut settled = vec![false; n];
        let mut heap = BinaryHeap::new();
        let source = self.vertex_pos(GOAL);
        self.dist_m[start] = source.distance(self.cell_pos(start)) * self.cell_m;
        self.parent[start] = GOAL;
        heap.push(key(self.dist_m[start], start));
        while let Some(Reverse(k)) = heap.pop() {
            let u = (k & 0xffff_ffff) as usize;
            let popped = f32::from_bits((k >> 32) as u32);
            if settled[u] || popped > self.dist_m[u] {
                continue;
            }
            let pu = self.cell_pos(u);
            if !self
                .mask
                .line_of_sight(self.vertex_pos(self.parent[u]), pu, true)
            {
                self.repair(u, &settled);
                if self.parent[u] == NONE {
                    continue;
                }
                if self.dist_m[u] > popped * (1.0 + 1e-6) {
                    // Its true value is larger: settle it in its proper turn.
                    heap.push(key(self.dist_m[u], u));
                    continue;
                }
            }
            settled[u] = true;
            let v = self.parent[u];
            let (vp, vd) = (self.vertex_pos(v), self.vertex_dist(v));
            let (ws, nw) = self.neighbours(u);
            for &w in &ws[..nw] {
                if settled[w] {
                    continue;
                }
                let cand = vd + vp.distance(self.cell_pos(w)) * self.cell_m;
                if cand < self.dist_m[w] {
                    self.dist_m[w] = cand;
                    self.parent[w] = v;
                    heap.push(key(cand, w));
                }
            }
        }
    }

    /// Gives cell `u` the best vertex in its sight among: its settled neighbours, their vertices,
    /// and the convex obstacle corners of the 3 x 3 cells around it.
    fn repair(&mut self, u: usize, settled: &[bool]) {
        let pu = self.cell_pos(u);
        let failed = self.parent[u];
        let (mut best_d, mut best_v) = (f32::INFINITY, NONE);
        let mut tried = [failed; 8];
        let mut ntried = 0;
        let (ws, nw) = self.neighbours(u);
        for &w in ws[..nw].iter().filter(|&&w| settled[w]) {
            let direct = self.dist_m[w] + self.cell_pos(w).distance(pu) * self.cell_m;
            if direct < best_d {
                (best_d, best_v) = (direct, w as u32);
            }
            let v = self.parent[w];
            if tried[..ntried].contains(&v) || v == failed {
                continue;
            }
            tried[ntried] = v;
            ntried += 1;
            let via = self.vertex_dist(v) + self.vertex_pos(v).distance(pu) * self.cell_m;
            if via < best_d && self.mask.line_of_sight(self.vertex_pos(v), pu, true) {
                (best_d, best_v) = (via, v);
            }
        }
        let (i, j) = (pu.x as i64, pu.y as i64);
        for cj in j - 2..=j + 1 {
            for ci in i - 2..=i + 1 {
                let Some(k) = self.settle_corner(ci, cj, settled) else {
                    continue;
                };
                let kp = self.vertex_pos(k);
                let via = self.dist_m[k as usize] + kp.distance(pu) * self.cell_m;
                if via < best_d && self.mask.line_of_sight(kp, pu, true) {
                    (best_d, best_v) = (via, k);
                }
            }
        }
        self.dist_m[u] = best_d;
        self.parent[u] = best_v;
    }

    /// The vertex id of the corner at (ci + 0.5, cj + 0.5), with its distance filled in, when it
    /// is a convex obstacle corner (exactly one of its four cells blocked: taut strings bend only
    /// there, and no path can squeeze through it) and a settled cell beside it reaches the goal.
    fn settle_corner(&mut self, ci: i64, cj: i64, settled: &[bool]) -> Option<u32> {
        if ci < 0 || cj < 0 || ci >= self.mask.nx as i64 || cj >= self.mask.nz as i64 {
            return None;
        }
        let k = self.height.len() + self.cell_index(ci, cj);
        if self.dist_m[k].is_finite() {
            return Some(k as u32);
        }
        let cells = [(ci, cj), (ci + 1, cj), (ci, cj + 1), (ci + 1, cj + 1)];
        if cells.iter().filter(|c| !self.mask.free(c.0, c.1)).count() != 1 {
            return None;
        }
        let kp = self.cell_pos(k - self.height.len()) + 0.5;
        let (mut best_d, mut best_v) = (f32::INFINITY, NONE);
        for (x, z) in cells {
            if !self.mask.free(x, z) || !settled[self.cell_index(x, z)] {
                continue;
            }
            let c = self.cell_index(x, z);
            let direct = self.dist_m[c] + self.cell_pos(c).distance(kp) * self.cell_m;
            if direct < best_d {
                (best_d, best_v) = (direct, c as u32);
            }
            let v = self.parent[c];
            let via = self.vertex_dist(v) + self.vertex_pos(v).distance(kp) * self.cell_m;
            if via < best_d && self.mask.line_of_sight(self.vertex_pos(v), kp, true) {
                (best_d, best_v) = (via, v);
            }
        }
        if best_v == NONE {
            return None;
        }
        self.dist_m[k] = best_d;
        self.parent[k] = best_v;
        Some(k as u32)
    }
}
