//! Stage I end to end on rendered data: a tiny dataset from the real generator, the reprojection
//! loss against the true motion, its gradient with respect to the pose, identity warps, and
//! unsupervised training with the pose files deleted.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use std::path::{Path, PathBuf};
use uvonav::vo::config::VoConfig;
use uvonav::vo::cues::CueSet;
use uvonav::vo::data::{make_batch, VoData};
use uvonav::vo::geometry::{MotionBatch, PixelRays};
use uvonav::vo::loss::{reprojection_loss, LossConfig, Source};

/// A small rendered dataset (val scenes, 64x48), made once per test process.
fn tiny_dataset() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("uvonav-vo-test-{}", std::process::id()));
        common::val_dataset(&dir, 120, (64, 48), 2);
        dir
    })
    .clone()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// The loss of the (t, t+1) pair of triple `k` with the source pose set to `m`.
fn pair_loss(data: &VoData, k: usize, m: [f32; 3], cfg: &LossConfig) -> f64 {
    let dev = Device::Cpu;
    let batch = make_batch(data, &data.triples[k..k + 1], CueSet::Rgbd, 1.0, &dev).unwrap();
    let rays = PixelRays::new(data.width, data.height, data.hfov_deg(), DType::F32, &dev).unwrap();
    let noise = Tensor::zeros((1, 1, data.height, data.width), DType::F32, &dev).unwrap();
    let src = [Source {
        cues: &batch.next,
        pose_in_target: MotionBatch::from_rows(&[m], DType::F32, &dev).unwrap(),
    }];
    let no_mask = LossConfig {
        automask: false,
        ..cfg.clone()
    };
    scalar(
        &reprojection_loss(&rays, &batch.mid, &src, &no_mask, &noise)
            .unwrap()
            .loss,
    )
}

/// Triples whose second step moved forward or turned by a clear amount.
fn moving_triples(data: &VoData) -> Vec<usize> {
    (0..data.triples.len())
        .filter(|&k| {
            let m = data.true_motion(data.triples[k] + 1).unwrap();
            m[1] < -0.15 || m[2].abs() > 0.15
        })
        .collect()
}

#[test]
fn loss_is_lowest_at_the_true_pose() {
    let data = VoData::load(&tiny_dataset(), true, None).unwrap();
    let cfg = LossConfig::default();
    let ks = moving_triples(&data);
    assert!(ks.len() >= 5, "only {} moving triples", ks.len());
    for &k in ks.iter().take(5) {
        let truth = data.true_motion(data.triples[k] + 1).unwrap();
        let at_truth = pair_loss(&data, k, truth, &cfg);
        // A grid over yaw and forward around the truth (lateral held at its true value).
        let mut best = (f64::INFINITY, 0.0f32, 0.0f32);
        for iy in -6..=6 {
            for iz in -6..=6 {
                let (dyaw, dz) = (iy as f32 * 0.02, iz as f32 * 0.03);
                let l = pair_loss(&data, k, [truth[0], truth[1] + dz, truth[2] + dyaw], &cfg);
                if l < best.0 {
                    best = (l, dyaw, dz);
                }
            }
        }
        assert!(
            best.1.abs() <= 0.021 && best.2.abs() <= 0.031,
            "triple {k}: truth {truth:?} loss {at_truth:.5}, grid minimum {:.5} at offset yaw {} forward {}",
            best.0,
            best.1,
            best.2
        );
        // And the identity (no motion) is clearly worse than the truth.
        assert!(pair_loss(&data, k, [0.0, 0.0, 0.0], &cfg) > at_truth * 1.2);
    }
}

#[test]
fn loss_gradient_wrt_pose_matches_finite_differences() {
    let data = VoData::load(&tiny_dataset(), true, None).unwrap();
    let k = moving_triples(&data)[0];
    let dev = Device::Cpu;
    let batch = make_batch(&data, &data.triples[k..k + 1], CueSet::Rgbd, 1.0, &dev).unwrap();
    let to64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
    let (mid, next) = (to64(&batch.mid), to64(&batch.next));
    let rays = PixelRays::new(data.width, data.height, data.hfov_deg(), DType::F64, &dev).unwrap();
    let noise = Tensor::zeros((1, 1, data.height, data.width), DType::F64, &dev).unwrap();
    let cfg = LossConfig {
        automask: false,
        ..Default::default()
    };
    let truth = data.true_motion(data.triples[k] + 1).unwrap();
    // Evaluate off the optimum so the gradient is not ~0.
    let p0 = [
        truth[0] as f64 + 0.02,
        truth[1] as f64 - 0.03,
        truth[2] as f64 + 0.02,
    ];
    let loss_at = |p: [f64; 3]| -> (Tensor, [Var; 3]) {
        let vars = p.map(|v| Var::from_tensor(&Tensor::new(&[v], &dev).unwrap()).unwrap());
        let m = MotionBatch {
            dx: vars[0].as_tensor().clone(),
            dz: vars[1].as_tensor().clone(),
            dyaw: vars[2].as_tensor().clone(),
        };
        let src = [Source {
            cues: &next,
            pose_in_target: m,
        }];
        (
            reprojection_loss(&rays, &mid, &src, &cfg, &noise)
                .unwrap()
                .loss,
            vars,
        )
    };
    let (l, vars) = loss_at(p0);
    let g = l.backward().unwrap();
    for i in 0..3 {
        let an = scalar(g.get(vars[i].as_tensor()).unwrap());
        let eps = 1e-5;
        let (mut a, mut b) = (p0, p0);
        a[i] += eps;
        b[i] -= eps;
        let num = (scalar(&loss_at(a).0) - scalar(&loss_at(b).0)) / (2.0 * eps);
        // The bilinear kinks and the validity mask make the loss piecewise smooth; at 1e-5 few
        // pixels cross a kink, so the two agree closely.
        assert!(
            (an - num).abs() <= 1e-3 * num.abs().max(1e-2),
            "component {i}: autograd {an} vs finite difference {num}"
        );
    }
}

#[test]
fn identity_pose_warps_a_frame_onto_itself() {
    let data = VoData::load(&tiny_dataset(), false, None).unwrap();
    let dev = Device::Cpu;
    let batch = make_batch(&data, &data.triples[..2], CueSet::Rgbd, 1.0, &dev).unwrap();
    let (b, c, h, w) = batch.mid.dims4().unwrap();
    let rays = PixelRays::new(w, h, data.hfov_deg(), DType::F32, &dev).unwrap();
    let depth = batch
        .mid
        .narrow(1, 3, 1)
        .unwrap()
        .reshape((b, h * w))
        .unwrap();
    let id = MotionBatch::from_rows(&[[0.0; 3], [0.0; 3]], DType::F32, &dev).unwrap();
    let r = uvonav::vo::geometry::reproject(&rays, &depth, &id).unwrap();
    let warped = uvonav::ops::bilinear_sample(&batch.mid, &r.u, &r.v)
        .unwrap()
        .reshape((b, c, h, w))
        .unwrap();
    // Interior pixels with a depth reading are exact (borders too: identity lands on centres).
    let diff = (warped.narrow(2, 1, h - 2).unwrap() - batch.mid.narrow(2, 1, h - 2).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(scalar(&diff) < 1e-5, "max difference {}", scalar(&diff));
}

fn tiny_config(dataset: &Path, out: &Path, supervision: &str) -> VoConfig {
    let text = format!(
        "dataset = {:?}\nout = {:?}\n[model]\ninput = 'rgbd'\nwidth = 8\nhead_channels = 16\n\
         [train]\nsupervision = '{supervision}'\nbatch = 2\nepochs = 2\nlr_decay_last_epochs = 1\n\
         checkpoint_every = 2\nsamples_per_epoch = 6\noptimizer = 'adam'\n",
        dataset.display().to_string(),
        out.display().to_string()
    );
    VoConfig::from_toml(&text, "test").unwrap()
}

/// A copy of the tiny dataset without its pose files, in `dir`.
fn copy_without_poses(dir: &Path) -> PathBuf {
    let ds = dir.join("no-poses");
    std::fs::create_dir_all(&ds).unwrap();
    for e in std::fs::read_dir(tiny_dataset()).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if !name.starts_with("poses-") {
            std::fs::copy(&p, ds.join(&name)).unwrap();
        }
    }
    ds
}

/// Copies the tiny dataset without its pose files: unsupervised training must not need them.
#[test]
fn unsupervised_training_runs_without_pose_files_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_without_poses(tmp.path());
    let out = tmp.path().join("run");
    let cfg = tiny_config(&ds, &out, "photometric");
    let opts = |n| uvonav::vo::train::RunOptions {
        max_steps: n,
        quiet: true,
    };
    // 2 steps, "killed", then resumed to the end: 2 epochs x 3 steps.
    let s = uvonav::vo::train::run(&cfg, &opts(Some(2))).unwrap();
    assert!(!s.finished && s.state.global_step == 2);
    let s = uvonav::vo::train::run(&cfg, &opts(None)).unwrap();
    assert!(s.finished && s.state.global_step == 6, "{:?}", s.state);
    assert!(out.join("model.safetensors").exists() && out.join("loss.png").exists());
    let csv = std::fs::read_to_string(out.join("losses.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7, "{csv}");
    // The supervised baseline on the same copy fails clearly: it needs the poses.
    let e = uvonav::vo::train::run(
        &tiny_config(&ds, &tmp.path().join("sup"), "supervised-baseline"),
        &opts(None),
    )
    .err()
    .unwrap();
    assert!(format!("{e:#}").contains("pose"), "{e:#}");
}

/// Self-distillation without labels: a teacher labels the pose-less copy from a photometric
/// run's weights (its labels beat that network's own estimates against the truth, which only the
/// check here reads), and a distilled run trains on them, still without the pose files.
#[test]
fn distilled_training_runs_on_teacher_motions_without_pose_files() {
    use uvonav::vo::eval::{predict_pairs, trajectories};
    use uvonav::vo::teacher::{label_dataset, load_teacher};
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_without_poses(tmp.path());
    let opts = uvonav::vo::train::RunOptions {
        max_steps: None,
        quiet: true,
    };
    let photo = tiny_config(&ds, &tmp.path().join("photo"), "photometric");
    uvonav::vo::train::run(&photo, &opts).unwrap();
    let dev = Device::Cpu;
    let (_vm, net) = uvonav::vo::model::load_net(
        &photo.model,
        &tmp.path().join("photo/model.safetensors"),
        &dev,
    )
    .unwrap();
    let data = VoData::load(&ds, false, None).unwrap();
    let file = tmp.path().join("teacher.csv");
    let n = label_dataset(&net, &photo, &data, 10, "test", &file, true).unwrap();
    let pairs: Vec<(usize, usize)> = trajectories(&data)
        .into_iter()
        .flat_map(|r| (r.start..r.end - 1).map(|i| (i, i + 1)))
        .collect();
    assert_eq!(n, pairs.len());
    // Labelling again finds nothing left to do and changes nothing.
    let before = std::fs::read_to_string(&file).unwrap();
    assert_eq!(
        label_dataset(&net, &photo, &data, 10, "test", &file, true).unwrap(),
        n
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap(), before);
    let teacher = load_teacher(&file, data.frames.len()).unwrap();
    // The check against the truth (the dataset with its poses; the run never saw them).
    let truth = VoData::load(&tiny_dataset(), true, None).unwrap();
    let (net_est, _) = predict_pairs(&net, &data, &pairs, 16, photo.loss.edge_sigma).unwrap();
    let err = |m: [f32; 3], t: [f32; 3]| ((m[0] - t[0]).powi(2) + (m[1] - t[1]).powi(2)).sqrt();
    let (mut e_teacher, mut e_net) = (0f32, 0f32);
    for (&(_, b), m) in pairs.iter().zip(&net_est) {
        let t = truth.true_motion(b).unwrap();
        e_teacher += err(teacher[b].unwrap(), t);
        e_net += err(*m, t);
    }
    let k = pairs.len() as f32;
    let (e_teacher, e_net) = (100.0 * e_teacher / k, 100.0 * e_net / k);
    eprintln!("per step: teacher {e_teacher:.2} cm, network {e_net:.2} cm ({k} steps)");
    assert!(
        e_teacher < 3.0 && e_teacher < 0.5 * e_net,
        "teacher {e_teacher:.2} cm, network {e_net:.2} cm per step"
    );
    // The distilled run trains on the teacher alone (no pose file) and logs both losses.
    let mut cfg = tiny_config(&ds, &tmp.path().join("distilled"), "distilled");
    let e = uvonav::vo::train::run(&cfg, &opts).err().unwrap();
    assert!(format!("{e:#}").contains("train.teacher"), "{e:#}");
    cfg.train.teacher = Some(file);
    let s = uvonav::vo::train::run(&cfg, &opts).unwrap();
    assert!(s.finished && s.state.last_loss.is_finite());
    let csv = std::fs::read_to_string(tmp.path().join("distilled/losses.csv")).unwrap();
    for row in csv.lines().skip(1) {
        let distill: f32 = row.rsplit(',').next().unwrap().parse().unwrap();
        assert!(distill.is_finite() && distill > 0.0, "{row}");
    }
}

/// The coarse-to-fine refinement (two levels) of moving triple `k`'s first step from the true
/// motion moved by `offset`: (the refined motion, the true motion).
fn refined_from_offset(
    data: &VoData,
    k: usize,
    offset: [f32; 3],
    cfg: &uvonav::vo::refine::RefineConfig,
) -> ([f32; 3], [f32; 3]) {
    let f = data.triples[k];
    let truth = data.true_motion(f + 1).unwrap();
    let start = [
        truth[0] + offset[0],
        truth[1] + offset[1],
        truth[2] + offset[2],
    ];
    let (a, b) = (data.cues(f, 1.0), data.cues(f + 1, 1.0));
    let m = uvonav::vo::refine::pyramid::refine_pose_pyramid(
        &a,
        &b,
        data.width,
        data.height,
        data.hfov_deg(),
        start,
        cfg,
        2,
    );
    (m, truth)
}

/// Test-time refinement from a start 2 cm / 0.03 rad off lands within 1 cm and 0.01 rad of the
/// true motion on rendered pairs (for most steps: textureless views may not constrain it).
#[test]
fn refinement_recovers_the_true_motion_from_a_perturbed_start() {
    use uvonav::vo::refine::RefineConfig;
    let data = VoData::load(&tiny_dataset(), true, None).unwrap();
    let ks = moving_triples(&data);
    let mut good = 0;
    for &k in ks.iter().take(6) {
        let (m, truth) =
            refined_from_offset(&data, k, [0.02, -0.02, 0.03], &RefineConfig::default());
        let t_err = ((m[0] - truth[0]).powi(2) + (m[1] - truth[1]).powi(2)).sqrt();
        let r_err = (m[2] - truth[2]).abs();
        let t0 = (0.02f32 * 0.02 * 2.0).sqrt();
        assert!(
            t_err <= t0 + 1e-4 && r_err <= 0.03 + 1e-4,
            "refinement made step {k} worse: {m:?} vs {truth:?}"
        );
        if t_err < 0.01 && r_err < 0.01 {
            good += 1;
        }
    }
    assert!(
        good >= 4,
        "only {good} of 6 steps refined to within 1 cm and 0.01 rad"
    );
}

/// A turn read the wrong way (the network's typical gross error) is outside the single-start
/// basin; the multi-hypothesis refinement recovers it from the action space's starts, on the
/// photometric cost alone, and keeps the pose inside the bins' range.
#[test]
fn multistart_refinement_recovers_a_turn_read_the_wrong_way() {
    use uvonav::vo::refine::pyramid::{action_space_starts, refine_pose_multistart};
    use uvonav::vo::refine::RefineConfig;
    let data = VoData::load(&tiny_dataset(), true, None).unwrap();
    let turns: Vec<usize> = (0..data.triples.len())
        .filter(|&k| {
            let m = data.true_motion(data.triples[k] + 1).unwrap();
            m[2].abs() > 0.15
        })
        .take(6)
        .collect();
    assert!(turns.len() >= 3, "only {} turns", turns.len());
    let bounds = [[-0.25, 0.25], [-0.40, 0.05], [-0.40, 0.40]];
    let cfg = RefineConfig {
        bounds: Some(bounds),
        ..Default::default()
    };
    let env = sim::env::EnvConfig::default();
    let starts = action_space_starts(env.forward_step_m, env.turn_step_rad);
    let mut good = 0;
    for &k in &turns {
        let f = data.triples[k];
        let truth = data.true_motion(f + 1).unwrap();
        let wrong = [0.0, 0.0, -truth[2]];
        let (a, b) = (data.cues(f, 1.0), data.cues(f + 1, 1.0));
        let m = refine_pose_multistart(
            &a,
            &b,
            data.width,
            data.height,
            data.hfov_deg(),
            wrong,
            &starts,
            &cfg,
            3,
        );
        for p in 0..3 {
            assert!(
                (bounds[p][0]..=bounds[p][1]).contains(&m[p]),
                "{m:?} leaves the bins' range"
            );
        }
        let t_err = ((m[0] - truth[0]).powi(2) + (m[1] - truth[1]).powi(2)).sqrt();
        if t_err < 0.02 && (m[2] - truth[2]).abs() < 0.02 {
            good += 1;
        }
    }
    assert!(
        2 * good >= turns.len(),
        "only {good} of {} wrong-way turns recovered",
        turns.len()
    );
}

/// With the yaw held at the truth (as the walls' heading gives it), the translation-only
/// refinement keeps the yaw exactly and brings a start 3 cm off each way to within 1 cm of
/// the true translation, on most steps.
#[test]
fn refinement_with_the_yaw_held_solves_the_translation_alone() {
    use uvonav::vo::refine::RefineConfig;
    let data = VoData::load(&tiny_dataset(), true, None).unwrap();
    let ks = moving_triples(&data);
    let held = RefineConfig {
        free_yaw: false,
        ..Default::default()
    };
    let (mut good, mut n) = (0, 0);
    for &k in ks.iter().take(6) {
        let (m, truth) = refined_from_offset(&data, k, [0.03, -0.03, 0.0], &held);
        assert_eq!(m[2], truth[2], "step {k}: the held yaw moved");
        let t_err = ((m[0] - truth[0]).powi(2) + (m[1] - truth[1]).powi(2)).sqrt();
        assert!(
            t_err <= 0.03 * 2f32.sqrt() + 1e-4,
            "step {k} got worse: {m:?} vs {truth:?}"
        );
        n += 1;
        if t_err < 0.01 {
            good += 1;
        }
    }
    assert!(
        good >= 4,
        "only {good} of {n} translations refined to within 1 cm"
    );
}
