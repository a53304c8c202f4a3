//! A* on an [`OccupancyMap`], 8-connected: a move costs its length times one plus the extra cost
//! of the cell it enters (infinite on obstacles; the goal cell is always enterable, so that a goal
//! seen beside a wall stays reachable). The heuristic is the octile distance, a lower bound of
//! every path's cost, so the path found is a cheapest one.

use super::occupancy::OccupancyMap;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Scratch space reused across plans on grids of one size (no allocation per step).
#[derive(Default)]
pub struct Planner {
    g: Vec<f32>,
    parent: Vec<u32>,
    stamp: Vec<u32>,
    closed: Vec<u32>,
    generation: u32,
    heap: BinaryHeap<Reverse<(u32, u32)>>,
}

const NEIGHBOURS: [(i32, i32, f32); 8] = [
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, std::f32::consts::SQRT_2),
    (1, -1, std::f32::consts::SQRT_2),
    (-1, 1, std::f32::consts::SQRT_2),
    (-1, -1, std::f32::consts::SQRT_2),
];

impl Planner {
    /// The cells of a cheapest path from `start` to `goal` (both included), or None when every
    /// way is closed by obstacles.
    pub fn plan(
        &mut self,
        map: &OccupancyMap,
        start: (usize, usize),
        goal: (usize, usize),
    ) -> Option<Vec<(usize, usize)>> {
        let (nx, nz) = map.dims();
        let n = nx * nz;
        if self.g.len() != n {
            self.g = vec![0.0; n];
            self.parent = vec![0; n];
            self.stamp = vec![0; n];
            self.closed = vec![0; n];
            self.generation = 0;
        }
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.stamp.fill(0);
            self.closed.fill(0);
            self.generation = 1;
        }
        let gen = self.generation;
        let cell_m = map.params().cell_m;
        let octile = |(i, j): (usize, usize)| {
            let dx = (i as f32 - goal.0 as f32).abs();
            let dz = (j as f32 - goal.1 as f32).abs();
            (dx.max(dz) + (std::f32::consts::SQRT_2 - 1.0) * dx.min(dz)) * cell_m
        };
        let (s, t) = (map.index(start), map.index(goal));
        self.heap.clear();
        self.g[s] = 0.0;
        self.parent[s] = s as u32;
        self.stamp[s] = gen;
        // Non-negative f32s order as their bit patterns.
        self.heap.push(Reverse((octile(start).to_bits(), s as u32)));
        while let Some(Reverse((_, k))) = self.heap.pop() {
            let k = k as usize;
            if self.closed[k] == gen {
                continue;
            }
            self.closed[k] = gen;
            if k == t {
                let mut path = vec![goal];
                let mut c = k;
                while c != s {
                    c = self.parent[c] as usize;
                    path.push((c % nx, c / nx));
                }
                path.reverse();
                return Some(path);
            }
            let (i, j) = ((k % nx) as i32, (k / nx) as i32);
            for &(di, dj, len) in &NEIGHBOURS {
                let (a, b) = (i + di, j + dj);
                if a < 0 || b < 0 || a as usize >= nx || b as usize >= nz {
                    continue;
                }
                let m = b as usize * nx + a as usize;
                let extra = if m == t { 0.0 } else { map.extra(m) };
                if extra.is_infinite() || self.closed[m] == gen {
                    continue;
                }
                let g = self.g[k] + len * cell_m * (1.0 + extra);
                if self.stamp[m] != gen || g < self.g[m] {
                    self.stamp[m] = gen;
                    self.g[m] = g;
                    self.parent[m] = k as u32;
                    let f = g + octile((a as usize, b as usize));
                    self.heap.push(Reverse((f.to_bits(), m as u32)));
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::occupancy::MapParams;

    fn length(map: &OccupancyMap, path: &[(usize, usize)]) -> f32 {
        path.windows(2)
            .map(|w| {
                let (a, b) = (map.center(w[0]), map.center(w[1]));
                (a.0 - b.0).hypot(a.1 - b.1)
            })
            .sum()
    }

    #[test]
    fn the_path_goes_straight_on_an_empty_map_and_round_a_wall_through_its_gap() {
        let params = MapParams {
            margin_m: 2.0,
            soft_m: 0.21,
            ..MapParams::default()
        };
        let mut map = OccupancyMap::new(params, (0.0, -4.0));
        let mut planner = Planner::default();
        let start = map.cell_of((0.05, 0.05)).unwrap();
        let goal = map.cell_of((0.05, -3.95)).unwrap();
        let straight = planner.plan(&map, start, goal).unwrap();
        assert!((length(&map, &straight) - 4.0).abs() < 1e-3);
        // A wall across z = -2 from x = -2 to 1.5 (the grid spans x in [-2, 2]): the only gap is
        // at x in [1.5, 2], so the path bends right to it.
        let wall_z = map.cell_of((0.05, -1.95)).unwrap().1;
        for i in 0..map.dims().0 {
            if map.center((i, wall_z)).0 < 1.5 {
                map.mark_obstacle((i, wall_z));
            }
        }
        let round = planner.plan(&map, start, goal).unwrap();
        let through = round.iter().find(|c| c.1 == wall_z).unwrap();
        assert!(map.center(*through).0 > 1.5);
        let cost_free = |p: &[(usize, usize)]| p.iter().all(|&c| !map.is_obstacle(map.index(c)));
        assert!(cost_free(&round));
        // Shortest: down the diagonal to the gap and back: 2 * hypot(1.5 + 0.2, 2) or so, and
        // no longer than an 8-connected grid makes it.
        let len = length(&map, &round);
        assert!(len > 2.0 * (1.65f32).hypot(2.0) - 0.2 && len < 6.0, "{len}");
        // Closing the gap leaves no way.
        for i in 0..map.dims().0 {
            map.mark_obstacle((i, wall_z));
        }
        assert!(planner.plan(&map, start, goal).is_none());
    }
}
