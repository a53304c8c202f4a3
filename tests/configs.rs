//! Every run config under `configs/` (walked, however many there are) parses, resolves its
//! `base` chain and round-trips: VO configs everywhere but `configs/policy/`, which holds the
//! navigation policy's, and `configs/map/`, the map guide's (checked by `uvonav::mapping`'s
//! tests); the shipped weights' full configs under `assets/` still load.

use std::path::{Path, PathBuf};
use uvonav::vo::config::{Supervision, VoConfig};

fn tomls(dir: &Path, name: &str, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() && (p == root().join("configs/policy") || p == root().join("configs/map")) {
            continue;
        }
        if p.is_dir() {
            tomls(&p, name, out);
        } else if p.extension().is_some_and(|x| x == "toml")
            && (name.is_empty() || p.file_name().is_some_and(|f| f == name))
        {
            out.push(p);
        }
    }
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn every_config_resolves_and_round_trips() {
    let mut paths = Vec::new();
    tomls(&root().join("configs"), "", &mut paths);
    paths.sort();
    assert!(!paths.is_empty());
    let mut outs = std::collections::BTreeMap::new();
    for p in &paths {
        let c = VoConfig::load(p).unwrap_or_else(|e| panic!("{e:#}"));
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        // Only a file named as the baseline may read true poses.
        assert_eq!(
            c.train.supervision == Supervision::SupervisedBaseline,
            name.starts_with("supervised-baseline"),
            "{}",
            p.display()
        );
        // A distilled run names its teacher file (and only a distilled run does).
        assert_eq!(
            c.train.supervision == Supervision::Distilled,
            c.train.teacher.is_some(),
            "{}",
            p.display()
        );
        let again = VoConfig::from_toml(&c.to_toml(), "round trip").unwrap();
        assert_eq!(c, again, "{}", p.display());
        if let Some(other) = outs.insert(c.out.clone(), p.clone()) {
            panic!(
                "{} and {} both write {}",
                other.display(),
                p.display(),
                c.out.display()
            );
        }
    }
    let paper = VoConfig::load(&root().join("configs/paper.toml")).unwrap();
    assert_eq!(
        (paper.model.width, paper.train.batch, paper.train.epochs),
        (64, 32, 20)
    );
}

#[test]
fn shipped_weights_configs_load() {
    let mut paths = Vec::new();
    tomls(&root().join("assets/vo"), "config.toml", &mut paths);
    assert!(!paths.is_empty());
    for p in &paths {
        VoConfig::load(p).unwrap_or_else(|e| panic!("{e:#}"));
    }
}

/// The policy configs: every file parses and validates, round-trips, and names the goal sensor
/// (GPS+compass runs are the oracle and say so; the GPS-free ones fine-tune from weights).
#[test]
fn every_policy_config_loads_and_round_trips() {
    use uvonav::policy::config::{GoalSensor, TrainPolicyConfig};
    let dir = root().join("configs/policy");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let c = TrainPolicyConfig::load(&p).unwrap_or_else(|e| panic!("{e:#}"));
        let again: TrainPolicyConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(c, again, "{}", p.display());
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if c.train.goal_sensor == GoalSensor::GpsCompass {
            assert!(
                name.contains("oracle") || name == "paper.toml",
                "{name}: a GPS+compass run must say it is the oracle"
            );
        } else {
            assert!(
                c.train.vo.is_some() && c.train.init.is_some(),
                "{name}: a GPS-free run names its VO and its initial weights"
            );
        }
        n += 1;
    }
    assert!(
        n >= 2,
        "configs/policy holds paper.toml and oracle-cpu.toml"
    );
    let paper = TrainPolicyConfig::load(&dir.join("paper.toml")).unwrap();
    assert_eq!(
        (
            paper.net.depth_width,
            paper.net.depth_height,
            paper.net.encoder_width,
            paper.net.hidden
        ),
        (341, 192, 32, 512)
    );
}

/// Training's success radius, DD-PPO's `sync_frac`, the collision vector's learning-rate factor,
/// the training noise, the path penalty and the map guide: the standard defaults, the
/// experiments' values, and clear refusals out of range.
#[test]
fn policy_configs_check_the_success_radius_and_sync_frac() {
    use uvonav::policy::config::TrainPolicyConfig;
    let dir = root().join("configs/policy");
    let shipped = TrainPolicyConfig::load(&dir.join("finetune-cpu.toml")).unwrap();
    assert_eq!(shipped.env.success_distance_m, 0.36);
    assert_eq!(shipped.train.sync_frac, 0.6);
    let tight_path = dir.join("finetune-tight-cpu.toml");
    let tight = TrainPolicyConfig::load(&tight_path).unwrap();
    assert_eq!(tight.env.success_distance_m, 0.2);
    // The overlay's `base` is relative to it: the copies below name it by its full path.
    let text = std::fs::read_to_string(&tight_path).unwrap().replace(
        "base = \"finetune-cpu.toml\"",
        &format!("base = {:?}", dir.join("finetune-cpu.toml")),
    );
    let tmp = tempfile::tempdir().unwrap();
    let refused = |from: &str, to: &str| {
        let p = tmp.path().join("c.toml");
        std::fs::write(&p, text.replace(from, to)).unwrap();
        format!("{:#}", TrainPolicyConfig::load(&p).unwrap_err())
    };
    let e = refused("success_distance_m = 0.2", "success_distance_m = 0.5");
    assert!(
        e.contains("env.success_distance_m must be in (0, 0.36]"),
        "{e}"
    );
    let e = refused("seed = 8", "seed = 8\nsync_frac = 0.0");
    assert!(e.contains("train.sync_frac must be in (0, 1]"), "{e}");
    // The collision vector's learning-rate factor: only for a network that has the vector.
    assert_eq!(tight.train.collision_lr_scale, 1.0);
    let e = refused("seed = 8", "seed = 8\ncollision_lr_scale = 10.0");
    assert!(e.contains("the network has no collision input"), "{e}");
    let e = refused("seed = 8", "seed = 8\ncollision_lr_scale = -1.0");
    assert!(
        e.contains("train.collision_lr_scale must be a positive number"),
        "{e}"
    );
    // Training noise is written as `eval --noise` takes it.
    assert_eq!(tight.env.noise, None);
    let e = refused(
        "success_distance_m = 0.2",
        "success_distance_m = 0.2\nnoise = \"kinect\"",
    );
    assert!(e.contains("env.noise: 'kinect'"), "{e}");
    let p = tmp.path().join("c.toml");
    let noisy = "success_distance_m = 0.2\nnoise = \"rgb=0.05,redwood\"";
    std::fs::write(&p, text.replace("success_distance_m = 0.2", noisy)).unwrap();
    let spec = TrainPolicyConfig::load(&p)
        .unwrap()
        .env
        .noise_spec()
        .unwrap();
    assert_eq!((spec.rgb_sigma, spec.redwood), (Some(0.05), true));
    // The path penalty: habitat's reward (0) unless a run asks; never negative.
    assert_eq!(tight.env.path_penalty_per_m, 0.0);
    let path = |name: &str| {
        TrainPolicyConfig::load(&dir.join(name))
            .unwrap()
            .env
            .path_penalty_per_m
    };
    assert_eq!(path("oracle-cpu-path.toml"), 0.25);
    assert_eq!(path("oracle-cpu-path2.toml"), 0.5);
    let e = refused(
        "success_distance_m = 0.2",
        "success_distance_m = 0.2\npath_penalty_per_m = -0.1",
    );
    assert!(
        e.contains("env.path_penalty_per_m must be finite and at least 0"),
        "{e}"
    );
    // The map guide: only where a run asks, and checked as `eval --map-config` checks it.
    assert_eq!(tight.env.map, None);
    let guided = TrainPolicyConfig::load(&dir.join("oracle-cpu-map.toml")).unwrap();
    assert_eq!(guided.env.map, Some(Default::default()));
    let p = tmp.path().join("c.toml");
    std::fs::write(&p, format!("{text}\n[env.map]\nlookahead_m = -1.0\n")).unwrap();
    let e = format!("{:#}", TrainPolicyConfig::load(&p).unwrap_err());
    assert!(
        e.contains("[env.map]: lookahead_m must be a positive"),
        "{e}"
    );
}

/// A policy config may be an overlay on a `base` (as the VO's are): Table II rows 7-9 are row
/// 12's recipe (`finetune-joint-cpu.toml`) with only the VO changed, and an unknown key in an
/// overlay is refused naming both files.
#[test]
fn policy_overlays_change_only_their_keys() {
    use uvonav::policy::config::TrainPolicyConfig;
    let dir = root().join("configs/policy");
    let base = TrainPolicyConfig::load(&dir.join("finetune-joint-cpu.toml")).unwrap();
    for (row, vo) in [
        (
            "table2-7-rgb-rgb-aim-cpu",
            "assets/vo/table2/1-rgb-rgb-regression",
        ),
        (
            "table2-8-rgbd-rgbd-aim-cpu",
            "assets/vo/table2/3-rgbd-rgbd-regression",
        ),
        (
            "table2-9-rgbd-rgbde-aim-cpu",
            "assets/vo/baselines/cpu-regression",
        ),
        (
            "table2-13-rgbde-rgbde-cpnet-aim-cpu",
            "assets/vo/table2/13-rgbde-rgbde-cpnet-distilled",
        ),
    ] {
        let c = TrainPolicyConfig::load(&dir.join(format!("{row}.toml"))).unwrap();
        let mut expected = base.clone();
        let v = expected.train.vo.as_mut().unwrap();
        v.weights = Path::new(vo).join("model.safetensors");
        assert_eq!(c, expected, "{row}");
        assert!(root().join(vo).join("model.safetensors").is_file(), "{vo}");
    }
    // The oracle's fourth run: run 2's PPO again, longer, from the shipped weights.
    let mut expected = TrainPolicyConfig::load(&dir.join("oracle-cpu-ppo.toml")).unwrap();
    expected.train.seed = 4;
    expected.train.init = Some("assets/policy/oracle-cpu/model.safetensors".into());
    expected.phase[0].frames = 614_400;
    let ppo2 = TrainPolicyConfig::load(&dir.join("oracle-cpu-ppo2.toml")).unwrap();
    assert_eq!(ppo2, expected);
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("bad.toml");
    let base_path = dir.join("finetune-joint-cpu.toml");
    std::fs::write(&p, format!("base = {base_path:?}\n[train]\nenvz = 2\n")).unwrap();
    let e = format!("{:#}", TrainPolicyConfig::load(&p).unwrap_err());
    assert!(
        e.contains("envz") && e.contains("bad.toml") && e.contains("finetune-joint-cpu.toml"),
        "{e}"
    );
}

/// `unset`: an overlay drops a table its base has. Table II row 6 (`finetune-emb-cpu.toml`) is
/// the shipped recipe without the AIM; as an overlay it resolves to what its full copy said.
#[test]
fn an_overlay_unsets_the_aim() {
    use uvonav::policy::config::TrainPolicyConfig;
    let dir = root().join("configs/policy");
    let mut expected = TrainPolicyConfig::load(&dir.join("finetune-cpu.toml")).unwrap();
    assert!(expected.net.aim.is_some());
    expected.net.aim = None;
    expected.net.aim_features = 0;
    expected.phase[1].name = "finetune".into();
    let emb = TrainPolicyConfig::load(&dir.join("finetune-emb-cpu.toml")).unwrap();
    assert_eq!(emb, expected);
    assert!(!emb.to_toml().contains("[net.aim"));

    let tmp = tempfile::tempdir().unwrap();
    let base = dir.join("finetune-cpu.toml");
    let overlay = |text: &str| {
        let p = tmp.path().join("c.toml");
        std::fs::write(&p, text).unwrap();
        TrainPolicyConfig::load(&p).map_err(|e| format!("{e:#}"))
    };
    let e = overlay(&format!("base = {base:?}\nunset = [\"net.aimm\"]\n")).unwrap_err();
    assert!(e.contains("net.aimm") && e.contains("no key `aimm`"), "{e}");
    let e = overlay(&format!("base = {base:?}\nunset = \"net.aim\"\n")).unwrap_err();
    assert!(e.contains("array of dotted keys"), "{e}");
    let e = overlay("unset = [\"net.aim\"]\n").unwrap_err();
    assert!(e.contains("needs a `base`"), "{e}");
}

/// `[train.vo] filtered`: the walls' heading weighed by its measured precision (the experiment
/// `eval --heading filtered` runs), only with the walls; the shipped recipe pins it plainly.
#[test]
fn the_filtered_heading_needs_the_walls() {
    use uvonav::policy::config::TrainPolicyConfig;
    use uvonav::vo::heading::HeadingConfig;
    let base = root().join("configs/policy/finetune-cpu.toml");
    let shipped = TrainPolicyConfig::load(&base).unwrap();
    let vo = shipped.train.vo.as_ref().unwrap();
    assert_eq!(vo.heading(), Some(HeadingConfig::default()));
    assert!(!shipped.to_toml().contains("filtered"));
    let tmp = tempfile::tempdir().unwrap();
    let overlay = |keys: &str| {
        let p = tmp.path().join("c.toml");
        std::fs::write(&p, format!("base = {base:?}\n[train.vo]\n{keys}\n")).unwrap();
        TrainPolicyConfig::load(&p)
    };
    let filtered = overlay("filtered = true").unwrap();
    let vo = filtered.train.vo.as_ref().unwrap();
    assert_eq!(vo.heading(), Some(HeadingConfig::filtered()));
    assert_ne!(HeadingConfig::filtered(), HeadingConfig::default());
    let e = format!(
        "{:#}",
        overlay("walls = false\nfiltered = true").unwrap_err()
    );
    assert!(e.contains("needs walls = true"), "{e}");
}
