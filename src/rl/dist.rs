//! Data-parallel training across processes, DD-PPO's way (Wijmans et al. 2020): every worker
//! steps its own environments and computes the gradient of its own rollout; the gradients are
//! averaged by an all-reduce before each optimiser step, so the workers' weights stay identical
//! (they start from the first worker's weights and optimiser state, broadcast at the start).
//!
//! The engine is MPI (OpenMPI through the `mpi` crate), behind the cargo feature `mpi` so the
//! default build needs no system library: `mpirun -np N uvonav finetune ...` on one machine or
//! across hosts (`--hostfile`). Without the feature, or outside `mpirun`, training runs as one
//! worker.
//!
//! Stragglers are pre-empted as in DD-PPO: a worker that has collected at least a quarter of its
//! rollout cuts it short once `sync_frac` (0.6) of all the workers have finished theirs
//! ([`preempt`]), so one slow worker (a heavy scene, a busy host) does not hold the others at the
//! all-reduce. Each worker tells the others when its rollout of update `k` is over
//! ([`Comm::announce_done`]); a worker still collecting counts those messages between steps
//! ([`Comm::others_done`]) and, after the update, takes in the ones still on their way
//! ([`Comm::finish_round`]), so no message of one update is counted in the next. The cut
//! rollout is learnt from as it is (GAE bootstraps from the critic at the cut). With two workers
//! nobody is ever cut (the other one alone is below 60% of two), which keeps two workers' run
//! equal to one run over the same data.

use anyhow::Result;

static SECONDARY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Marks this process as a worker other than the first (set by the runner).
pub fn set_secondary() {
    SECONDARY.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// Whether this process is a worker other than the first: it leaves reporting to worker 0.
pub fn is_secondary() -> bool {
    SECONDARY.load(std::sync::atomic::Ordering::Relaxed)
}

/// A group of workers.
pub trait Comm {
    /// This worker's index, from 0.
    fn rank(&self) -> usize;
    /// How many workers there are.
    fn size(&self) -> usize;
    /// Replaces `buf` on every worker by its element-wise mean over the workers.
    fn all_reduce_mean(&self, buf: &mut [f32]) -> Result<()>;
    /// Replaces `buf` on every worker by worker 0's.
    fn broadcast_from_first(&self, buf: &mut [f32]) -> Result<()>;
    /// The sum of `x` over the workers, on every worker.
    fn sum_u64(&self, x: u64) -> Result<u64>;
    /// Tells every other worker that this one's rollout of update `round` is over. Does not
    /// wait for them to be done.
    fn announce_done(&self, round: u64) -> Result<()>;
    /// How many other workers have said so far that their rollout of `round` is over (does not
    /// wait).
    fn others_done(&self, round: u64) -> Result<usize>;
    /// Waits until every other worker has said its rollout of `round` is over, and forgets
    /// `round`. Every worker calls it once per update, after [`announce_done`](Self::announce_done).
    fn finish_round(&self, round: u64) -> Result<()>;
}

/// DD-PPO's rule: whether a worker that has collected `done_steps` of a `steps`-step rollout
/// cuts it now, `others_done` of the other `workers - 1` being finished. It cuts once it has at
/// least a quarter of its rollout and the finished workers are at least `sync_frac` of all
/// the workers (habitat-baselines' DD-PPO trainer: `num_done >= sync_frac * world_size` and
/// `step >= num_steps / 4`).
pub fn preempt(
    done_steps: usize,
    steps: usize,
    others_done: usize,
    workers: usize,
    sync_frac: f64,
) -> bool {
    workers > 1
        && done_steps < steps
        && 4 * done_steps >= steps
        && others_done as f64 >= sync_frac * workers as f64
}

/// One worker alone.
pub struct Single;

impl Comm for Single {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_reduce_mean(&self, _buf: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn broadcast_from_first(&self, _buf: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn sum_u64(&self, x: u64) -> Result<u64> {
        Ok(x)
    }
    fn announce_done(&self, _round: u64) -> Result<()> {
        Ok(())
    }
    fn others_done(&self, _round: u64) -> Result<usize> {
        Ok(0)
    }
    fn finish_round(&self, _round: u64) -> Result<()> {
        Ok(())
    }
}

/// Whether this process was started by a launcher for more than one worker.
fn launched_size() -> Option<usize> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"]
        .iter()
        .find_map(|k| std::env::var(k).ok()?.parse().ok())
}

/// The workers this process belongs to: MPI's world when started by `mpirun` (and built with
/// the `mpi` feature), else one worker alone.
pub fn from_env() -> Result<Box<dyn Comm>> {
    match launched_size() {
        Some(n) if n > 1 => mpi_world(n),
        _ => Ok(Box::new(Single)),
    }
}

#[cfg(not(feature = "mpi"))]
fn mpi_world(n: usize) -> Result<Box<dyn Comm>> {
    anyhow::bail!(
        "started by an MPI launcher for {n} workers, but this uvonav was built without MPI: \
         build it with `cargo build --release --features mpi` (needs OpenMPI: \
         apt-get install libopenmpi-dev openmpi-bin libclang-dev)"
    )
}

#[cfg(feature = "mpi")]
fn mpi_world(_n: usize) -> Result<Box<dyn Comm>> {
    Ok(Box::new(mpi_comm::Mpi::init()?))
}

#[cfg(feature = "mpi")]
mod mpi_comm {
    use super::Comm;
    use anyhow::Result;
    use mpi::collective::SystemOperation;
    use mpi::topology::SimpleCommunicator;
    use mpi::traits::*;
    use std::cell::RefCell;
    use std::collections::HashMap;

    /// The tag of the "my rollout is over" messages (their payload: the update's index).
    const DONE_TAG: mpi::Tag = 0x5c;

    /// MPI's world communicator; MPI is finalised when it drops.
    pub struct Mpi {
        _universe: mpi::environment::Universe,
        world: SimpleCommunicator,
        /// Per update, how many other workers said their rollout is over.
        done: RefCell<HashMap<u64, usize>>,
    }

    impl Mpi {
        /// Takes in every "rollout over" message already here (does not wait).
        fn poll(&self) {
            while let Some((msg, _)) = self
                .world
                .any_process()
                .immediate_matched_probe_with_tag(DONE_TAG)
            {
                let (round, _) = msg.matched_receive::<u64>();
                *self.done.borrow_mut().entry(round).or_default() += 1;
            }
        }
    }

    impl Mpi {
        pub fn init() -> Result<Self> {
            let universe =
                mpi::initialize().ok_or_else(|| anyhow::anyhow!("MPI was already initialised"))?;
            let world = universe.world();
            Ok(Self {
                _universe: universe,
                world,
                done: RefCell::new(HashMap::new()),
            })
        }
    }

    impl Comm for Mpi {
        fn rank(&self) -> usize {
            self.world.rank() as usize
        }
        fn size(&self) -> usize {
            self.world.size() as usize
        }
        fn all_reduce_mean(&self, buf: &mut [f32]) -> Result<()> {
            let mut out = vec![0f32; buf.len()];
            self.world
                .all_reduce_into(&buf[..], &mut out[..], SystemOperation::sum());
            let k = self.size() as f32;
            for (b, o) in buf.iter_mut().zip(out) {
                *b = o / k;
            }
            Ok(())
        }
        fn broadcast_from_first(&self, buf: &mut [f32]) -> Result<()> {
            self.world.process_at_rank(0).broadcast_into(buf);
            Ok(())
        }
        fn sum_u64(&self, x: u64) -> Result<u64> {
            let mut out = 0u64;
            self.world
                .all_reduce_into(&x, &mut out, SystemOperation::sum());
            Ok(out)
        }
        fn announce_done(&self, round: u64) -> Result<()> {
            let me = self.world.rank();
            mpi::request::scope(|scope| {
                let mut pending: Vec<_> = (0..self.world.size())
                    .filter(|&r| r != me)
                    .map(|r| {
                        self.world
                            .process_at_rank(r)
                            .immediate_send_with_tag(scope, &round, DONE_TAG)
                    })
                    .collect();
                // Take in the others' messages while ours go out: two workers finishing at once
                // must not wait on each other's sends.
                while !pending.is_empty() {
                    pending = pending.into_iter().filter_map(|p| p.test().err()).collect();
                    self.poll();
                    if !pending.is_empty() {
                        std::thread::yield_now();
                    }
                }
            });
            Ok(())
        }
        fn others_done(&self, round: u64) -> Result<usize> {
            self.poll();
            Ok(self.done.borrow().get(&round).copied().unwrap_or(0))
        }
        fn finish_round(&self, round: u64) -> Result<()> {
            let others = self.world.size() as usize - 1;
            loop {
                self.poll();
                let n = self.done.borrow().get(&round).copied().unwrap_or(0);
                if n >= others {
                    break;
                }
                let (msg, _) = self.world.any_process().matched_probe_with_tag(DONE_TAG);
                let (r, _) = msg.matched_receive::<u64>();
                *self.done.borrow_mut().entry(r).or_default() += 1;
            }
            self.done.borrow_mut().remove(&round);
            Ok(())
        }
    }
}

/// Fails unless every worker holds the same weights (within float rounding of the mean).
pub fn check_workers_agree(vm: &candle_nn::VarMap, comm: &dyn Comm) -> Result<()> {
    let mut flat = Vec::new();
    {
        let data = vm.data().lock().expect("var map lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for k in names {
            flat.extend(data[k].flatten_all()?.to_vec1::<f32>()?);
        }
    }
    let mut mean = flat.clone();
    comm.all_reduce_mean(&mut mean)?;
    let off = flat
        .iter()
        .zip(&mean)
        .any(|(a, m)| (a - m).abs() > 1e-6 * (1.0 + m.abs()));
    let disagreeing = comm.sum_u64(off as u64)?;
    anyhow::ensure!(
        disagreeing == 0,
        "{disagreeing} of {} workers ended with other weights than the rest",
        comm.size()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_worker_leaves_everything_as_it_is() {
        let c = Single;
        let mut b = vec![1.0, -2.5];
        c.all_reduce_mean(&mut b).unwrap();
        c.broadcast_from_first(&mut b).unwrap();
        assert_eq!(b, vec![1.0, -2.5]);
        assert_eq!((c.rank(), c.size(), c.sum_u64(7).unwrap()), (0, 1, 7));
        c.announce_done(3).unwrap();
        assert_eq!(c.others_done(3).unwrap(), 0);
        c.finish_round(3).unwrap();
    }

    #[test]
    fn stragglers_are_cut_after_a_quarter_once_sixty_percent_are_done() {
        // 128-step rollouts, sync_frac 0.6.
        let cut = |done, others, workers| preempt(done, 128, others, workers, 0.6);
        // Two workers: the other one alone is half of two, never enough.
        assert!(!cut(100, 1, 2));
        // Three workers: both others done (2 >= 1.8) cuts, one (1 < 1.8) does not.
        assert!(cut(32, 2, 3));
        assert!(!cut(100, 1, 3));
        // Not before a quarter of the rollout (32 of 128).
        assert!(!cut(31, 2, 3));
        // Five workers: three of the other four done is 60%.
        assert!(cut(64, 3, 5) && !cut(64, 2, 5));
        // A full rollout is not cut; one worker alone never is; sync_frac 1.0 never cuts (the
        // others are at most workers - 1).
        assert!(!cut(128, 2, 3));
        assert!(!preempt(64, 128, 0, 1, 0.6));
        assert!(!preempt(64, 128, 4, 5, 1.0));
    }
}
