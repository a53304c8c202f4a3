//! Data-parallel training across processes, DD-PPO's way (Wijmans et al. 2020): every worker
//! steps its own environments and computes the gradient of its own rollout; the gradients are
//! averaged by an all-reduce before each optimiser step, so the workers' weights stay identical
//! (they start from the first worker's weights and optimiser state, broadcast at the start).
//!
//! The engine is MPI (OpenMPI through the `mpi` crate), behind the cargo feature `mpi` so the
//! default build needs no system library: `mpirun -np N uvonav finetune ...` on one machine or
//! across hosts (`--hostfile`). Without the feature, or outside `mpirun`, training runs as one
//! worker. Not implemented: DD-PPO's pre-emption of stragglers (a worker cutting its rollout
//! once 60% of the others are done); every worker collects its whole rollout.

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

    /// MPI's world communicator; MPI is finalised when it drops.
    pub struct Mpi {
        _universe: mpi::environment::Universe,
        world: SimpleCommunicator,
    }

    impl Mpi {
        pub fn init() -> Result<Self> {
            let universe =
                mpi::initialize().ok_or_else(|| anyhow::anyhow!("MPI was already initialised"))?;
            let world = universe.world();
            Ok(Self {
                _universe: universe,
                world,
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
    }
}
