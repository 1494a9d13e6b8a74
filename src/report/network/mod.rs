//! The network figures of a run, typed and flattened into summary.json: per-edge bandwidth and
//! accounts (`edges`), overhead by kind, the audit and the verdict, tick jitter, lateness and
//! overruns; the tables and the bit-rate plot (`tables`).

mod edges;
mod incomplete;
mod tables;
mod verdict;

pub use edges::{edges, table, EdgeFigures};
pub use incomplete::{incomplete, IncompleteSummary};
pub use tables::{bitrate_plot, fault_table, verdict_line};
pub use verdict::Pace;

use serde::Serialize;

use crate::core::id::PlayerId;
use crate::net::audit::Agreement;
use crate::net::coordinator::{FaultReport, NetRun, Repair, Stall};
use crate::net::proto::ClockMode;
use crate::scenario::Setup;

/// p50, p99 and max of |lateness|.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Jitter {
    pub samples: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Jitter {
    pub fn of(l: &Lateness) -> Self {
        let h = &l.0;
        let ms = |us: u64| us as f64 / 1e3;
        let at = |q: f64| if h.is_empty() { 0 } else { h.value_at_quantile(q) };
        Jitter { samples: h.len() as usize, p50_ms: ms(at(0.5)), p99_ms: ms(at(0.99)), max_ms: ms(if h.is_empty() { 0 } else { h.max() }) }
    }
}

/// |lateness| in microseconds, in memory bounded at any run length: a histogram to three
/// significant digits.
#[derive(Debug, Clone)]
pub struct Lateness(hdrhistogram::Histogram<u64>);

impl Default for Lateness {
    fn default() -> Self {
        Self(hdrhistogram::Histogram::new(3).expect("three significant digits is a valid precision"))
    }
}

/// Kept in a snapshot as (value, count) per non-empty bucket: a restored histogram answers
/// every quantile as the original did.
impl Serialize for Lateness {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let buckets: Vec<(u64, u64)> = self.0.iter_recorded().map(|v| (v.value_iterated_to(), v.count_at_value())).collect();
        buckets.serialize(s)
    }
}

impl<'de> serde::Deserialize<'de> for Lateness {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let mut l = Self::default();
        for (value, count) in Vec::<(u64, u64)>::deserialize(d)? {
            l.0.saturating_record_n(value, count);
        }
        Ok(l)
    }
}

impl Lateness {
    pub fn push(&mut self, us: i64) {
        self.0.saturating_record(us.unsigned_abs());
    }

    pub fn len(&self) -> u64 {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Lateness measured in microseconds, one value each.
    pub fn of(values: &[i64]) -> Self {
        let mut l = Self::default();
        values.iter().for_each(|&v| l.push(v));
        l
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
    /// Every check agreed, nothing lost, nothing tampered with, the scenario's initial state,
    /// and in real time the clock held (the promises are in `verdict`).
    Clean,
    /// Divergences or tampering were seen, and each was repaired; the end agreed.
    Repaired,
    /// Real time: the copies are clean or repaired, but the clock was not held beyond what the
    /// faults explain, or the coordinator's process stalled.
    Late,
    /// A copy disagreed with its owner at the end, a divergence was never repaired, frames
    /// were lost or duplicated, or a player did not start from the scenario's state.
    Diverged,
    /// The run did not finish, or the audit could not check all of it.
    Incomplete,
}

impl Verdict {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Clean => "clean",
            Self::Repaired => "repaired",
            Self::Late => "late",
            Self::Diverged => "diverged",
            Self::Incomplete => "incomplete",
        }
    }

    /// Scripts and CI rely on the exit status: late, diverged and incomplete fail.
    pub fn ok(&self) -> bool {
        matches!(self, Self::Clean | Self::Repaired)
    }

    /// The exit status of `qnash run` and `qnash coordinator` with this verdict (1 is any other
    /// error, 2 a command line clap refused).
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Clean | Self::Repaired => 0,
            Self::Diverged => 3,
            Self::Incomplete => 4,
            Self::Late => 5,
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        [Self::Clean, Self::Repaired, Self::Late, Self::Diverged, Self::Incomplete].into_iter().find(|v| v.as_str() == s)
    }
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
    /// Stalls of the coordinator's own process while the clock ran (late in real time; in
    /// lockstep only reported, since the clock there is the players' progress).
    pub coordinator_stalls: Vec<Stall>,
    /// Wall seconds the clock ran in the last coordinator's process, the time stalls are looked for.
    pub clock_wall_seconds: f64,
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
        total: bytes(&|l| l.overhead_bytes_besides_auth()),
    };
    let fin = &net.finals;
    let realtime = net.params.clock == ClockMode::Realtime;
    let wall = |f: &dyn Fn(&EdgeFigures) -> Option<f64>| realtime.then(|| max_of(&e, |x| f(x).unwrap_or(0.0)));
    let tampered = sum(&|x| x.tampered);
    let pace = realtime.then(|| verdict::pace(setup, net));
    let facts = verdict::Facts {
        audit: &net.agreement,
        edges: &e,
        tampered,
        links: setup.scenario.graph.players() > 1,
        initial: verdict::initial_state(setup, net),
        pace: pace.as_ref(),
        stalls: if realtime { &net.coordinator_stalls } else { &[] },
    };
    let (v, why) = verdict::verdict(&facts);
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
        pace,
        coordinator_stalls: net.coordinator_stalls.clone(),
        clock_wall_seconds: net.clock_wall_seconds,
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
