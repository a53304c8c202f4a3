//! The shipped GPS+compass oracle (`assets/policy/oracle-cpu/`) loads, is labelled as the
//! baseline it is, stays compact, and runs as `uvonav eval --agent oracle`; the shipped GPS-free
//! agent (`assets/policy/gps-free-cpu/`) reads the VO's goal, holds an AIM and is `uvonav eval`'s
//! default.

use std::path::Path;
use std::process::Command;

#[test]
fn the_shipped_oracle_loads_and_evaluates() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/policy/oracle-cpu");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(
        meta["goal_sensor"], "gps-compass",
        "the oracle reads GPS+compass"
    );
    let size = std::fs::metadata(dir.join("model.safetensors"))
        .unwrap()
        .len();
    assert!(size < 20 << 20, "{size} bytes");
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_uvonav"))
        .env("UVONAV_HOME", env!("CARGO_MANIFEST_DIR"))
        .args([
            "--quiet",
            "eval",
            "--agent",
            "oracle",
            "--limit",
            "2",
            "--deterministic",
        ])
        .arg("--out")
        .arg(tmp.path().join("o"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("eval val oracle: SR "), "{stdout}");
}

#[test]
fn the_shipped_gps_free_agent_is_the_default_and_reads_the_vo() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/policy/gps-free-cpu");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(meta["goal_sensor"], "vo", "GPS-free: the VO's goal");
    assert_eq!(meta["net"]["aim_features"], 32, "the AIM feeds the policy");
    let size = std::fs::metadata(dir.join("model.safetensors"))
        .unwrap()
        .len();
    assert!(size < 20 << 20, "{size} bytes");
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_uvonav"))
        .env("UVONAV_HOME", env!("CARGO_MANIFEST_DIR"))
        .args(["--quiet", "eval", "--limit", "2", "--vo-refine", "0"])
        .arg("--out")
        .arg(tmp.path().join("g"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("eval val gps-free: SR "), "{stdout}");
}
