//! Bad input the binary once mishandled (found by these tests, since fixed): each test states the
//! wanted behaviour.

mod common;

use common::{episode_file, render_8x8_args, stderr, uvonav, write_file};
use std::path::Path;
use std::process::Output;

/// Renders `scene` at 8x8 into `dir/r` with `extra` arguments and returns how uvonav ended.
fn render_8x8(dir: &Path, scene: &str, extra: &[&str]) -> Output {
    uvonav(&render_8x8_args(scene, extra, &dir.join("r")))
}

#[test]
fn render_of_an_episode_starting_far_outside_the_scene_does_not_panic() {
    let t = tempfile::tempdir().unwrap();
    let f = episode_file(t.path(), "far.json", "val/0", "[1e30,0,1e30]");
    let o = render_8x8(t.path(), "val/0", &["--episodes", &f]);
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
    let o = render_8x8(t.path(), "val/0", &["--episodes", &f]);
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
    let o = render_8x8(
        t.path(),
        "val/3",
        &["--episodes", ep.to_str().unwrap(), "--episode-id", "1"],
    );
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
        let o = render_8x8(t.path(), "val/0", &["--hfov", hfov]);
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
    let p = write_file(
        t.path(),
        "wall.obj",
        b"v 0 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n",
    );
    let o = uvonav(&["scene", "info", "--scene", p.to_str().unwrap()]);
    let e = stderr(&o);
    assert!(!o.status.success() && !e.contains("panicked"));
    assert!(e.contains("wall.obj"), "{e}");
}

#[test]
fn a_missing_episode_file_states_the_os_error_once() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("missing.json.gz");
    let o = render_8x8(t.path(), "val/0", &["--episodes", p.to_str().unwrap()]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("missing.json.gz"), "{e}");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
}
