//! The core's decisions, driven by hand: no sockets, no processes, a clock the test moves.
//! `Run` plays the players (their registrations, readiness and batches) and keeps every output.

mod clock;
mod faults;
mod hostile;
mod resume;

use std::time::Duration;

use super::stage::Stage;
use super::{ConnId, CoordinatorCore, CoreConfig, Input, Output};
use crate::core::id::PlayerId;
use crate::net::coordinator::record::Entry;
use crate::net::coordinator::roster::Phase;
use crate::net::proto::{Batch, ClockMode, Registration, RunParams, ToCoordinator, ToPlayer, PROTOCOL_VERSION};
use crate::scenario::{Scenario, Setup};

/// The five-player paper scenario of `scenarios/faults-lockstep.toml`, with `faults` (TOML
/// `[[faults]]` tables) in place of its own.
fn setup(faults: &str) -> Setup {
    let text = include_str!("../../../../../scenarios/faults-lockstep.toml");
    let head = text.split("[[faults]]").next().unwrap_or(text);
    let sc = Scenario::from_str(&format!("{head}{faults}"), "test", &[]).expect("the test scenario parses");
    Setup::new(sc).expect("the test scenario has an equilibrium")
}

fn config(setup: Setup, clock: ClockMode) -> CoreConfig {
    CoreConfig {
        setup,
        params: RunParams::defaults(clock, 10.0),
        window: 8,
        max_lag: None,
        resets: Vec::new(),
        checkpoints: false,
        wait_bound: Duration::from_secs(5),
        record: true,
        launcher: true,
        progress: false,
        addr: "127.0.0.1:1".into(),
        started_unix: 1_000.0,
        launch_lead: Duration::ZERO,
    }
}

pub(super) fn id(n: u32) -> PlayerId {
    PlayerId::from_number(n).expect("ids from 1")
}

/// A core, the players' connections, the time, and every output so far.
struct Run {
    core: CoordinatorCore,
    now: Duration,
    conns: Vec<ConnId>,
    next_conn: u64,
    seqs: Vec<u64>,
    outputs: Vec<Output>,
}

impl Run {
    fn new(cfg: CoreConfig) -> Self {
        let players = cfg.setup.scenario.graph.players();
        let core = CoordinatorCore::new(cfg, Duration::ZERO);
        Self { core, now: Duration::ZERO, conns: Vec::new(), next_conn: 0, seqs: vec![0; players], outputs: Vec::new() }
    }

    fn players(&self) -> usize {
        self.seqs.len()
    }

    fn feed(&mut self, input: Input) -> Vec<Output> {
        self.core.handle(input, self.now);
        let mut got = Vec::new();
        while let Some(o) = self.core.poll() {
            got.push(o);
        }
        self.outputs.extend(got.iter().cloned());
        got
    }

    fn register(&mut self, n: u32, incarnation: u64) -> Vec<Output> {
        let conn = ConnId(self.next_conn);
        self.next_conn += 1;
        let i = id(n).index();
        if self.conns.len() <= i {
            self.conns.resize(i + 1, ConnId(u64::MAX));
        }
        self.conns[i] = conn;
        self.seqs[i] = 0;
        let reg = Registration {
            version: PROTOCOL_VERSION,
            id: id(n),
            listen: format!("127.0.0.1:{}", 9000 + n),
            pid: 100 + n,
            nonce: [0; 32],
            incarnation,
            checkpoint: None,
            continuing: None,
        };
        self.feed(Input::Registered { conn, id: id(n), reg: Box::new(reg) })
    }

    fn say(&mut self, n: u32, msg: ToCoordinator) -> Vec<Output> {
        let conn = self.conns[id(n).index()];
        self.feed(Input::Message { conn, msg })
    }

    /// Every player registers and is ready: the clock starts.
    fn start(&mut self) -> Vec<Output> {
        for n in 1..=self.players() as u32 {
            self.register(n, u64::from(n));
        }
        let mut out = Vec::new();
        for n in 1..=self.players() as u32 {
            out = self.say(n, ToCoordinator::Ready { peers: 2 });
        }
        out
    }

    /// Player `n` reports every tick below `done`.
    fn done(&mut self, n: u32, done: u64) -> Vec<Output> {
        let i = id(n).index();
        self.seqs[i] += 1;
        let links = self.core.sc().graph.degree(i);
        let b = Batch { seq: self.seqs[i], done, rows: Vec::new(), digests: Vec::new(), overhead_bytes: vec![0; links] };
        self.say(n, ToCoordinator::Batch(Box::new(b)))
    }

    /// Every live player reports every tick below `done`.
    fn all_done(&mut self, done: u64) -> Vec<Output> {
        let mut out = Vec::new();
        for n in 1..=self.players() as u32 {
            if self.core.roster.is_live(id(n)) {
                out.extend(self.done(n, done));
            }
        }
        out
    }

    /// Moves the clock to the core's next deadline and fires it.
    fn fire(&mut self) -> Vec<Output> {
        let due = self.core.poll_timeout().expect("the core waits for a deadline");
        self.now = self.now.max(due);
        self.feed(Input::Timeout)
    }

    fn records(&self) -> Vec<Entry> {
        self.outputs.iter().filter_map(|o| if let Output::Record(e) = o { Some(e.clone()) } else { None }).collect()
    }

    fn phases(&self) -> Vec<&'static str> {
        let r = &self.core.roster;
        r.ids().map(|i| phase_name(&r.slot(i).phase)).collect()
    }
}

fn phase_name(p: &Phase) -> &'static str {
    match p {
        Phase::Live => "live",
        Phase::Dying => "dying",
        Phase::Down => "down",
        Phase::Rejoining(_) => "rejoining",
        Phase::Welcomed => "welcomed",
        Phase::Resuming => "resuming",
    }
}

/// The messages sent, with the player each went to (by its connection).
fn sent(run: &Run, out: &[Output]) -> Vec<(PlayerId, ToPlayer)> {
    out.iter()
        .filter_map(|o| match o {
            Output::Send { conn, msg } => {
                let i = run.conns.iter().position(|c| c == conn)?;
                Some((PlayerId::from_index(i), msg.clone()))
            }
            _ => None,
        })
        .collect()
}

fn grants(out: &[Output]) -> Vec<u64> {
    let mut g: Vec<u64> =
        out.iter().filter_map(|o| if let Output::Send { msg: ToPlayer::Grant { until }, .. } = o { Some(*until) } else { None }).collect();
    g.dedup();
    g
}

#[test]
fn a_second_registration_for_one_id_is_refused_and_closed_and_the_first_kept() {
    let mut run = Run::new(config(setup(""), ClockMode::Lockstep));
    run.register(1, 1);
    let first = run.conns[0];
    let out = run.register(1, 2);
    let refused = run.conns[0];
    assert!(out.contains(&Output::Send { conn: refused, msg: ToPlayer::Refused { code: crate::net::proto::Refusal::Registered } }));
    assert!(out.contains(&Output::Close { conn: refused }));
    assert_eq!(run.core.roster.slot(id(1)).conn, Some(first));
    assert!(matches!(run.core.stage, Stage::Registering { .. }));
}
