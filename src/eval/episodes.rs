//! Where evaluation episodes come from: a split of the procedural apartments (the same episodes
//! `uvonav gen-episodes` writes), any habitat PointNav-v1 file, or a user's mesh; and the scenes
//! they need, built once each.

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use sim::env::SceneAssets;
use sim::rng::Rng;
use sim::scene::apartment::{scene_seed, split_scene, Split};
use sim::task::episode::{check_episode, read_episodes, sample_episodes, Episode, EpisodeRules};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// Episodes per scene in the PointNav splits: 14 val scenes x 71 = Gibson-4+'s 994 val episodes.
pub const EPISODES_PER_SCENE: usize = 71;

/// Episodes of one scene of a split, deterministic in (seed, split, scene index).
pub fn scene_episodes(
    split: Split,
    index: usize,
    per_scene: usize,
    seed: u64,
) -> Result<Vec<Episode>> {
    let scene = split_scene(split, index)?;
    let name = scene.name.clone();
    let assets = SceneAssets::new(scene, Default::default(), Default::default())?;
    let mut rng = Rng::derive(seed ^ scene_seed(split, index), 0xe915_0de5);
    sample_episodes(
        &assets.grid,
        &name,
        per_scene,
        &EpisodeRules::default(),
        &mut rng,
    )
    .with_context(|| format!("sampling episodes in {name}"))
}

/// The episodes of the first `scenes` scenes of `split` (all when None), numbered 0.. in order.
pub fn split_episodes(
    split: Split,
    per_scene: usize,
    seed: u64,
    scenes: Option<usize>,
) -> Result<Vec<Episode>> {
    let n = scenes
        .unwrap_or(split.scene_count())
        .clamp(1, split.scene_count());
    let per: Vec<Vec<Episode>> = (0..n)
        .into_par_iter()
        .map(|i| scene_episodes(split, i, per_scene, seed))
        .collect::<Result<_>>()?;
    let mut episodes: Vec<Episode> = per.into_iter().flatten().collect();
    for (i, e) in episodes.iter_mut().enumerate() {
        e.episode_id = i.to_string();
    }
    Ok(episodes)
}

/// `count` episodes sampled in a user's mesh, deterministic in (seed, the mesh's name).
pub fn mesh_episodes(assets: &SceneAssets, count: usize, seed: u64) -> Result<Vec<Episode>> {
    let name = &assets.scene.name;
    let tag = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let mut rng = Rng::derive(seed ^ tag, 0xe915_0de5);
    let mut eps = sample_episodes(
        &assets.grid,
        name,
        count,
        &EpisodeRules::default(),
        &mut rng,
    )
    .with_context(|| format!("sampling episodes in {name}"))?;
    for (i, e) in eps.iter_mut().enumerate() {
        e.episode_id = i.to_string();
    }
    Ok(eps)
}

/// Episodes and the scenes they run in, keyed by the episodes' `scene_id`.
pub struct EpisodeSet {
    pub episodes: Vec<Episode>,
    pub scenes: HashMap<String, Arc<SceneAssets>>,
}

impl EpisodeSet {
    /// Builds every scene the episodes name (in parallel) and checks each episode against its
    /// scene, naming the file and episode that does not fit.
    pub fn new(episodes: Vec<Episode>, z_up: bool, origin: &str) -> Result<Self> {
        let set = Self::sampled(episodes, z_up, origin)?;
        // One geodesic field per episode (~10 ms each: minutes for a whole train split), so in
        // parallel; the first episode in file order that does not fit is the one reported.
        let checks: Vec<Result<(), String>> = set
            .episodes
            .par_iter()
            .map(|e| check_episode(&set.scenes[&e.scene_id].grid, e))
            .collect();
        if let Some((e, Err(m))) = set.episodes.iter().zip(checks).find(|(_, c)| c.is_err()) {
            bail!(
                "{origin}: episode '{}' does not fit scene '{}': {m}",
                e.episode_id,
                e.scene_id
            );
        }
        Ok(set)
    }

    /// As [`EpisodeSet::new`] without the check of each episode, for episodes this process has
    /// just sampled (`split_episodes`), whose sampler applied the same rules.
    pub fn sampled(episodes: Vec<Episode>, z_up: bool, origin: &str) -> Result<Self> {
        let mut ids: Vec<&str> = episodes.iter().map(|e| e.scene_id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        let built: Vec<(String, Arc<SceneAssets>)> = ids
            .par_iter()
            .map(|id| {
                let scene = crate::scenes::load(id, z_up)
                    .with_context(|| format!("{origin}: the scene of its episodes"))?;
                let assets = SceneAssets::new(scene, Default::default(), Default::default())?;
                Ok((id.to_string(), Arc::new(assets)))
            })
            .collect::<Result<_>>()?;
        let scenes: HashMap<_, _> = built.into_iter().collect();
        Ok(Self { episodes, scenes })
    }

    /// A habitat PointNav-v1 file (`json.gz` or `json`).
    pub fn from_file(path: &Path, z_up: bool) -> Result<Self> {
        let file = read_episodes(path)?;
        anyhow::ensure!(!file.episodes.is_empty(), "{}: no episodes", path.display());
        Self::new(file.episodes, z_up, &path.display().to_string())
    }

    /// `count` episodes generated for a mesh file.
    pub fn from_mesh(spec: &str, z_up: bool, count: usize, seed: u64) -> Result<Self> {
        let assets = SceneAssets::new(
            crate::scenes::load(spec, z_up)?,
            Default::default(),
            Default::default(),
        )?;
        let episodes = mesh_episodes(&assets, count, seed)?;
        let mut scenes = HashMap::new();
        scenes.insert(assets.scene.name.clone(), Arc::new(assets));
        Ok(Self { episodes, scenes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check of a read-back file runs in parallel, and still names the first episode (in
    /// file order) that does not fit; episodes just sampled pass it.
    #[test]
    fn a_bad_episode_is_named_first_in_file_order() {
        let eps = split_episodes(Split::Val, 6, 3, Some(1)).unwrap();
        assert!(EpisodeSet::new(eps.clone(), false, "test").is_ok());
        let mut bad = eps;
        for i in [2, 4] {
            // Far outside the apartment: on no navigable cell.
            bad[i].start_position = [500.0, bad[i].start_position[1], 500.0];
        }
        let msg = EpisodeSet::new(bad.clone(), false, "test")
            .err()
            .expect("episodes off the grid are refused")
            .to_string();
        assert!(msg.contains("episode '2'"), "{msg}");
        assert!(msg.contains("not on a navigable cell"), "{msg}");
        // Without the check (episodes this process sampled) the set is built as given.
        assert_eq!(
            EpisodeSet::sampled(bad, false, "test")
                .unwrap()
                .episodes
                .len(),
            6
        );
    }
}
