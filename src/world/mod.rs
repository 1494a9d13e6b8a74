//! A deterministic world: N player cores, their links and the coordinator core in one process,
//! on one thread, with one virtual clock and one seeded RNG. Bytes move between the cores
//! through in-memory pipes with seeded latencies; faults are world events. The cores are the
//! code that runs in production; the world replaces only the shells (sockets, timers, files,
//! processes). A failing schedule replays exactly from (seed, index), and shrinks.
//!
//! `schedule` draws a run's faults and clock, `queue` is the event queue and the virtual clock,
//! `pipes` the connections.

pub mod pipes;
pub mod queue;
pub mod schedule;
