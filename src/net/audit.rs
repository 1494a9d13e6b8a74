//! The audit, online and with no I/O: every copy of every x_hat is checked against its owner's
//! digest at the same stream position. Each check is agreed, diverged or unverifiable (no owner
//! digest at that position exists), and a divergence asks for a repair. `recovery` follows the
//! faults until every copy touching them agrees again.

use std::collections::HashMap;

use serde::Serialize;

use crate::core::id::PlayerId;
use crate::net::proto::{CopyDigest, FinalReport};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Divergence {
    /// The tick at which it was seen (None: at the end).
    pub tick: Option<u64>,
    /// The player holding the copy, and the player it is a copy of.
    pub holder: PlayerId,
    pub owner: PlayerId,
    pub next_k: u64,
}

/// A divergence, and whether a later check of the same copy agreed.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Seen {
    #[serde(flatten)]
    pub divergence: Divergence,
    /// The tick of the first agreeing check after it.
    pub repaired_at: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    pub checks: u64,
    pub agreed: u64,
    pub diverged: u64,
    pub unverifiable: u64,
    /// agreed / checks.
    pub decoder_agreement: f64,
    /// Checks at the end, after every stream ended: each copy against its owner's final state.
    pub final_checks: u64,
    pub final_agreed: u64,
    pub first_divergence: Option<Divergence>,
    pub divergences: Vec<Seen>,
}

/// The outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Agreed,
    Diverged,
}

/// A check the auditor resolved, for the coordinator to act on (repairs, fault recovery).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Checked {
    pub holder: PlayerId,
    pub owner: PlayerId,
    pub next_k: u64,
    pub tick: u64,
    pub outcome: Outcome,
}

/// A multiply-rotate hasher for the audit's small integer keys: the maps are hit for every
/// digest of every player, and SipHash's resistance to chosen keys is not needed here.
#[derive(Default, Clone, Copy)]
pub struct FastHash(u64);

impl std::hash::Hasher for FastHash {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }

    fn write_u32(&mut self, v: u32) {
        self.write_u64(v as u64);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

type Fast = std::hash::BuildHasherDefault<FastHash>;

/// Copy digests waiting for their owner's: (owner, position) -> (holder, digest, tick).
type Pending = HashMap<(PlayerId, u64), Vec<(PlayerId, u64, u64)>, Fast>;

#[derive(Debug, Default)]
pub struct Auditor {
    /// Owner digests by (owner, position).
    owners: HashMap<(PlayerId, u64), u64, Fast>,
    pending: Pending,
    agreed: u64,
    diverged: u64,
    first: Option<Divergence>,
    seen: Vec<Seen>,
    finals: Option<(u64, u64)>,
}

impl Auditor {
    fn check(&mut self, holder: PlayerId, owner: PlayerId, next_k: u64, digest: u64, want: u64, tick: u64) -> Checked {
        let outcome = if digest == want { Outcome::Agreed } else { Outcome::Diverged };
        match outcome {
            Outcome::Agreed => {
                self.agreed += 1;
                self.repaired(holder, owner, next_k, tick);
            }
            Outcome::Diverged => {
                self.diverged += 1;
                let d = Divergence { tick: Some(tick), holder, owner, next_k };
                // The first one seen stays the first one: nothing later overwrites it.
                self.first.get_or_insert(d);
                self.seen.push(Seen { divergence: d, repaired_at: None });
            }
        }
        Checked { holder, owner, next_k, tick, outcome }
    }

    /// `holder`'s copy of `owner` agreed at `next_k`: what diverged up to there is repaired.
    fn repaired(&mut self, holder: PlayerId, owner: PlayerId, next_k: u64, tick: u64) {
        let open = |s: &&mut Seen| s.divergence.holder == holder && s.divergence.owner == owner && s.repaired_at.is_none();
        for s in self.seen.iter_mut().filter(open).filter(|s| next_k >= s.divergence.next_k) {
            s.repaired_at = Some(tick);
        }
    }

    /// `owner`'s own digest at a position; resolves the copies that waited for it.
    pub fn owner(&mut self, owner: PlayerId, at: CopyDigest) -> Vec<Checked> {
        self.owners.insert((owner, at.next_k), at.digest);
        let waiting = self.pending.remove(&(owner, at.next_k)).unwrap_or_default();
        waiting.into_iter().map(|(holder, digest, tick)| self.check(holder, owner, at.next_k, digest, at.digest, tick)).collect()
    }

    /// `holder`'s copy of `owner` at a position, reported with tick `tick`.
    pub fn copy(&mut self, holder: PlayerId, owner: PlayerId, at: CopyDigest, tick: u64) -> Option<Checked> {
        match self.owners.get(&(owner, at.next_k)).copied() {
            Some(want) => Some(self.check(holder, owner, at.next_k, at.digest, want, tick)),
            None => {
                self.pending.entry((owner, at.next_k)).or_default().push((holder, at.digest, tick));
                None
            }
        }
    }

    /// `owner`'s stream starts again at `from`: what was said about its positions from there on
    /// belonged to a stream that no longer exists.
    pub fn forget(&mut self, owner: PlayerId, from: u64) {
        self.owners.retain(|&(o, k), _| o != owner || k < from);
        self.pending.retain(|&(o, k), _| o != owner || k < from);
    }

    /// `holder` set its copy of `owner` back to `from`: what it said about positions from there
    /// on was about frames the owner's rebuilt stream does not have.
    pub fn forget_copies(&mut self, holder: PlayerId, owner: PlayerId, from: u64) {
        for ((o, k), waiting) in self.pending.iter_mut() {
            if *o == owner && *k >= from {
                waiting.retain(|(h, _, _)| *h != holder);
            }
        }
        self.pending.retain(|_, w| !w.is_empty());
    }

    /// The end, after tick `end_tick`: each copy must agree with its owner's final state and
    /// have caught up with it. A copy that does is repaired of what diverged before, as a later
    /// agreeing check repairs it during the run (a divergence in the last ticks has no other).
    pub fn finish(&mut self, finals: &[FinalReport], end_tick: u64) {
        let (mut checks, mut agreed) = (0u64, 0u64);
        for f in finals {
            for (owner, c) in &f.copies {
                checks += 1;
                let ok = finals.iter().find(|g| g.id == *owner).is_some_and(|g| g.own == *c);
                agreed += ok as u64;
                if ok {
                    self.repaired(f.id, *owner, c.next_k, end_tick);
                } else {
                    let d = Divergence { tick: None, holder: f.id, owner: *owner, next_k: c.next_k };
                    self.first.get_or_insert(d);
                    self.seen.push(Seen { divergence: d, repaired_at: None });
                }
            }
        }
        self.finals = Some((checks, agreed));
    }

    pub fn report(&self) -> Agreement {
        let unverifiable: u64 = self.pending.values().map(|v| v.len() as u64).sum();
        let (final_checks, final_agreed) = self.finals.unwrap_or((0, 0));
        let checks = self.agreed + self.diverged + unverifiable + final_checks;
        let agreed = self.agreed + final_agreed;
        Agreement {
            checks,
            agreed,
            diverged: self.diverged + (final_checks - final_agreed),
            unverifiable,
            decoder_agreement: if checks == 0 { 1.0 } else { agreed as f64 / checks as f64 },
            final_checks,
            final_agreed,
            first_divergence: self.first,
            divergences: self.seen.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(n: u32) -> PlayerId {
        PlayerId::from_number(n).unwrap()
    }

    fn at(next_k: u64, digest: u64) -> CopyDigest {
        CopyDigest { next_k, digest }
    }

    #[test]
    fn a_check_is_agreed_diverged_or_unverifiable_never_skipped() {
        let mut a = Auditor::default();
        a.owner(id(1), at(4, 40));
        assert_eq!(a.copy(id(2), id(1), at(4, 40), 4).unwrap().outcome, Outcome::Agreed);
        assert_eq!(a.copy(id(3), id(1), at(4, 41), 4).unwrap().outcome, Outcome::Diverged);
        // No owner digest yet: it waits, and counts as unverifiable if none ever comes.
        assert!(a.copy(id(2), id(1), at(5, 50), 5).is_none());
        assert!(a.copy(id(2), id(1), at(6, 60), 6).is_none());
        let r = a.owner(id(1), at(5, 50));
        assert_eq!(r.len(), 1);
        let rep = a.report();
        assert_eq!((rep.checks, rep.agreed, rep.diverged, rep.unverifiable), (4, 2, 1, 1));
        assert_eq!(rep.decoder_agreement, 0.5);
    }

    #[test]
    fn the_first_divergence_is_never_overwritten_and_repairs_are_seen() {
        let mut a = Auditor::default();
        a.owner(id(1), at(4, 40));
        a.owner(id(1), at(8, 80));
        a.copy(id(2), id(1), at(4, 1), 4);
        a.copy(id(3), id(1), at(8, 2), 8);
        assert_eq!(a.report().first_divergence.unwrap().holder, id(2));
        a.copy(id(2), id(1), at(8, 80), 9);
        let rep = a.report();
        assert_eq!(rep.first_divergence.unwrap().holder, id(2));
        assert_eq!(rep.divergences[0].repaired_at, Some(9));
        assert_eq!(rep.divergences[1].repaired_at, None);
    }

    #[test]
    fn a_divergence_in_the_last_ticks_is_repaired_by_the_final_agreement_and_only_by_it() {
        let report = |id_: u32, own: CopyDigest, copies: Vec<(PlayerId, CopyDigest)>| FinalReport {
            id: id(id_),
            state: vec![],
            error: 0.0,
            stats: Default::default(),
            links: vec![],
            peak_rss_kb: 0,
            bad_handshakes: 0,
            auth_failures: 0,
            decode_errors: 0,
            telemetry_bytes: 0,
            own,
            copies,
            overruns: 0,
            tick_span_s: 0.0,
            ticks_processed: 0,
        };
        for (copy, repaired) in [(at(12, 120), Some(20)), (at(12, 7), None)] {
            let mut a = Auditor::default();
            a.owner(id(1), at(8, 80));
            a.copy(id(2), id(1), at(8, 1), 19);
            a.finish(&[report(1, at(12, 120), vec![]), report(2, at(0, 0), vec![(id(1), copy)])], 20);
            assert_eq!(a.report().divergences[0].repaired_at, repaired, "final copy {copy:?}");
        }
    }
}
