//! The shipped GPS+compass oracle (`assets/policy/oracle-cpu-tight/`, run 7, the start of the
//! shipped GPS-free agent) and its run 5 (`assets/policy/oracle-cpu-collision/`) load, are
//! labelled as the baseline they are, read the collision bit and stay compact; run 7 runs as
//! `uvonav eval --agent oracle`; the oracle before them (`assets/policy/oracle-cpu/`, the start of the Table II runs)
//! stays compact and runs as `--agent dropin`; the shipped GPS-free
//! agent (`assets/policy/gps-free-cpu/`) reads the VO's goal, holds an AIM and is `uvonav eval`'s
//! default.

mod common;

use common::uvonav_ok;
use std::path::Path;

/// The `policy.json` of the shipped policy `name` (under `assets/policy/`), whose weights stay
/// well under 20 MB.
fn shipped(name: &str) -> serde_json::Value {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets/policy")
        .join(name);
    let size = std::fs::metadata(dir.join("model.safetensors"))
        .unwrap()
        .len();
    assert!(size < 20 << 20, "{name}: {size} bytes");
    serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap()
}

/// `uvonav --quiet eval ARGS --out OUT`'s stdout.
fn eval(args: &[&str], out: &Path) -> String {
    let mut all = vec!["--quiet", "eval"];
    all.extend_from_slice(args);
    all.extend(["--out", out.to_str().unwrap()]);
    uvonav_ok(&all)
}

#[test]
fn the_shipped_oracle_loads_and_evaluates() {
    // The shipped oracle (run 7, the start of the shipped GPS-free agent) and its run 5.
    for name in ["oracle-cpu-tight", "oracle-cpu-collision"] {
        let meta = shipped(name);
        assert_eq!(
            meta["goal_sensor"], "gps-compass",
            "{name}: the oracle reads GPS+compass"
        );
        assert_eq!(
            meta["net"]["collision_input"], true,
            "{name}: and its collision bit"
        );
    }
    assert_eq!(shipped("oracle-cpu")["goal_sensor"], "gps-compass");
    let tmp = tempfile::tempdir().unwrap();
    let stdout = eval(
        &["--agent", "oracle", "--limit", "2", "--deterministic"],
        &tmp.path().join("o"),
    );
    assert!(stdout.starts_with("eval val oracle: SR "), "{stdout}");
    // `--agent oracle` is run 7's folder: the same episodes, step for step.
    let folder = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/policy/oracle-cpu-tight");
    eval(
        &[
            "--agent",
            folder.to_str().unwrap(),
            "--limit",
            "2",
            "--deterministic",
        ],
        &tmp.path().join("f"),
    );
    let csv = |d: &str| std::fs::read_to_string(tmp.path().join(d).join("episodes.csv")).unwrap();
    assert_eq!(csv("o"), csv("f"));
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("o").join("report.json")).unwrap(),
    )
    .unwrap();
    let weights = report["settings"]["weights"].as_str().unwrap_or_default();
    assert!(
        weights.ends_with("assets/policy/oracle-cpu-tight"),
        "the report names the folder: {report}"
    );
    let stdout = eval(
        &[
            "--agent",
            "dropin",
            "--vo-refine",
            "0",
            "--limit",
            "1",
            "--deterministic",
        ],
        &tmp.path().join("d"),
    );
    assert!(stdout.starts_with("eval val dropin: SR "), "{stdout}");
}

#[test]
fn the_shipped_gps_free_agent_is_the_default_and_reads_the_vo() {
    let meta = shipped("gps-free-cpu");
    assert_eq!(meta["goal_sensor"], "vo", "GPS-free: the VO's goal");
    assert_eq!(meta["net"]["aim_features"], 32, "the AIM feeds the policy");
    assert_eq!(
        meta["net"]["collision_input"], true,
        "fine-tuned from the oracle"
    );
    assert_eq!(
        meta["vo"]["walls"], true,
        "fine-tuned with the VO it runs at evaluation: yaw pinned to the walls"
    );
    let tmp = tempfile::tempdir().unwrap();
    let stdout = eval(&["--limit", "2", "--vo-refine", "0"], &tmp.path().join("g"));
    assert!(stdout.starts_with("eval val gps-free: SR "), "{stdout}");
}
