//! The 2-D navigation grid: cells where the agent's cylinder is free and stands on floor.
//! Built once per scene at its main floor level; islands are 4-connected components of cells.

use crate::collision::CollisionWorld;
use crate::rng::Rng;
use crate::scene::Aabb;
use glam::Vec3;
use rayon::prelude::*;

/// How the grid is built.
#[derive(Clone, Debug, PartialEq)]
pub struct NavGridParams {
    /// Cell size in metres (0.05 or finer).
    pub cell_m: f32,
}

impl Default for NavGridParams {
    fn default() -> Self {
        Self { cell_m: 0.05 }
    }
}

/// Island id of a cell that is not navigable.
pub const NO_ISLAND: u32 = u32::MAX;

/// Navigable cells of one floor level, their islands (connected components) and island radii.
#[derive(Clone, Debug)]
pub struct NavGrid {
    /// World x of the centre of cell column 0.
    pub origin_x: f32,
    /// World z of the centre of cell row 0.
    pub origin_z: f32,
    pub cell_m: f32,
    /// Columns (along +x) and rows (along +z).
    pub nx: usize,
    pub nz: usize,
    /// Height of the floor of this level (world y, metres).
    pub floor_y: f32,
    /// Row-major `nz * nx`: floor height under the cell when navigable, NaN otherwise.
    pub height: Vec<f32>,
    /// Row-major `nz * nx`: island id of each navigable cell, [`NO_ISLAND`] otherwise.
    pub island: Vec<u32>,
    /// Radius in metres of each island, indexed by island id.
    pub island_radius_m: Vec<f32>,
    /// Indices of the navigable cells, for uniform sampling.
    navigable_cells: Vec<u32>,
}

/// At most this many sample columns are used to find the floor level.
const FLOOR_SAMPLE_COLUMNS: f32 = 20_000.0;
/// Histogram bin of floor heights in metres.
const FLOOR_BIN_M: f32 = 0.02;

impl NavGrid {
    /// Builds the grid of the scene's main floor level. Errors when no cell is navigable.
    pub fn build(
        world: &CollisionWorld,
        bounds: Aabb,
        params: &NavGridParams,
    ) -> Result<NavGrid, crate::SimError> {
        let invalid = |msg: String| crate::SimError::Invalid(format!("navigation grid: {msg}"));
        if bounds.is_empty() || !bounds.min.is_finite() || !bounds.max.is_finite() {
            return Err(invalid("the scene bounds are empty".into()));
        }
        if params.cell_m.is_nan() || params.cell_m <= 1e-3 {
            return Err(invalid(format!(
                "cell size {} m is too small",
                params.cell_m
            )));
        }
        let cell_m = params.cell_m;
        let body = world.body();
        let floor_y = find_floor_level(world, bounds)
            .ok_or_else(|| invalid("no floor found in the scene".into()))?;
        let size = bounds.max - bounds.min;
        let count = |extent: f32| ((extent / cell_m) - 1e-4).ceil().max(1.0) as usize;
        let (nx, nz) = (count(size.x), count(size.z));
        if nx.saturating_mul(nz) > 16_000_000 {
            return Err(invalid(format!(
                "{nx} x {nz} cells is too many; use larger cells"
            )));
        }
        let (origin_x, origin_z) = (bounds.min.x + 0.5 * cell_m, bounds.min.z + 0.5 * cell_m);
        // Cast from just above the agent's head: the first surface must be this level's floor, so
        // cells under furniture tops or a low ceiling are excluded.
        let top = floor_y + body.height_m + 0.02;
        let reach = top - floor_y + body.clearance_m;
        let mut height = vec![f32::NAN; nx * nz];
        height.par_chunks_mut(nx).enumerate().for_each(|(iz, row)| {
            let z = origin_z + iz as f32 * cell_m;
            for (ix, h) in row.iter_mut().enumerate() {
                let x = origin_x + ix as f32 * cell_m;
                // The floor must face up by its winding (as Recast's walkable test has it): a
                // floor met from inside a closed box (a wardrobe) faces down and is not standable.
                if let Some((t, n)) =
                    world.raycast_winding_normal(Vec3::new(x, top, z), -Vec3::Y, reach)
                {
                    let y = top - t;
                    if n.y > 0.9
                        && (y - floor_y).abs() <= body.clearance_m
                        && world.is_free(Vec3::new(x, y, z))
                    {
                        *h = y;
                    }
                }
            }
        });
        let mut grid = NavGrid {
            origin_x,
            origin_z,
            cell_m,
            nx,
            nz,
            floor_y,
            height,
            island: Vec::new(),
            island_radius_m: Vec::new(),
            navigable_cells: Vec::new(),
        };
        grid.navigable_cells = (0..nx * nz)
            .filter(|&i| !grid.height[i].is_nan())
            .map(|i| i as u32)
            .collect();
        if grid.navigable_cells.is_empty() {
            return Err(invalid(format!(
                "no navigable cell at the floor level y = {floor_y:.3} m"
            )));
        }
        grid.label_islands();
        Ok(grid)
    }

    /// Row-major index of cell (ix, iz).
    pub fn index(&self, ix: usize, iz: usize) -> usize {
        iz * self.nx + ix
    }

    /// The cell whose centre is nearest to `p` in x/z, if `p` lies over the grid.
    pub fn cell_of(&self, p: Vec3) -> Option<(usize, usize)> {
        let fx = ((p.x - self.origin_x) / self.cell_m).round();
        let fz = ((p.z - self.origin_z) / self.cell_m).round();
        let inside = fx >= 0.0 && fz >= 0.0 && (fx as usize) < self.nx && (fz as usize) < self.nz;
        inside.then_some((fx as usize, fz as usize))
    }

    /// World feet position of the centre of cell (ix, iz) (y = its floor, or the level's floor).
    pub fn cell_center(&self, ix: usize, iz: usize) -> Vec3 {
        let h = self.height[self.index(ix, iz)];
        let y = if h.is_nan() { self.floor_y } else { h };
        Vec3::new(
            self.origin_x + ix as f32 * self.cell_m,
            y,
            self.origin_z + iz as f32 * self.cell_m,
        )
    }

    /// True when cell (ix, iz) exists and is navigable.
    pub fn is_cell_navigable(&self, ix: usize, iz: usize) -> bool {
        ix < self.nx && iz < self.nz && !self.height[self.index(ix, iz)].is_nan()
    }

    /// Number of navigable cells.
    pub fn navigable_count(&self) -> usize {
        self.navigable_cells.len()
    }

    /// Number of islands.
    pub fn island_count(&self) -> usize {
        self.island_radius_m.len()
    }

    /// True when the agent can stand with its feet at `p` (x, z looked up; y ignored).
    pub fn is_navigable(&self, p: Vec3) -> bool {
        self.cell_of(p)
            .is_some_and(|(ix, iz)| self.is_cell_navigable(ix, iz))
    }

    /// Island (connected component) id of the cell under `p`, if navigable.
    pub fn island_of(&self, p: Vec3) -> Option<u32> {
        let (ix, iz) = self.cell_of(p)?;
        let id = self.island[self.index(ix, iz)];
        (id != NO_ISLAND).then_some(id)
    }

    /// Radius in metres of an island (habitat: the island's extent from its centre).
    pub fn island_radius(&self, island: u32) -> f32 {
        self.island_radius_m
            .get(island as usize)
            .copied()
            .unwrap_or(0.0)
    }

    /// A uniformly random navigable feet position (on the floor), or None if the grid is empty.
    /// Points are jittered inside their cell only where all 8 neighbours are navigable too, so
    /// that a jittered point never leaves the free space the grid certifies.
    pub fn sample_navigable(&self, rng: &mut Rng) -> Option<Vec3> {
        if self.navigable_cells.is_empty() {
            return None;
        }
        let i = self.navigable_cells[rng.below(self.navigable_cells.len())] as usize;
        let (jx, jz) = (rng.uniform() as f32 - 0.5, rng.uniform() as f32 - 0.5);
        let (ix, iz) = (i % self.nx, i / self.nx);
        let mut p = self.cell_center(ix, iz);
        let surrounded = (-1..=1).all(|dz: i64| {
            (-1..=1).all(|dx: i64| {
                let (x, z) = (ix as i64 + dx, iz as i64 + dz);
                x >= 0 && z >= 0 && self.is_cell_navigable(x as usize, z as usize)
            })
        });
        if surrounded {
            p.x += jx * self.cell_m;
            p.z += jz * self.cell_m;
        }
        Some(p)
    }

    /// Labels 4-connected components and measures each one's radius: the largest distance of its
    /// cell centres from their centroid (habitat's island radius).
    fn label_islands(&mut self) {
        let (nx, nz) = (self.nx, self.nz);
        let mut island = vec![NO_ISLAND; nx * nz];
        let mut radii = Vec::new();
        let mut stack = Vec::new();
        let mut members = Vec::new();
        for &start in &self.navigable_cells {
            let start = start as usize;
            if island[start] != NO_ISLAND {
                continue;
            }
            let id = radii.len() as u32;
            island[start] = id;
            stack.push(start);
            members.clear();
            while let Some(i) = stack.pop() {
                members.push(i);
                let (ix, iz) = (i % nx, i / nx);
                let mut visit = |j: usize| {
                    if island[j] == NO_ISLAND && !self.height[j].is_nan() {
                        island[j] = id;
                        stack.push(j);
                    }
                };
                if ix > 0 {
                    visit(i - 1);
                }
                if ix + 1 < nx {
                    visit(i + 1);
                }
                if iz > 0 {
                    visit(i - nx);
                }
                if iz + 1 < nz {
                    visit(i + nx);
                }
            }
            let xz = |i: usize| ((i % nx) as f64, (i / nx) as f64);
            let n = members.len() as f64;
            let (sx, sz) = members
                .iter()
                .fold((0.0, 0.0), |(a, b), &i| (a + xz(i).0, b + xz(i).1));
            let (cx, cz) = (sx / n, sz / n);
            let r2 = members
                .iter()
                .map(|&i| (xz(i).0 - cx).powi(2) + (xz(i).1 - cz).powi(2))
                .fold(0.0, f64::max);
            radii.push((r2.sqrt() * self.cell_m as f64) as f32);
        }
        self.island = island;
        self.island_radius_m = radii;
    }
}

/// Height of the level with the most floor area. Each sample column collects every horizontal
/// surface along a vertical ray that has room for the agent above it (so ceilings, the tops of
/// ceiling slabs and the undersides of furniture never count; rays report normals facing the ray,
/// so the gap test is what tells floors from ceilings). Falls back to any horizontal surface.
fn find_floor_level(world: &CollisionWorld, bounds: Aabb) -> Option<f32> {
    let body = world.body();
    let size = bounds.max - bounds.min;
    let spacing_m = (size.x * size.z / FLOOR_SAMPLE_COLUMNS).sqrt().max(0.1);
    let cols = ((size.x / spacing_m).ceil() as usize).max(1);
    let rows = ((size.z / spacing_m).ceil() as usize).max(1);
    let start_y = bounds.max.y + 0.05;
    let bottom_y = bounds.min.y - 0.05;
    // (height, has room above) of every horizontal hit.
    let hits: Vec<(f32, bool)> = (0..rows)
        .into_par_iter()
        .flat_map_iter(|r| {
            let z = bounds.min.z + (r as f32 + 0.5) * spacing_m;
            let mut out = Vec::new();
            for c in 0..cols {
                let x = bounds.min.x + (c as f32 + 0.5) * spacing_m;
                let (mut y, mut above) = (start_y, bounds.max.y);
                for _ in 0..64 {
                    let Some((t, n)) =
                        world.raycast_normal(Vec3::new(x, y, z), -Vec3::Y, y - bottom_y)
                    else {
                        break;
                    };
                    let hy = y - t;
                    if n.y.abs() > 0.9 {
                        out.push((hy, above - hy >= body.height_m));
                    }
                    above = hy;
                    y = hy - 1e-3;
                }
            }
            out
        })
        .collect();
    let roomy: Vec<f32> = hits.iter().filter(|h| h.1).map(|h| h.0).collect();
    let heights = if roomy.is_empty() {
        hits.iter().map(|h| h.0).collect()
    } else {
        roomy
    };
    if heights.is_empty() {
        return None;
    }
    // Histogram, smoothed over the clearance so that an uneven scanned floor counts as one level.
    let nbins = ((size.y + 0.2) / FLOOR_BIN_M).ceil() as usize + 1;
    let bin = |y: f32| (((y - bottom_y) / FLOOR_BIN_M) as usize).min(nbins - 1);
    let mut counts = vec![0usize; nbins];
    for &y in &heights {
        counts[bin(y)] += 1;
    }
    let w = ((body.clearance_m / FLOOR_BIN_M) as usize).max(1);
    let score = |b: usize| {
        counts[b.saturating_sub(w)..(b + w + 1).min(nbins)]
            .iter()
            .sum::<usize>()
    };
    let best = (0..nbins).max_by_key(|&b| (score(b), counts[b], std::cmp::Reverse(b)))?;
    let centre = bottom_y + (best as f32 + 0.5) * FLOOR_BIN_M;
    let mut level: Vec<f32> = heights
        .into_iter()
        .filter(|y| (y - centre).abs() <= body.clearance_m)
        .collect();
    level.sort_by(f32::total_cmp);
    level.get(level.len() / 2).copied()
}

#[cfg(test)]
mod tests;
