//! Two evaluations of the same episodes, episode by episode (`uvonav compare-evals`).
//!
//! Two agents' success rates on the same 994 episodes differ by chance as well as by skill, and
//! most episodes are won or lost by both. The paired view counts only the episodes where they
//! disagree: B won (success in B, failure in A) and B lost. Under "neither is better" each such
//! episode is a fair coin, so the exact two-sided sign test on those counts says how surprising
//! the split is. SPL and SoftSPL are compared by their mean paired difference and its standard
//! error.

use super::report::{EpisodeResult, Summary};
use std::collections::BTreeMap;

/// The paired comparison of evaluation A against evaluation B on their common episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// Episodes in both (matched by scene and episode id).
    pub common: usize,
    pub only_a: usize,
    pub only_b: usize,
    /// Each evaluation on the common episodes only.
    pub a: Summary,
    pub b: Summary,
    /// Common episodes B succeeded on and A failed.
    pub b_won: usize,
    /// Common episodes A succeeded on and B failed.
    pub b_lost: usize,
    /// Exact two-sided sign test of `b_won` against `b_lost`.
    pub sign_test_p: f64,
    /// Mean of B's minus A's per-episode value, and its standard error.
    pub spl_diff: (f64, f64),
    pub soft_spl_diff: (f64, f64),
    pub collisions_diff: (f64, f64),
}

/// Pairs `a` and `b` by (scene, episode id). `None` when they share no episode.
pub fn compare(a: &[EpisodeResult], b: &[EpisodeResult]) -> Option<Comparison> {
    let key = |e: &EpisodeResult| (e.scene.clone(), e.episode_id.clone());
    let in_b: BTreeMap<_, &EpisodeResult> = b.iter().map(|e| (key(e), e)).collect();
    let pairs: Vec<(&EpisodeResult, &EpisodeResult)> = a
        .iter()
        .filter_map(|ea| in_b.get(&key(ea)).map(|eb| (ea, *eb)))
        .collect();
    if pairs.is_empty() {
        return None;
    }
    let b_won = pairs
        .iter()
        .filter(|(x, y)| y.success && !x.success)
        .count();
    let b_lost = pairs
        .iter()
        .filter(|(x, y)| x.success && !y.success)
        .count();
    let diff = |f: fn(&EpisodeResult) -> f64| {
        mean_and_standard_error(pairs.iter().map(|(x, y)| f(y) - f(x)).collect())
    };
    let common = pairs.len();
    let a_common: Vec<EpisodeResult> = pairs.iter().map(|(x, _)| (*x).clone()).collect();
    let b_common: Vec<EpisodeResult> = pairs.iter().map(|(_, y)| (*y).clone()).collect();
    Some(Comparison {
        common,
        only_a: a.len() - common,
        only_b: b.len() - common,
        a: Summary::of(&a_common),
        b: Summary::of(&b_common),
        b_won,
        b_lost,
        sign_test_p: sign_test_p(b_won, b_lost),
        spl_diff: diff(|e| e.spl as f64),
        soft_spl_diff: diff(|e| e.soft_spl as f64),
        collisions_diff: diff(|e| e.collisions as f64),
    })
}

/// Mean of `v` and its standard error (sample standard deviation / sqrt(n); 0 for one value).
fn mean_and_standard_error(v: Vec<f64>) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// The exact two-sided sign test: the probability, with each of the `won + lost` discordant
/// episodes a fair coin, of a split at least as uneven as this one (1 when there is none).
/// Summed in log space, so it holds for thousands of episodes.
pub fn sign_test_p(won: usize, lost: usize) -> f64 {
    let n = won + lost;
    if n == 0 || won == lost {
        return 1.0;
    }
    let k = won.min(lost);
    // ln C(n, i) - n ln 2 for i = 0..=k, C(n, i+1) = C(n, i) (n - i) / (i + 1).
    let mut ln_terms = Vec::with_capacity(k + 1);
    let mut ln_c = 0.0f64;
    for i in 0..=k {
        ln_terms.push(ln_c - n as f64 * std::f64::consts::LN_2);
        ln_c += ((n - i) as f64).ln() - ((i + 1) as f64).ln();
    }
    let top = ln_terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let tail = top.exp() * ln_terms.iter().map(|t| (t - top).exp()).sum::<f64>();
    (2.0 * tail).min(1.0)
}

impl Comparison {
    /// The report `uvonav compare-evals` prints.
    pub fn lines(&self, name_a: &str, name_b: &str) -> Vec<String> {
        let mut out = vec![format!(
            "compare-evals on {} common episodes (only in A: {}, only in B: {})",
            self.common, self.only_a, self.only_b
        )];
        for (tag, name, s) in [("A", name_a, &self.a), ("B", name_b, &self.b)] {
            out.push(format!(
                "  {tag} {name}: SR {:.1}% SPL {:.3} SoftSPL {:.3}, collisions {:.1} per episode",
                100.0 * s.success.mean,
                s.spl.mean,
                s.soft_spl.mean,
                s.collisions.mean
            ));
        }
        out.push(format!(
            "  success: B won {} episodes, lost {} (exact sign test, two-sided: p {})",
            self.b_won,
            self.b_lost,
            format_p(self.sign_test_p)
        ));
        let d = |(m, se): (f64, f64), digits: usize| format!("{m:+.digits$} +- {se:.digits$}");
        out.push(format!(
            "  B - A per episode (mean +- standard error): SPL {}, SoftSPL {}, collisions {}",
            d(self.spl_diff, 3),
            d(self.soft_spl_diff, 3),
            d(self.collisions_diff, 1)
        ));
        out
    }
}

fn format_p(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".into()
    } else {
        format!("= {p:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(scene: &str, id: usize, success: bool, spl: f32) -> EpisodeResult {
        EpisodeResult {
            index: id,
            episode_id: id.to_string(),
            scene: scene.into(),
            geodesic_start_m: 4.0,
            steps: 50,
            collisions: if success { 2 } else { 10 },
            success,
            spl,
            soft_spl: spl,
            final_distance_m: if success { 0.1 } else { 3.0 },
        }
    }

    #[test]
    fn sign_test_matches_hand_computed_binomial_tails() {
        // 5 against 0: 2 * (1/2)^5.
        assert!((sign_test_p(5, 0) - 0.0625).abs() < 1e-12);
        assert!((sign_test_p(0, 5) - 0.0625).abs() < 1e-12);
        // 8 against 2: 2 * (1 + 10 + 45) / 1024.
        assert!((sign_test_p(8, 2) - 112.0 / 1024.0).abs() < 1e-12);
        // A tie and nothing discordant say nothing.
        assert_eq!(sign_test_p(7, 7), 1.0);
        assert_eq!(sign_test_p(0, 0), 1.0);
        // 6 against 5 sums past one half on each side: capped at 1.
        assert!((sign_test_p(6, 5) - 1.0).abs() < 1e-12);
        // Large counts stay finite and tiny where the split is lopsided.
        let p = sign_test_p(900, 100);
        assert!(p > 0.0 && p < 1e-100, "{p}");
        assert!((sign_test_p(510, 490) - sign_test_p(490, 510)).abs() < 1e-12);
        assert!(sign_test_p(510, 490) > 0.5);
    }

    #[test]
    fn pairs_by_scene_and_id_and_counts_only_discordant_episodes() {
        // The same episode ids in two scenes: only the scene tells them apart.
        let a = vec![
            ep("s1", 0, true, 0.8),
            ep("s1", 1, false, 0.0),
            ep("s2", 0, false, 0.0),
            ep("s2", 1, true, 0.5),
            ep("s3", 9, true, 0.9), // only in A
        ];
        let b = vec![
            ep("s2", 1, true, 0.7),
            ep("s2", 0, true, 0.6),
            ep("s1", 1, true, 0.4),
            ep("s1", 0, false, 0.0),
        ];
        let c = compare(&a, &b).unwrap();
        assert_eq!((c.common, c.only_a, c.only_b), (4, 1, 0));
        assert_eq!((c.b_won, c.b_lost), (2, 1));
        assert_eq!(c.sign_test_p, 1.0);
        assert!((c.a.success.mean - 0.5).abs() < 1e-12);
        assert!((c.b.success.mean - 0.75).abs() < 1e-12);
        // SPL differences +0.2 (s2/1), +0.6 (s2/0), +0.4 (s1/1), -0.8 (s1/0).
        let (m, se) = c.spl_diff;
        assert!((m - 0.1).abs() < 1e-6, "{m}");
        let var = [0.1f64, 0.5, 0.3, -0.9].iter().map(|x| x * x).sum::<f64>() / 3.0;
        assert!((se - (var / 4.0).sqrt()).abs() < 1e-6, "{se}");
        assert!(compare(&a[4..], &b).is_none());
        let text = c.lines("a", "b").join("\n");
        assert!(text.contains("B won 2 episodes, lost 1"), "{text}");
    }
}
