//! The network figures of a run, typed and flattened into summary.json: per-edge bandwidth and
//! accounts (`edges`), overhead by kind, the audit and the verdict, tick jitter, lateness and
//! overruns; the tables and the bit-rate plot (`tables`).

mod edges;
mod incomplete;
mod tables;

pub use edges::{edges, table, EdgeFigures};
pub use incomplete::{incomplete, IncompleteSummary};
pub use tables::{bitrate_plot, fault_table, verdict_line};

use serde::Serialize;

use crate::core::id::PlayerId;
use crate::net::audit::Agreement;
use crate::net::coordinator::{FaultReport, NetRun, Repair};
use crate::net::proto::ClockMode;
use crate::scenario::Setup;

fn percentile(sorted: &[i64], p: f64) -> i64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// p50, p99 and max of |lateness|.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Jitter {
    pub samples: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Jitter {
    /// From lateness in microseconds.
    pub fn of(v: &[i64]) -> Self {
        let mut s: Vec<i64> = v.iter().map(|x| x.abs()).collect();
        s.sort_unstable();
        let ms = |us: i64| us as f64 / 1e3;
        Jitter {
            samples: s.len(),
            p50_ms: ms(percentile(&s, 0.5)),
            p99_ms: ms(percentile(&s, 0.99)),
            max_ms: ms(s.last().copied().unwrap_or(0)),
        }
    }
}

/// Bits that are not payload, by what they were for. Tags are `auth_bits`, apart.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Overhead {
    pub handshake: u64,
    pub replay: u64,
    pub refresh: u64,
    pub resync: u64,
    pub repair: u64,
    pub end: u64,
    pub total: u64,
}

/// Connections and frames that were refused or failed a check.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Refused {
    pub bad_handshakes: u64,
    pub auth_failures: u64,
    pub coordinator_registrations: u64,
    pub decode_errors: u64,
    /// Stream tags that failed: the link was tampered with, dropped and its copy resynchronised.
    pub tampered: u64,
}

/// What the run's audit and accounts conclude.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// Every check agreed, nothing lost, nothing tampered with.
    Clean,
    /// Divergences or tampering were seen, and each was repaired; the end agreed.
    Repaired,
    /// A copy disagreed with its owner at the end, a divergence was never repaired, or frames
    /// were lost or duplicated.
    Diverged,
    /// The run did not finish, or the audit could not check it.
    Incomplete,
}

impl Verdict {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Clean => "clean",
            Self::Repaired => "repaired",
            Self::Diverged => "diverged",
            Self::Incomplete => "incomplete",
        }
    }

    /// Scripts and CI rely on the exit status: diverged and incomplete fail.
    pub fn ok(&self) -> bool {
        matches!(self, Self::Clean | Self::Repaired)
    }
}

/// Real time: did the players keep the clock?
#[derive(Debug, Clone, Serialize)]
pub struct Pace {
    pub requested_ticks_per_s: f64,
    /// The slowest player's ticks over its wall time from first to last tick.
    pub achieved_ticks_per_s: f64,
    pub held: bool,
    /// The wall period the coordinator kept (longer than requested only with --max-lag).
    pub achieved_period_s: Option<f64>,
    /// Ticks that came before the previous tick's work was done, per player.
    pub overruns: Vec<(PlayerId, u64)>,
}

/// What `qnash run` adds to summary.json.
#[derive(Debug, Clone, Serialize)]
pub struct NetFigures {
    pub clock: ClockMode,
    pub time_scale: f64,
    pub verdict: Verdict,
    /// Why the verdict is not clean, one line each.
    pub verdict_reasons: Vec<String>,
    pub wire_bandwidth_bps: f64,
    pub tcp_bytes_sent_bps: f64,
    /// Measured payload bandwidth over the bound n log2(2L+1)/T (payload only).
    pub bound_ratio: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured_bandwidth_bps_wall: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wire_bandwidth_bps_wall: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tcp_bytes_sent_bps_wall: Option<f64>,
    pub overhead_bits: Overhead,
    /// Stream tags (integrity), over all links.
    pub auth_bits: u64,
    pub telemetry_bytes: u64,
    pub messages_sent: u64,
    pub messages_applied: u64,
    pub messages_refreshed: u64,
    pub messages_superseded: u64,
    pub messages_replayed: u64,
    pub messages_duplicated: u64,
    pub messages_lost: u64,
    /// Every edge's accounts closed (sent = applied + refreshed + superseded + lost).
    pub accounts_close: bool,
    pub late_messages: u64,
    /// Frames applied this many ticks after their own tick: 0 (or early), 1, 2, 3, 4-7, 8-15, 16+.
    pub lateness_ticks: [u64; 7],
    pub resyncs: u64,
    pub refreshes: u64,
    pub reconnects: u64,
    pub refused: Refused,
    pub repairs: Vec<Repair>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pace: Option<Pace>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tick_jitter: Option<Jitter>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coordinator_tick_jitter: Option<Jitter>,
    /// The OS floor in the same run: a bare absolute-deadline sleep loop at the same period.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clock_floor: Option<Jitter>,
    pub startup_seconds: f64,
    pub tick_wall_seconds: f64,
    pub ticks_per_wall_second: f64,
    pub peak_rss_kb: Vec<(PlayerId, u64)>,
    pub per_edge: Vec<EdgeFigures>,
    pub decoder_agreement: f64,
    pub audit: Agreement,
    pub faults: Vec<FaultReport>,
    pub missing_samples: u64,
}

fn max_of(e: &[EdgeFigures], f: impl Fn(&EdgeFigures) -> f64) -> f64 {
    e.iter().map(f).fold(0.0, f64::max)
}

/// `linked`: the graph has an edge. Without one (a lone player) there is no copy to audit, and
/// zero checks is what a whole run makes.
fn verdict(audit: &Agreement, e: &[EdgeFigures], tampered: u64, linked: bool) -> (Verdict, Vec<String>) {
    let mut why = Vec::new();
    let unrepaired = audit.divergences.iter().filter(|d| d.repaired_at.is_none()).count();
    if audit.checks == 0 && linked {
        why.push("the audit made no check".to_string());
        return (Verdict::Incomplete, why);
    }
    let lost: u64 = e.iter().map(|x| x.lost).sum();
    let dup: u64 = e.iter().map(|x| x.duplicated + x.out_of_order).sum();
    if audit.final_agreed < audit.final_checks {
        why.push(format!(
            "{} of {} copies disagree with their owner at the end",
            audit.final_checks - audit.final_agreed,
            audit.final_checks
        ));
    }
    if unrepaired > 0 {
        why.push(format!("{unrepaired} divergences were never repaired"));
    }
    if lost > 0 || dup > 0 {
        why.push(format!("{lost} frames lost, {dup} duplicated or out of order"));
    }
    if e.iter().any(|x| !x.accounts_close) {
        why.push("an edge's accounts do not close".to_string());
    }
    if !why.is_empty() {
        return (Verdict::Diverged, why);
    }
    if !audit.divergences.is_empty() || tampered > 0 {
        why.push(format!("{} divergences and {tampered} tampered streams, all repaired", audit.divergences.len()));
        return (Verdict::Repaired, why);
    }
    (Verdict::Clean, why)
}

fn pace(setup: &Setup, net: &NetRun) -> Pace {
    let requested = net.params.time_scale / setup.sampling().period;
    let achieved = net
        .finals
        .iter()
        .map(|f| if f.tick_span_s > 0.0 { (f.ticks_processed.saturating_sub(1)) as f64 / f.tick_span_s } else { f64::INFINITY })
        .fold(f64::INFINITY, f64::min);
    let achieved = if achieved.is_finite() { achieved } else { requested };
    // Held: the players ran the ticks at the rate asked, and (nearly) never had a tick come
    // before the previous one's work was done.
    let worst_overruns = net.finals.iter().map(|f| f.overruns as f64 / f.ticks_processed.max(1) as f64).fold(0.0, f64::max);
    Pace {
        requested_ticks_per_s: requested,
        achieved_ticks_per_s: achieved,
        held: achieved >= 0.95 * requested && worst_overruns <= 0.05,
        achieved_period_s: net.achieved_period_s,
        overruns: net.finals.iter().map(|f| (f.id, f.overruns)).collect(),
    }
}

/// The network figures of a run, computed once and shared by summary.json and the tables.
pub fn figures(setup: &Setup, net: &NetRun) -> NetFigures {
    let e = edges(setup, net);
    let bound = setup.sampling().bound_bps();
    let sum = |f: &dyn Fn(&EdgeFigures) -> u64| e.iter().map(f).sum::<u64>();
    let links = || net.finals.iter().flat_map(|f| &f.links).map(|l| &l.stats);
    let bytes = |f: &dyn Fn(&crate::net::proto::LinkStats) -> u64| 8 * links().map(f).sum::<u64>();
    let overhead = Overhead {
        handshake: bytes(&|l| l.handshake_bytes),
        replay: bytes(&|l| l.replay_bytes),
        refresh: bytes(&|l| l.control_bytes.refresh),
        resync: bytes(&|l| l.control_bytes.resync),
        repair: bytes(&|l| l.control_bytes.repair),
        end: bytes(&|l| l.control_bytes.end),
        total: bytes(&|l| l.handshake_bytes + l.replay_bytes + l.control_bytes.total() - l.control_bytes.tag),
    };
    let fin = &net.finals;
    let realtime = net.params.clock == ClockMode::Realtime;
    let wall = |f: &dyn Fn(&EdgeFigures) -> Option<f64>| realtime.then(|| max_of(&e, |x| f(x).unwrap_or(0.0)));
    let tampered = sum(&|x| x.tampered);
    let (v, why) = verdict(&net.agreement, &e, tampered, setup.scenario.graph.players() > 1);
    let mut lateness = [0u64; 7];
    for l in links() {
        for (a, b) in lateness.iter_mut().zip(l.lateness_ticks) {
            *a += b;
        }
    }
    NetFigures {
        clock: net.params.clock,
        time_scale: net.params.time_scale,
        verdict: v,
        verdict_reasons: why,
        wire_bandwidth_bps: max_of(&e, |x| x.wire_bps),
        tcp_bytes_sent_bps: max_of(&e, |x| x.tcp_bytes_sent_bps),
        bound_ratio: max_of(&e, |x| x.payload_bps) / bound,
        measured_bandwidth_bps_wall: wall(&|x| x.payload_bps_wall),
        wire_bandwidth_bps_wall: wall(&|x| x.wire_bps_wall),
        tcp_bytes_sent_bps_wall: wall(&|x| x.tcp_bytes_sent_bps_wall),
        overhead_bits: overhead,
        auth_bits: sum(&|x| x.auth_bits),
        telemetry_bytes: fin.iter().map(|f| f.telemetry_bytes).sum(),
        messages_sent: sum(&|x| x.sent),
        messages_applied: sum(&|x| x.applied),
        messages_refreshed: sum(&|x| x.refreshed),
        messages_superseded: sum(&|x| x.superseded),
        messages_replayed: sum(&|x| x.replayed),
        messages_duplicated: sum(&|x| x.duplicated),
        messages_lost: sum(&|x| x.lost),
        accounts_close: e.iter().all(|x| x.accounts_close),
        late_messages: sum(&|x| x.late),
        lateness_ticks: lateness,
        resyncs: sum(&|x| x.controls.resync),
        refreshes: fin.iter().map(|f| f.stats.refreshes).sum(),
        // Both ends count a connection; count each undirected link once, at its dialer (lower id).
        reconnects: e.iter().filter(|x| x.from < x.to).map(|x| x.connections.saturating_sub(1)).sum(),
        refused: Refused {
            bad_handshakes: fin.iter().map(|f| f.bad_handshakes).sum(),
            auth_failures: fin.iter().map(|f| f.auth_failures).sum(),
            coordinator_registrations: net.refused_registrations,
            decode_errors: fin.iter().map(|f| f.decode_errors).sum(),
            tampered,
        },
        repairs: net.repairs.clone(),
        pace: realtime.then(|| pace(setup, net)),
        tick_jitter: realtime.then(|| Jitter::of(&net.lateness_us)),
        coordinator_tick_jitter: realtime.then(|| Jitter::of(&net.coordinator_lateness_us)),
        clock_floor: realtime.then(|| Jitter::of(&net.clock_floor_us)),
        startup_seconds: net.startup_seconds,
        tick_wall_seconds: net.tick_wall_seconds,
        ticks_per_wall_second: net.record.ticks as f64 / net.tick_wall_seconds.max(1e-9),
        peak_rss_kb: fin.iter().map(|f| (f.id, f.peak_rss_kb)).collect(),
        per_edge: e,
        decoder_agreement: net.agreement.decoder_agreement,
        audit: net.agreement.clone(),
        faults: net.faults.clone(),
        missing_samples: net.missing_samples,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_audit_check_is_incomplete_unless_there_is_no_link_to_check() {
        let none = Agreement {
            checks: 0,
            agreed: 0,
            diverged: 0,
            unverifiable: 0,
            decoder_agreement: 1.0,
            final_checks: 0,
            final_agreed: 0,
            first_divergence: None,
            divergences: Vec::new(),
        };
        let (v, why) = verdict(&none, &[], 0, true);
        assert_eq!((v.as_str(), why), ("incomplete", vec!["the audit made no check".to_string()]));
        assert_eq!(verdict(&none, &[], 0, false).0.as_str(), "clean");
    }
}
