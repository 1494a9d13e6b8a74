//! The coordinator's decisions, sans IO (in the manner of quinn-proto): inputs come in with the
//! run time they happened at (`handle`), outputs queue for the shell to carry out in order
//! (`poll`), and `poll_timeout` says when the core wants to be woken. No sockets, files, OS
//! clock or randomness; every deadline is a value in here. A resumed coordinator is a fresh core
//! fed its record (`Input::Replay`) whose outputs are dropped, then `Input::Resume`.
//!
//! `stage` is where the run is (registration, the clock, the finish), `events` what a player's
//! message does, `clock` the two clocks, `schedule` the faults at their ticks, `rejoin` restarted
//! players, `resume` the replay, `snapshot` the state a replay may start from, `watch` the
//! bounds, `stall` the core's own stalls, `ending` what the run measured.

mod clock;
mod ending;
mod events;
mod rejoin;
mod resume;
mod schedule;
mod snapshot;
mod stage;
pub mod stall;
#[cfg(test)]
mod tests;
mod watch;

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use self::stage::Stage;
use self::stall::StallWatch;
use self::watch::{Heard, Progress};
use super::record::Entry;
use super::roster::Roster;
use super::telemetry::Telemetry;
use super::{Aborted, CoordError, CoordinatorConfig, LinkReset, NetRun, ProcFault};
use crate::core::id::PlayerId;
use crate::net::proto::{Registration, RunParams, ToCoordinator, ToPlayer};
use crate::player::StreamState;
use crate::scenario::{Scenario, Setup};

/// A connection the shell accepted and authenticated; the shell numbers them and never reuses one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ConnId(pub u64);

/// The run's settings, without the I/O: what the core decides with.
#[derive(Debug, Clone)]
pub struct CoreConfig {
    pub setup: Setup,
    pub params: RunParams,
    /// Lockstep: how many ticks past the slowest player a grant reaches.
    pub window: u64,
    /// Real time: stretch the clock while a player is more than this many ticks behind.
    pub max_lag: Option<u64>,
    pub resets: Vec<LinkReset>,
    /// Players keep on-disk checkpoints (a rejoin may wait for one).
    pub checkpoints: bool,
    /// How long the run waits on a player beyond what its faults explain.
    pub wait_bound: Duration,
    /// A record is kept: `Output::Record` and the players' acknowledgements are made.
    pub record: bool,
    /// A launcher carries `Output::Proc`; without one, faults that need it are refused.
    pub launcher: bool,
    /// `Output::Progress` is wanted.
    pub progress: bool,
    /// Where the coordinator listens (the record's header).
    pub addr: String,
    /// Unix seconds at run time zero (the record's header and its end).
    pub started_unix: f64,
    /// How long before run time zero the launch began (the start-up time counts it).
    pub launch_lead: Duration,
}

impl CoreConfig {
    pub fn from_config(cfg: &CoordinatorConfig, addr: String, started_unix: f64, launch_lead: Duration) -> Self {
        Self {
            setup: cfg.setup.clone(),
            params: cfg.params,
            window: cfg.window,
            max_lag: cfg.max_lag,
            resets: cfg.resets.clone(),
            checkpoints: cfg.checkpoints,
            wait_bound: cfg.wait_bound,
            record: cfg.record.is_some(),
            launcher: cfg.proc_faults.is_some(),
            progress: cfg.progress,
            addr,
            started_unix,
            launch_lead,
        }
    }
}

/// What happened, for the core to decide on.
#[derive(Debug)]
pub enum Input {
    /// A connection that passed the challenge (the shell's intake authenticates it).
    Registered {
        conn: ConnId,
        id: PlayerId,
        reg: Box<Registration>,
    },
    Message {
        conn: ConnId,
        msg: ToCoordinator,
    },
    /// The connection's reader ended, or a send on it failed.
    Closed {
        conn: ConnId,
        reason: String,
    },
    /// `poll_timeout`'s deadline passed.
    Timeout,
    /// The launcher or a signal ends the run.
    Abort(String),
    /// The shell failed at I/O the run depends on (the record file).
    Failed(CoordError),
    /// The launcher finished a garbage flood the core asked for.
    FloodDone,
    /// On resume: `Entry::Header` first, then the record's entries in order, each at its own
    /// time; the outputs made meanwhile are for nobody and are dropped.
    Replay(Entry),
    /// The record is all in: go on live.
    Resume,
}

/// What the shell is to do, in this order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    Send {
        conn: ConnId,
        msg: ToPlayer,
    },
    /// Drop this connection.
    Close {
        conn: ConnId,
    },
    /// Write-ahead: appended and flushed before any later output that is not a record.
    Record(Entry),
    Proc(ProcFault),
    Progress {
        tick: u64,
        error: Option<f64>,
        bps: Option<f64>,
    },
    /// Every player is ready (a fresh run): pid and listen address of each, for run.json.
    RunInfo {
        players: Vec<(PlayerId, u32, String)>,
    },
    /// The run is over: `outcome()` says how.
    Ended,
}

/// The coordinator's state; see the module docs.
pub struct CoordinatorCore {
    cfg: CoreConfig,
    roster: Roster,
    telemetry: Telemetry,
    /// The run time of the input being handled.
    now: Duration,
    stage: Stage,
    out: VecDeque<Output>,
    /// The tick the clock is at: released (real time) or reached by every player (lockstep).
    next_tick: u64,
    /// Faults and resets are carried out at their tick, once: the next tick still to visit.
    events_done_to: u64,
    /// Control bytes of state shares since the last welcome, charged to the next kill record.
    share_bytes: u64,
    /// Streams lost everywhere and started again, by owner: every rejoin gets the same state.
    restarted: BTreeMap<PlayerId, StreamState>,
    /// Streams handed out from their owner's checkpoint while no copy was left to check it, by
    /// owner, until the owner is welcomed: a neighbour's copy equal to it then vouches for
    /// nothing.
    unchecked: BTreeMap<PlayerId, StreamState>,
    heard: Heard,
    /// Lockstep: the highest grant sent.
    granted: u64,
    /// A stream was lost and started again: every player refreshes on saturation from now on.
    refreshing: bool,
    /// Copies (holder, owner) with a repair ordered and no agreeing check since.
    repairing: Vec<(PlayerId, PlayerId)>,
    /// Each player as the record knows it (what a snapshot keeps of the roster).
    recorded: Vec<snapshot::Recorded>,
    achieved_period_s: Option<f64>,
    stalls: StallWatch,
    /// Seconds the clock ran in this core (its stalls are looked for only then).
    clock_seconds: f64,
    /// Registrations this core refused (the shell's intake counts its own).
    refused: u64,
    /// Garbage floods asked of the launcher and not reported done.
    floods: u64,
    /// The next look at the bounds, and the next acknowledgement of the record, while due.
    watch_at: Option<Duration>,
    flush_at: Option<Duration>,
    progress: Progress,
    rt: clock::Realtime,
    startup_seconds: f64,
    /// When the ticking began in this core (the run's tick seconds count from here).
    tick_started: Duration,
    clock_started: Duration,
    /// Inputs that came before every player registered, handled after the Welcomes.
    deferred: Vec<Input>,
    /// How the run ended, once it did.
    ended: Option<Result<(), CoordError>>,
}

impl CoordinatorCore {
    pub fn new(mut cfg: CoreConfig, now: Duration) -> Self {
        cfg.params = crate::net::settings::resolved(cfg.params, &cfg.setup);
        let graph = &cfg.setup.scenario.graph;
        let sampling = cfg.setup.sampling();
        let series = crate::record::Series::new(crate::report::summary::plan(&cfg.setup));
        let untagged = crate::net::link::untagged_bound(cfg.params.history as u64, cfg.params.tag_every as u64);
        let telemetry = Telemetry::new(graph, sampling, series, cfg.setup.scenario.game().dim(), untagged);
        let mut core = Self {
            roster: Roster::new(graph.players()),
            heard: Heard::new(graph.players(), now),
            telemetry,
            now,
            stage: Stage::registering(graph.players(), now),
            out: VecDeque::new(),
            next_tick: 0,
            events_done_to: 0,
            share_bytes: 0,
            restarted: BTreeMap::new(),
            unchecked: BTreeMap::new(),
            granted: 0,
            refreshing: false,
            repairing: Vec::new(),
            recorded: vec![Default::default(); graph.players()],
            achieved_period_s: None,
            stalls: StallWatch::default(),
            clock_seconds: 0.0,
            refused: 0,
            floods: 0,
            watch_at: None,
            flush_at: None,
            progress: Progress::new(now),
            rt: clock::Realtime::default(),
            startup_seconds: 0.0,
            tick_started: now,
            clock_started: now,
            deferred: Vec::new(),
            ended: None,
            cfg,
        };
        if !core.cfg.launcher {
            if let Some(f) = core.sc().faults.iter().find(|f| f.needs_launcher()) {
                let e = CoordError::Fault { kind: f.name(), target: f.target(), why: "it needs the launcher; use qnash run".into() };
                core.end(Err(e));
            }
        }
        core
    }

    /// One input at run time `now`; any failure ends the run (see `Output::Ended`).
    pub fn handle(&mut self, input: Input, now: Duration) {
        if self.ended.is_some() {
            return;
        }
        // A replayed entry says its own time; live time never goes back.
        if !matches!(input, Input::Replay(_)) {
            self.now = self.now.max(now);
        }
        if let Err(e) = self.input(input).and_then(|()| self.advance()) {
            self.end(Err(e));
        }
    }

    pub fn poll(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    /// The earliest run time at which the core wants an `Input::Timeout`.
    pub fn poll_timeout(&self) -> Option<Duration> {
        if self.ended.is_some() {
            return None;
        }
        let watched = self.watch_at.map(|w| [Some(w), self.earliest_due_back(), self.rejoin_wait_over()]);
        [self.stage.deadline(), self.flush_at].into_iter().chain(watched.into_iter().flatten()).flatten().min()
    }

    pub fn is_ended(&self) -> bool {
        self.ended.is_some()
    }

    /// The tick the clock is at (after a replay: the tick the run goes on from).
    pub fn tick(&self) -> u64 {
        match self.stage {
            Stage::Replaying => self.replayed_tick(),
            _ => self.next_tick,
        }
    }

    /// How the run ended: what it measured, or why it ended early and what it measured until then.
    pub fn outcome(mut self) -> Result<NetRun, Box<Aborted>> {
        match self.ended.take() {
            Some(Ok(())) => Ok(self.into_run()),
            Some(Err(error)) => Err(Box::new(Aborted { partial: self.partial(), error })),
            None => {
                let error = CoordError::Aborted("the run had not ended".into());
                Err(Box::new(Aborted { partial: self.partial(), error }))
            }
        }
    }

    fn sc(&self) -> &Scenario {
        &self.cfg.setup.scenario
    }

    fn now_s(&self) -> f64 {
        self.now.as_secs_f64()
    }

    /// The run is over: on a failure every player with a connection is told why.
    fn end(&mut self, result: Result<(), CoordError>) {
        if let Err(e) = &result {
            tracing::error!("run aborted: {e}");
            let msg = ToPlayer::Abort { reason: e.to_string() };
            for id in self.roster.ids().collect::<Vec<_>>() {
                if let Some(conn) = self.roster.slot(id).conn {
                    self.out.push_back(Output::Send { conn, msg: msg.clone() });
                }
            }
        }
        self.close_all();
        self.stage = Stage::Ended;
        self.ended = Some(result);
        self.out.push_back(Output::Ended);
    }

    fn close_all(&mut self) {
        for id in self.roster.ids().collect::<Vec<_>>() {
            if let Some(conn) = self.roster.slot_mut(id).conn.take() {
                self.out.push_back(Output::Close { conn });
            }
        }
    }
}
