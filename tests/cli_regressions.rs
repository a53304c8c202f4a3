//! Bad input the binary once mishandled (found by these tests, since fixed): each test states the
//! wanted behaviour.

use std::path::Path;
use std::process::{Command, Output};

fn uvonav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_uvonav"))
        .args(args)
        .output()
        .expect("running uvonav")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn episode_file(dir: &Path, name: &str, scene: &str, start: &str) -> String {
    let p = dir.join(name);
    let json = format!(
        r#"{{"episodes":[{{"episode_id":"0","scene_id":"{scene}","start_position":{start},"start_rotation":[0,0,0,1],"goals":[{{"position":[1,0,1],"radius":null}}]}}]}}"#
    );
    std::fs::write(&p, json).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn render_of_an_episode_starting_far_outside_the_scene_does_not_panic() {
    let t = tempfile::tempdir().unwrap();
    let f = episode_file(t.path(), "far.json", "val/0", "[1e30,0,1e30]");
    let o = uvonav(&[
        "render",
        "--scene",
        "val/0",
        "--res",
        "8x8",
        "--episodes",
        &f,
        "--out",
        t.path().join("r").to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(!e.contains("panicked"), "{e}");
    assert!(
        !o.status.success() && e.contains("far.json"),
        "a start off the scene is an error naming the file: {e}"
    );
}

#[test]
fn render_refuses_an_episode_whose_start_has_no_floor() {
    let t = tempfile::tempdir().unwrap();
    let f = episode_file(t.path(), "off.json", "val/0", "[100,0,100]");
    let o = uvonav(&[
        "render",
        "--scene",
        "val/0",
        "--res",
        "8x8",
        "--episodes",
        &f,
        "--out",
        t.path().join("r").to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("error") && e.contains("off.json"),
        "exit {:?}, stderr: {e}",
        o.status
    );
}

#[test]
fn render_refuses_an_episode_of_another_scene() {
    let t = tempfile::tempdir().unwrap();
    let ep = t.path().join("e.json.gz");
    let o = uvonav(&[
        "gen-episodes",
        "--split",
        "val",
        "--scenes",
        "1",
        "--per-scene",
        "2",
        "--out",
        ep.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = uvonav(&[
        "render",
        "--scene",
        "val/3",
        "--res",
        "8x8",
        "--episodes",
        ep.to_str().unwrap(),
        "--episode-id",
        "1",
        "--out",
        t.path().join("r").to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("val/0") && e.contains("val/3"),
        "exit {:?}, stderr: {e}",
        o.status
    );
}

#[test]
fn render_rejects_an_hfov_outside_0_to_180_degrees() {
    let t = tempfile::tempdir().unwrap();
    for hfov in ["0", "180", "-10", "nan"] {
        let o = uvonav(&[
            "render",
            "--scene",
            "val/0",
            "--res",
            "8x8",
            "--hfov",
            hfov,
            "--out",
            t.path().join("r").to_str().unwrap(),
        ]);
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains("hfov"),
            "--hfov {hfov}: exit {:?}, stderr: {e}",
            o.status
        );
    }
}

#[test]
fn a_mesh_without_a_floor_is_reported_naming_the_file() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("wall.obj");
    std::fs::write(&p, b"v 0 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n").unwrap();
    let o = uvonav(&["scene", "info", "--scene", p.to_str().unwrap()]);
    let e = stderr(&o);
    assert!(!o.status.success() && !e.contains("panicked"));
    assert!(e.contains("wall.obj"), "{e}");
}

#[test]
fn a_missing_episode_file_states_the_os_error_once() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("missing.json.gz");
    let o = uvonav(&[
        "render",
        "--scene",
        "val/0",
        "--res",
        "8x8",
        "--episodes",
        p.to_str().unwrap(),
        "--out",
        t.path().join("r").to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("missing.json.gz"), "{e}");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
}
