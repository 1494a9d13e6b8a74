//! N [`Node`]s in one process with a stand-in coordinator: connections are numbered here, bytes
//! move between the nodes in a seeded order (each connection in order, as TCP keeps it), and the
//! clock only moves to the nodes' own timeouts. The links' whole life runs (dial, handshake,
//! stream, tags, end), and lockstep stays bit-exact with the simulator.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use tokio::time::Instant;

use super::{Input, Node, NodeOutput, NodeSetup};
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;
use crate::net::link::ConnId;
use crate::net::proto::{ClockMode, FinalReport, LinkFault, PeerInfo, RunParams, ToCoordinator, ToPlayer, Welcome};
use crate::scenario::{Scenario, Setup};

struct World {
    nodes: Vec<Node>,
    now: Instant,
    rng: SplitMix64,
    next_conn: u64,
    /// Open connections: (dialer, acceptor).
    conns: BTreeMap<ConnId, (usize, usize)>,
    flight: VecDeque<(ConnId, usize, Vec<u8>)>,
    ready: usize,
    finals: BTreeMap<usize, FinalReport>,
    ended: BTreeMap<usize, Result<(), String>>,
    ticks: u64,
    finished: bool,
    /// Batch numbers the coordinator read, per node; and how many batches a coordinator that
    /// comes back claims it lost (it answers a registration with `have` that much lower).
    batches: BTreeMap<usize, Vec<u64>>,
    forget: u64,
}

fn addr(i: usize) -> String {
    format!("player-{i}")
}

impl World {
    fn new(overrides: &[&str], seed: u64) -> (Self, Setup) {
        Self::with_grace(overrides, seed, Duration::ZERO)
    }

    fn with_grace(overrides: &[&str], seed: u64, grace: Duration) -> (Self, Setup) {
        let ov: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        let setup = Setup::new(Scenario::load(None, &ov).unwrap()).unwrap();
        let params = RunParams { batch: 8, tag_every: 4, ..RunParams::defaults(ClockMode::Lockstep, 1.0) };
        let now = Instant::now();
        let players = setup.players();
        let peers: Vec<PeerInfo> = (0..players.len()).map(|i| PeerInfo { id: PlayerId::from_index(i), addr: addr(i) }).collect();
        let nodes = players
            .into_iter()
            .enumerate()
            .map(|(i, player)| {
                let welcome = Welcome {
                    scenario: String::new(),
                    source: String::new(),
                    digest: "run".into(),
                    peers: peers.clone(),
                    params,
                    recovery: None,
                    solved: None,
                };
                let setup = NodeSetup {
                    player,
                    welcome,
                    starts: BTreeMap::new(),
                    secret: std::sync::Arc::from(&b"world secret"[..]),
                    grace,
                    checkpoint: false,
                    restarted: None,
                    seed: [i as u8; 32],
                    channels: Vec::new(),
                    shaping: Vec::new(),
                    drain_allowance: Duration::ZERO,
                };
                Node::new(setup, now).unwrap()
            })
            .collect();
        let ticks = setup.sampling().ticks;
        let w = Self {
            nodes,
            now,
            rng: SplitMix64::new(seed),
            next_conn: 0,
            conns: BTreeMap::new(),
            flight: VecDeque::new(),
            ready: 0,
            finals: BTreeMap::new(),
            ended: BTreeMap::new(),
            ticks,
            finished: false,
            batches: BTreeMap::new(),
            forget: 0,
        };
        (w, setup)
    }

    fn feed(&mut self, i: usize, input: Input) {
        let now = self.now;
        self.nodes[i].handle(input, now);
        self.outputs(i);
    }

    fn other(&self, conn: ConnId, i: usize) -> Option<usize> {
        self.conns.get(&conn).map(|&(d, a)| if d == i { a } else { d })
    }

    fn outputs(&mut self, i: usize) {
        while let Some(o) = self.nodes[i].poll() {
            match o {
                NodeOutput::Transmit(t) => {
                    if let Some(to) = self.other(t.conn, i) {
                        self.flight.push_back((t.conn, to, t.bytes));
                    }
                }
                NodeOutput::Dial { peer, addr: a } => {
                    let target = (0..self.nodes.len()).find(|&j| addr(j) == a).unwrap();
                    self.next_conn += 1;
                    let conn = ConnId(self.next_conn);
                    self.conns.insert(conn, (i, target));
                    self.feed(target, Input::Accepted { conn });
                    self.feed(i, Input::Dialed { peer, conn });
                }
                NodeOutput::Close { conn } => {
                    if let Some(to) = self.other(conn, i) {
                        self.conns.remove(&conn);
                        self.flight.retain(|f| f.0 != conn);
                        self.feed(to, Input::Closed { conn });
                    }
                }
                NodeOutput::ToCoordinator(msg) => self.coordinator(i, msg),
                NodeOutput::Register { continuing, .. } => {
                    let have = self.batches.get(&i).and_then(|b| b.last()).map_or(0, |&s| s.saturating_sub(self.forget));
                    assert!(continuing.acked <= have, "it claims acknowledgements it never got");
                    self.feed(i, Input::Registered { have });
                }
                NodeOutput::Checkpoint(_) => {}
                NodeOutput::End(r) => {
                    self.ended.insert(i, r.map_err(|e| e.to_string()));
                }
            }
        }
        self.feed_idle(i);
    }

    fn feed_idle(&mut self, i: usize) {
        let now = self.now;
        self.nodes[i].handle(Input::Idle, now);
    }

    fn coordinator(&mut self, i: usize, msg: ToCoordinator) {
        match msg {
            ToCoordinator::Ready { .. } => {
                self.ready += 1;
                if self.ready == self.nodes.len() {
                    let until = self.ticks;
                    (0..self.nodes.len()).for_each(|j| self.feed(j, Input::Control(ToPlayer::Grant { until })));
                }
            }
            ToCoordinator::Batch(b) => self.batches.entry(i).or_default().push(b.seq),
            ToCoordinator::Final(r) => {
                self.finals.insert(i, *r);
                // The coordinator hangs up once it has the report.
                self.feed(i, Input::ControlLost { why: "hung up".into() });
            }
            _ => {}
        }
    }

    /// One step: a chunk of bytes on a random connection (in its order), else the Finish, else
    /// time to the next timeout. False when nothing is left to happen.
    fn step(&mut self) -> bool {
        if !self.flight.is_empty() {
            let pick = (self.rng.next_u64() % self.flight.len() as u64) as usize;
            let (conn, to) = (self.flight[pick].0, self.flight[pick].1);
            let first = self.flight.iter().position(|f| f.0 == conn && f.1 == to).unwrap();
            let (_, _, bytes) = self.flight.remove(first).unwrap();
            self.feed(to, Input::Received { conn, bytes });
            return true;
        }
        if !self.finished && self.nodes.iter().all(|n| n.core().next_tick() >= self.ticks) {
            self.finished = true;
            let ticks = self.ticks;
            (0..self.nodes.len()).for_each(|j| self.feed(j, Input::Control(ToPlayer::Finish { ticks })));
            return true;
        }
        let Some(at) = self.nodes.iter().filter_map(Node::poll_timeout).min() else { return false };
        self.now = self.now.max(at);
        (0..self.nodes.len()).for_each(|j| self.feed(j, Input::Timeout));
        true
    }

    fn run(&mut self, mut between: impl FnMut(&mut Self)) {
        (0..self.nodes.len()).for_each(|i| self.outputs(i));
        for _ in 0..1_000_000 {
            between(self);
            if self.ended.len() == self.nodes.len() || !self.step() {
                return;
            }
        }
        panic!("the world did not finish");
    }
}

#[test]
fn nodes_over_in_memory_connections_give_the_simulation_bit_for_bit() {
    for seed in 0..3 {
        let (mut w, setup) = World::new(&["run.duration=3"], seed);
        w.run(|_| {});
        assert!(w.ended.values().all(Result::is_ok), "seed {seed}: every node ended well: {:?}", w.ended);
        let got: Vec<Vec<f64>> = w.finals.values().map(|r| r.state.clone()).collect();
        assert_eq!(got, crate::sim::simulate(&setup, false).final_states, "seed {seed}");
        let r = &w.finals[&0];
        assert!(r.links.iter().all(|l| l.stats.tags_verified > 0 && l.stats.connections == 1), "{:?}", r.links);
    }
}

#[test]
fn a_reset_and_a_cut_in_the_middle_of_the_run_lose_nothing() {
    let (mut w, setup) = World::new(&["run.duration=3"], 5);
    let mut faults = 0;
    w.run(|w| {
        let t = w.nodes[0].core().next_tick();
        let now = w.now;
        if faults == 0 && t >= 5 {
            faults += 1;
            w.nodes[0].handle(Input::Control(ToPlayer::ResetLink { peer: PlayerId::from_index(1) }), now);
            w.outputs(0);
        } else if faults == 1 && t >= 12 {
            faults += 1;
            let cut = LinkFault::Cut { lasting: Duration::from_millis(200) };
            let peer = w.nodes[0].core().peers()[0];
            w.nodes[0].handle(Input::Control(ToPlayer::LinkFault { peer, fault: cut }), now);
            w.outputs(0);
        }
    });
    assert_eq!(faults, 2);
    assert!(w.ended.values().all(Result::is_ok), "{:?}", w.ended);
    let got: Vec<Vec<f64>> = w.finals.values().map(|r| r.state.clone()).collect();
    assert_eq!(got, crate::sim::simulate(&setup, false).final_states);
    let conns: u64 = w.finals[&0].links.iter().map(|l| l.stats.connections).sum();
    assert!(conns >= 4, "both links came back: {conns}");
}

#[test]
fn a_player_that_loses_its_coordinator_registers_again_and_sends_what_the_new_one_lacks() {
    let (mut w, setup) = World::with_grace(&["run.duration=3"], 2, Duration::from_secs(5));
    w.forget = 2;
    let mut lost = false;
    w.run(|w| {
        if !lost && w.batches.get(&0).map_or(0, Vec::len) >= 3 {
            lost = true;
            w.feed(0, Input::ControlLost { why: "the coordinator died".into() });
        }
    });
    assert!(lost);
    assert!(w.ended.values().all(Result::is_ok), "{:?}", w.ended);
    // Numbered 1, 2, ... in the process; the two the new coordinator lacked came again, once.
    let seqs = &w.batches[&0];
    let again: Vec<u64> = seqs.windows(2).filter(|p| p[1] <= p[0]).map(|p| p[1]).collect();
    assert_eq!(again.len(), 1, "one registration sent batches again: {seqs:?}");
    let at = seqs.windows(2).position(|p| p[1] <= p[0]).unwrap() + 1;
    assert_eq!(seqs[at], seqs[at - 1] - 1, "from the first the coordinator lacked: {seqs:?}");
    let got: Vec<Vec<f64>> = w.finals.values().map(|r| r.state.clone()).collect();
    assert_eq!(got, crate::sim::simulate(&setup, false).final_states);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

    /// Bytes from anyone on a player's port, before any handshake: refused, timed out or waiting,
    /// never a panic; and the run is unchanged.
    #[test]
    fn arbitrary_bytes_on_a_players_port_never_panic_it(
        chunks in proptest::collection::vec(proptest::collection::vec(proptest::prelude::any::<u8>(), 0..96), 0..8),
    ) {
        let (mut w, _) = World::new(&["run.duration=1"], 1);
        let conn = ConnId(1_000_000);
        w.feed(0, Input::Accepted { conn });
        for bytes in chunks {
            w.feed(0, Input::Received { conn, bytes });
        }
        w.run(|_| {});
        proptest::prop_assert_eq!(w.ended.len(), w.nodes.len());
        proptest::prop_assert!(w.ended.values().all(Result::is_ok), "{:?}", w.ended);
    }
}
