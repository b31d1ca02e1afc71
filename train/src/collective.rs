//! The world a run trains in: one process, or the ranks of an MPI job (`mpirun -np N`,
//! `srun --mpi=pmix`), and the few collectives data-parallel training needs: a broadcast from
//! rank 0, a sum over ranks of one flat buffer, a vote, a byte broadcast (records, optimiser
//! state). MPI is the engine (the `mpi` feature); without it, or outside a launcher, the world
//! is one process and every collective is the identity.
//!
//! What it does not do: touch tensors, files or devices (that is `run::replicas` and the
//! trainers), or start processes (the launcher does). Buffers are host memory.

use crate::error::TrainError;

/// The processes of a run. Every rank calls the same collectives in the same order.
pub struct World {
    inner: Inner,
}

enum Inner {
    /// One process: collectives are the identity.
    Single,
    /// Ranks of an MPI job.
    #[cfg(feature = "mpi")]
    Mpi(mpi_world::Mpi),
}

/// How a launcher said the job is laid out, from its environment variables.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Launch {
    /// Processes in the job.
    pub size: usize,
    /// The variable that said so (for messages).
    pub var: &'static str,
}

/// The variables launchers set with the job's size: Open MPI's `mpirun`, MPICH/Hydra and
/// Intel MPI (PMI), and Slurm's `srun` (per job step).
const SIZE_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_STEP_NUM_TASKS"];

impl Launch {
    /// The layout `env` describes, or `None` outside a launcher.
    pub fn from_env(env: impl Fn(&str) -> Option<String>) -> Option<Launch> {
        SIZE_VARS.iter().find_map(|&var| {
            let size = env(var)?.trim().parse::<usize>().ok()?;
            Some(Launch { size, var })
        })
    }
}

impl World {
    /// One process.
    pub fn single() -> World {
        World {
            inner: Inner::Single,
        }
    }

    /// The world of this process: one process outside a launcher (or under one that started a
    /// single task), else the MPI job. A launcher with several tasks and a build without MPI
    /// is refused: each task would train alone, all into one run folder.
    pub fn from_launcher() -> Result<World, TrainError> {
        let launch = Launch::from_env(|k| std::env::var(k).ok());
        match launch {
            None => Ok(World::single()),
            Some(l) if l.size <= 1 => Ok(World::single()),
            Some(l) => Self::mpi(&l),
        }
    }

    #[cfg(feature = "mpi")]
    fn mpi(launch: &Launch) -> Result<World, TrainError> {
        let m = mpi_world::Mpi::init()?;
        if m.size != launch.size {
            return Err(TrainError::Parallel(format!(
                "the launcher started {} tasks ({}={}) but MPI sees a world of {}: this tpp was \
                 built against another MPI than the launcher's (see `ompi_info`), or srun was \
                 not told which PMI to use (`srun --mpi=pmix`)",
                launch.size, launch.var, launch.size, m.size
            )));
        }
        Ok(World {
            inner: Inner::Mpi(m),
        })
    }

    #[cfg(not(feature = "mpi"))]
    fn mpi(launch: &Launch) -> Result<World, TrainError> {
        Err(TrainError::Parallel(format!(
            "launched as one of {} tasks ({}={}), but this tpp was built without the `mpi` \
             feature: each task would train alone, into the same run folder. Build it with \
             MPI (`cargo build --release -p cli`, whose default features include `mpi`, after \
             scripts/setup.sh) or run a single process",
            launch.size, launch.var, launch.size
        )))
    }

    /// This process's rank (0 outside MPI).
    pub fn rank(&self) -> usize {
        match &self.inner {
            Inner::Single => 0,
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.rank,
        }
    }

    /// Processes in the world.
    pub fn size(&self) -> usize {
        match &self.inner {
            Inner::Single => 1,
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.size,
        }
    }

    /// The rank among the processes on this node (it picks the GPU).
    pub fn local_rank(&self) -> usize {
        match &self.inner {
            Inner::Single => 0,
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.local_rank,
        }
    }

    /// The processes on this node (they share its cores).
    pub fn local_size(&self) -> usize {
        match &self.inner {
            Inner::Single => 1,
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.local_size,
        }
    }

    /// Rank 0: the one that reads and writes the run folder.
    pub fn is_root(&self) -> bool {
        self.rank() == 0
    }

    /// Whether there is more than one process.
    pub fn is_parallel(&self) -> bool {
        self.size() > 1
    }

    /// Sums `buf` over the ranks, in place (the same order on every rank, so every rank gets
    /// the same bits).
    pub fn sum(&self, buf: &mut [f32]) {
        match &self.inner {
            // Nothing to exchange with.
            Inner::Single => {
                let _ = buf;
            }
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.sum(buf),
        }
    }

    /// Overwrites `buf` on every rank with rank 0's.
    pub(crate) fn broadcast(&self, buf: &mut [f32]) {
        match &self.inner {
            // Nothing to exchange with.
            Inner::Single => {
                let _ = buf;
            }
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.broadcast(buf),
        }
    }

    /// Rank 0's bytes, on every rank (`bytes` is ignored elsewhere).
    pub(crate) fn broadcast_bytes(&self, bytes: Vec<u8>) -> Vec<u8> {
        match &self.inner {
            Inner::Single => bytes,
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.broadcast_bytes(bytes),
        }
    }

    /// Whether any rank says yes (a stop, a failure).
    pub fn any(&self, yes: bool) -> bool {
        let mut v = [yes as u8 as f32];
        self.sum(&mut v);
        v[0] > 0.0
    }

    /// The ranks whose `bytes` differ from rank 0's (empty when all agree).
    pub(crate) fn differing_from_root(&self, bytes: &[u8]) -> Vec<usize> {
        let root = self.broadcast_bytes(bytes.to_vec());
        let mut flags = vec![0f32; self.size()];
        flags[self.rank()] = (root != bytes) as u8 as f32;
        self.sum(&mut flags);
        (0..flags.len()).filter(|&r| flags[r] > 0.0).collect()
    }

    /// Ends the whole job after a failure on this rank (MPI_Abort: the other ranks are stopped
    /// by the launcher, not left waiting); one process simply exits.
    pub fn abort(&self, code: i32) -> ! {
        match &self.inner {
            Inner::Single => std::process::exit(code),
            #[cfg(feature = "mpi")]
            Inner::Mpi(m) => m.abort(code),
        }
    }

    /// "rank 1 of 4" (or "1 process").
    pub fn describe(&self) -> String {
        if self.is_parallel() {
            format!("rank {} of {}", self.rank(), self.size())
        } else {
            "1 process".into()
        }
    }
}

#[cfg(feature = "mpi")]
mod mpi_world {
    //! The MPI side, through rsmpi: initialised once, funneled (only the training thread calls
    //! MPI; burn's worker threads never do).

    use mpi::collective::{CommunicatorCollectives, Root, SystemOperation};
    use mpi::topology::{Communicator, SimpleCommunicator};

    use crate::error::TrainError;

    pub(super) struct Mpi {
        // Finalises MPI when dropped, so it lives as long as the world.
        _universe: mpi::environment::Universe,
        comm: SimpleCommunicator,
        pub(super) rank: usize,
        pub(super) size: usize,
        pub(super) local_rank: usize,
        pub(super) local_size: usize,
    }

    impl Mpi {
        pub(super) fn init() -> Result<Mpi, TrainError> {
            let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)
                .ok_or_else(|| {
                    TrainError::Parallel("MPI was initialised twice in one process".into())
                })?;
            let comm = universe.world();
            let rank = comm.rank() as usize;
            let size = comm.size() as usize;
            // The ranks sharing this node's memory, numbered from 0: the local rank.
            let node = comm.split_shared(comm.rank());
            let (local_rank, local_size) = (node.rank() as usize, node.size() as usize);
            Ok(Mpi {
                _universe: universe,
                comm,
                rank,
                size,
                local_rank,
                local_size,
            })
        }

        pub(super) fn sum(&self, buf: &mut [f32]) {
            let send = buf.to_vec();
            self.comm
                .all_reduce_into(&send[..], buf, SystemOperation::sum());
        }

        pub(super) fn broadcast(&self, buf: &mut [f32]) {
            self.comm.process_at_rank(0).broadcast_into(buf);
        }

        pub(super) fn broadcast_bytes(&self, bytes: Vec<u8>) -> Vec<u8> {
            let root = self.comm.process_at_rank(0);
            let mut len = [bytes.len() as u64];
            root.broadcast_into(&mut len[..]);
            let mut buf = if self.rank == 0 {
                bytes
            } else {
                vec![0u8; len[0] as usize]
            };
            root.broadcast_into(&mut buf[..]);
            buf
        }

        pub(super) fn abort(&self, code: i32) -> ! {
            self.comm.abort(code)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn launchers_are_recognised_by_their_variables() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(Launch::from_env(env(&[])), None);
        assert_eq!(
            Launch::from_env(env(&[("OMPI_COMM_WORLD_SIZE", "4")])),
            Some(Launch {
                size: 4,
                var: "OMPI_COMM_WORLD_SIZE"
            })
        );
        // srun's per-step count; the allocation's SLURM_NTASKS alone is not a launch (a batch
        // script runs once whatever it asked for).
        assert_eq!(
            Launch::from_env(env(&[("SLURM_STEP_NUM_TASKS", "8"), ("SLURM_NTASKS", "8")])),
            Some(Launch {
                size: 8,
                var: "SLURM_STEP_NUM_TASKS"
            })
        );
        assert_eq!(Launch::from_env(env(&[("SLURM_NTASKS", "8")])), None);
        // mpirun inside an allocation: its own count wins.
        assert_eq!(
            Launch::from_env(env(&[
                ("OMPI_COMM_WORLD_SIZE", "2"),
                ("SLURM_STEP_NUM_TASKS", "1")
            ]))
            .map(|l| l.size),
            Some(2)
        );
    }

    #[test]
    fn one_process_is_a_world_of_one() {
        let w = World::single();
        assert_eq!(
            (w.rank(), w.size(), w.is_root(), w.is_parallel()),
            (0, 1, true, false)
        );
        let mut v = [1.5f32, -2.0];
        w.sum(&mut v);
        w.broadcast(&mut v);
        assert_eq!(v, [1.5, -2.0]);
        assert!(w.any(true) && !w.any(false));
        assert!(w.differing_from_root(b"x").is_empty());
    }
}
