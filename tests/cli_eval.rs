//! End-to-end tests of `uvonav eval`: the printed line, determinism whatever the batch size,
//! resuming after a kill, pictures, sensor noise and the refusals.

mod common;

use common::{fails_cleanly, uvonav_ok};
use std::path::Path;

fn eval(out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "eval",
        "--agent",
        "expert",
        "--limit",
        "6",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    uvonav_ok(&args)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn the_expert_reaches_the_goal_and_results_do_not_depend_on_the_batch() {
    let t = tempfile::tempdir().unwrap();
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    let stdout = eval(&a, &["--envs", "3", "--pictures", "2"]);
    let line = stdout.lines().next().unwrap();
    assert!(line.starts_with("eval val expert: SR "), "{stdout}");
    assert!(line.ends_with("(6 episodes)"), "{line}");
    let sr: f32 = line["eval val expert: SR ".len()..line.find('%').unwrap()]
        .parse()
        .unwrap();
    assert!(sr >= 80.0, "the expert under LoCoBot noise: {line}");
    eval(&b, &["--envs", "1"]);
    let csv = read(&a.join("episodes.csv"));
    assert_eq!(
        csv,
        read(&b.join("episodes.csv")),
        "batch of 3 and of 1 agree"
    );
    assert_eq!(csv.lines().count(), 7, "a header and six episodes:\n{csv}");
    for row in csv.lines().skip(1) {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f.len(), 10, "{row}");
        let (steps, success, spl): (usize, u8, f32) = (
            f[4].parse().unwrap(),
            f[6].parse().unwrap(),
            f[7].parse().unwrap(),
        );
        assert!(steps > 0 && steps <= 500);
        assert!(
            (0.0..=1.0).contains(&spl) && (success == 1 || spl == 0.0),
            "{row}"
        );
    }
    let report: serde_json::Value = serde_json::from_str(&read(&a.join("report.json"))).unwrap();
    assert_eq!(report["summary"]["episodes"], 6);
    assert!(
        report["settings"].get("weights").is_none(),
        "the expert has no weights: {report}"
    );
    assert!(read(&a.join("row.md")).starts_with("| expert | val | none | "));
    for id in ["0", "1"] {
        let p = a.join("pictures").join(format!("episode-{id}.png"));
        let img = image::open(&p).unwrap().to_rgb8();
        assert!(
            img.pixels().any(|p| p.0 == [220, 40, 40]),
            "the goal is drawn"
        );
        assert!(
            img.pixels().any(|p| p.0 == [30, 60, 220]),
            "the path is drawn"
        );
    }
    assert!(
        !a.join("pictures/episode-2.png").exists(),
        "only --pictures 2"
    );
}

#[test]
fn a_killed_evaluation_resumes_to_the_same_results() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("e");
    eval(&out, &["--noise", "rgb=0.05,redwood"]);
    let full = read(&out.join("episodes.csv"));
    // As if killed after two episodes, in the middle of writing the third row.
    let partial = read(&out.join("partial.csv"));
    let rows: Vec<&str> = partial.lines().take(3).collect();
    let cut = format!("{}\n4,4,val/0,6.1", rows.join("\n"));
    std::fs::write(out.join("partial.csv"), cut).unwrap();
    std::fs::remove_file(out.join("episodes.csv")).unwrap();
    eval(&out, &["--noise", "rgb=0.05,redwood"]);
    assert_eq!(read(&out.join("episodes.csv")), full);
    // Other settings in the same folder are refused, not mixed in.
    fails_cleanly(
        &[
            "eval",
            "--agent",
            "expert",
            "--limit",
            "6",
            "--out",
            out.to_str().unwrap(),
        ],
        &["other settings"],
    );
}

#[test]
fn bad_eval_arguments_fail_cleanly() {
    let t = tempfile::tempdir().unwrap();
    let o = t.path().join("o");
    let o = o.to_str().unwrap();
    for (args, needle) in [
        (vec!["eval", "--noise", "kinect", "--out", o], "kinect"),
        (vec!["eval", "--noise", "rgb=2", "--out", o], "rgb=2"),
        (
            vec!["eval", "--denoise", "bilateral", "--out", o],
            "--noise rgb=SIGMA",
        ),
        (vec!["eval", "--split", "dev", "--out", o], "dev"),
        (
            vec!["eval", "--episodes", "no/such.json.gz", "--out", o],
            "no/such.json.gz",
        ),
        (
            vec!["eval", "--agent", "no/such/policy", "--out", o],
            "no/such/policy",
        ),
    ] {
        fails_cleanly(&args, &[needle]);
    }
}

#[test]
fn vo_episode_drift_prints_its_line_and_is_byte_identical_twice() {
    let t = tempfile::tempdir().unwrap();
    let run = |out: &Path| {
        uvonav_ok(&[
            "eval-vo",
            "--episodes",
            "val",
            "--limit",
            "3",
            "--refine",
            "1",
            "--envs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    let stdout = run(&a);
    let line = stdout
        .lines()
        .find(|l| l.starts_with("vo episode drift: "))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(
        line.contains(" within 0.36 m on ") && line.ends_with("of 3 episodes"),
        "{line}"
    );
    run(&b);
    let csv = |d: &Path| read(&d.join("episodes-val/drift.csv"));
    assert_eq!(csv(&a), csv(&b), "the same seed gives the same drift");
    assert_eq!(csv(&a).lines().count(), 4);
    let worst = std::fs::read_dir(a.join("episodes-val/worst"))
        .unwrap()
        .count();
    assert_eq!(worst, 3, "a picture per episode (fewer than 10)");
    assert!(a.join("episodes-val/tum").read_dir().unwrap().count() == 6);
}

#[test]
fn vo_episode_drift_takes_a_policy_as_driver() {
    let t = tempfile::tempdir().unwrap();
    let stdout = uvonav_ok(&[
        "eval-vo",
        "--episodes",
        "val",
        "--limit",
        "2",
        "--refine",
        "1",
        "--driver",
        "oracle",
        "--out",
        t.path().to_str().unwrap(),
    ]);
    assert!(
        stdout.contains("oracle driving, dead reckoning by VO"),
        "{stdout}"
    );
    let line = stdout
        .lines()
        .find(|l| l.starts_with("vo episode drift: "))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(line.ends_with("of 2 episodes"), "{line}");
    fails_cleanly(
        &["eval-vo", "--episodes", "val", "--driver", "no/such/policy"],
        &["no/such/policy"],
    );
}
