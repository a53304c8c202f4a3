//! Tests of the episode file reader and writer: habitat-lab's own JSON, round trips, corrupt files.
//! Part of `episode.rs` (`mod tests`), kept apart so that each file stays short.

use super::*;
use std::path::PathBuf;

/// Exactly the shape habitat-lab writes, with its extra keys (`difficulty`, `start_room`).
const HABITAT_JSON: &str = r#"{"episodes": [{"episode_id": "0", "scene_id": "data/scene_datasets/gibson/Adrian.glb", "start_position": [-3.9, 0.16, 1.09], "start_rotation": [0, 0.97, 0, -0.24], "info": {"geodesic_distance": 6.88, "difficulty": "hard"}, "goals": [{"position": [-2.3, 0.16, 6.2], "radius": null}], "shortest_paths": null, "start_room": null}]}"#;

fn gzip_to(path: &Path, bytes: &[u8]) {
    let mut gz = flate2::write::GzEncoder::new(
        std::fs::File::create(path).unwrap(),
        flate2::Compression::default(),
    );
    gz.write_all(bytes).unwrap();
    gz.finish().unwrap();
}

fn episode(id: usize, yaw_rad: f32) -> Episode {
    let s = AgentState::new(Vec3::new(1.25, 0.0, -3.5 + id as f32), yaw_rad);
    Episode {
        episode_id: id.to_string(),
        scene_id: "val/3".into(),
        start_position: s.position.to_array(),
        start_rotation: s.quat_xyzw(),
        goals: vec![Goal {
            position: [4.0, 0.02, 1.0 / 3.0],
            radius: None,
        }],
        info: Some(EpisodeInfo {
            geodesic_distance: 7.123_456,
        }),
        shortest_paths: None,
    }
}

/// Writes `text` gzipped, reads it back, and returns the error message.
fn read_error_of_gz(dir: &Path, name: &str, text: &str) -> (PathBuf, String) {
    let path = dir.join(name);
    gzip_to(&path, text.as_bytes());
    (path.clone(), read_episodes(&path).unwrap_err().to_string())
}

#[test]
fn habitat_lab_written_gz_episode_reads_with_its_extra_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("val.json.gz");
    gzip_to(&path, HABITAT_JSON.as_bytes());
    let f = read_episodes(&path).unwrap();
    assert_eq!(f.episodes.len(), 1);
    let e = &f.episodes[0];
    assert_eq!(e.episode_id, "0");
    assert_eq!(e.scene_id, "data/scene_datasets/gibson/Adrian.glb");
    assert_eq!(e.start_position, [-3.9, 0.16, 1.09]);
    assert_eq!(e.start_rotation, [0.0, 0.97, 0.0, -0.24]);
    assert_eq!(
        e.goals,
        vec![Goal {
            position: [-2.3, 0.16, 6.2],
            radius: None
        }]
    );
    assert_eq!(
        e.info,
        Some(EpisodeInfo {
            geodesic_distance: 6.88
        })
    );
    assert_eq!(e.shortest_paths, None);
    assert_eq!(e.goal_position(), Vec3::new(-2.3, 0.16, 6.2));
    // The rotation turns -Z towards the agent's facing; yaw = 2 atan2(y, w) up to 2 pi.
    let yaw = e.start_state().yaw_rad;
    let expect = crate::agent::wrap_angle(2.0 * 0.97f32.atan2(-0.24));
    assert!(
        (crate::agent::wrap_angle(yaw - expect)).abs() < 1e-4,
        "yaw {yaw} vs {expect}"
    );
}

#[test]
fn plain_json_file_reads_the_same_as_gzip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("val.json");
    std::fs::write(&path, HABITAT_JSON).unwrap();
    let gz = dir.path().join("val.json.gz");
    gzip_to(&gz, HABITAT_JSON.as_bytes());
    assert_eq!(read_episodes(&path).unwrap(), read_episodes(&gz).unwrap());
}

#[test]
fn written_episodes_read_back_equal_and_carry_habitats_keys() {
    let dir = tempfile::tempdir().unwrap();
    let file = EpisodeFile {
        episodes: (0..5).map(|i| episode(i, 0.7 * i as f32 - 1.3)).collect(),
    };
    for name in ["ep.json.gz", "ep.json"] {
        let path = dir.path().join(name);
        write_episodes(&path, &file).unwrap();
        assert_eq!(read_episodes(&path).unwrap(), file, "{name}");
        assert!(!dir.path().join(format!("{name}.tmp")).exists());
    }
    let raw = std::fs::read(dir.path().join("ep.json.gz")).unwrap();
    assert_eq!(
        &raw[..2],
        &[0x1f, 0x8b],
        "habitat-lab opens episode files with gzip"
    );
    let mut text = String::new();
    flate2::read::GzDecoder::new(&raw[..])
        .read_to_string(&mut text)
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let e0 = &v["episodes"][0];
    assert!(e0.get("shortest_paths").is_some_and(|x| x.is_null()));
    assert!(e0["goals"][0].get("radius").is_some_and(|x| x.is_null()));
    assert_eq!(
        e0["info"]["geodesic_distance"].as_f64().unwrap() as f32,
        7.123_456
    );
    assert_eq!(e0["episode_id"], "0");
}

#[test]
fn unit_quaternion_with_pitch_is_accepted_but_non_unit_is_rejected() {
    let mut e = episode(0, 0.0);
    let h = 0.5f32 * 0.3;
    e.start_rotation = [h.sin(), 0.0, 0.0, h.cos()];
    assert!(e.validate().is_ok());
    e.start_rotation = [0.0, 0.6, 0.0, 0.81];
    assert!(e.validate().unwrap_err().contains("not a unit quaternion"));
}

#[test]
fn corrupt_files_give_errors_naming_the_file_and_the_fault() {
    let dir = tempfile::tempdir().unwrap();
    // Not gzip at all, under a .gz name.
    let p = dir.path().join("text.json.gz");
    std::fs::write(&p, HABITAT_JSON).unwrap();
    let msg = read_episodes(&p).unwrap_err().to_string();
    assert!(
        msg.contains(&*p.to_string_lossy()) && msg.contains("not a gzip"),
        "{msg}"
    );
    // Truncated gzip.
    let p = dir.path().join("cut.json.gz");
    gzip_to(&p, HABITAT_JSON.as_bytes());
    let raw = std::fs::read(&p).unwrap();
    std::fs::write(&p, &raw[..raw.len() / 2]).unwrap();
    let msg = read_episodes(&p).unwrap_err().to_string();
    assert!(
        msg.contains(&*p.to_string_lossy()) && msg.contains("gzip"),
        "{msg}"
    );
    // Missing file.
    let p = dir.path().join("absent.json.gz");
    assert!(read_episodes(&p)
        .unwrap_err()
        .to_string()
        .contains("absent.json.gz"));

    let cases: [(&str, String, &[&str]); 6] = [
        (
            "syntax.json.gz",
            HABITAT_JSON.replace("\"goals\":", "\"goals\""),
            &["line 1 column"],
        ),
        (
            "nan.json.gz",
            HABITAT_JSON.replace("-3.9", "NaN"),
            &["line 1 column"],
        ),
        (
            "huge.json.gz",
            HABITAT_JSON.replace("-3.9", "1e39"),
            &["episode 0", "non-finite"],
        ),
        (
            "nogoal.json.gz",
            HABITAT_JSON.replace(r#"{"position": [-2.3, 0.16, 6.2], "radius": null}"#, ""),
            &["episode 0", "goals is empty"],
        ),
        (
            "rot.json.gz",
            HABITAT_JSON.replace("0.97", "0.5"),
            &["episode 0", "unit quaternion"],
        ),
        (
            "missing.json.gz",
            HABITAT_JSON.replace(
                r#""scene_id": "data/scene_datasets/gibson/Adrian.glb", "#,
                "",
            ),
            &["episode 0 (id '0')", "scene_id", "line 1 column"],
        ),
    ];
    for (name, text, needles) in cases {
        assert_ne!(text, HABITAT_JSON, "{name}: the fault was not injected");
        let (path, msg) = read_error_of_gz(dir.path(), name, &text);
        assert!(msg.contains(&*path.to_string_lossy()), "{name}: {msg}");
        for n in needles {
            assert!(msg.contains(n), "{name}: '{n}' not in: {msg}");
        }
    }
}

#[test]
fn writing_a_nan_episode_fails_naming_the_file_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.json.gz");
    let mut e = episode(2, 0.0);
    e.goals[0].position[1] = f32::NAN;
    let msg = write_episodes(&path, &EpisodeFile { episodes: vec![e] })
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("bad.json.gz")
            && msg.contains("episode 0 (id '2')")
            && msg.contains("non-finite"),
        "{msg}"
    );
    assert!(!path.exists());
}
