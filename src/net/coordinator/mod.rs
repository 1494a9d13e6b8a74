//! The coordinator: registers N authenticated players, tells each only its neighbours'
//! addresses, keeps the sampling clock (lockstep grants or real time), executes the fault
//! schedule, rebuilds killed players from their neighbours, audits every copy online and orders
//! repairs, and collects telemetry and the final reports. `core` makes every decision, sans IO
//! ([`CoordinatorCore`]); `shell` drives it with the port, the sockets, the timer and the record
//! file; `intake` owns the port (authentication, forwarding), `roster` who is live or
//! rejoining, `telemetry` what was measured, `recovery` the faults' recoveries, `faults` what a
//! fault turns into.

pub mod core;
mod faults;
mod files;
#[cfg(test)]
mod hostile;
mod intake;
pub mod record;
mod recovery;
mod roster;
pub mod samples;
mod shell;
mod telemetry;

pub use self::core::stall::Stall;
pub use self::core::{ConnId, CoordinatorCore, CoreConfig, Input, Output};
pub use faults::wall;
pub use files::measured;
pub use record::{Entry, Header, RecordError};
pub use recovery::{fault_end_s, FaultRecord, FaultReport};
pub use telemetry::Repair;

use std::path::PathBuf;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::audit::Agreement;
use super::proto::{FinalReport, RunParams};
use super::transport::Listener;
use crate::core::id::PlayerId;
use crate::record::RunRecord;
use crate::report::network::Lateness;
use crate::scenario::faults::{CheckpointDamage, Target};
use crate::scenario::Setup;

#[derive(Debug, Error)]
pub enum CoordError {
    #[error("coordinator: {0}")]
    Io(#[from] std::io::Error),
    #[error("player {id} was lost at tick {tick}: {reason}")]
    PlayerLost { id: PlayerId, tick: u64, reason: String },
    #[error("player {id} failed: {reason}")]
    PlayerFailed { id: PlayerId, reason: String },
    #[error("timed out waiting for {what}")]
    Timeout { what: String },
    #[error("fault {kind} on {target} cannot run here: {why}")]
    Fault { kind: &'static str, target: Target, why: String },
    #[error("lockstep made no progress for {waited:?} at tick {tick}: {waiting}")]
    Stalled { waited: Duration, tick: u64, waiting: String },
    #[error("aborted: {0}")]
    Aborted(String),
    #[error(transparent)]
    Record(#[from] record::RecordError),
    #[error("trajectory {0}")]
    Trajectory(String),
}

/// Close one link mid-run (test hook): once tick `at` is reached, `player` drops its link to `peer`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkReset {
    pub at: u64,
    pub player: PlayerId,
    pub peer: PlayerId,
}

impl LinkReset {
    /// Whether the run can carry it out: a player of the graph, one of its neighbours, a tick
    /// the run reaches. The coordinator indexes its roster by these ids, and a tick past the
    /// end would never come; either is refused before anything starts, naming which.
    pub fn check(&self, graph: &crate::core::graph::Graph, ticks: u64) -> Result<(), String> {
        let players = graph.players();
        let flag = format!("--reset-link {}:{}:{}", self.at, self.player, self.peer);
        if self.player.index() >= players {
            return Err(format!("{flag}: player {} is outside 1..={players}", self.player));
        }
        if !graph.neighbors(self.player.index()).iter().any(|&(j, _)| j == self.peer.index()) {
            return Err(format!("{flag}: player {} is not a neighbour of player {}, so they have no link", self.peer, self.player));
        }
        if self.at >= ticks {
            return Err(format!("{flag}: tick {} is past the run's last tick {}", self.at, ticks.saturating_sub(1)));
        }
        Ok(())
    }
}

/// Faults the launcher carries out, since it owns the processes. Durations are wall time.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum ProcFault {
    Kill {
        id: PlayerId,
        restart_after: Duration,
        /// Damage its checkpoint before the restart.
        damage: Option<CheckpointDamage>,
    },
    /// Kill this coordinator and start it again from its record after `restart_after`.
    KillCoordinator {
        restart_after: Duration,
    },
    Pause {
        id: PlayerId,
        lasting: Duration,
    },
    Garbage {
        id: PlayerId,
        addr: String,
        digest: String,
        connections: u32,
        seed: u64,
        neighbour: PlayerId,
    },
    OsCut {
        i: PlayerId,
        j: PlayerId,
        lasting: Duration,
    },
}

pub struct CoordinatorConfig {
    pub setup: Setup,
    pub params: RunParams,
    /// Lockstep: how many ticks past the slowest player a grant reaches.
    pub window: u64,
    /// Real time: stretch the clock while a player is more than this many ticks behind.
    pub max_lag: Option<u64>,
    pub secret: Vec<u8>,
    pub resets: Vec<LinkReset>,
    pub progress: bool,
    /// Written once every player is ready: addresses and pids, for tests and operators.
    pub run_file: Option<PathBuf>,
    /// When the launch began (before children were spawned), for the start-up time.
    pub launched: Option<Instant>,
    /// The launcher's end of process faults; None when the coordinator runs alone.
    pub proc_faults: Option<mpsc::UnboundedSender<ProcFault>>,
    /// Garbage floods still running; the run does not end before they do, so their refusals
    /// are all in the final reports.
    pub pending_floods: Arc<AtomicUsize>,
    /// Players keep on-disk checkpoints: a stream whose holders are all down may come back
    /// with its owner, so a rejoin waits for it (bounded) before calling it lost.
    pub checkpoints: bool,
    /// How long the run waits on a player beyond what its faults explain, then ends incomplete.
    pub wait_bound: Duration,
    /// The append-only record of the run (`<out>/record`), for a coordinator that must resume.
    pub record: Option<PathBuf>,
    /// The folder of the trajectory file, written as ticks complete (from its start again after
    /// a resume), in the format of the run's parameters.
    pub trajectory: Option<PathBuf>,
}

/// Everything a networked run measured.
pub struct NetRun {
    pub params: RunParams,
    pub record: RunRecord,
    pub finals: Vec<FinalReport>,
    /// What each player's rows said (pace, the t = 0 state, the bit rate), kept as they came.
    pub rows: Vec<samples::PlayerRows>,
    /// Samples released when the run ended: the trajectory file's last rows.
    pub tail: Vec<samples::OwnedSample>,
    /// The trajectory file the shell wrote (None where it wrote none).
    pub trajectory: Option<crate::report::trajectory::TrajectoryInfo>,
    pub lateness_us: Lateness,
    pub coordinator_lateness_us: Lateness,
    pub clock_floor_us: Lateness,
    pub refused_registrations: u64,
    pub startup_seconds: f64,
    pub tick_wall_seconds: f64,
    pub faults: Vec<FaultReport>,
    pub repairs: Vec<Repair>,
    pub agreement: Agreement,
    pub missing_samples: u64,
    pub pids: Vec<u32>,
    /// Real time: the wall period the clock actually kept (stretched by --max-lag).
    pub achieved_period_s: Option<f64>,
    /// Stalls of the coordinator's own process while the clock ran.
    pub coordinator_stalls: Vec<Stall>,
    /// Wall seconds the clock ran in this coordinator's process (not the finish).
    pub clock_wall_seconds: f64,
}

impl NetRun {
    /// What a finished run measured, as an aborted one reports it (a run that could not write
    /// its last outputs ends incomplete, with this).
    pub fn partial(&self) -> Partial {
        Partial {
            reached: vec![self.record.ticks; self.finals.len()],
            not_live: Vec::new(),
            faults: self.faults.clone(),
            repairs: self.repairs.clone(),
            agreement: self.agreement.clone(),
            record: self.record.clone(),
            refused_registrations: self.refused_registrations,
        }
    }
}

pub struct Coordinator {
    listener: Listener,
}

impl Coordinator {
    pub async fn bind(addr: &str) -> std::io::Result<Self> {
        Ok(Self { listener: Listener::bind(addr).await? })
    }

    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.listener.local_addr()
    }

    /// Runs to the end. Any failure, or an abort request on `abort` (the launcher saw a child
    /// die, or a signal came), ends the run with what it measured so far.
    pub async fn run(self, cfg: CoordinatorConfig, abort: Option<mpsc::UnboundedReceiver<String>>) -> Result<NetRun, Box<Aborted>> {
        self.go(cfg, abort, None).await
    }

    /// Goes on with a run whose coordinator died, from its record (`header`, `entries`).
    pub async fn resume(
        self,
        cfg: CoordinatorConfig,
        abort: Option<mpsc::UnboundedReceiver<String>>,
        header: Header,
        entries: Vec<Entry>,
    ) -> Result<NetRun, Box<Aborted>> {
        self.go(cfg, abort, Some((header, entries))).await
    }

    async fn go(
        self,
        cfg: CoordinatorConfig,
        abort: Option<mpsc::UnboundedReceiver<String>>,
        resume: Option<(Header, Vec<Entry>)>,
    ) -> Result<NetRun, Box<Aborted>> {
        shell::drive(self.listener, &cfg, abort, resume).await
    }
}

/// A run that ended early, with what it measured until then.
#[derive(Debug)]
pub struct Aborted {
    pub error: CoordError,
    pub partial: Partial,
}

/// What an aborted run measured.
#[derive(Debug)]
pub struct Partial {
    /// The tick each player reported reaching.
    pub reached: Vec<u64>,
    /// Players that were down, rejoining or never registered when the run ended.
    pub not_live: Vec<PlayerId>,
    pub faults: Vec<FaultReport>,
    pub repairs: Vec<Repair>,
    pub agreement: Agreement,
    /// The ticks every player reported.
    pub record: RunRecord,
    pub refused_registrations: u64,
}
