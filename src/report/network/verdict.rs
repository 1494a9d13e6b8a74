//! The verdict of a networked run, derived from measured facts only. What each one promises:
//!
//! - `clean`: every check of every copy agreed (none diverged, none is left unverifiable at the
//!   end), no frame was lost or duplicated, every edge's accounts close, no stream was tampered
//!   with, every player's t = 0 row is the scenario's initial estimate, and in real time the
//!   clock was held (see [`Pace`]) and the coordinator's own process never stalled.
//! - `repaired`: as clean, but divergences or tampered streams were seen, and each was repaired
//!   before the end (so the decoder agreement is below 1 and the end agreed).
//! - `late`: real time only; the copies are as clean or repaired, but the clock was not held
//!   beyond what the scheduled faults explain, or the coordinator's process stalled.
//! - `diverged`: a copy disagreed with its owner at the end, a divergence was never repaired,
//!   frames were lost or duplicated, an edge's accounts do not close, or a player started from
//!   another state than the scenario's.
//! - `incomplete`: the run ended early, or the audit could not check it (no check at all on a
//!   run with links, checks left unverifiable, a missing t = 0 row).
//!
//! When several apply the first of diverged, incomplete, late, repaired is the verdict, and the
//! reasons list every one that applies.

use serde::Serialize;

use super::{EdgeFigures, Verdict};
use crate::core::id::PlayerId;
use crate::net::audit::Agreement;
use crate::net::coordinator::samples::{PlayerRows, Runs};
use crate::net::coordinator::{FaultReport, NetRun, Stall};
use crate::scenario::Setup;

/// Real time: did the players keep the clock?
///
/// Held means: the slowest player ran its ticks at no less than 95% of the requested rate, and
/// no player had more than 5% of its ticks overrun (due before the previous tick's work was
/// done), nor more than 5% of them apply frames a tick or more late, not counting what a
/// scheduled fault explains: the ticks while a fault touching the player ran, and the unbroken
/// streak right after it (the catch-up).
#[derive(Debug, Clone, Serialize)]
pub struct Pace {
    pub requested_ticks_per_s: f64,
    /// The slowest player's ticks over its wall time from first to last tick.
    pub achieved_ticks_per_s: f64,
    pub held: bool,
    /// The wall period the coordinator kept (longer than requested only with --max-lag).
    pub achieved_period_s: Option<f64>,
    /// Ticks that came before the previous tick's work was done, per player (from its rows,
    /// over every process it ran as).
    pub overruns: Vec<(PlayerId, u64)>,
    /// Of those, the ones a scheduled fault explains.
    pub overruns_explained: Vec<(PlayerId, u64)>,
    /// Ticks at which a player applied frames a tick or more late: its links did not keep up
    /// with the clock, and the dynamics ran on older estimates than the sampled-data scheme's.
    pub late_frame_ticks: Vec<(PlayerId, u64)>,
    /// Of those, the ones a scheduled fault explains (as for overruns).
    pub late_frame_ticks_explained: Vec<(PlayerId, u64)>,
}

/// The share of a player's ticks that may overrun, and the share of the rate it must reach.
const OVERRUN_SHARE: f64 = 0.05;
const RATE_SHARE: f64 = 0.95;

/// The tick windows of the faults that touch `id`: from the fault's tick until its copies
/// agreed again (the run's end if they never did).
fn windows(faults: &[FaultReport], id: PlayerId, ticks: u64) -> Vec<(u64, u64)> {
    faults
        .iter()
        .filter(|f| f.touches(id))
        .map(|f| (f.at_tick, f.end_tick.map_or(ticks, |e| e + f.recovered_after_ticks.unwrap_or(0)).max(f.at_tick)))
        .collect()
}

/// A count per player.
type PerPlayer = Vec<(PlayerId, u64)>;

pub(super) fn pace(setup: &Setup, net: &NetRun) -> Pace {
    let ticks = setup.sampling().ticks;
    let requested = net.params.time_scale / setup.sampling().period;
    let achieved = net
        .finals
        .iter()
        .map(|f| if f.tick_span_s > 0.0 { (f.ticks_processed.saturating_sub(1)) as f64 / f.tick_span_s } else { f64::INFINITY })
        .fold(f64::INFINITY, f64::min);
    let achieved = if achieved.is_finite() { achieved } else { requested };
    // Counted from the rows, both sides: a restarted player's process counts only its own ticks,
    // and its rows are every process's.
    let rows = |id: PlayerId| net.rows.get(id.index());
    let count = |late: fn(&PlayerRows) -> &Runs| -> (PerPlayer, PerPlayer) {
        let all = net.finals.iter().map(|f| (f.id, rows(f.id).map_or(0, |r| late(r).count))).collect();
        let explained =
            net.finals.iter().map(|f| (f.id, rows(f.id).map_or(0, |r| late(r).explained(&windows(&net.faults, f.id, ticks))))).collect();
        (all, explained)
    };
    let worst = |(all, explained): &(PerPlayer, PerPlayer)| {
        all.iter()
            .zip(explained)
            .map(|(&(id, o), &(_, e))| o.saturating_sub(e) as f64 / rows(id).map_or(0, |r| r.rows).max(1) as f64)
            .fold(0.0, f64::max)
    };
    let overruns = count(|r| &r.overran);
    let late_frames = count(|r| &r.late_frames);
    Pace {
        requested_ticks_per_s: requested,
        achieved_ticks_per_s: achieved,
        held: achieved >= RATE_SHARE * requested && worst(&overruns) <= OVERRUN_SHARE && worst(&late_frames) <= OVERRUN_SHARE,
        achieved_period_s: net.achieved_period_s,
        overruns: overruns.0,
        overruns_explained: overruns.1,
        late_frame_ticks: late_frames.0,
        late_frame_ticks_explained: late_frames.1,
    }
}

/// What the t = 0 rows say of the initial state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Initial {
    /// Every player's t = 0 row is the scenario's initial estimate, bit for bit.
    Scenario,
    Missing(PlayerId),
    Other(PlayerId),
}

pub(super) fn initial_state(setup: &Setup, net: &NetRun) -> Initial {
    // In real time the rows a killed process had not sent yet die with it (missing_samples);
    // a restarted process goes on from the clock's tick and cannot send them again.
    let killed = |id: PlayerId| {
        let first = net.rows.get(id.index()).and_then(|r| r.first_k);
        let kills = net.faults.iter().filter(|f| f.kind == "kill" && f.target == crate::scenario::faults::Target::Player(id));
        // Only when its first process delivered no row before it was killed.
        kills.map(|f| f.at_tick).min().is_some_and(|at| first.is_none_or(|k| k > at))
    };
    for (i, init) in setup.scenario.init.rows().enumerate() {
        let id = PlayerId::from_index(i);
        match net.rows.get(i).and_then(|r| r.initial_state.as_ref()) {
            None if killed(id) => {}
            None => return Initial::Missing(id),
            Some(x) if x.iter().map(|v| v.to_bits()).ne(init.iter().map(|v| v.to_bits())) => return Initial::Other(id),
            Some(_) => {}
        }
    }
    Initial::Scenario
}

/// What the verdict is derived from.
pub(super) struct Facts<'a> {
    pub audit: &'a Agreement,
    pub edges: &'a [EdgeFigures],
    pub tampered: u64,
    /// Whether the graph has links (a one-player game has nothing to audit).
    pub links: bool,
    pub initial: Initial,
    /// Real time only.
    pub pace: Option<&'a Pace>,
    pub stalls: &'a [Stall],
}

fn diverged(f: &Facts) -> Vec<String> {
    let (a, e) = (f.audit, f.edges);
    let mut why = Vec::new();
    if a.final_agreed < a.final_checks {
        why.push(format!("{} of {} copies disagree with their owner at the end", a.final_checks - a.final_agreed, a.final_checks));
    }
    let unrepaired = a.divergences.iter().filter(|d| d.repaired_at.is_none()).count();
    if unrepaired > 0 {
        why.push(format!("{unrepaired} divergences were never repaired"));
    }
    let lost: u64 = e.iter().map(|x| x.lost).sum();
    let dup: u64 = e.iter().map(|x| x.duplicated + x.out_of_order).sum();
    if lost > 0 || dup > 0 {
        why.push(format!("{lost} frames lost, {dup} duplicated or out of order"));
    }
    if e.iter().any(|x| !x.accounts_close) {
        why.push("an edge's accounts do not close".to_string());
    }
    if let Initial::Other(id) = f.initial {
        why.push(format!("player {id} started from another state than the scenario's initial estimate"));
    }
    why
}

fn incomplete(f: &Facts) -> Vec<String> {
    let a = f.audit;
    let mut why = Vec::new();
    if a.checks == 0 && f.links {
        why.push("the audit made no check".to_string());
    }
    if a.unverifiable > 0 {
        why.push(format!("{} of {} checks are unverifiable (no owner digest at their position)", a.unverifiable, a.checks));
    }
    if let Initial::Missing(id) = f.initial {
        why.push(format!("player {id}'s t = 0 row is missing: the initial state cannot be checked"));
    }
    // Agreement below 1 is never clean: whatever made it so must be named somewhere.
    if a.decoder_agreement < 1.0 && a.diverged == 0 && a.unverifiable == 0 {
        why.push(format!("decoder agreement {} is below 1", a.decoder_agreement));
    }
    why
}

fn late(f: &Facts) -> Vec<String> {
    let mut why = Vec::new();
    let Some(p) = f.pace else { return why };
    if !p.held {
        let unexplained =
            |all: &[(PlayerId, u64)], ex: &[(PlayerId, u64)]| -> u64 { all.iter().zip(ex).map(|(o, e)| o.1.saturating_sub(e.1)).sum() };
        why.push(format!(
            "the clock was not held: requested {:.0} ticks/s, achieved {:.0} ticks/s, {} overruns and {} ticks with frames applied late that no fault explains",
            p.requested_ticks_per_s,
            p.achieved_ticks_per_s,
            unexplained(&p.overruns, &p.overruns_explained),
            unexplained(&p.late_frame_ticks, &p.late_frame_ticks_explained)
        ));
    }
    for s in f.stalls {
        why.push(format!("the coordinator's process stalled for {:.3} s at tick {} (its monotonic clock jumped)", s.seconds, s.tick));
    }
    why
}

/// The verdict and every reason it is not clean.
pub(super) fn verdict(f: &Facts) -> (Verdict, Vec<String>) {
    let repaired = if !f.audit.divergences.is_empty() || f.tampered > 0 {
        vec![format!("{} divergences and {} tampered streams, all repaired", f.audit.divergences.len(), f.tampered)]
    } else {
        Vec::new()
    };
    let found =
        [(Verdict::Diverged, diverged(f)), (Verdict::Incomplete, incomplete(f)), (Verdict::Late, late(f)), (Verdict::Repaired, repaired)];
    let verdict = found.iter().find(|(_, why)| !why.is_empty()).map_or(Verdict::Clean, |(v, _)| *v);
    (verdict, found.into_iter().flat_map(|(_, why)| why).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::audit::{Divergence, Seen};

    fn audit(agreed: u64, diverged: u64, unverifiable: u64) -> Agreement {
        let checks = agreed + diverged + unverifiable;
        Agreement {
            checks,
            agreed,
            diverged,
            unverifiable,
            decoder_agreement: if checks == 0 { 1.0 } else { agreed as f64 / checks as f64 },
            final_checks: 0,
            final_agreed: 0,
            first_divergence: None,
            divergences: Vec::new(),
        }
    }

    fn facts(a: &Agreement) -> Facts<'_> {
        Facts { audit: a, edges: &[], tampered: 0, links: true, initial: Initial::Scenario, pace: None, stalls: &[] }
    }

    #[test]
    fn a_check_left_unverifiable_is_never_clean() {
        let a = audit(520, 0, 2);
        let (v, why) = verdict(&facts(&a));
        assert_eq!(v, Verdict::Incomplete);
        assert!(why[0].contains("2 of 522 checks are unverifiable"), "{why:?}");
    }

    #[test]
    fn repaired_divergences_are_repaired_and_an_unrepaired_one_diverged() {
        let mut a = audit(9, 1, 0);
        let d = Divergence { tick: Some(4), holder: PlayerId::from_index(0), owner: PlayerId::from_index(1), next_k: 4 };
        a.divergences.push(Seen { divergence: d, repaired_at: Some(8) });
        assert_eq!(verdict(&facts(&a)).0, Verdict::Repaired);
        a.divergences[0].repaired_at = None;
        assert_eq!(verdict(&facts(&a)).0, Verdict::Diverged);
    }

    #[test]
    fn the_initial_state_the_pace_and_stalls_each_have_their_verdict_and_every_reason_is_listed() {
        let a = audit(10, 0, 0);
        assert_eq!(verdict(&facts(&a)), (Verdict::Clean, vec![]));
        let mut f = facts(&a);
        f.initial = Initial::Other(PlayerId::from_index(0));
        assert_eq!(verdict(&f).0, Verdict::Diverged);
        f.initial = Initial::Missing(PlayerId::from_index(0));
        assert_eq!(verdict(&f).0, Verdict::Incomplete);
        let pace = Pace {
            requested_ticks_per_s: 1e4,
            achieved_ticks_per_s: 4e3,
            held: false,
            achieved_period_s: None,
            overruns: vec![(PlayerId::from_index(0), 30)],
            overruns_explained: vec![(PlayerId::from_index(0), 10)],
            late_frame_ticks: vec![(PlayerId::from_index(0), 0)],
            late_frame_ticks_explained: vec![(PlayerId::from_index(0), 0)],
        };
        let stalls = [Stall { tick: 7, at_s: 1.0, seconds: 3.0 }];
        let mut f = facts(&a);
        f.pace = Some(&pace);
        f.stalls = &stalls;
        let (v, why) = verdict(&f);
        assert_eq!(v, Verdict::Late);
        assert!(
            why[0].contains("20 overruns and 0 ticks with frames applied late that no fault explains")
                && why[1].contains("stalled for 3.000 s at tick 7"),
            "{why:?}"
        );
        f.initial = Initial::Other(PlayerId::from_index(0));
        let (v, why) = verdict(&f);
        assert_eq!((v, why.len()), (Verdict::Diverged, 3), "{why:?}");
        let none = audit(0, 0, 0);
        assert_eq!(verdict(&facts(&none)).1, vec!["the audit made no check".to_string()], "a run with links");
        let mut one = facts(&none);
        one.links = false;
        assert_eq!(verdict(&one).0, Verdict::Clean, "a game of one player has no copies to check");
    }
}
