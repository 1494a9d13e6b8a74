//! The audit of a networked run, after the fact: do all copies of every x_hat agree with their
//! owner (digests at equal stream positions), and when did agreement come back after each fault.

use std::collections::HashMap;

use serde::Serialize;

use super::proto::{FinalReport, Sample};
use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::scenario::faults::{Fault, Target};

#[derive(Debug, Clone, Serialize)]
pub struct Divergence {
    pub tick: Option<u64>,
    /// The player holding the copy, and the player it is a copy of.
    pub holder: PlayerId,
    pub owner: PlayerId,
    pub next_k: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    pub checks: u64,
    pub agreed: u64,
    pub decoder_agreement: f64,
    /// Checks at the end, after every frame was drained.
    pub final_checks: u64,
    pub final_agreed: u64,
    pub first_divergence: Option<Divergence>,
}

/// What the coordinator knows of one executed fault.
#[derive(Debug, Clone)]
pub struct FaultRecord {
    pub fault: Fault,
    /// Wall seconds since the run began.
    pub start_s: f64,
    pub end_s: f64,
    /// Bytes of state moved to rebuild a killed player.
    pub state_bytes: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct FaultReport {
    pub kind: &'static str,
    pub target: Target,
    pub at_tick: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub end_tick: u64,
    /// Ticks from the fault's end until every copy touching its players agreed again.
    pub recovered_after_ticks: Option<u64>,
    /// Wall seconds from the fault's end to the release of that tick.
    pub recovered_after_s: Option<f64>,
    /// Handshake, replay and resync bits on the links touching the fault, from its start until
    /// recovery, plus any state moved to rebuild a killed player.
    pub recovery_bits: u64,
}

type Owners = HashMap<(PlayerId, u64), u64>;

fn owners(samples: &[Vec<Option<Sample>>], finals: &[FinalReport]) -> Owners {
    let mut m = HashMap::new();
    for s in samples.iter().flatten().flatten() {
        m.insert((s.id, s.own.next_k), s.own.digest);
    }
    for f in finals {
        m.insert((f.id, f.own.next_k), f.own.digest);
    }
    m
}

/// Checks every copy reported every `every` ticks, and the final copies.
pub fn agreement(samples: &[Vec<Option<Sample>>], finals: &[FinalReport], every: u64) -> Agreement {
    let own = owners(samples, finals);
    let (mut checks, mut agreed) = (0u64, 0u64);
    let mut first: Option<Divergence> = None;
    let check =
        |tick: Option<u64>, holder: PlayerId, owner: PlayerId, next_k: u64, digest: u64, first: &mut Option<Divergence>| -> Option<bool> {
            let want = own.get(&(owner, next_k))?;
            let ok = *want == digest;
            if !ok && first.as_ref().is_none_or(|f| f.tick > tick) {
                *first = Some(Divergence { tick, holder, owner, next_k });
            }
            Some(ok)
        };
    for s in samples.iter().flatten().flatten().filter(|s| s.k % every.max(1) == 0) {
        for (owner, c) in &s.copies {
            if let Some(ok) = check(Some(s.k), s.id, *owner, c.next_k, c.digest, &mut first) {
                checks += 1;
                agreed += ok as u64;
            }
        }
    }
    let (mut fchecks, mut fagreed) = (0u64, 0u64);
    for f in finals {
        for (owner, c) in &f.copies {
            let ok = check(None, f.id, *owner, c.next_k, c.digest, &mut first).unwrap_or(false);
            // At the end a copy must also have caught up with its owner's stream.
            let caught_up = finals.iter().find(|g| g.id == *owner).is_some_and(|g| g.own.next_k == c.next_k);
            fchecks += 1;
            fagreed += (ok && caught_up) as u64;
            if !caught_up && first.is_none() {
                first = Some(Divergence { tick: None, holder: f.id, owner: *owner, next_k: c.next_k });
            }
        }
    }
    let total = checks + fchecks;
    Agreement {
        checks: total,
        agreed: agreed + fagreed,
        decoder_agreement: if total == 0 { 1.0 } else { (agreed + fagreed) as f64 / total as f64 },
        final_checks: fchecks,
        final_agreed: fagreed,
        first_divergence: first,
    }
}

/// Every directed link (holder, owner) with an end among `players`.
fn links(graph: &Graph, players: &[PlayerId]) -> Vec<(PlayerId, PlayerId)> {
    let mut out = Vec::new();
    for h in PlayerId::all(graph.players()) {
        for &(o, _) in graph.neighbors(h.index()) {
            let o = PlayerId::from_index(o);
            if players.contains(&h) || players.contains(&o) {
                out.push((h, o));
            }
        }
    }
    out
}

fn restored(samples: &[Vec<Option<Sample>>], own: &Owners, pairs: &[(PlayerId, PlayerId)], k: usize) -> bool {
    pairs.iter().all(|&(h, o)| {
        let (Some(Some(hs)), Some(Some(os))) = (samples[h.index()].get(k), samples[o.index()].get(k)) else { return false };
        let Some((_, c)) = hs.copies.iter().find(|(p, _)| *p == o) else { return false };
        c.next_k + 1 >= os.own.next_k && own.get(&(o, c.next_k)) == Some(&c.digest)
    })
}

fn overhead_at(graph: &Graph, samples: &[Vec<Option<Sample>>], h: PlayerId, o: PlayerId, k: usize) -> Option<u64> {
    let slot = graph.neighbors(h.index()).iter().position(|&(j, _)| j == o.index())?;
    let mine = &samples[h.index()];
    mine.get(..=k.min(mine.len().saturating_sub(1)))?.iter().rev().flatten().next()?.overhead_bytes.get(slot).copied()
}

pub fn faults(
    graph: &Graph,
    samples: &[Vec<Option<Sample>>],
    finals: &[FinalReport],
    tick_wall: &[f64],
    records: &[FaultRecord],
) -> Vec<FaultReport> {
    let own = owners(samples, finals);
    let ticks = samples.first().map_or(0, Vec::len);
    records
        .iter()
        .map(|r| {
            let end_tick = tick_wall.iter().position(|&w| w >= r.end_s).unwrap_or(tick_wall.len()).max(r.fault.at() as usize);
            let players = r.fault.players();
            let pairs = links(graph, &players);
            let back = (end_tick..ticks).find(|&k| restored(samples, &own, &pairs, k));
            let recovery_bits = back.map_or(0, |k| {
                let start = r.fault.at().saturating_sub(1) as usize;
                let moved: u64 = pairs
                    .iter()
                    .map(|&(h, o)| {
                        let after = overhead_at(graph, samples, h, o, k).unwrap_or(0);
                        let before = overhead_at(graph, samples, h, o, start).unwrap_or(0);
                        // A restarted process counts from zero again.
                        if after >= before {
                            after - before
                        } else {
                            after
                        }
                    })
                    .sum();
                8 * (moved + r.state_bytes)
            });
            FaultReport {
                kind: r.fault.name(),
                target: r.fault.target(),
                at_tick: r.fault.at(),
                start_s: r.start_s,
                end_s: r.end_s,
                end_tick: end_tick as u64,
                recovered_after_ticks: back.map(|k| (k - end_tick) as u64),
                recovered_after_s: back.map(|k| (tick_wall.get(k).copied().unwrap_or(r.end_s) - r.end_s).max(0.0)),
                recovery_bits,
            }
        })
        .collect()
}
