//! `uvonav train-policy` end to end on a tiny config: a run killed mid-way resumes from its last
//! checkpoint and finishes with every update logged once; its folder then evaluates as an agent
//! (`uvonav eval --agent <folder>`), byte-identical twice with the same seed.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = r#"
[net]
depth_width = 32
depth_height = 24
encoder_width = 8
encoder_groups = 4
compressed_features = 64
visual_features = 24
goal_features = 8
action_features = 8
aim_features = 0
hidden = 16
layers = 2

[env]
split = "train"
episodes_per_scene = 4
scenes = 1
hfov_deg = 70.0

[train]
goal_sensor = "gps-compass"
envs = 2
rollout_steps = 8
gamma = 0.99
gae_lambda = 0.95
adam_eps = 1e-5
seed = 3
checkpoint_every = 1

[[phase]]
name = "bc"
frames = 320
expert_share_start = 1.0
expert_share_end = 0.5
lr = 1e-3
lr_end = 1e-3
[phase.update]
epochs = 1
minibatches = 2
max_grad_norm = 1.0
clip = 0.2
value_coef = 0.5
entropy_coef = 0.0
ppo_weight = 0.0
imitation_weight = 1.0
[phase.replay]
capacity_frames = 64
rollouts_per_update = 2

[[phase]]
name = "ppo"
frames = 320
expert_share_start = 0.0
expert_share_end = 0.0
lr = 2.5e-4
lr_end = 0.0
[phase.update]
epochs = 2
minibatches = 2
max_grad_norm = 0.2
clip = 0.2
value_coef = 0.5
entropy_coef = 0.01
ppo_weight = 1.0
imitation_weight = 0.0
"#;

fn uvonav() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_uvonav"));
    c.env("UVONAV_HOME", env!("CARGO_MANIFEST_DIR"));
    c
}

fn updates_done(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("state.json"))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .and_then(|v| v["updates"].as_u64())
        .unwrap_or(0)
}

#[test]
fn a_killed_run_resumes_and_its_folder_evaluates_deterministically() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, TINY).unwrap();
    let run = tmp.path().join("run");
    let args = |c: &mut Command| {
        c.args(["--quiet", "train-policy", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&run);
    };
    // 40 updates of 16 frames; killed once two checkpoints are committed.
    let mut first = uvonav();
    args(&mut first);
    let mut child = first.stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while updates_done(&run) < 2 {
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before the kill"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let at_kill = updates_done(&run);
    assert!((2..40).contains(&at_kill), "killed at update {at_kill}");

    let mut second = uvonav();
    args(&mut second);
    let out = second.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains(&format!("resuming at update {at_kill}")),
        "{err}"
    );
    assert_eq!(updates_done(&run), 40);
    let csv = std::fs::read_to_string(run.join("train.csv")).unwrap();
    let updates: Vec<u64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(updates, (1..=40).collect::<Vec<_>>(), "every update once");
    for f in [
        "model.safetensors",
        "policy.json",
        "curves.png",
        "phase-bc.safetensors",
        "phase-ppo.safetensors",
        "episodes.json.gz",
    ] {
        assert!(run.join(f).exists(), "{f}");
    }
    // A config that differs from the run's is refused, the run left alone.
    std::fs::write(&cfg, TINY.replace("seed = 3", "seed = 4")).unwrap();
    let mut third = uvonav();
    args(&mut third);
    let out = third.output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("different config"));

    // The run folder as an agent: the same seed gives byte-identical episodes.
    let eval = |name: &str| {
        let o = tmp.path().join(name);
        let out = uvonav()
            .args(["--quiet", "eval", "--agent"])
            .arg(&run)
            .args(["--split", "val", "--limit", "3", "--envs", "2", "--out"])
            .arg(&o)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // A GPS+compass run folder is named for its sensor, not as the shipped oracle.
        assert!(stdout.starts_with("eval val gps-compass: SR "), "{stdout}");
        std::fs::read(o.join("episodes.csv")).unwrap()
    };
    assert_eq!(eval("a"), eval("b"));

    // `finetune` refuses a GPS+compass config, then fine-tunes the run GPS-free: the shipped
    // VO's dead-reckoned goal, the visual encoder frozen; the folder evaluates as `gps-free`.
    std::fs::write(&cfg, TINY).unwrap();
    let out = uvonav()
        .args(["--quiet", "finetune", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("GPS-free"));
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let phases = TINY.find("[[phase]]").unwrap();
    // With a small AIM: the run's weights have none, so it starts fresh and the LSTM's F_a
    // inputs start at zero.
    let aim = r#"
[net.aim]
hidden = 16
action_embedding = 4
collision_embedding = 2
features = 8
place_weight = 0.05
head_weight = 0.05
[net.aim.cells]
place_per_axis = 20
place_extent_m = 25.0
place_sigma_m = 0.5
head_cells = 12
head_kappa = 20.0
"#;
    // The VO the policy is fine-tuned with, copied away from the shipped path, so that its
    // evaluation shows which VO it ran.
    let vo = tmp.path().join("vo");
    std::fs::create_dir(&vo).unwrap();
    for f in ["model.safetensors", "config.toml", "meta.json"] {
        std::fs::copy(root.join("assets/vo/cpu").join(f), vo.join(f)).unwrap();
    }
    let ft = TINY[..phases]
        .replace("goal_sensor = \"gps-compass\"", "goal_sensor = \"vo\"")
        .replace("aim_features = 0", "aim_features = 8")
        .replace("\n[env]", &format!("{aim}\n[env]"))
        + &format!(
            "init = {:?}\n[train.vo]\nweights = {:?}\nrefine = 0\n\n",
            run.join("model.safetensors"),
            vo.join("model.safetensors")
        )
        + r#"[[phase]]
name = "finetune"
frames = 32
expert_share_start = 0.0
expert_share_end = 0.0
lr = 2.5e-4
lr_end = 0.0
[phase.update]
epochs = 2
minibatches = 2
max_grad_norm = 0.5
clip = 0.2
value_coef = 0.5
entropy_coef = 0.01
ppo_weight = 1.0
imitation_weight = 0.0
freeze_visual = true
"#;
    let ft_cfg = tmp.path().join("ft.toml");
    std::fs::write(&ft_cfg, ft).unwrap();
    let ft_run = tmp.path().join("ft");
    let out = uvonav()
        .args(["--quiet", "finetune", "--config"])
        .arg(&ft_cfg)
        .arg("--out")
        .arg(&ft_run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("finetune: 2 updates"));
    let meta = std::fs::read_to_string(ft_run.join("policy.json")).unwrap();
    assert!(meta.contains("\"goal_sensor\": \"vo\""), "{meta}");
    // L_vc was logged: the AIM's two cross-entropies are numbers.
    let csv = std::fs::read_to_string(ft_run.join("train.csv")).unwrap();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    assert_eq!(last.len(), 22, "{csv}");
    for f in &last[20..] {
        assert!(f.parse::<f32>().unwrap().is_finite(), "{csv}");
    }
    let o = tmp.path().join("ft-eval");
    let out = uvonav()
        .args(["--quiet", "eval", "--agent"])
        .arg(&ft_run)
        .args(["--limit", "2", "--envs", "2", "--vo-refine", "0", "--out"])
        .arg(&o)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.starts_with("eval val gps-free: SR "), "{stdout}");
    // With no `--vo`, a fine-tuned policy runs the VO it was fine-tuned with (its policy.json).
    let report = std::fs::read_to_string(o.join("report.json")).unwrap();
    let vo_path = format!("{}", vo.join("model.safetensors").display());
    assert!(report.contains(&vo_path.replace('\\', "\\\\")), "{report}");
    // ... and the report names the weights folder it evaluated.
    let json: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert_eq!(
        json["settings"]["weights"].as_str(),
        Some(ft_run.display().to_string().as_str()),
        "{report}"
    );
}

/// A run with the map guide (`[env.map]`, not the paper's design) trains on the guided goal,
/// records the guide in its `policy.json`, and its folder evaluates with that guide: named
/// `+map`, the guide's settings in the report.
#[test]
fn a_run_with_the_map_guide_records_it_and_evaluates_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("map.toml");
    let phases = TINY.find("[[phase]]").unwrap();
    let ppo = TINY.rfind("[[phase]]").unwrap();
    let text = TINY[..phases].replace("\n[train]", "\n[env.map]\nlookahead_m = 0.75\n\n[train]")
        + &TINY[ppo..].replace("frames = 320", "frames = 32");
    std::fs::write(&cfg, text).unwrap();
    let run = tmp.path().join("run");
    let out = uvonav()
        .args(["--quiet", "train-policy", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("policy.json")).unwrap()).unwrap();
    assert_eq!(meta["map"]["lookahead_m"].as_f64(), Some(0.75), "{meta}");
    let o = tmp.path().join("eval");
    let out = uvonav()
        .args(["--quiet", "eval", "--agent"])
        .arg(&run)
        .args(["--split", "val", "--limit", "2", "--envs", "2", "--out"])
        .arg(&o)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.starts_with("eval val gps-compass+map: SR "),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(o.join("report.json")).unwrap()).unwrap();
    assert_eq!(
        report["settings"]["map"]["lookahead_m"].as_f64(),
        Some(0.75),
        "{report}"
    );
    // `--map-lookahead` without `--map` is refused.
    let out = uvonav()
        .args(["--quiet", "eval", "--agent"])
        .arg(&run)
        .args(["--map-lookahead", "2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

/// `mpirun -np N uvonav train-policy --config CFG --out RUN` (as root, oversubscribed: CI and
/// sessions run as root on 2 cores).
#[cfg(feature = "mpi")]
fn mpirun_train(workers: usize, cfg: &Path, run: &Path) -> std::process::Output {
    Command::new("mpirun")
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .args(["--oversubscribe", "-np", &workers.to_string()])
        .arg(env!("CARGO_BIN_EXE_uvonav"))
        .args(["--quiet", "train-policy", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(run)
        .output()
        .expect("mpirun (apt-get install openmpi-bin libopenmpi-dev)")
}

/// DD-PPO over MPI (built with `--features mpi`; needs OpenMPI's `mpirun`): two workers on this
/// machine train the tiny config, their gradients all-reduced, and end with the same weights
/// (the runner checks and says so); frames count both workers'. That the averaged update equals
/// one update over both workers' data is `rl::update`'s test.
#[cfg(feature = "mpi")]
#[test]
fn two_mpi_workers_train_one_policy() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, TINY).unwrap();
    let run = tmp.path().join("run");
    let out = mpirun_train(2, &cfg, &run);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("2 workers (DD-PPO"), "{stderr}");
    assert!(stderr.contains("the 2 workers' weights agree"), "{stderr}");
    // 640 frames over two workers of 16 frames per update: 20 updates, reported once.
    assert_eq!(
        stdout
            .matches("train-policy: 20 updates, 640 frames")
            .count(),
        1,
        "{stdout}"
    );
    assert_eq!(updates_done(&run), 20);
    assert_eq!(updates_done(&run.join("rank-1")), 20);
    let a = std::fs::read(run.join("model.safetensors")).unwrap();
    let b = std::fs::read(run.join("rank-1/model.safetensors")).unwrap();
    assert_eq!(a, b, "both workers saved the same weights");
}

/// A group of three workers seen from worker 0, where the other two have always finished
/// their rollouts already (and hold the same gradients as worker 0: the mean is worker 0's).
struct AlwaysLast;

impl uvonav::rl::dist::Comm for AlwaysLast {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        3
    }
    fn all_reduce_mean(&self, _buf: &mut [f32]) -> anyhow::Result<()> {
        Ok(())
    }
    fn broadcast_from_first(&self, _buf: &mut [f32]) -> anyhow::Result<()> {
        Ok(())
    }
    fn sum_u64(&self, x: u64) -> anyhow::Result<u64> {
        // Worker 0's own count (what the others add is not simulated).
        Ok(x)
    }
    fn announce_done(&self, _round: u64) -> anyhow::Result<()> {
        Ok(())
    }
    fn others_done(&self, _round: u64) -> anyhow::Result<usize> {
        Ok(2)
    }
    fn finish_round(&self, _round: u64) -> anyhow::Result<()> {
        Ok(())
    }
}

/// DD-PPO's pre-emption through the whole runner: a worker that is always the last of three
/// cuts every rollout at a quarter (2 of 8 steps), learns from the cut rollouts (GAE, PPO, and
/// imitation with a replay that keeps whole rollouts only) and counts the frames it collected.
#[test]
fn a_straggler_cuts_its_rollouts_at_a_quarter() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    let tiny = TINY
        .replace("frames = 320", "frames = 64")
        .replace("seed = 3", "seed = 3\nsync_frac = 0.6");
    std::fs::write(&cfg, tiny).unwrap();
    let cfg = uvonav::policy::config::TrainPolicyConfig::load(&cfg).unwrap();
    let run = tmp.path().join("run");
    let state = uvonav::rl::runner::train_with(&cfg, &run, &AlwaysLast).unwrap();
    // 128 frames in updates of 2 environments x 2 steps.
    assert_eq!((state.frames, state.updates), (128, 32));
    assert_eq!(updates_done(&run), 32);
}

/// Three MPI workers, where DD-PPO's pre-emption can cut a straggler's rollout (two of three
/// done is above 60%; with two workers it never is): however the cuts fall, the workers end
/// with the same weights, say how many rollouts were cut, and count only the frames collected.
#[cfg(feature = "mpi")]
#[test]
fn three_mpi_workers_preempt_stragglers_and_agree() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, TINY).unwrap();
    let run = tmp.path().join("run");
    let out = mpirun_train(3, &cfg, &run);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("the 3 workers' weights agree"), "{stderr}");
    let cut_line = stderr
        .lines()
        .find(|l| l.contains("rollouts cut short by DD-PPO's pre-emption"))
        .unwrap_or_else(|| panic!("{stderr}"));
    let words: Vec<&str> = cut_line.split_whitespace().collect();
    let (cut, rollouts): (u64, u64) = (words[1].parse().unwrap(), words[3].parse().unwrap());
    assert!(cut <= rollouts, "{cut_line}");
    let updates = updates_done(&run);
    assert_eq!(rollouts, 3 * updates, "{cut_line}");
    // Each update collects 16 frames per worker, fewer where a rollout was cut (4 frames at
    // least: a quarter of 8 steps x 2 environments); the run stops at 640 frames or more.
    let frames: u64 = std::fs::read_to_string(run.join("state.json"))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .and_then(|v| v["frames"].as_u64())
        .unwrap();
    assert!(
        frames >= 640 && frames <= 48 * updates,
        "{frames} frames in {updates} updates"
    );
    assert!(
        frames >= 48 * updates - 12 * cut,
        "{frames} frames, {cut} cut"
    );
    let a = std::fs::read(run.join("model.safetensors")).unwrap();
    for r in 1..3 {
        let b = std::fs::read(run.join(format!("rank-{r}/model.safetensors"))).unwrap();
        assert_eq!(a, b, "worker {r} saved the same weights as worker 0");
    }
    assert!(stdout.contains("train-policy: "), "{stdout}");
}
