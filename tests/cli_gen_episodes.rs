//! End-to-end tests of `uvonav gen-episodes`: the real binary writes habitat PointNav-v1 files that
//! the simulator reads back, deterministically, with episodes that agree with the scene's geometry.

mod common;

use common::uvonav_ok;
use sim::env::SceneAssets;
use sim::nav::GeodesicField;
use sim::scene::apartment::{split_scene, Split};
use sim::task::episode::{read_episodes, EpisodeFile};
use std::path::Path;

fn gen(out: &Path, scenes: &str, per_scene: &str, seed: &str) -> EpisodeFile {
    let stdout = uvonav_ok(&[
        "gen-episodes",
        "--split",
        "val",
        "--scenes",
        scenes,
        "--per-scene",
        per_scene,
        "--seed",
        seed,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(stdout.contains(out.to_str().unwrap()), "{stdout}");
    read_episodes(out).unwrap_or_else(|e| panic!("sim cannot read what gen-episodes wrote: {e}"))
}

#[test]
fn gen_episodes_writes_episodes_sim_reads_with_geodesic_distances_of_the_scene() {
    let t = tempfile::tempdir().unwrap();
    // A missing parent folder is created.
    let out = t.path().join("new/e.json.gz");
    let file = gen(&out, "1", "5", "0");
    assert_eq!(
        std::fs::read(&out).unwrap()[..2],
        [0x1f, 0x8b],
        "the file is gzip"
    );
    assert_eq!(file.episodes.len(), 5);
    let assets = SceneAssets::new(
        split_scene(Split::Val, 0).unwrap(),
        Default::default(),
        Default::default(),
    )
    .unwrap();
    for (i, e) in file.episodes.iter().enumerate() {
        assert_eq!(e.episode_id, i.to_string());
        assert_eq!(e.scene_id, "val/0");
        assert_eq!(e.goals.len(), 1);
        let [x, y, z, w] = e.start_rotation;
        assert!(
            x == 0.0 && z == 0.0 && ((y * y + w * w) - 1.0).abs() < 1e-4,
            "yaw-only unit quaternion: {:?}",
            e.start_rotation
        );
        let geo_m = e
            .info
            .as_ref()
            .expect("info.geodesic_distance is written")
            .geodesic_distance;
        assert!(
            (1.0..=30.0).contains(&geo_m),
            "episode {i}: geodesic distance {geo_m} m"
        );
        let (start, goal) = (e.start_position(), e.goal_position());
        assert!(
            assets.grid.is_navigable(start) && assets.grid.is_navigable(goal),
            "episode {i}: start or goal off the navigable space"
        );
        assert_eq!(
            assets.grid.island_of(start),
            assets.grid.island_of(goal),
            "episode {i}: goal on another island"
        );
        let recomputed_m = GeodesicField::compute(&assets.grid, goal).distance(start);
        assert!(
            (recomputed_m - geo_m).abs() < 0.05,
            "episode {i}: file says {geo_m} m, the scene says {recomputed_m} m"
        );
        assert!(
            geo_m + 1e-3 >= (start - goal).length(),
            "episode {i}: geodesic shorter than the straight line"
        );
    }
}

#[test]
fn the_same_seed_gives_the_same_file_and_another_seed_other_episodes() {
    let t = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        t.path().join("a.json.gz"),
        t.path().join("b.json.gz"),
        t.path().join("c.json.gz"),
    );
    let (ea, eb, ec) = (
        gen(&a, "1", "5", "3"),
        gen(&b, "1", "5", "3"),
        gen(&c, "1", "5", "4"),
    );
    assert_eq!(ea, eb);
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "gzip output is byte-deterministic"
    );
    assert_ne!(ea.episodes[0].start_position, ec.episodes[0].start_position);
}

#[test]
fn episodes_of_several_scenes_are_numbered_in_order_and_name_their_scene() {
    let t = tempfile::tempdir().unwrap();
    let file = gen(&t.path().join("e.json.gz"), "2", "3", "0");
    let ids: Vec<&str> = file
        .episodes
        .iter()
        .map(|e| e.episode_id.as_str())
        .collect();
    assert_eq!(ids, ["0", "1", "2", "3", "4", "5"]);
    let scenes: Vec<&str> = file.episodes.iter().map(|e| e.scene_id.as_str()).collect();
    assert_eq!(
        scenes,
        ["val/0", "val/0", "val/0", "val/1", "val/1", "val/1"]
    );
    // The first scene's episodes do not depend on how many scenes were asked for.
    let one = gen(&t.path().join("one.json.gz"), "1", "3", "0");
    assert_eq!(one.episodes[..], file.episodes[..3]);
}

#[test]
fn plain_json_output_is_written_when_the_name_ends_in_json() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("e.json");
    let file = gen(&p, "1", "2", "0");
    let text = std::fs::read_to_string(&p).expect("plain JSON is text");
    assert!(
        text.starts_with("{\"episodes\""),
        "{}",
        &text[..40.min(text.len())]
    );
    assert_eq!(file.episodes.len(), 2);
}

#[test]
fn render_of_an_episode_starts_at_its_start_pose() {
    let t = tempfile::tempdir().unwrap();
    let ep = t.path().join("e.json.gz");
    let file = gen(&ep, "1", "5", "0");
    let e = &file.episodes[3];
    let s = e.start_state();
    let out = t.path().join("r");
    let stdout = uvonav_ok(&[
        "render",
        "--scene",
        "val/0",
        "--episodes",
        ep.to_str().unwrap(),
        "--episode-id",
        "3",
        "--res",
        "32x24",
        "--out",
        out.to_str().unwrap(),
    ]);
    let expected = format!(
        "pose x={:.3} z={:.3} yaw={:.1} deg",
        s.position.x,
        s.position.z,
        s.yaw_rad.to_degrees()
    );
    assert!(stdout.contains(&expected), "{stdout} lacks '{expected}'");
    let map = image::open(out.join("map.png")).unwrap().to_rgb8();
    assert!(
        map.pixels().any(|p| p.0 == [220, 40, 40]),
        "the map marks the episode's goal"
    );
}
