//! Evaluation results: one record per episode (CSV), their means and spreads (JSON), the line
//! `uvonav eval` prints and a Markdown table row for `docs/results/`.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What one episode ended with. Distances are geodesic, in metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Position of the episode in the evaluated list (results are kept in this order).
    pub index: usize,
    pub episode_id: String,
    pub scene: String,
    pub geodesic_start_m: f32,
    pub steps: usize,
    pub collisions: usize,
    pub success: bool,
    pub spl: f32,
    pub soft_spl: f32,
    pub final_distance_m: f32,
}

pub const CSV_HEADER: &str =
    "index,episode_id,scene,geodesic_start_m,steps,collisions,success,spl,soft_spl,final_distance_m";

impl EpisodeResult {
    pub fn csv_row(&self) -> String {
        format!(
            "{},{},{},{:.4},{},{},{},{:.6},{:.6},{:.4}",
            self.index,
            csv_field(&self.episode_id),
            csv_field(&self.scene),
            self.geodesic_start_m,
            self.steps,
            self.collisions,
            self.success as u8,
            self.spl,
            self.soft_spl,
            self.final_distance_m
        )
    }

    /// Parses a row written by [`csv_row`](Self::csv_row) (the fields it quotes hold no quotes).
    pub fn parse_csv(line: &str) -> Result<Self> {
        let mut f: Vec<String> = vec![];
        let mut rest = line;
        while !rest.is_empty() || f.len() < 10 {
            let (field, next) = if let Some(q) = rest.strip_prefix('"') {
                let end = q.find('"').context("unterminated quote")?;
                (&q[..end], q[end + 1..].strip_prefix(',').unwrap_or(""))
            } else {
                rest.split_once(',').unwrap_or((rest, ""))
            };
            f.push(field.to_string());
            rest = next;
            if f.len() > 10 {
                bail!("more than 10 fields");
            }
        }
        let num = |i: usize| -> Result<f32> {
            f[i].parse()
                .with_context(|| format!("field {i} '{}'", f[i]))
        };
        let int = |i: usize| -> Result<usize> {
            f[i].parse()
                .with_context(|| format!("field {i} '{}'", f[i]))
        };
        Ok(Self {
            index: int(0)?,
            episode_id: f[1].clone(),
            scene: f[2].clone(),
            geodesic_start_m: num(3)?,
            steps: int(4)?,
            collisions: int(5)?,
            success: int(6)? == 1,
            spl: num(7)?,
            soft_spl: num(8)?,
            final_distance_m: num(9)?,
        })
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "'"))
    } else {
        s.to_string()
    }
}

/// Writes `episodes.csv` in episode order.
pub fn write_csv(path: &Path, results: &[EpisodeResult]) -> Result<()> {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in results {
        s += &r.csv_row();
        s.push('\n');
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Reads an `episodes.csv` written by [`write_csv`]; a malformed row is an error naming its line.
pub fn read_csv(path: &Path) -> Result<Vec<EpisodeResult>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    if lines.next() != Some(CSV_HEADER) {
        bail!(
            "{}: not an episodes.csv of `uvonav eval` (its header is `{CSV_HEADER}`)",
            path.display()
        );
    }
    lines
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, l)| {
            EpisodeResult::parse_csv(l)
                .with_context(|| format!("{} line {}", path.display(), i + 2))
        })
        .collect()
}

/// Mean and standard deviation (over episodes) of one measure.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

impl Stat {
    fn of(v: impl Iterator<Item = f64> + Clone) -> Self {
        let n = v.clone().count().max(1) as f64;
        // Folded from +0.0: an empty sum of floats is -0.0, which would print as "-0.0%".
        let mean = v.clone().fold(0.0, |a, x| a + x) / n;
        let var = v.map(|x| (x - mean).powi(2)).fold(0.0, |a, x| a + x) / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The means (+- std over episodes) of an evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    /// Success as a fraction in [0, 1].
    pub success: Stat,
    pub spl: Stat,
    pub soft_spl: Stat,
    /// Over the episodes that end where the goal has a geodesic distance.
    pub final_distance_m: Stat,
    /// Episodes that end off the navigation grid (no reached cell within the distance query's
    /// snap: e.g. the agent squeezed into a gap the 5 cm grid does not resolve), so their final
    /// distance reads infinite; they count as failures with SoftSPL 0 and are left out of the
    /// final distance's mean.
    #[serde(default)]
    pub off_grid: usize,
    pub steps: Stat,
    pub collisions: Stat,
}

impl Summary {
    pub fn of(r: &[EpisodeResult]) -> Self {
        let s = |f: fn(&EpisodeResult) -> f64| Stat::of(r.iter().map(f));
        Self {
            episodes: r.len(),
            success: s(|e| e.success as u8 as f64),
            spl: s(|e| e.spl as f64),
            soft_spl: s(|e| e.soft_spl as f64),
            final_distance_m: Stat::of(
                r.iter()
                    .map(|e| e.final_distance_m as f64)
                    .filter(|d| d.is_finite()),
            ),
            off_grid: r.iter().filter(|e| !e.final_distance_m.is_finite()).count(),
            steps: s(|e| e.steps as f64),
            collisions: s(|e| e.collisions as f64),
        }
    }

    /// `eval <split> <agent>: SR <x>% SPL <y> SoftSPL <z> (<n> episodes)`.
    pub fn line(&self, split: &str, agent: &str) -> String {
        format!(
            "eval {split} {agent}: SR {:.1}% SPL {:.3} SoftSPL {:.3} ({} episodes)",
            100.0 * self.success.mean,
            self.spl.mean,
            self.soft_spl.mean,
            self.episodes
        )
    }

    /// The spreads, one line.
    pub fn spread_line(&self) -> String {
        let off_grid = match self.off_grid {
            0 => String::new(),
            n => format!(" ({n} ended off the grid, no distance)"),
        };
        format!(
            "  per episode (mean +- std): SPL {:.3} +- {:.3}, SoftSPL {:.3} +- {:.3}, final distance {:.2} +- {:.2} m{off_grid}, steps {:.1} +- {:.1}, collisions {:.1} +- {:.1}",
            self.spl.mean,
            self.spl.std,
            self.soft_spl.mean,
            self.soft_spl.std,
            self.final_distance_m.mean,
            self.final_distance_m.std,
            self.steps.mean,
            self.steps.std,
            self.collisions.mean,
            self.collisions.std
        )
    }

    /// `| agent | split | noise | SR % | SPL | SoftSPL | episodes | command |`.
    pub fn markdown_row(&self, agent: &str, split: &str, noise: &str, command: &str) -> String {
        format!(
            "| {agent} | {split} | {noise} | {:.1} | {:.3} | {:.3} | {} | `{command}` |",
            100.0 * self.success.mean,
            self.spl.mean,
            self.soft_spl.mean,
            self.episodes
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(i: usize, success: bool, spl: f32) -> EpisodeResult {
        EpisodeResult {
            index: i,
            episode_id: format!("{i}"),
            scene: "a,b/c.glb".into(),
            geodesic_start_m: 5.0,
            steps: 40 + i,
            collisions: i,
            success,
            spl,
            soft_spl: spl.max(0.5),
            final_distance_m: if success { 0.1 } else { 2.0 },
        }
    }

    #[test]
    fn csv_rows_round_trip_with_commas_in_scene_names() {
        let e = ep(3, true, 0.75);
        assert_eq!(EpisodeResult::parse_csv(&e.csv_row()).unwrap(), e);
        assert!(EpisodeResult::parse_csv("1,2,3").is_err());
    }

    #[test]
    fn episodes_csv_files_round_trip_and_bad_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.csv");
        let r = vec![ep(0, true, 0.75), ep(1, false, 0.0)];
        write_csv(&path, &r).unwrap();
        assert_eq!(read_csv(&path).unwrap(), r);
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        assert!(read_csv(&path)
            .unwrap_err()
            .to_string()
            .contains("not an episodes.csv"));
        std::fs::write(&path, format!("{CSV_HEADER}\n{}\n1,2\n", r[0].csv_row())).unwrap();
        let e = format!("{:#}", read_csv(&path).unwrap_err());
        assert!(e.contains("line 3"), "{e}");
    }

    #[test]
    fn summary_of_hand_built_episodes() {
        let r = [
            ep(0, true, 0.8),
            ep(1, false, 0.0),
            ep(2, true, 0.6),
            ep(3, true, 1.0),
        ];
        let s = Summary::of(&r);
        assert!((s.success.mean - 0.75).abs() < 1e-12);
        assert!((s.spl.mean - 0.6).abs() < 1e-7);
        // std of (0.8, 0, 0.6, 1.0) around 0.6: sqrt((0.04 + 0.36 + 0 + 0.16) / 4).
        assert!((s.spl.std - (0.56f64 / 4.0).sqrt()).abs() < 1e-6);
        assert_eq!(
            s.line("val", "expert"),
            "eval val expert: SR 75.0% SPL 0.600 SoftSPL 0.725 (4 episodes)"
        );
        assert_eq!(s.off_grid, 0);
        assert!(!s.spread_line().contains("off the grid"));
    }

    #[test]
    fn an_episode_that_ends_off_the_grid_leaves_the_final_distance_finite() {
        let mut off = ep(1, false, 0.0);
        off.final_distance_m = f32::INFINITY;
        off.soft_spl = 0.0;
        let s = Summary::of(&[ep(0, true, 0.8), off, ep(2, false, 0.0)]);
        assert_eq!(s.off_grid, 1);
        // The mean of 0.1 (the success) and 2.0 (the other failure), the off-grid one left out.
        assert!((s.final_distance_m.mean - 1.05).abs() < 1e-6, "{s:?}");
        assert!(
            s.spread_line()
                .contains("final distance 1.05 +- 0.95 m (1 ended off the grid, no distance)"),
            "{}",
            s.spread_line()
        );
        assert!((s.success.mean - 1.0 / 3.0).abs() < 1e-12);
    }
}
