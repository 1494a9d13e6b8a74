//! qnash: distributed Nash equilibrium seeking under quantized communication, after Chen, Ma,
//! Liang and Li, run as N player processes over TCP and measured.
//!
//! # Layout
//! - [`app`]: the subcommands as library functions; [`cli`]: the command line that parses and
//!   dispatches to them (`bin/qnash.rs` only calls [`cli::main`], and a binary with game kinds of
//!   its own does the same after registering them), whose `signals` turn SIGINT/SIGTERM into
//!   the launcher's shutdown.
//! - [`core`]: the numeric core, free of tokio and I/O: [`core::game`] (the `Game` and `Affine`
//!   traits; the built-in games held by their structure, with closed forms in
//!   [`core::game::structure`]), [`core::graph`],
//!   [`core::id`] (player ids), [`core::sampling`] (time(k) and the bandwidth bound),
//!   [`core::quantizer`] (eq. quanter, zoom-in scale, differential encoder/decoder),
//!   [`core::codec`] (mixed-radix bit packing), [`core::channel`] (a link's capacity, delay and
//!   queue as a model of simulated time), [`core::dynamics`] (RK4 flows), [`core::exact`] (the exact step for affine games),
//!   [`core::design`] (Section 3 and Theorems 1-3), [`core::ne`], [`core::rng`] (seeded SplitMix64).
//! - [`player`]: the sans-IO player state machine. Ticks and frames in, frames and counters out;
//!   `player::recovery` keeps copies in agreement through faults (resync, refresh, rebuild).
//! - [`scenario`]: TOML loading, `--set` overrides and validation, the limits on hostile input
//!   ([`scenario::limits`]), the fault schedule ([`scenario::faults`]), the links' channels
//!   ([`scenario::channel`]), game kinds of one's own ([`scenario::games`]), and [`scenario::Setup`],
//!   what every run builds from a scenario.
//! - [`sim`]: drives N players in memory through the same bytes the network carries (over a
//!   `[channel]`, each frame at its arrival).
//! - [`net`]: the networked system: players as processes over TCP ([`net::node`]: the sans-IO
//!   [`net::node::Node`], a player's `NodeCore`, its links' [`net::link::LinkCore`]s and its
//!   control link composed, under a shell that owns every socket and the one timer), the
//!   coordinator ([`net::coordinator`]), `qnash run` ([`net::launch`], which a
//!   [`net::launch::Shutdown`] stops: the binary owns the signals that drive it); the run's
//!   settings in one shape ([`net::settings`]), the flags parse into it and the launcher passes it
//!   on; [`net::transport`] alone opens sockets, [`net::proto`] is the pure message codec. The
//!   coordinator is a sans-IO core ([`net::coordinator::CoordinatorCore`]: inputs with their
//!   run time in, outputs and its next deadline out, no sockets, clock or files) driven by a
//!   shell that owns the port, the connections, the timer, the record and the trajectory file
//!   (which it writes as the core releases samples); its append-only record
//!   ([`net::coordinator::record`]), started again from a snapshot of the core as it grows,
//!   lets a new one resume by feeding it back into a fresh core;
//!   [`net::checkpoint`] is a player's on-disk checkpoint and why a restart refuses one.
//! - [`record`]: the shape of a run's results, bounded at any length: samples stream to a
//!   [`record::Sink`] (the trajectory file) and into a [`record::Series`] that keeps what the
//!   reports need; [`report`]: summary.json, the network figures
//!   and the verdict, derived from measured facts only ([`report::network`]), CSVs and plots.
//! - [`bench`](mod@bench): `qnash bench net` (networked against in-process ticks per second) and
//!   `qnash bench clock` (the bare sleep loop under real-time jitter), `qnash bench long` and
//!   `qnash bench scale` (growth with the run's length and with its number of players).
//! - [`chaos`]: `qnash chaos`, seeded campaigns of random overlapping fault schedules
//!   ([`chaos::schedule`]) run over the network and checked against the system's invariants.
//! - [`theory`]: the design calculator applied to a scenario; [`sweep`]: the measured side of Fig. 5,
//!   and ([`sweep::channel`]) the final error over channels of each capacity and delay.
//! - [`tune`]: `qnash tune`, the fewest payload bits per edge to a target accuracy ([`tune::space`]
//!   what is searched, [`tune::objective`] what a point is worth, [`tune::search`] the parallel
//!   Nelder-Mead, [`tune::robust`] the checks, [`tune::outputs`] what it writes), and the
//!   tune-first step of `qnash sim` and `qnash run` on a file with auto keys ([`tune::ready`]).
//! - [`world`]: a deterministic world that runs the production coordinator, node and link cores
//!   in one process on a virtual clock, with seeded faults and mischief; `qnash chaos --world`
//!   ([`world::campaign()`]) checks and shrinks its schedules.

// Numeric kernels index several arrays with one loop variable; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

pub mod app;
pub mod bench;
pub mod chaos;
pub mod cli;
#[warn(missing_docs)]
pub mod core;
pub mod net;
#[warn(missing_docs)]
pub mod player;
pub mod record;
pub mod report;
#[warn(missing_docs)]
pub mod scenario;
#[warn(missing_docs)]
pub mod sim;
pub mod sweep;
pub mod theory;
pub mod tune;
pub mod world;
