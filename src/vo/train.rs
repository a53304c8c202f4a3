//! `uvonav train-vo`: stage I training. One step takes a batch of triples (t-1, t, t+1), runs
//! CP-Net on the pairs (t-1, t) and (t, t+1) in one batch, warps both neighbours into t with the
//! predicted poses and minimises the reprojection loss (plus, for a distilled run, the error
//! against a teacher's motions from the label-free refinement; or, for the labelled supervised
//! baseline only, the error against the true poses).
//!
//! A run folder holds the resolved config, checkpoints (`model-<step>.safetensors` with the
//! optimiser state beside it, committed by `state.json`, written last), `losses.csv` and
//! `loss.png`. Starting again on the same folder resumes from the last checkpoint.

use super::config::{Supervision, VoConfig};
use super::data::{make_batch, Batch, TrueMotions, VoData};
use super::geometry::{MotionBatch, PixelRays};
use super::loss::{cue_pyramid, reprojection_loss, volume_spread_penalty, LossConfig, Source};
use super::net::{CpNet, NetConfig, PoseOutput};
use super::optim::Optimizer;
use super::teacher::{load_teacher, TeacherMotions};
use crate::dataset::format::write_atomic;
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use sim::rng::Rng;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A fresh network and its parameters.
pub fn build_net(cfg: &NetConfig, dev: &Device) -> Result<(VarMap, CpNet)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    let net = CpNet::new(vb, cfg)?;
    Ok((vm, net))
}

/// Loads weights saved by training (safetensors, f32; or f16 as shipped under `assets/`) into a
/// network built from `cfg`.
pub fn load_net(cfg: &NetConfig, weights: &Path, dev: &Device) -> Result<(VarMap, CpNet)> {
    let (vm, net) = build_net(cfg, dev)?;
    let ctx = || format!("loading VO weights {}", weights.display());
    let file = candle_core::safetensors::load(weights, dev).with_context(ctx)?;
    let vars = vm.data().lock().expect("var map lock");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let t = file.get(name).with_context(|| {
            format!("{}: no tensor '{name}' (another config's weights?)", ctx())
        })?;
        let var = &vars[name];
        if t.dims() != var.dims() {
            bail!(
                "{}: '{name}' is {:?}, the config's network wants {:?} (another config's weights?)",
                ctx(),
                t.dims(),
                var.dims()
            );
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    drop(vars);
    Ok((vm, net))
}

/// Writes the network's parameters as f16 safetensors: half the size of training's f32
/// checkpoints, for the weights shipped under `assets/` (`load_net` reads both).
pub fn save_f16(vm: &VarMap, path: &Path) -> Result<()> {
    let vars = vm.data().lock().expect("var map lock");
    let mut map = std::collections::HashMap::new();
    for (name, var) in vars.iter() {
        map.insert(name.clone(), var.as_tensor().to_dtype(DType::F16)?);
    }
    candle_core::safetensors::save(&map, path)
        .with_context(|| format!("writing {}", path.display()))
}

/// What one step measured besides the loss.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    pub loss: f32,
    pub valid_fraction: f32,
    pub automasked_fraction: f32,
    /// The distilled run's loss against its teacher's motions (0 otherwise).
    pub distill_loss: f32,
}

/// Two-hot targets (rows, bins): each value split linearly between its two neighbouring bin
/// centres (values outside the range go to the end bin).
fn two_hot(
    bins: &super::net::Bins,
    values: impl Iterator<Item = f32>,
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let n = bins.n.max(2);
    let step = bins.step();
    let mut v = Vec::new();
    let mut rows = 0;
    for x in values {
        let pos = ((x - bins.lo) / step).clamp(0.0, (n - 1) as f32);
        let i = (pos.floor() as usize).min(n - 2);
        let f = pos - i as f32;
        let mut row = vec![0f32; n];
        row[i] = 1.0 - f;
        row[i + 1] = f;
        v.extend(row);
        rows += 1;
    }
    Ok(Tensor::from_vec(v, (rows, n), dev)?.to_dtype(dtype)?)
}

/// The loss of one batch (before backward).
pub fn step_loss(
    net: &CpNet,
    batch: &Batch,
    rays: &[PixelRays],
    loss_cfg: &LossConfig,
    supervision: Supervision,
    tie_noise: &Tensor,
) -> Result<(Tensor, StepStats)> {
    let out = net.forward(&batch.input)?;
    match supervision {
        Supervision::Photometric => photometric_loss(net, &out, batch, rays, loss_cfg, tie_noise),
        Supervision::Distilled => {
            let Some((a, c)) = &batch.teacher_motions else {
                bail!("a distilled run needs teacher motions for every batch (train.teacher)");
            };
            let (photo, mut stats) = photometric_loss(net, &out, batch, rays, loss_cfg, tie_noise)?;
            let labels = label_loss(net, &out, a, c, loss_cfg.label_l1, batch.mid.device())?;
            stats.distill_loss = labels.to_dtype(DType::F32)?.to_scalar::<f32>()?;
            Ok(((photo + (labels * loss_cfg.distill)?)?, stats))
        }
        Supervision::SupervisedBaseline => {
            let Some((a, c)) = &batch.true_motions else {
                bail!("the supervised baseline needs the dataset's pose files");
            };
            let loss = label_loss(net, &out, a, c, loss_cfg.label_l1, batch.mid.device())?;
            let stats = StepStats {
                loss: loss.to_dtype(DType::F32)?.to_scalar::<f32>()?,
                valid_fraction: 1.0,
                automasked_fraction: 0.0,
                distill_loss: 0.0,
            };
            Ok((loss, stats))
        }
    }
}

/// The reprojection loss of the network's poses over the loss pyramid, plus the LM volumes'
/// spread penalty when configured. Its stats' `loss` is the reprojection loss alone.
fn photometric_loss(
    net: &CpNet,
    out: &PoseOutput,
    batch: &Batch,
    rays: &[PixelRays],
    loss_cfg: &LossConfig,
    tie_noise: &Tensor,
) -> Result<(Tensor, StepStats)> {
    let b = batch.mid.dim(0)?;
    let part = |t: &Tensor, start: usize| t.narrow(0, start, b);
    let half = |start: usize| -> candle_core::Result<MotionBatch> {
        Ok(MotionBatch {
            dx: part(&out.motion.dx, start)?,
            dz: part(&out.motion.dz, start)?,
            dyaw: part(&out.motion.dyaw, start)?,
        })
    };
    // (t-1 -> t) is t's pose in t-1's frame; the source t-1 in t's frame is its inverse.
    let (prev_to_mid, mid_to_next) = (half(0)?, half(b)?);
    let (inv_prev, next) = (prev_to_mid.inverse()?, mid_to_next);
    let levels = rays.len().min(loss_cfg.scales.max(1));
    let pyr = |t: &Tensor| cue_pyramid(t, levels);
    let (prev, mid, nextc) = (pyr(&batch.prev)?, pyr(&batch.mid)?, pyr(&batch.next)?);
    let mut total: Option<Tensor> = None;
    let mut stats = StepStats::default();
    for l in 0..mid.len() {
        let sources = [
            Source {
                cues: &prev[l],
                pose_in_target: inv_prev.clone(),
            },
            Source {
                cues: &nextc[l],
                pose_in_target: next.clone(),
            },
        ];
        let (_, _, h, w) = mid[l].dims4()?;
        let noise_l = if l == 0 {
            tie_noise.clone()
        } else {
            tie_noise.narrow(2, 0, h)?.narrow(3, 0, w)?.contiguous()?
        };
        let out = reprojection_loss(&rays[l], &mid[l], &sources, loss_cfg, &noise_l)?;
        if l == 0 {
            stats.valid_fraction = out.valid_fraction;
            stats.automasked_fraction = out.automasked_fraction;
        }
        total = Some(match total {
            None => out.loss,
            Some(t) => (t + out.loss)?,
        });
    }
    let loss = (total.expect("at least one level") / mid.len() as f64)?;
    // The logged loss is the reprojection loss alone, comparable across runs with and
    // without the volume floor.
    stats.loss = loss.to_dtype(DType::F32)?.to_scalar::<f32>()?;
    let loss = match &out.logits {
        Some(logits)
            if loss_cfg.volume_std_weight > 0.0
                && (loss_cfg.volume_std_floor_bins > 0.0
                    || loss_cfg.volume_std_ceiling_bins > 0.0) =>
        {
            let spread = volume_spread_penalty(
                logits,
                &net.cfg.bins,
                loss_cfg.volume_std_floor_bins,
                loss_cfg.volume_std_ceiling_bins,
                loss_cfg.volume_std_weight,
            )?;
            (loss + spread)?
        }
        _ => loss,
    };
    Ok((loss, stats))
}

/// The loss of the network's poses against given motions of (t-1 -> t) and (t -> t+1): the true
/// ones (supervised baseline) or a teacher's (distilled). L1 on each component; CP-Net's heads
/// add a cross-entropy over their bins.
fn label_loss(
    net: &CpNet,
    out: &PoseOutput,
    prev: &[[f32; 3]],
    next: &[[f32; 3]],
    l1_weight: f64,
    dev: &Device,
) -> Result<Tensor> {
    let rows = [prev, next].concat();
    let truth = MotionBatch::from_rows(&rows, out.motion.dx.dtype(), dev)?;
    let l1 = |p: &Tensor, t: &Tensor| (p - t)?.abs()?.mean_all();
    let m = &out.motion;
    let l1_sum = (((l1(&m.dx, &truth.dx)? + l1(&m.dz, &truth.dz)?)? + l1(&m.dyaw, &truth.dyaw)?)?
        * l1_weight)?;
    // CP-Net's heads are trained as classifiers over their bins: cross-entropy against a
    // two-hot target (the value split between its two neighbouring bins), plus the L1 of the
    // expectation. L1 alone collapses: it first pulls every expectation to the median motion,
    // the softmax saturates on one bin there, and its gradient p_i (v_i - E) vanishes before
    // the heads learn to tell the actions apart.
    let Some(logits) = &out.logits else {
        return Ok(l1_sum);
    };
    let bins = &net.cfg.bins;
    let mut ce = l1_sum;
    for (comp, (bin, lg)) in [&bins.lateral, &bins.forward, &bins.yaw]
        .into_iter()
        .zip(logits)
        .enumerate()
    {
        let target = two_hot(bin, rows.iter().map(|r| r[comp]), lg.dtype(), dev)?;
        let shifted = lg.broadcast_sub(&lg.max_keepdim(1)?.detach())?;
        let log_p = shifted.broadcast_sub(&shifted.exp()?.sum_keepdim(1)?.log()?)?;
        let term = (target * log_p)?.sum(1)?.mean_all()?.neg()?;
        ce = (ce + term)?;
    }
    Ok(ce)
}

/// A batch's teacher motions of (t-1 -> t) and (t -> t+1), from a table per frame.
fn teacher_rows(t: &TeacherMotions, triples: &[usize]) -> Result<TrueMotions> {
    let get = |f: usize| {
        t.get(f)
            .copied()
            .flatten()
            .ok_or_else(|| anyhow::anyhow!("no teacher motion into frame {f}"))
    };
    Ok((
        triples.iter().map(|&m| get(m)).collect::<Result<_>>()?,
        triples.iter().map(|&m| get(m + 1)).collect::<Result<_>>()?,
    ))
}

/// The rays of each level of the loss pyramid (see `loss::cue_pyramid`).
pub fn pyramid_rays(
    w: usize,
    h: usize,
    hfov_deg: f32,
    scales: usize,
    dev: &Device,
) -> Result<Vec<PixelRays>> {
    let mut out = Vec::new();
    let (mut w, mut h) = (w, h);
    for l in 0..scales.max(1) {
        if l > 0 && (h < 8 || w < 8) {
            break;
        }
        out.push(PixelRays::new(w, h, hfov_deg, DType::F32, dev)?);
        (w, h) = (w / 2, h / 2);
    }
    Ok(out)
}

/// Uniform noise in [0, 1e-5) for the auto-masking tie break, from the step's own stream.
pub fn tie_noise(
    seed: u64,
    step: u64,
    b: usize,
    h: usize,
    w: usize,
    dev: &Device,
) -> Result<Tensor> {
    let mut rng = Rng::derive(seed ^ 0x7469_6573, step);
    let v: Vec<f32> = (0..b * h * w)
        .map(|_| (rng.uniform() * 1e-5) as f32)
        .collect();
    Ok(Tensor::from_vec(v, (b, 1, h, w), dev)?)
}

/// The committed progress of a run.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunState {
    pub epoch: usize,
    /// Steps done inside `epoch`.
    pub step_in_epoch: usize,
    pub global_step: u64,
    pub samples: u64,
    pub elapsed_s: f64,
    pub model_file: String,
    pub optim_file: String,
    pub last_loss: f32,
}

/// Options of one invocation (not part of the run's config).
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop after this many steps in this invocation (the run stays resumable).
    pub max_steps: Option<u64>,
    pub quiet: bool,
}

pub struct RunSummary {
    pub state: RunState,
    pub finished: bool,
    pub out: PathBuf,
}

const CSV_HEADER: &str =
    "step,epoch,loss,valid_fraction,automasked_fraction,lr,samples_per_s,distill_loss";

/// The triples of `epoch` in their shuffled order (deterministic from the seed).
fn epoch_order(n: usize, cfg: &VoConfig, epoch: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    let mut rng = Rng::derive(cfg.train.seed, 1_000 + epoch as u64);
    for i in (1..n).rev() {
        idx.swap(i, rng.below(i + 1));
    }
    idx.truncate(cfg.train.samples_per_epoch.unwrap_or(n).min(n));
    idx
}

fn lr_at(cfg: &VoConfig, epoch: usize) -> f64 {
    let t = &cfg.train;
    if epoch + t.lr_decay_last_epochs >= t.epochs && t.lr_decay_last_epochs > 0 {
        t.lr * t.lr_decay
    } else {
        t.lr
    }
}

/// Trains (or resumes) the run `cfg` describes.
pub fn run(cfg: &VoConfig, opts: &RunOptions) -> Result<RunSummary> {
    let out = cfg.out.clone();
    std::fs::create_dir_all(&out)
        .with_context(|| format!("creating run folder {}", out.display()))?;
    let cfg_path = out.join("config.toml");
    let state_path = out.join("state.json");
    let resolved = cfg.to_toml();
    let previous: Option<RunState> = if state_path.exists() {
        let old = VoConfig::load(&cfg_path)?;
        if &old != cfg {
            bail!(
                "{} holds a run with a different config ({}); use another `out` or delete the folder",
                out.display(),
                cfg_path.display()
            );
        }
        let s = std::fs::read_to_string(&state_path)?;
        Some(
            serde_json::from_str(&s)
                .with_context(|| format!("parsing {}", state_path.display()))?,
        )
    } else {
        write_atomic(&cfg_path, resolved.as_bytes())?;
        None
    };

    let dev = Device::Cpu;
    let with_poses = cfg.train.supervision == Supervision::SupervisedBaseline;
    let t0 = Instant::now();
    let data = VoData::load(&cfg.dataset, with_poses, cfg.train.max_chunks)?;
    anyhow::ensure!(
        !data.triples.is_empty(),
        "dataset {} has no frame triples (t-1, t, t+1)",
        cfg.dataset.display()
    );
    if !opts.quiet {
        eprintln!(
            "train-vo: {} triples of {}x{} from {} in {:.1} s; supervision {}",
            data.triples.len(),
            data.width,
            data.height,
            cfg.dataset.display(),
            t0.elapsed().as_secs_f64(),
            match cfg.train.supervision {
                Supervision::Photometric => "photometric (no pose labels)",
                Supervision::Distilled => "distilled from a refinement teacher (no pose labels)",
                Supervision::SupervisedBaseline => "SUPERVISED BASELINE (true poses)",
            }
        );
    }
    let teacher = match (cfg.train.supervision, &cfg.train.teacher) {
        (Supervision::Distilled, Some(path)) => Some(load_teacher(path, data.frames.len())?),
        (Supervision::Distilled, None) => bail!(
            "supervision = \"distilled\" needs train.teacher (a file written by `uvonav vo-teacher`)"
        ),
        (_, Some(_)) => bail!("train.teacher is read only with supervision = \"distilled\""),
        (_, None) => None,
    };
    if let Some(t) = &teacher {
        let missing = data
            .triples
            .iter()
            .filter(|&&m| t[m].is_none() || t[m + 1].is_none())
            .count();
        anyhow::ensure!(
            missing == 0,
            "{}: {missing} of {} triples lack teacher motions (finish `uvonav vo-teacher` on this dataset)",
            cfg.train.teacher.as_ref().unwrap().display(),
            data.triples.len()
        );
    }
    let meta = super::eval::WeightsMeta {
        width: data.width,
        height: data.height,
        hfov_deg: data.hfov_deg(),
    };
    write_atomic(
        &out.join("meta.json"),
        serde_json::to_string_pretty(&meta)?.as_bytes(),
    )?;
    let rays = pyramid_rays(
        data.width,
        data.height,
        data.hfov_deg(),
        cfg.loss.scales,
        &dev,
    )?;
    let (vm, net) = build_net(&cfg.model, &dev)?;
    let params: Vec<(String, candle_core::Var)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut opt = Optimizer::new(cfg.train.optimizer, params)?;
    opt.scale_lr(|name| name.starts_with("head_"), cfg.train.head_lr_scale);
    let mut vm = vm;
    let mut state = RunState::default();
    if let Some(s) = previous {
        vm.load(out.join(&s.model_file))
            .with_context(|| format!("resuming from {}", out.join(&s.model_file).display()))?;
        opt.load(&out.join(&s.optim_file))?;
        state = s;
        if !opts.quiet {
            eprintln!(
                "train-vo: resuming at epoch {} step {} (global step {})",
                state.epoch, state.step_in_epoch, state.global_step
            );
        }
    }
    let csv_path = out.join("losses.csv");
    let mut rows = read_csv_rows(&csv_path, state.global_step)?;
    let mut csv = String::new();
    csv.push_str(CSV_HEADER);
    csv.push('\n');
    for r in &rows {
        csv.push_str(&r.line);
        csv.push('\n');
    }
    write_atomic(&csv_path, csv.as_bytes())?;
    let mut csv = std::fs::OpenOptions::new().append(true).open(&csv_path)?;

    let b = cfg.train.batch;
    let steps_per_epoch = epoch_order(data.triples.len(), cfg, 0).len() / b;
    anyhow::ensure!(
        steps_per_epoch > 0,
        "fewer triples per epoch than one batch of {b}"
    );
    let total_steps = steps_per_epoch * cfg.train.epochs;
    let mut progress = Progress::resumed("steps", total_steps, state.global_step as usize);
    let mut this_call = 0u64;
    let run_start = Instant::now();
    let elapsed_before = state.elapsed_s;
    let mut window = (Instant::now(), 0usize);
    let mut rate = 0.0f64;
    let save = |opt: &Optimizer, state: &mut RunState, rows: &[CsvRow]| {
        let elapsed = elapsed_before + run_start.elapsed().as_secs_f64();
        checkpoint(&out, &vm, opt, state, elapsed, rows)
    };
    while state.epoch < cfg.train.epochs {
        let order = epoch_order(data.triples.len(), cfg, state.epoch);
        let lr = lr_at(cfg, state.epoch);
        while state.step_in_epoch < steps_per_epoch {
            if opts.max_steps.is_some_and(|m| this_call >= m) {
                save(&opt, &mut state, &rows)?;
                if !opts.quiet {
                    progress.finish(state.global_step as usize);
                }
                return Ok(RunSummary {
                    state,
                    finished: false,
                    out,
                });
            }
            let s = state.step_in_epoch;
            let triples: Vec<usize> = order[s * b..(s + 1) * b]
                .iter()
                .map(|&i| data.triples[i])
                .collect();
            let mut batch =
                make_batch(&data, &triples, cfg.model.input, cfg.loss.edge_sigma, &dev)?;
            if let Some(t) = &teacher {
                batch.teacher_motions = Some(teacher_rows(t, &triples)?);
            }
            let noise = tie_noise(
                cfg.train.seed,
                state.global_step,
                b,
                data.height,
                data.width,
                &dev,
            )?;
            let (loss, stats) = step_loss(
                &net,
                &batch,
                &rays,
                &cfg.loss,
                cfg.train.supervision,
                &noise,
            )?;
            if !stats.loss.is_finite() {
                bail!(
                    "loss is {} at step {}; stopping (the last checkpoint is intact)",
                    stats.loss,
                    state.global_step
                );
            }
            opt.backward_step(&loss, lr)?;
            state.step_in_epoch += 1;
            state.global_step += 1;
            state.samples += b as u64;
            state.last_loss = stats.loss;
            this_call += 1;
            window.1 += b;
            let dt = window.0.elapsed().as_secs_f64();
            if dt > 5.0 || rate == 0.0 {
                rate = window.1 as f64 / dt.max(1e-9);
                window = (Instant::now(), 0);
            }
            let line = format!(
                "{},{},{:.6},{:.4},{:.4},{:e},{:.2},{:.6}",
                state.global_step,
                state.epoch,
                stats.loss,
                stats.valid_fraction,
                stats.automasked_fraction,
                lr,
                rate,
                stats.distill_loss
            );
            writeln!(csv, "{line}")?;
            rows.push(CsvRow {
                step: state.global_step,
                loss: stats.loss,
                line,
            });
            if !opts.quiet {
                progress.set_message(format!(
                    "epoch {} | loss {:.4} | {rate:.1} samples/s",
                    state.epoch, stats.loss
                ));
                progress.update(state.global_step as usize);
            }
            if state.global_step % cfg.train.checkpoint_every as u64 == 0 {
                save(&opt, &mut state, &rows)?;
            }
        }
        state.epoch += 1;
        state.step_in_epoch = 0;
        save(&opt, &mut state, &rows)?;
    }
    // The finished weights under a stable name.
    std::fs::copy(out.join(&state.model_file), out.join("model.safetensors"))?;
    if !opts.quiet {
        progress.finish(state.global_step as usize);
    }
    Ok(RunSummary {
        state,
        finished: true,
        out,
    })
}

struct CsvRow {
    step: u64,
    loss: f32,
    line: String,
}

/// The rows of an existing loss CSV up to `upto` (later rows belong to steps a kill undid).
fn read_csv_rows(path: &Path, upto: u64) -> Result<Vec<CsvRow>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(vec![]);
    };
    let mut rows = Vec::new();
    for line in text.lines().skip(1) {
        let mut f = line.split(',');
        let (Some(step), _, Some(loss)) = (f.next(), f.next(), f.next()) else {
            continue;
        };
        let (Ok(step), Ok(loss)) = (step.parse::<u64>(), loss.parse::<f32>()) else {
            continue;
        };
        if step <= upto {
            rows.push(CsvRow {
                step,
                loss,
                line: line.to_string(),
            });
        }
    }
    Ok(rows)
}

fn checkpoint(
    out: &Path,
    vm: &VarMap,
    opt: &Optimizer,
    state: &mut RunState,
    elapsed_s: f64,
    rows: &[CsvRow],
) -> Result<()> {
    let old = (state.model_file.clone(), state.optim_file.clone());
    let model_file = format!("model-{:08}.safetensors", state.global_step);
    let optim_file = format!("optim-{:08}.safetensors", state.global_step);
    if model_file == old.0 {
        // Same weights (an epoch ended right after a checkpoint): only the bookkeeping changed.
        state.elapsed_s = elapsed_s;
        write_atomic(
            &out.join("state.json"),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )?;
        return Ok(());
    }
    let tmp = out.join(format!("{model_file}.tmp"));
    vm.save(&tmp)?;
    std::fs::rename(&tmp, out.join(&model_file))?;
    let tmp = out.join(format!("{optim_file}.tmp"));
    opt.save(&tmp)?;
    std::fs::rename(&tmp, out.join(&optim_file))?;
    state.model_file = model_file;
    state.optim_file = optim_file;
    state.elapsed_s = elapsed_s;
    write_atomic(
        &out.join("state.json"),
        serde_json::to_string_pretty(state)?.as_bytes(),
    )?;
    for f in [old.0, old.1] {
        if !f.is_empty() {
            std::fs::remove_file(out.join(f)).ok();
        }
    }
    let pts: Vec<(f32, f32)> = rows.iter().map(|r| (r.step as f32, r.loss)).collect();
    crate::viz::plot_curve(&pts, 800, 400, &out.join("loss.png")).ok();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vo::net::Bins;

    /// f16 export: `load_net` reads it back into the same network to f16 precision, and weights
    /// of another config (another width) are refused with the parameter's name.
    #[test]
    fn f16_weights_load_back_and_other_configs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = NetConfig {
            width: 8,
            head_channels: 16,
            ..NetConfig::default()
        };
        let (vm, _) = build_net(&cfg, &Device::Cpu).unwrap();
        let path = dir.path().join("m.safetensors");
        save_f16(&vm, &path).unwrap();
        let (back, _) = load_net(&cfg, &path, &Device::Cpu).unwrap();
        let (a, b) = (vm.data().lock().unwrap(), back.data().lock().unwrap());
        assert_eq!(a.len(), b.len());
        for (name, v) in a.iter() {
            let w = &b[name];
            assert_eq!(w.dtype(), DType::F32, "{name}");
            let err = (v.as_tensor() - w.as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let scale = v.as_tensor().abs().unwrap().max_all().unwrap();
            let scale = scale.to_scalar::<f32>().unwrap();
            assert!(err <= scale * 1e-3, "{name}: f16 round trip off by {err}");
        }
        let wider = NetConfig { width: 16, ..cfg };
        let e = load_net(&wider, &path, &Device::Cpu).err().unwrap();
        assert!(format!("{e:#}").contains("another config"), "{e:#}");
    }

    /// `label_l1` scales exactly the L1 of the expectation inside the label loss and leaves the
    /// bins' cross-entropy alone: the loss is affine in the weight, with the plain L1 as slope.
    #[test]
    fn label_l1_weighs_only_the_expectations_l1() {
        let dev = Device::Cpu;
        let cfg = NetConfig {
            width: 8,
            head_channels: 16,
            ..NetConfig::default()
        };
        let (_vm, net) = build_net(&cfg, &dev).unwrap();
        let x = Tensor::rand(0f32, 1.0, (4, cfg.input.channels() * 2, 24, 40), &dev).unwrap();
        let out = net.forward(&x).unwrap();
        let prev = [[0.01f32, -0.24, 0.0], [0.0, 0.0, 0.2]];
        let next = [[-0.02f32, 0.01, -0.21], [0.05, -0.3, 0.01]];
        let at = |w: f64| {
            label_loss(&net, &out, &prev, &next, w, &dev)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let (l0, l1, l3) = (at(0.0), at(1.0), at(3.0));
        let rows = out.motion.to_rows().unwrap();
        let truth = [prev, next].concat();
        let mut plain = 0f64;
        for c in 0..3 {
            let mae: f64 = rows
                .iter()
                .zip(&truth)
                .map(|(r, t)| (r[c] - t[c]).abs() as f64)
                .sum::<f64>()
                / rows.len() as f64;
            plain += mae;
        }
        assert!(l0 > 1.0, "the cross-entropy alone: {l0}");
        assert!(
            ((l1 - l0) - plain).abs() < 1e-5,
            "{l1} - {l0} against {plain}"
        );
        assert!(
            ((l3 - l0) - 3.0 * plain).abs() < 1e-5,
            "{l3} - {l0} against 3 x {plain}"
        );
    }

    /// A two-hot target sums to one and its expectation over the bin centres is the value
    /// itself inside the range (clamped to the end bins outside it).
    #[test]
    fn two_hot_targets_reproduce_their_value() {
        let bins = Bins {
            lo: -0.4,
            hi: 0.05,
            n: 51,
        };
        let vals = [-0.4f32, -0.2513, -0.0001, 0.0, 0.05, 0.3, -1.0];
        let t = two_hot(&bins, vals.iter().copied(), DType::F32, &Device::Cpu).unwrap();
        let rows = t.to_vec2::<f32>().unwrap();
        let centres = bins.values();
        for (v, row) in vals.iter().zip(&rows) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            assert!(row.iter().filter(|&&w| w > 0.0).count() <= 2);
            let e: f32 = row.iter().zip(&centres).map(|(w, c)| w * c).sum();
            let want = v.clamp(bins.lo, bins.hi);
            assert!((e - want).abs() < 1e-5, "{v}: expectation {e}, want {want}");
        }
    }
}
