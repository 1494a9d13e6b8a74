//! The audit, online and with no I/O: every copy of every x_hat is checked against its owner's
//! digest at the same stream position. Each check is agreed, diverged or unverifiable (no owner
//! digest at that position exists), and a divergence asks for a repair. `recovery` follows the
//! faults until every copy touching them agrees again.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use crate::core::id::PlayerId;
use crate::net::proto::{CopyDigest, FinalReport};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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

/// Owner digests kept at least this many stream positions behind the last copy every holder
/// reported: a copy set back (by a rebuild, and never further than a link holds unproven items,
/// see [`Auditor::with_holders`]) is checked again against the owner's digests, which the owner
/// reports again from there.
pub const KEPT_BEHIND: u64 = 4096;

/// The most digests of one owner held at once (or twice its kept-behind window, if more), and
/// of copies of one owner waiting for theirs: far above what an honest run holds (the window
/// over audit_every, and a batch of each holder's), a bound on what a lying peer can make the
/// coordinator keep. Copies beyond it count as unverifiable.
pub const MAX_HELD: usize = 1 << 16;

#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Auditor {
    /// Owner digests by owner, then position; only those a copy may still be checked against,
    /// so that memory does not grow with the run.
    #[serde(serialize_with = "sorted")]
    owners: HashMap<PlayerId, BTreeMap<u64, u64>, Fast>,
    /// Per owner: each holder's furthest copy position reported. The holders are the graph's
    /// (`with_holders`), or those heard from.
    #[serde(serialize_with = "sorted")]
    reached: HashMap<PlayerId, Vec<(PlayerId, u64)>, Fast>,
    /// Owner digests kept this far behind every holder (0: [`KEPT_BEHIND`]).
    kept_behind: u64,
    #[serde(serialize_with = "sorted")]
    pending: Pending,
    /// Copies in `pending` per owner, and copies that found their owner's full (unverifiable).
    #[serde(serialize_with = "sorted")]
    waiting: HashMap<PlayerId, usize, Fast>,
    dropped: u64,
    agreed: u64,
    diverged: u64,
    first: Option<Divergence>,
    /// As (divergence, repaired_at) in a snapshot: the reports' flattened form is not one
    /// postcard can write.
    #[serde(with = "seen_pairs")]
    seen: Vec<Seen>,
    finals: Option<(u64, u64)>,
}

/// A map in key order: two auditors that hold the same serialise alike, whatever order their
/// tables grew in.
fn sorted<K: Ord + Serialize, V: Serialize, S: serde::Serializer>(m: &HashMap<K, V, Fast>, s: S) -> Result<S::Ok, S::Error> {
    m.iter().collect::<BTreeMap<_, _>>().serialize(s)
}

mod seen_pairs {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::{Divergence, Seen};

    pub fn serialize<S: Serializer>(seen: &[Seen], s: S) -> Result<S::Ok, S::Error> {
        seen.iter().map(|x| (x.divergence, x.repaired_at)).collect::<Vec<_>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Seen>, D::Error> {
        let pairs = Vec::<(Divergence, Option<u64>)>::deserialize(d)?;
        Ok(pairs.into_iter().map(|(divergence, repaired_at)| Seen { divergence, repaired_at }).collect())
    }
}

impl Auditor {
    /// An auditor that knows who holds a copy of each owner's stream (`holders[o]`), and keeps
    /// owner digests twice as far behind as a link's unproven items reach (`untagged`, at least
    /// [`KEPT_BEHIND`]).
    pub fn with_holders(holders: &[Vec<PlayerId>], untagged: u64) -> Self {
        let mut a = Self { kept_behind: KEPT_BEHIND.max(untagged.saturating_mul(2)), ..Self::default() };
        for (o, hs) in holders.iter().enumerate() {
            a.reached.insert(PlayerId::from_index(o), hs.iter().map(|&h| (h, 0)).collect());
        }
        a
    }

    /// Owner digests every holder's copy passed long ago are dropped.
    fn prune(&mut self, owner: PlayerId) {
        let Some(floor) = self.reached.get(&owner).and_then(|r| r.iter().map(|&(_, k)| k).min()) else { return };
        if let Some(d) = self.owners.get_mut(&owner) {
            *d = d.split_off(&floor.saturating_sub(self.kept_behind.max(KEPT_BEHIND)));
        }
    }

    fn copy_reached(&mut self, holder: PlayerId, owner: PlayerId, k: u64) {
        let r = self.reached.entry(owner).or_default();
        match r.iter_mut().find(|(h, _)| *h == holder) {
            Some((_, at)) => *at = (*at).max(k),
            None => r.push((holder, k)),
        }
        self.prune(owner);
    }

    fn recount_waiting(&mut self) {
        self.waiting.clear();
        for ((o, _), w) in &self.pending {
            *self.waiting.entry(*o).or_default() += w.len();
        }
    }

    /// Owner digests held now (bounded: see [`KEPT_BEHIND`]).
    pub fn held(&self) -> usize {
        self.owners.values().map(BTreeMap::len).sum()
    }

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

    /// `holder`'s copy of `owner` diverged and no agreeing check came after: a rebuild must not
    /// take it on trust (a flip the tags did not catch yet).
    pub fn unrepaired(&self, holder: PlayerId, owner: PlayerId) -> bool {
        self.seen.iter().any(|s| s.divergence.holder == holder && s.divergence.owner == owner && s.repaired_at.is_none())
    }

    /// `owner`'s own digest at a position; resolves the copies that waited for it.
    pub fn owner(&mut self, owner: PlayerId, at: CopyDigest) -> Vec<Checked> {
        let cap = MAX_HELD.max(2 * self.kept_behind as usize);
        let d = self.owners.entry(owner).or_default();
        d.insert(at.next_k, at.digest);
        if d.len() > cap {
            d.pop_first();
        }
        let waiting = self.pending.remove(&(owner, at.next_k)).unwrap_or_default();
        if let Some(w) = self.waiting.get_mut(&owner) {
            *w -= waiting.len();
            // None waiting is no entry, as a recount leaves it (and as a snapshot compares it).
            if *w == 0 {
                self.waiting.remove(&owner);
            }
        }
        waiting.into_iter().map(|(holder, digest, tick)| self.check(holder, owner, at.next_k, digest, at.digest, tick)).collect()
    }

    /// `holder`'s copy of `owner` at a position, reported with tick `tick`.
    pub fn copy(&mut self, holder: PlayerId, owner: PlayerId, at: CopyDigest, tick: u64) -> Option<Checked> {
        let checked = match self.owners.get(&owner).and_then(|d| d.get(&at.next_k)).copied() {
            Some(want) => Some(self.check(holder, owner, at.next_k, at.digest, want, tick)),
            None if self.waiting.get(&owner).is_some_and(|&w| w >= MAX_HELD) => {
                self.dropped += 1;
                None
            }
            None => {
                *self.waiting.entry(owner).or_default() += 1;
                self.pending.entry((owner, at.next_k)).or_default().push((holder, at.digest, tick));
                None
            }
        };
        self.copy_reached(holder, owner, at.next_k);
        checked
    }

    /// `owner`'s stream starts again at `from`: what was said about its positions from there on
    /// belonged to a stream that no longer exists.
    pub fn forget(&mut self, owner: PlayerId, from: u64) {
        if let Some(d) = self.owners.get_mut(&owner) {
            d.split_off(&from);
        }
        self.pending.retain(|&(o, k), _| o != owner || k < from);
        self.recount_waiting();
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
        self.recount_waiting();
        // It reports these positions again, and they are checked against the owner's digests.
        if let Some((_, at)) = self.reached.get_mut(&owner).and_then(|r| r.iter_mut().find(|(h, _)| *h == holder)) {
            *at = (*at).min(from);
        }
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
        let unverifiable: u64 = self.pending.values().map(|v| v.len() as u64).sum::<u64>() + self.dropped;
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
    fn owner_digests_every_holder_passed_are_dropped_and_a_copy_set_back_is_still_checked() {
        let mut a = Auditor::with_holders(&[vec![id(2), id(3)], vec![id(1)], vec![id(1)]], 0);
        let owner = id(1);
        for k in (0..1_000_000u64).step_by(4) {
            a.owner(owner, at(k, k));
            assert_eq!(a.copy(id(2), owner, at(k, k), k).unwrap().outcome, Outcome::Agreed);
            // Holder 3 lags by 100 positions: the owner's digests wait for it.
            if k >= 100 {
                assert_eq!(a.copy(id(3), owner, at(k - 100, k - 100), k).unwrap().outcome, Outcome::Agreed);
            }
        }
        assert!(a.held() <= (KEPT_BEHIND + 100) as usize / 4 + 2, "{} digests held", a.held());
        // Set back by a rebuild to 999_000: it reports those positions again, and they check.
        a.forget_copies(id(2), owner, 999_000);
        assert_eq!(a.copy(id(2), owner, at(999_000, 999_000), 1).unwrap().outcome, Outcome::Agreed);
        assert_eq!(a.report().unverifiable, 0);
    }

    #[test]
    fn a_link_whose_unproven_items_reach_further_keeps_its_owner_digests_further_back() {
        // --tag-every 8000: a copy may be set back 16,000 positions and must still be checked.
        let mut a = Auditor::with_holders(&[vec![id(2)], vec![id(1)]], crate::net::link::untagged_bound(256, 8000));
        for k in (0..40_000u64).step_by(4) {
            a.owner(id(1), at(k, k));
            a.copy(id(2), id(1), at(k, k), k);
        }
        a.forget_copies(id(2), id(1), 40_000 - 20_000);
        assert_eq!(a.copy(id(2), id(1), at(20_000, 20_000), 1).unwrap().outcome, Outcome::Agreed);
        assert!(a.held() <= 2 * 16_260 / 4 + 2);
    }

    #[test]
    fn copies_waiting_on_many_owners_at_once_are_all_checked() {
        // 300 owners, each with 299 holders a batch (16 digests) ahead of it: 1.4 million
        // copies wait at once, as on a complete graph of 300 players, and every one is checked.
        let mut a = Auditor::default();
        for o in 1..=300u32 {
            for h in (1..=300u32).filter(|&h| h != o) {
                for k in 0..16u64 {
                    assert!(a.copy(id(h), id(o), at(4 * k, 7), 0).is_none());
                }
            }
        }
        for o in 1..=300u32 {
            for k in 0..16u64 {
                a.owner(id(o), at(4 * k, 7));
            }
        }
        let r = a.report();
        assert_eq!((r.unverifiable, r.agreed), (0, 300 * 299 * 16));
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
        // Holder 3's copy diverged and nothing agreed since; holder 2's never did.
        assert!(a.unrepaired(id(3), id(1)) && !a.unrepaired(id(2), id(1)));
        a.owner(id(1), at(8, 80));
        a.copy(id(3), id(1), at(8, 80), 8);
        assert!(!a.unrepaired(id(3), id(1)), "an agreeing check repairs it");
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
