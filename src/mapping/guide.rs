//! The map-guided goal: per slot (one running episode each), the agent's map of that episode,
//! a plan on it at every step, and the pointgoal the policy is given in place of the true one:
//! the direction of the point `lookahead_m` along the plan, and as its distance the plan's
//! remaining length. Within `lookahead_m` of the goal along the plan it is the goal itself, so
//! the policy's stop sees the true distance. Where there is no plan (the agent or the goal
//! off the grid, or every way closed by what was seen) it is the goal vector unchanged.

use super::occupancy::{MapParams, OccupancyMap};
use super::plan::Planner;
use crate::policy::vo_goal::polar_of;
use crate::se2::Pose2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sim::render::CameraSpec;

/// How the guide builds its maps and picks its point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuideParams {
    pub grid: MapParams,
    /// How far along the plan the policy's goal direction points, metres.
    pub lookahead_m: f32,
    /// Where the way lies more than this far to one side (degrees), the agent turns towards it
    /// instead of taking the policy's action; 180 never overrides the policy.
    pub turn_beyond_deg: f32,
}

impl GuideParams {
    /// Settings from a TOML file; keys left out keep their defaults.
    pub fn load(path: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the map settings {}", path.display()))?;
        let p: Self = toml::from_str(&text)
            .with_context(|| format!("parsing the map settings {}", path.display()))?;
        p.check()
            .with_context(|| format!("the map settings {}", path.display()))?;
        Ok(p)
    }

    /// Refuses settings that cannot build a map or a plan.
    pub fn check(&self) -> anyhow::Result<()> {
        let m = &self.grid;
        let positive = |x: f32| x.is_finite() && x > 0.0;
        anyhow::ensure!(
            positive(self.lookahead_m),
            "lookahead_m must be a positive number of metres, not {}",
            self.lookahead_m
        );
        anyhow::ensure!(
            positive(m.cell_m) && positive(m.margin_m) && positive(m.max_range_m),
            "grid.cell_m, grid.margin_m and grid.max_range_m must be positive"
        );
        anyhow::ensure!(
            m.min_height_m < m.max_height_m,
            "grid.min_height_m ({}) must be below grid.max_height_m ({})",
            m.min_height_m,
            m.max_height_m
        );
        anyhow::ensure!(
            m.hard_m >= 0.0 && m.soft_m >= m.hard_m && m.hard_cost >= 0.0 && m.soft_cost >= 0.0,
            "need 0 <= grid.hard_m <= grid.soft_m and non-negative costs"
        );
        anyhow::ensure!(m.min_frames >= 1, "grid.min_frames must be at least 1");
        Ok(())
    }
}

impl Default for GuideParams {
    fn default() -> Self {
        Self {
            grid: MapParams::default(),
            lookahead_m: 1.0,
            turn_beyond_deg: 180.0,
        }
    }
}

/// One slot's episode.
struct SlotMap {
    goal: (f32, f32),
    map: OccupancyMap,
    planner: Planner,
}

/// One step's inputs for one slot.
pub struct GuideInput<'a> {
    /// The agent's pose in its episode's start frame.
    pub pose: Pose2,
    /// The goal in the start frame (from the static pointgoal: `eval::drift::goal_point`).
    pub goal: (f32, f32),
    /// This step's depth frame (metres, 0 = no reading), from the guide's camera.
    pub depth_m: &'a [f32],
}

/// The guide of a batch of slots.
pub struct MapGuide {
    params: GuideParams,
    camera: CameraSpec,
    slots: Vec<Option<SlotMap>>,
}

impl MapGuide {
    /// A guide mapping frames of `camera`.
    pub fn new(params: GuideParams, camera: CameraSpec) -> Self {
        Self {
            params,
            camera,
            slots: vec![],
        }
    }

    pub fn params(&self) -> &GuideParams {
        &self.params
    }

    /// The turn that overrides the policy for a guided pointgoal `polar`, if the way lies beyond
    /// `turn_beyond_deg` to one side.
    pub fn turn(&self, polar: [f32; 2]) -> Option<sim::agent::Action> {
        let beyond = self.params.turn_beyond_deg.to_radians();
        (polar[1].abs() > beyond).then_some(if polar[1] > 0.0 {
            sim::agent::Action::TurnLeft
        } else {
            sim::agent::Action::TurnRight
        })
    }

    /// A new episode starts in `slot`: its map starts empty.
    pub fn reset(&mut self, slot: usize) {
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, || None);
        }
        self.slots[slot] = None;
    }

    /// The guided pointgoal (rho m, phi rad, phi > 0 left) of each slot, the frames mapped first.
    /// Slots with `active` false are skipped (their answer is the goal vector).
    pub fn goals(&mut self, inputs: &[GuideInput], active: &[bool]) -> Vec<[f32; 2]> {
        if self.slots.len() < inputs.len() {
            self.slots.resize_with(inputs.len(), || None);
        }
        let (params, cam) = (&self.params, &self.camera);
        self.slots
            .par_iter_mut()
            .zip(inputs.par_iter())
            .zip(active.par_iter())
            .map(|((slot, x), &on)| {
                let direct = towards(x.pose, x.goal);
                if !on {
                    return direct;
                }
                let s = match slot {
                    Some(s) if s.goal == x.goal => s,
                    _ => slot.insert(SlotMap {
                        goal: x.goal,
                        map: OccupancyMap::new(params.grid.clone(), x.goal),
                        planner: Planner::default(),
                    }),
                };
                s.map.integrate(x.pose, cam, x.depth_m);
                guided(s, x.pose, params.lookahead_m).unwrap_or(direct)
            })
            .collect()
    }
}

/// The guided pointgoal of one slot at `pose`, or None without a plan.
fn guided(s: &mut SlotMap, pose: Pose2, lookahead_m: f32) -> Option<[f32; 2]> {
    let here = (pose.x, pose.z);
    let from = s.map.cell_of(here)?;
    let to = s.map.cell_of(s.goal)?;
    let cells = s.planner.plan(&s.map, from, to)?;
    // The plan as points: the agent's own position, the cells' centres between, the goal itself.
    let mut pts: Vec<(f32, f32)> = Vec::with_capacity(cells.len() + 1);
    pts.push(here);
    let between = cells.get(1..cells.len().saturating_sub(1)).unwrap_or(&[]);
    pts.extend(between.iter().map(|&c| s.map.center(c)));
    pts.push(s.goal);
    let dist = |a: (f32, f32), b: (f32, f32)| (a.0 - b.0).hypot(a.1 - b.1);
    let total: f32 = pts.windows(2).map(|w| dist(w[0], w[1])).sum();
    if total <= lookahead_m {
        return Some(towards(pose, s.goal));
    }
    let mut walked = 0.0;
    let mut point = s.goal;
    for w in pts.windows(2) {
        let d = dist(w[0], w[1]);
        if walked + d >= lookahead_m {
            let t = (lookahead_m - walked) / d.max(1e-6);
            point = (
                w[0].0 + t * (w[1].0 - w[0].0),
                w[0].1 + t * (w[1].1 - w[0].1),
            );
            break;
        }
        walked += d;
    }
    Some([total, towards(pose, point)[1]])
}

/// The pointgoal of start-frame point `p` seen from `pose`.
fn towards(pose: Pose2, p: (f32, f32)) -> [f32; 2] {
    let m = pose.relative(&Pose2::new(p.0, p.1, 0.0));
    polar_of((m.dx, m.dz))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    #[test]
    fn the_shipped_map_settings_are_the_defaults_and_bad_ones_are_refused() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let shipped = GuideParams::load(&root.join("configs/map/default.toml")).unwrap();
        assert_eq!(shipped, GuideParams::default());
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "[grid]\nsoft_m = 0.1\n").unwrap();
        let e = format!("{:#}", GuideParams::load(&bad).unwrap_err());
        assert!(e.contains("hard_m <= grid.soft_m"), "{e}");
        std::fs::write(&bad, "lookahed_m = 1.0\n").unwrap();
        let e = format!("{:#}", GuideParams::load(&bad).unwrap_err());
        assert!(e.contains("lookahed_m"), "a misspelt key is named: {e}");
    }

    #[test]
    fn the_guide_points_at_the_goal_when_the_way_is_clear_and_round_a_wall_it_has_seen() {
        let cam = CameraSpec::new(32, 18);
        let mut guide = MapGuide::new(GuideParams::default(), cam.clone());
        guide.reset(0);
        // The goal 4 m ahead of the start; nothing seen yet (every depth reading a hole).
        let holes = vec![0.0; 32 * 18];
        let x = GuideInput {
            pose: Pose2::default(),
            goal: (0.0, -4.0),
            depth_m: &holes,
        };
        let g = guide.goals(&[x], &[true])[0];
        // Within the grid's half cell (0.05 m) of straight ahead.
        assert!((g[0] - 4.0).abs() < 0.1 && g[1].abs() < 0.06, "{g:?}");
        // A wall 2.05 m ahead fills the view (and 1.4 m to either side): the plan goes round it,
        // so the direction turns away from straight ahead and the distance grows.
        let wall = vec![2.05; 32 * 18];
        let x = GuideInput {
            pose: Pose2::default(),
            goal: (0.0, -4.0),
            depth_m: &wall,
        };
        let g = guide.goals(&[x], &[true])[0];
        assert!(g[1].abs() > 0.3, "turns: {g:?}");
        assert!(g[0] > 4.5, "a longer way: {g:?}");
        // Near the goal the guided pointgoal is the goal itself, exactly.
        let x = GuideInput {
            pose: Pose2::new(0.3, -3.5, FRAC_PI_2),
            goal: (0.0, -4.0),
            depth_m: &holes,
        };
        let g = guide.goals(&[x], &[true])[0];
        let want = towards(Pose2::new(0.3, -3.5, FRAC_PI_2), (0.0, -4.0));
        assert_eq!(g, want);
        // A slot that is not active gets the goal vector.
        let x = GuideInput {
            pose: Pose2::default(),
            goal: (0.0, -4.0),
            depth_m: &wall,
        };
        let g = guide.goals(&[x], &[false])[0];
        assert!((g[0] - 4.0).abs() < 1e-5 && g[1].abs() < 1e-5);
    }
}
