//! An in-memory harness in the manner of quinn-proto's: N [`NodeCore`]s, their links as byte
//! streams through the real wire format, a coordinator that grants ticks and audits digests
//! online, and a virtual clock. Delivery order is drawn from a seed, so a property can be checked
//! over many schedules.

use std::collections::VecDeque;
use std::time::Duration;

use tokio::time::Instant;

use super::machine::{NodeCore, Output};
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;
use crate::net::audit::{Auditor, Outcome};
use crate::net::proto::{ClockMode, RunParams, ToCoordinator, ToPlayer};
use crate::net::wire::{Item, StreamReader, Wire};
use crate::scenario::{Scenario, Setup};

/// One directed link: the bytes in flight and the receiver's reader.
struct Pipe {
    from: PlayerId,
    to: PlayerId,
    bytes: VecDeque<u8>,
    reader: StreamReader,
    ended: bool,
}

pub(super) struct Harness {
    pub(super) setup: Setup,
    pub(super) cores: Vec<NodeCore>,
    pipes: Vec<Pipe>,
    pub(super) auditor: Auditor,
    pub(super) repairs: Vec<(PlayerId, PlayerId)>,
    rng: SplitMix64,
    now: Instant,
    finished: bool,
}

impl Harness {
    pub(super) fn new(overrides: &[&str], seed: u64) -> Self {
        let ov: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        let setup = Setup::new(Scenario::load(None, &ov).unwrap()).unwrap();
        // Small batches, so the audit sees a divergence while the run still has ticks to go.
        let params = RunParams { batch: 8, ..RunParams::defaults(ClockMode::Lockstep, 1.0) };
        let now = Instant::now();
        let cores: Vec<NodeCore> = setup
            .players()
            .into_iter()
            .map(|p| {
                let wire = Wire::new(p.config().codec.clone(), params.tag_bytes as usize);
                let framing = wire.framing(params.tag_every as u64);
                let id = p.id();
                let channels: Vec<_> = p.config().neighbors.iter().filter_map(|&(j, _)| setup.stream_model(j, id, framing)).collect();
                let mut core = NodeCore::new(p, params, wire, false, now);
                if !channels.is_empty() {
                    core.set_channels(channels);
                }
                core
            })
            .collect();
        let mut pipes = Vec::new();
        for c in &cores {
            for &to in c.peers() {
                let wire = Wire::new(c.player().config().codec.clone(), params.tag_bytes as usize);
                pipes.push(Pipe { from: c.player().id(), to, bytes: VecDeque::new(), reader: StreamReader::new(wire, 0), ended: false });
            }
        }
        Self { setup, cores, pipes, auditor: Auditor::default(), repairs: Vec::new(), rng: SplitMix64::new(seed), now, finished: false }
    }

    fn pipe(&mut self, from: PlayerId, to: PlayerId) -> &mut Pipe {
        self.pipes.iter_mut().find(|p| p.from == from && p.to == to).expect("a link of the graph")
    }

    /// Carries out what player i's core asked for: bytes into pipes, batches to the audit.
    fn outputs(&mut self, i: usize) {
        let me = PlayerId::from_index(i);
        while let Some(o) = self.cores[i].pop() {
            match o {
                Output::Send { to, item } => {
                    let peers: Vec<PlayerId> = to.map_or_else(|| self.cores[i].peers().to_vec(), |p| vec![p]);
                    for p in peers {
                        self.pipe(me, p).bytes.extend(item.bytes.iter());
                    }
                }
                Output::EndLinks => {
                    for p in self.cores[i].peers().to_vec() {
                        self.pipe(me, p).ended = true;
                    }
                }
                Output::Report(ToCoordinator::Batch(b)) => {
                    let tick = b.rows.last().map_or(b.done, |r| r.k);
                    let mut checks = Vec::new();
                    for d in b.digests {
                        if d.owner == me {
                            checks.extend(self.auditor.owner(me, d.at));
                        } else {
                            checks.extend(self.auditor.copy(me, d.owner, d.at, tick));
                        }
                    }
                    for c in checks.into_iter().filter(|c| c.outcome == Outcome::Diverged) {
                        self.repairs.push((c.holder, c.owner));
                        let now = self.now;
                        self.cores[c.owner.index()].control(ToPlayer::Repair { peer: c.holder }, now).unwrap();
                    }
                }
                Output::Report(_) | Output::Link { .. } | Output::Ticked => {}
            }
        }
    }

    /// Moves a random number of bytes along one random pipe and hands whole items over.
    fn deliver_some(&mut self) -> bool {
        let busy: Vec<usize> = (0..self.pipes.len()).filter(|&i| !self.pipes[i].bytes.is_empty()).collect();
        if busy.is_empty() {
            return false;
        }
        let i = busy[(self.rng.next_u64() % busy.len() as u64) as usize];
        let n = 1 + (self.rng.next_u64() % 8) as usize;
        let p = &mut self.pipes[i];
        let chunk: Vec<u8> = p.bytes.drain(..n.min(p.bytes.len())).collect();
        p.reader.push(&chunk);
        let (from, to) = (p.from, p.to);
        let mut items = Vec::new();
        while let Some(item) = p.reader.next(|_| {}).unwrap() {
            items.push(item);
        }
        for item in items {
            if !matches!(item, Item::Tag { .. } | Item::End { .. }) {
                self.cores[to.index()].item(from, item, self.now).unwrap();
            }
        }
        true
    }

    /// Runs the whole lockstep run; `between(h, tick)` sees the harness after each step.
    pub(super) fn run(&mut self, mut between: impl FnMut(&mut Self)) {
        let ticks = self.setup.sampling().ticks;
        for i in 0..self.cores.len() {
            self.cores[i].control(ToPlayer::Grant { until: ticks }, self.now).unwrap();
        }
        for _ in 0..10_000_000u64 {
            for i in 0..self.cores.len() {
                self.outputs(i);
            }
            self.now += Duration::from_micros(10);
            between(self);
            if self.deliver_some() {
                continue;
            }
            if !self.finished && self.cores.iter().all(|c| c.next_tick() >= ticks) {
                self.finished = true;
                for i in 0..self.cores.len() {
                    self.cores[i].control(ToPlayer::Finish { ticks }, self.now).unwrap();
                }
                continue;
            }
            if self.finished && self.pipes.iter().all(|p| p.ended && p.bytes.is_empty()) {
                for k in 0..self.pipes.len() {
                    let (from, to) = (self.pipes[k].from, self.pipes[k].to);
                    self.cores[to.index()].ended(from, self.now).unwrap();
                }
                for i in 0..self.cores.len() {
                    self.outputs(i);
                }
                assert!(self.cores.iter().all(NodeCore::finished), "every core finished");
                return;
            }
        }
        panic!("the harness did not finish");
    }

    pub(super) fn close(&mut self) -> Vec<Vec<f64>> {
        let now = self.now;
        self.cores
            .iter_mut()
            .map(|c| {
                let _ = c.close(now);
                c.player().state().to_vec()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::simulate;

    #[test]
    fn any_delivery_order_gives_the_simulation_bit_for_bit() {
        let ov = ["run.duration=3"];
        let setup = Setup::new(Scenario::load(None, &ov.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()).unwrap();
        let want = simulate(&setup, false).final_states;
        for seed in 0..6 {
            let mut h = Harness::new(&ov, seed);
            h.run(|_| {});
            let got = h.close();
            assert_eq!(got, want, "delivery order from seed {seed} changed a bit");
            assert_eq!(h.auditor.report().diverged, 0);
            assert_eq!(h.auditor.report().unverifiable, 0);
        }
    }

    #[test]
    fn over_a_channel_any_delivery_order_gives_the_simulation_bit_for_bit() {
        // Light, saturated, jittered, and slower than a period: arrivals that cross ticks and
        // cross each other's links.
        let channels = [
            ["channel.capacity_bps=2400", "channel.delay=0.01", "channel.jitter=0"],
            ["channel.capacity_bps=200", "channel.delay=0", "channel.jitter=0"],
            ["channel.capacity_bps=300", "channel.delay=0.1", "channel.jitter=0.05"],
            ["channel.capacity_bps=5000", "channel.delay=0.25", "channel.jitter=0.3"],
        ];
        for (c, ch) in channels.iter().enumerate() {
            let ov: Vec<&str> = ["run.duration=3"].into_iter().chain(ch.iter().copied()).collect();
            let setup = Setup::new(Scenario::load(None, &ov.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()).unwrap();
            let want = simulate(&setup, false);
            assert!(!want.channels.is_empty());
            assert_ne!(
                want.final_states,
                simulate(&Setup::new(Scenario::load(None, &["run.duration=3".into()]).unwrap()).unwrap(), false).final_states
            );
            for seed in 0..3 {
                let mut h = Harness::new(&ov, seed);
                h.run(|_| {});
                let got = h.close();
                assert_eq!(got, want.final_states, "channel {c}: delivery order from seed {seed} changed a bit");
                assert_eq!(h.auditor.report().diverged, 0);
            }
        }
    }

    #[test]
    fn a_corrupted_copy_is_seen_diverging_and_is_repaired_in_band() {
        let mut h = Harness::new(&["run.duration=10"], 7);
        let mut corrupted = false;
        h.run(|h| {
            if !corrupted && h.cores[1].next_tick() >= 10 {
                corrupted = true;
                // Player 2's copy of player 1's stream goes wrong, as a fault in memory would.
                h.cores[1].player_mut().corrupt_copy(PlayerId::from_index(0), 0.5);
            }
        });
        let r = h.auditor.report();
        assert!(corrupted);
        assert!(r.diverged > 0, "the audit saw it");
        let first = r.first_divergence.unwrap();
        assert_eq!((first.holder, first.owner), (PlayerId::from_index(1), PlayerId::from_index(0)));
        assert_eq!(h.repairs.first(), Some(&(first.holder, first.owner)), "the owner was ordered to repair it");
        assert!(r.divergences.iter().all(|d| d.repaired_at.is_some()), "every divergence was repaired: {:?}", r.divergences);
        // After the repair the copy agrees with its owner again.
        let holder = h.cores[1].player().peer_state(PlayerId::from_index(0)).unwrap();
        assert_eq!(holder, h.cores[0].player().own_state());
    }

    #[test]
    fn a_real_time_player_that_missed_the_last_ticks_keeps_its_state_instead_of_integrating_them() {
        let setup = Setup::new(Scenario::load(None, &[]).unwrap()).unwrap();
        let ticks = setup.sampling().ticks;
        let params = RunParams::defaults(ClockMode::Realtime, 10.0);
        let now = Instant::now();
        let p = setup.players().into_iter().next().unwrap();
        let wire = Wire::new(p.config().codec.clone(), params.tag_bytes as usize);
        let mut core = NodeCore::new(p, params, wire, false, now);
        let before = core.player().state().to_vec();
        // It never ran a tick (it came back after them) when the run's Finish came.
        core.control(ToPlayer::Finish { ticks }, now).unwrap();
        core.close(now);
        assert_eq!(core.player().state(), &before[..], "the ticks it never ran moved x^i");
        assert_eq!(core.player().time(), setup.sampling().time(ticks));
    }
}
