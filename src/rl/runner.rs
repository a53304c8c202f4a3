//! `uvonav train-policy`'s runner: environments stepped in a batch (one render call per step),
//! the policy acting, the geodesic expert labelling every step, rollouts stored and learned from
//! by [`update`](super::update), the run folder checkpointed and resumed.
//!
//! Each phase of the config mixes the acting policy with the expert (DAgger's beta) and weighs
//! imitation against PPO; `configs/policy/oracle-cpu.toml` runs behaviour cloning, then DAgger,
//! then PPO. The expert reads the true pose (its labels and DAgger's steps); the policy's goal
//! is the GPS+compass one (the labelled oracle) or, for `uvonav finetune`, the VO's
//! dead-reckoned goal (GPS-free). The acting side lives in `rl::actors`.

use super::actors::{Actors, WINDOW};
use super::dist::Comm;
use super::envs::Envs;
use super::gae::{gae, Rollout};
use super::replay::{Replay, ReplayConfig};
use super::run_folder::{
    plot_curves, read_rows, row_line, Finished, Folder, Row, TrainState, CSV_HEADER,
};
use super::storage::RolloutStorage;
use super::update::{update_dist, Targets, UpdateStats};
use crate::eval::episodes::{split_episodes, EpisodeSet};
use crate::eval::Sensors;
use crate::nn::init::SeededVarMap;
use crate::nn::io::named_vars;
use crate::policy::config::{GoalSensor, Phase, PolicyMeta, TrainPolicyConfig};
use crate::policy::vo_goal::VoGoalSensor;
use crate::policy::{PolicyNet, RecurrentState};
use crate::progress::Progress;
use crate::vo::optim::{Optimizer, OptimizerKind};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use sim::env::EnvConfig;
use sim::nav::ShortestPathFollower;
use sim::render::CameraSpec;
use sim::rng::Rng;
use sim::scene::apartment::Split;
use sim::task::episode::{read_episodes, write_episodes, EpisodeFile};
use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// Trains the policy `cfg` describes into the run folder `out` (resuming a run found there).
pub fn train(cfg: &TrainPolicyConfig, out: &Path) -> Result<TrainState> {
    let comm = super::dist::from_env()?;
    train_with(cfg, out, comm.as_ref())
}

/// The training environments' settings from the run's config: the policy camera, and the
/// training-only success radius and path penalty (evaluation keeps habitat's).
fn env_config(cfg: &TrainPolicyConfig) -> EnvConfig {
    let mut camera = CameraSpec::new(cfg.net.depth_width, cfg.net.depth_height);
    camera.hfov_deg = cfg.env.hfov_deg;
    EnvConfig {
        camera,
        success_distance_m: cfg.env.success_distance_m,
        path_penalty_per_m: cfg.env.path_penalty_per_m,
        ..EnvConfig::default()
    }
}

/// [`train`] as one worker of `comm` (DD-PPO, `rl::dist`). Worker 0 owns the run folder
/// `out`; worker r keeps its own checkpoints and log in `out/rank-<r>/`. At the start every
/// worker takes worker 0's weights, optimiser state and progress; each then steps its own
/// environments (its own seeds), and the gradients are averaged every minibatch, so the
/// weights stay the same everywhere (checked at the end). Frames count all workers'.
///
/// Each update: a rollout (`Actors::collect`), its advantages (GAE, bootstrapped from the
/// critic), the PPO / imitation update, the replay's imitation updates where the phase keeps
/// one (`Imitation`), a `train.csv` row (`Log`), and a checkpoint every
/// `checkpoint_every` updates and at each phase's end.
pub fn train_with(cfg: &TrainPolicyConfig, out: &Path, comm: &dyn Comm) -> Result<TrainState> {
    let dev = Device::Cpu;
    let (rank, workers) = (comm.rank(), comm.size());
    let out = if rank == 0 {
        out.to_path_buf()
    } else {
        // Only worker 0 reports progress; the others keep their log in their own folder.
        crate::progress::set_quiet(true);
        super::dist::set_secondary();
        out.join(format!("rank-{rank}"))
    };
    // Worker 0's seeds are the single-worker run's; the others' are derived from them.
    let salt = |x: u64| {
        if rank == 0 {
            x
        } else {
            Rng::derive(x, 0xd15_0000 + rank as u64).next_u64()
        }
    };
    let (folder, resumed) = Folder::open(&out, cfg)?;
    let set = run_episodes(cfg, &folder)?;
    let env_config = env_config(cfg);
    let camera = env_config.camera.clone();
    let meta = PolicyMeta {
        net: cfg.net.clone(),
        goal_sensor: cfg.train.goal_sensor,
        hfov_deg: cfg.env.hfov_deg,
        frames: init_frames(cfg),
        vo: cfg.train.vo.clone(),
        map: cfg.env.map.clone(),
    };
    let (mut model, mut state) = Model::open(cfg, &folder, resumed, &dev)?;
    if workers > 1 {
        model.opt.sync_state(|b| comm.broadcast_from_first(b))?;
        let first = |x: u64| comm.sum_u64(if rank == 0 { x } else { 0 });
        state.updates = first(state.updates)?;
        state.frames = first(state.frames)?;
        state.episodes = first(state.episodes)?;
        if rank == 0 {
            eprintln!(
                "train-policy: {workers} workers (DD-PPO: gradients averaged over them every minibatch)"
            );
        }
    }
    let total = cfg.total_frames();
    let mut log = Log::open(&folder, &state, total)?;
    if cfg.env.success_distance_m != sim::task::measures::SUCCESS_DISTANCE_M && rank == 0 {
        eprintln!(
            "train-policy: success needs a stop within {} m in training (evaluation: {} m)",
            cfg.env.success_distance_m,
            sim::task::measures::SUCCESS_DISTANCE_M
        );
    }
    if cfg.env.path_penalty_per_m > 0.0 && rank == 0 {
        eprintln!(
            "train-policy: {} of reward taken per metre walked in training (evaluation: 0)",
            cfg.env.path_penalty_per_m
        );
    }
    let (n, t_len) = (cfg.train.envs, cfg.train.rollout_steps);
    let px = camera.width * camera.height;
    let sensors = Sensors::new(cfg.env.noise_spec()?, None)?;
    if !sensors.is_clean() && rank == 0 {
        eprintln!("train-policy: sensor noise {} in training", sensors.spec);
    }
    // Environments restart with fresh episodes on resume, drawn from a seed of the update.
    let envs = Envs::new(
        &set,
        env_config,
        n,
        salt(Rng::derive(cfg.train.seed, 0x7a11 + state.updates).next_u64()),
        goal_vo(cfg)?,
        sensors,
    )?
    .with_map_guide(cfg.env.map.clone());
    let mut actors = Actors {
        envs,
        expert: ShortestPathFollower::default(),
        sensor: cfg.train.goal_sensor,
        rec: RecurrentState::zeros(&cfg.net, n, &dev)?,
        done_before: vec![true; n],
        finished: VecDeque::new(),
        hw: (camera.height, camera.width),
        dev: dev.clone(),
    };
    let mut storage = RolloutStorage::new(t_len, n, px);
    if let Some(aim) = &model.net.aim {
        storage = storage.with_aim(aim.place.len());
    }
    let mut imitation = Imitation {
        replay: None,
        replayed: RolloutStorage::new(t_len, n, px),
        announce: rank == 0,
    };
    let run_start = Instant::now();
    let elapsed0 = state.elapsed_s;
    // This worker's rollouts pre-empted in this process's life.
    let (mut cut_rollouts, updates0) = (0u64, state.updates);
    while state.frames < total {
        let (phase, into) = cfg.phase_at(state.frames);
        let share = lerp(phase.expert_share_start, phase.expert_share_end, into);
        let lr = lerp(phase.lr, phase.lr_end, into);
        let mut rng = Rng::new(salt(
            Rng::derive(cfg.train.seed, 0xac7 + state.updates).next_u64(),
        ));
        let rollout_t0 = Instant::now();
        storage.begin(actors.rec.detach(), actors.done_before.clone());
        let updates = state.updates;
        // DD-PPO: a straggler cuts its rollout once enough of the others are done.
        let cut = |len: usize| -> Result<bool> {
            Ok(workers > 1
                && super::dist::preempt(
                    len,
                    t_len,
                    comm.others_done(updates)?,
                    workers,
                    cfg.train.sync_frac,
                ))
        };
        state.episodes += actors.collect(&model.net, &mut storage, share, &mut rng, cut)?;
        comm.announce_done(state.updates)?;
        let len = storage.len;
        cut_rollouts += (len < t_len) as u64;
        let last = actors.bootstrap(&model.net)?;
        let values: Vec<Vec<f32>> = (0..len)
            .map(|t| storage.values[t * n..(t + 1) * n].to_vec())
            .collect();
        let (advantages, returns) = gae(
            &Rollout {
                rewards: &storage.rewards[..len],
                values: &values,
                last_values: &last,
                terminated: &storage.terminated[..len],
                truncated: &storage.truncated[..len],
                truncated_values: &storage.truncated_values[..len],
            },
            cfg.train.gamma,
            cfg.train.gae_lambda,
        );
        let rollout_s = rollout_t0.elapsed().as_secs_f64();
        let update_t0 = Instant::now();
        let stats = update_dist(
            &model.net,
            &mut model.opt,
            lr,
            &phase.update,
            &storage,
            &Targets {
                advantages,
                returns,
            },
            &mut rng,
            &dev,
            comm,
        )?;
        if let Some(rc) = &phase.replay {
            imitation.learn(&mut model, phase, rc, lr, &storage, &mut rng, comm)?;
        }
        let times = (rollout_s, update_t0.elapsed().as_secs_f64());
        comm.finish_round(state.updates)?;
        state.frames += comm.sum_u64((n * len) as u64)?;
        state.updates += 1;
        log.record(&state, phase, (share, lr), &actors.finished, &stats, times)?;
        let phase_over = state.frames >= total || cfg.phase_at(state.frames).0.name != phase.name;
        if phase_over {
            // Each phase's final weights stay (the checkpoints replace each other).
            let keep = folder.dir.join(format!("phase-{}.safetensors", phase.name));
            model.vm.save(&keep)?;
        }
        if phase_over || state.updates % cfg.train.checkpoint_every as u64 == 0 {
            state.elapsed_s = elapsed0 + run_start.elapsed().as_secs_f64();
            folder.checkpoint(&model.vm, &model.opt, &mut state)?;
            let meta = PolicyMeta {
                frames: meta.frames + state.frames,
                ..meta.clone()
            };
            crate::dataset::format::write_atomic(
                &folder.dir.join("policy.json"),
                serde_json::to_string_pretty(&meta)?.as_bytes(),
            )?;
            plot_curves(&log.rows, WINDOW, &folder.dir.join("curves.png")).ok();
        }
    }
    log.progress.finish(state.frames as usize);
    if workers > 1 {
        super::dist::check_workers_agree(&model.vm, comm)?;
        let cut = comm.sum_u64(cut_rollouts)?;
        if rank == 0 {
            eprintln!("train-policy: the {workers} workers' weights agree");
            eprintln!(
                "train-policy: {cut} of {} rollouts cut short by DD-PPO's pre-emption (sync_frac {})",
                (state.updates - updates0) * workers as u64,
                cfg.train.sync_frac
            );
        }
    }
    std::fs::copy(
        folder.dir.join(&state.model_file),
        folder.dir.join("model.safetensors"),
    )?;
    Ok(state)
}

/// The run's training episodes. They are kept in the run folder: a resumed run reads them back
/// instead of sampling again (minutes for the whole train split).
fn run_episodes(cfg: &TrainPolicyConfig, folder: &Folder) -> Result<EpisodeSet> {
    let split = match cfg.env.split.as_str() {
        "train" => Split::Train,
        "val" => Split::Val,
        "test" => Split::Test,
        other => bail!("env.split = '{other}': one of train, val, test"),
    };
    let t0 = Instant::now();
    let ep_path = folder.dir.join("episodes.json.gz");
    let origin = format!("the {} split", cfg.env.split);
    let set = if ep_path.exists() {
        EpisodeSet::new(read_episodes(&ep_path)?.episodes, false, &origin)?
    } else {
        eprintln!(
            "train-policy: sampling {} episodes per scene in the {} split ...",
            cfg.env.episodes_per_scene, cfg.env.split
        );
        let episodes = split_episodes(
            split,
            cfg.env.episodes_per_scene,
            cfg.train.seed,
            cfg.env.scenes,
        )?;
        write_episodes(
            &ep_path,
            &EpisodeFile {
                episodes: episodes.clone(),
            },
        )?;
        EpisodeSet::sampled(episodes, false, &origin)?
    };
    eprintln!(
        "train-policy: {} episodes in {} scenes ready in {:.0} s",
        set.episodes.len(),
        set.scenes.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(set)
}

/// Frames the initial weights had already seen (their run's `policy.json`, when beside them).
fn init_frames(cfg: &TrainPolicyConfig) -> u64 {
    cfg.train
        .init
        .as_ref()
        .and_then(|p| {
            crate::paths::resolve(p)
                .parent()
                .map(|d| d.join("policy.json"))
        })
        .and_then(|p| PolicyMeta::load(&p).ok())
        .map_or(0, |m| m.frames)
}

/// The GPS-free goal sensor of a `goal_sensor = "vo"` run (None for GPS+compass).
fn goal_vo(cfg: &TrainPolicyConfig) -> Result<Option<VoGoalSensor>> {
    let (GoalSensor::Vo, Some(v)) = (&cfg.train.goal_sensor, &cfg.train.vo) else {
        return Ok(None);
    };
    eprintln!(
        "train-policy: GPS-free goal from the VO {} ({} refinement iterations{})",
        v.weights.display(),
        v.refine,
        crate::vo::heading::describe(v.heading().as_ref(), v.walls && v.standing)
    );
    Ok(Some(VoGoalSensor::new(v.odometry()?)))
}

/// The network being trained, its variables and its optimiser.
struct Model {
    vm: VarMap,
    net: PolicyNet,
    opt: Optimizer,
}

/// Adam over every parameter of `vm` with the run's epsilon and parameter groups.
fn optimizer(cfg: &TrainPolicyConfig, vm: &VarMap) -> Result<Optimizer> {
    let mut opt = Optimizer::new(OptimizerKind::Adam, named_vars(vm))?;
    opt.eps = cfg.train.adam_eps;
    opt.scale_lr(
        |name| name.starts_with(crate::policy::net::COLLISION_VECTOR),
        cfg.train.collision_lr_scale,
    );
    Ok(opt)
}

impl Model {
    /// The network of `cfg`: resumed from the run folder's checkpoint (`resumed`), else from
    /// `train.init`'s weights, else from its seeded initialisation; with the run's progress.
    fn open(
        cfg: &TrainPolicyConfig,
        folder: &Folder,
        resumed: Option<TrainState>,
        dev: &Device,
    ) -> Result<(Self, TrainState)> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_backend(
            Box::new(SeededVarMap::new(vm.clone(), cfg.train.seed)),
            DType::F32,
            dev.clone(),
        );
        let net = PolicyNet::new(vb, &cfg.net)?;
        let mut opt = optimizer(cfg, &vm)?;
        let mut vm = vm;
        let state = match resumed {
            Some(s) => {
                vm.load(folder.dir.join(&s.model_file))
                    .with_context(|| format!("resuming from {}", s.model_file))?;
                opt.load(&folder.dir.join(&s.optim_file))?;
                eprintln!(
                    "train-policy: resuming at update {} ({} frames) from {}",
                    s.updates,
                    s.frames,
                    folder.dir.join(&s.model_file).display()
                );
                s
            }
            None => {
                if let Some(init) = &cfg.train.init {
                    let path = crate::paths::existing(init, "train.init weights")?;
                    // The initial weights may have no AIM (it starts from its seeded
                    // initialisation and the LSTM's weights on F_a from zero) and no collision
                    // vector (it starts at zero): the loaded network's function is unchanged.
                    let mut fresh = vec![];
                    if cfg.net.aim.is_some() {
                        fresh.push("aim.");
                    }
                    if cfg.net.collision_input {
                        fresh.push(crate::policy::net::COLLISION_VECTOR);
                    }
                    if !fresh.is_empty() {
                        let new = crate::nn::io::load_into_widening(
                            &vm,
                            &path,
                            "initial policy weights",
                            &fresh,
                            dev,
                        )?;
                        if !new.is_empty() {
                            eprintln!(
                                "train-policy: {} tensors not in the initial weights start fresh ({}; widened inputs at zero): {}",
                                new.len(),
                                fresh.join(", "),
                                new.join(", ")
                            );
                        }
                    } else {
                        crate::nn::io::load_into(&vm, &path, "initial policy weights", dev)?;
                    }
                    eprintln!("train-policy: starting from {}", path.display());
                }
                TrainState::default()
            }
        };
        Ok((Self { vm, net, opt }, state))
    }
}

/// DAgger's aggregated dataset, made when a phase first asks for one (memory only: a resumed
/// run starts it empty), and the rollout a stored one is unpacked into.
struct Imitation {
    replay: Option<Replay>,
    replayed: RolloutStorage,
    /// Whether this worker reports the replay's size (worker 0).
    announce: bool,
}

impl Imitation {
    /// Keeps `storage`'s rollout and learns by imitation from `rc.rollouts_per_update` past
    /// ones drawn at random (each draw an all-reduced update).
    #[allow(clippy::too_many_arguments)]
    fn learn(
        &mut self,
        model: &mut Model,
        phase: &Phase,
        rc: &ReplayConfig,
        lr: f64,
        storage: &RolloutStorage,
        rng: &mut Rng,
        comm: &dyn Comm,
    ) -> Result<()> {
        let (n, t_len, px) = (storage.envs, storage.steps, storage.pixels);
        let buffer = match &mut self.replay {
            Some(b) if b.capacity() == (rc.capacity_frames / (n * t_len)).max(1) => b,
            _ => {
                let b = Replay::new(rc.capacity_frames, n * t_len);
                if self.announce {
                    eprintln!(
                        "train-policy: phase '{}' keeps up to {} rollouts ({} frames, {:.1} GB) for imitation",
                        phase.name,
                        b.capacity(),
                        b.capacity() * n * t_len,
                        (b.capacity() * n * t_len * px * 2) as f64 / 1e9
                    );
                }
                self.replay.insert(b)
            }
        };
        // The replay keeps whole rollouts only (a pre-empted one is not kept).
        if storage.len == t_len {
            buffer.push(storage);
        }
        let imitation_only = super::update::UpdateConfig {
            epochs: 1,
            ppo_weight: 0.0,
            value_coef: 0.0,
            entropy_coef: 0.0,
            ..phase.update.clone()
        };
        let zeros = Targets {
            advantages: vec![vec![0.0; n]; t_len],
            returns: vec![vec![0.0; n]; t_len],
        };
        // Every worker draws as many (each draw is an all-reduced update), none from an
        // empty replay.
        let draws = match comm.sum_u64(buffer.is_empty() as u64)? {
            0 => rc.rollouts_per_update,
            _ => 0,
        };
        for _ in 0..draws {
            buffer.draw_into(rng, &mut self.replayed);
            update_dist(
                &model.net,
                &mut model.opt,
                lr,
                &imitation_only,
                &self.replayed,
                &zeros,
                rng,
                &Device::Cpu,
                comm,
            )?;
        }
        Ok(())
    }
}

/// The run's log: `train.csv` (rewritten from the rows kept up to the resumed update), the
/// rows for the curves, and the progress line.
struct Log {
    csv: std::fs::File,
    rows: Vec<Row>,
    progress: Progress,
    /// The frames/s window: since the last row.
    window_start: (Instant, u64),
}

impl Log {
    fn open(folder: &Folder, state: &TrainState, total: u64) -> Result<Self> {
        let csv_path = folder.dir.join("train.csv");
        let rows = read_rows(&csv_path, state.updates)?;
        let mut csv = std::fs::File::create(&csv_path)?;
        writeln!(csv, "{CSV_HEADER}")?;
        for r in &rows {
            writeln!(csv, "{}", r.line)?;
        }
        csv.flush()?;
        Ok(Self {
            csv,
            rows,
            progress: Progress::resumed("frames", total as usize, state.frames as usize),
            window_start: (Instant::now(), state.frames),
        })
    }

    /// One update's row: `(share, lr)` the phase's schedule at it, `times` its rollout and
    /// update seconds.
    fn record(
        &mut self,
        state: &TrainState,
        phase: &Phase,
        (share, lr): (f64, f64),
        finished: &VecDeque<Finished>,
        stats: &UpdateStats,
        times: (f64, f64),
    ) -> Result<()> {
        let (w0, f0) = self.window_start;
        let fps = (state.frames - f0) as f64 / w0.elapsed().as_secs_f64().max(1e-9);
        self.window_start = (Instant::now(), state.frames);
        let line = row_line(state, &phase.name, share, lr, finished, stats, fps, times);
        writeln!(self.csv, "{line}")?;
        self.csv.flush()?;
        let row = Row::parse(&line)?;
        self.progress.set_message(format!(
            "{} | reward {:.2} SR {:.0}% SPL {:.2} | {:.0} frames/s",
            phase.name,
            row.reward,
            100.0 * row.success,
            row.spl,
            fps
        ));
        self.progress.update(state.frames as usize);
        self.rows.push(row);
        Ok(())
    }
}

#[cfg(test)]
mod tests;
