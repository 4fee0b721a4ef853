//! The [`Collective`] over MPI (feature `mpi`, the rsmpi crate): the ring all-reduce of
//! [`collective`](super::collective) with each round an `MPI_Sendrecv` to the right neighbour
//! and from the left, so the sums are bit-identical on every rank and from run to run (which
//! `MPI_Allreduce` does not promise), and a broadcast with `MPI_Bcast`. MPI is initialised once
//! per process; its own errors are fatal (the MPI default: the launcher ends the job), and a
//! rank that fails aborts the job ([`finish`]).

use super::collective::{ring_all_reduce, Collective, Kind, Shift, PIECE};
use crate::{Error, Result};
use mpi::environment::Universe;
use mpi::point_to_point::send_receive_into_with_tags;
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::{Equivalence, Root};
use std::cell::RefCell;

thread_local! {
    /// The MPI environment of this process, from [`Mpi::init`] to [`finish`]. `Mpi` does not own
    /// it: dropping it finalises MPI, and a rank that fails must not finalise (that waits for the
    /// other ranks, which wait for it) but abort.
    static UNIVERSE: RefCell<Option<Universe>> = const { RefCell::new(None) };
}

/// This process's place in `MPI_COMM_WORLD`.
pub struct Mpi {
    world: SimpleCommunicator,
    rank: usize,
    size: usize,
    scratch: Vec<f32>,
}

impl Mpi {
    /// Initialises MPI (an error when this process did so before). Call [`finish`] at the end.
    pub fn init() -> Result<Mpi> {
        let universe =
            mpi::initialize().ok_or_else(|| Error::invalid("mpi", "MPI is already initialised in this process"))?;
        let world = universe.world();
        let (rank, size) = (world.rank() as usize, world.size() as usize);
        UNIVERSE.with(|u| *u.borrow_mut() = Some(universe));
        Ok(Mpi { world, rank, size, scratch: Vec::new() })
    }
}

/// Finalises MPI after a clean end (`error` None); otherwise prints the error and aborts the
/// job. Nothing when MPI was not initialised.
pub fn finish(error: Option<String>) {
    let Some(universe) = UNIVERSE.with(|u| u.borrow_mut().take()) else { return };
    match error {
        None => drop(universe),
        Some(e) => {
            eprintln!("dimer: error: {e}");
            universe.world().abort(1)
        }
    }
}

struct MpiShift<'a> {
    world: &'a SimpleCommunicator,
    rank: usize,
    size: usize,
}

impl Shift for MpiShift<'_> {
    fn shift(&mut self, kind: Kind, send: &[f32], recv: &mut [f32]) -> Result<()> {
        let right = self.world.process_at_rank(((self.rank + 1) % self.size) as i32);
        let left = self.world.process_at_rank(((self.rank + self.size - 1) % self.size) as i32);
        let tag = kind as i32;
        let st = send_receive_into_with_tags(send, &right, tag, recv, &left, tag);
        let got = st.count(f32::equivalent_datatype());
        if got as usize != recv.len() {
            return Err(Error::Collective {
                rank: self.rank,
                msg: format!(
                    "MPI message of {got} floats from rank {} where {} were expected (do all ranks reduce the \
                     same number of values?)",
                    st.source_rank(),
                    recv.len()
                ),
            });
        }
        Ok(())
    }
}

impl Collective for Mpi {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.size
    }

    fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<()> {
        let mut t = MpiShift { world: &self.world, rank: self.rank, size: self.size };
        ring_all_reduce(&mut t, self.rank, self.size, data, &mut self.scratch)
    }

    fn broadcast(&mut self, data: &mut Vec<u8>) -> Result<()> {
        if self.size == 1 {
            return Ok(());
        }
        let root = self.world.process_at_rank(0);
        let mut n = data.len() as u64;
        root.broadcast_into(&mut n);
        data.resize(n as usize, 0);
        // In pieces that keep MPI's `int` counts in range.
        for c in data.chunks_mut(4 * PIECE) {
            root.broadcast_into(c);
        }
        Ok(())
    }
}
