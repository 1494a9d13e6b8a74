//! A deterministic world: N player cores, their links and the coordinator core in one process,
//! on one thread, with one virtual clock and one seeded RNG. Bytes move between the cores
//! through in-memory pipes with seeded latencies; faults are world events. The cores are the
//! code that runs in production; the world replaces only the shells (sockets, timers, files,
//! processes). A failing schedule replays exactly from (seed, index), and shrinks.
//!
//! `schedule` draws a run's faults and clock, `queue` is the event queue and the virtual clock,
//! `pipes` the connections.

pub mod campaign;
mod faults;
mod node;
pub mod pipes;
mod players;
pub mod queue;
pub mod run;
pub mod schedule;
#[allow(clippy::module_inception)]
mod world;

pub use campaign::{campaign, WorldCampaign, WorldOptions, WorldOutcome};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum WorldError {
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
    #[error("the fault-free scenario: {0}")]
    Setup(String),
    #[error("{0}")]
    Io(String),
    #[error("{0} schedules were lost by a worker thread that panicked")]
    Lost(usize),
}
