//! The network figures of a run, typed: per-edge bandwidth (payload, wire, kernel), overhead,
//! audit counts and tick jitter, flattened into summary.json; the bit-rate plot; the tables.

use serde::Serialize;

use super::plots::{color, write, Panel, Series};
use super::ReportError;
use crate::core::id::PlayerId;
use crate::net::audit::{self, Agreement, FaultReport};
use crate::net::coordinator::NetRun;
use crate::net::proto::ClockMode;
use crate::scenario::Setup;

#[derive(Debug, Clone, Serialize)]
pub struct EdgeFigures {
    pub from: PlayerId,
    pub to: PlayerId,
    pub messages: u64,
    pub payload_bits: u64,
    /// Steady-state payload bits per simulated second (k >= 1).
    pub payload_bps: f64,
    pub wire_bytes: u64,
    pub wire_bps: f64,
    pub tcp_bytes_sent: u64,
    pub tcp_bytes_sent_bps: f64,
    pub tcp_segs_out: u64,
    /// Real time only: the same per wall-clock second.
    pub payload_bps_wall: Option<f64>,
    pub wire_bps_wall: Option<f64>,
    pub tcp_bytes_sent_bps_wall: Option<f64>,
    pub connections: u64,
    pub replayed: u64,
    pub resyncs: u64,
    pub overhead_bits: u64,
    /// Audit. `sent` is the sender's stream position at the end (every frame it ever produced,
    /// across restarts); `applied`, `duplicated` and `late` are counted at the receiver `to`;
    /// `lost` is what the receiver's copy lacks at the end plus any gap it detected.
    pub sent: u64,
    pub applied: u64,
    /// Frames a reconnect delivered again, read past by the receiver's link and never applied.
    pub received_twice: u64,
    /// Frames a full-precision resync made unnecessary (counted neither applied nor lost).
    pub superseded: u64,
    pub duplicated: u64,
    pub lost: u64,
    pub late: u64,
}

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

/// Bits that are not payload, by what they were for.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Overhead {
    pub handshake: u64,
    pub replay: u64,
    pub resync: u64,
    pub total: u64,
}

/// Connections and frames that were refused.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Refused {
    pub bad_handshakes: u64,
    pub auth_failures: u64,
    pub coordinator_registrations: u64,
    pub decode_errors: u64,
}

/// What `qnash run` adds to summary.json.
#[derive(Debug, Clone, Serialize)]
pub struct NetFigures {
    pub clock: ClockMode,
    pub time_scale: f64,
    pub wire_bandwidth_bps: f64,
    pub tcp_bytes_sent_bps: f64,
    /// Measured payload bandwidth over the bound n log2(2L+1)/T.
    pub bound_ratio: f64,
    /// Real time only: per wall-clock second.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured_bandwidth_bps_wall: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wire_bandwidth_bps_wall: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tcp_bytes_sent_bps_wall: Option<f64>,
    pub overhead_bits: Overhead,
    pub telemetry_bytes: u64,
    pub messages_sent: u64,
    pub messages_applied: u64,
    pub messages_replayed: u64,
    pub messages_duplicated: u64,
    pub messages_lost: u64,
    pub late_messages: u64,
    pub resyncs: u64,
    pub reconnects: u64,
    pub refused: Refused,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tick_jitter: Option<Jitter>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coordinator_tick_jitter: Option<Jitter>,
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

pub fn edges(setup: &Setup, net: &NetRun, clock: ClockMode) -> Vec<EdgeFigures> {
    let sampling = setup.sampling();
    let secs = sampling.end();
    let wall = (clock == ClockMode::Realtime).then_some(net.tick_wall_seconds);
    let mut out = Vec::new();
    for f in &net.finals {
        for link in &f.links {
            let l = &link.stats;
            let peer = net.finals.iter().find(|g| g.id == link.peer);
            let rx = peer.and_then(|g| g.links.iter().find(|m| m.peer == f.id)).map(|m| &m.stats);
            let (applied, dup, gaps, late, superseded, twice) = rx.map_or((0, 0, 0, 0, 0, 0), |m| {
                (
                    m.frames_applied,
                    m.frames_duplicated,
                    m.frames_out_of_order,
                    m.late_frames,
                    m.frames_skipped_by_resync,
                    m.frames_received_twice,
                )
            });
            let sent = f.own.next_k;
            let held = peer.and_then(|g| g.copies.iter().find(|c| c.0 == f.id)).map_or(0, |c| c.1.next_k);
            out.push(EdgeFigures {
                from: f.id,
                to: link.peer,
                messages: l.frames_queued,
                payload_bits: l.payload_bits,
                payload_bps: if l.steady_frames > 0 {
                    sampling.per_second(l.steady_payload_bits as f64 / l.steady_frames as f64)
                } else {
                    0.0
                },
                wire_bytes: l.wire_frame_bytes,
                wire_bps: 8.0 * l.wire_frame_bytes as f64 / secs,
                tcp_bytes_sent: l.tcp_bytes_sent,
                tcp_bytes_sent_bps: 8.0 * l.tcp_bytes_sent as f64 / secs,
                tcp_segs_out: l.tcp_segs_out,
                payload_bps_wall: wall.map(|w| l.payload_bits as f64 / w),
                wire_bps_wall: wall.map(|w| 8.0 * l.wire_frame_bytes as f64 / w),
                tcp_bytes_sent_bps_wall: wall.map(|w| 8.0 * l.tcp_bytes_sent as f64 / w),
                connections: l.connections,
                replayed: l.frames_replayed,
                resyncs: l.resyncs_sent,
                overhead_bits: 8 * (l.handshake_bytes + l.replay_bytes + l.resync_bytes),
                sent,
                applied,
                received_twice: twice,
                superseded,
                duplicated: dup,
                lost: sent.saturating_sub(held) + gaps,
                late,
            });
        }
    }
    out
}

fn max_of(e: &[EdgeFigures], f: impl Fn(&EdgeFigures) -> f64) -> f64 {
    e.iter().map(f).fold(0.0, f64::max)
}

/// The network figures of a run, computed once and shared by summary.json and the tables.
pub fn figures(setup: &Setup, net: &NetRun, clock: ClockMode, time_scale: f64) -> NetFigures {
    let e = edges(setup, net, clock);
    let agreement = audit::agreement(&net.samples, &net.finals, net.telemetry_every.max(1));
    let faults = audit::faults(&setup.scenario.graph, &net.samples, &net.finals, &net.tick_wall, &net.faults);
    let bound = setup.sampling().bound_bps();
    let sum = |f: &dyn Fn(&EdgeFigures) -> u64| e.iter().map(f).sum::<u64>();
    let links = || net.finals.iter().flat_map(|f| &f.links).map(|l| &l.stats);
    let (handshake, replay, resync) = (
        links().map(|l| 8 * l.handshake_bytes).sum(),
        links().map(|l| 8 * l.replay_bytes).sum(),
        links().map(|l| 8 * l.resync_bytes).sum(),
    );
    let fin = &net.finals;
    let realtime = clock == ClockMode::Realtime;
    let wall = |f: &dyn Fn(&EdgeFigures) -> Option<f64>| realtime.then(|| max_of(&e, |x| f(x).unwrap_or(0.0)));
    NetFigures {
        clock,
        time_scale,
        wire_bandwidth_bps: max_of(&e, |x| x.wire_bps),
        tcp_bytes_sent_bps: max_of(&e, |x| x.tcp_bytes_sent_bps),
        bound_ratio: max_of(&e, |x| x.payload_bps) / bound,
        measured_bandwidth_bps_wall: wall(&|x| x.payload_bps_wall),
        wire_bandwidth_bps_wall: wall(&|x| x.wire_bps_wall),
        tcp_bytes_sent_bps_wall: wall(&|x| x.tcp_bytes_sent_bps_wall),
        overhead_bits: Overhead { handshake, replay, resync, total: handshake + replay + resync },
        telemetry_bytes: fin.iter().map(|f| f.telemetry_bytes).sum(),
        messages_sent: sum(&|x| x.sent),
        messages_applied: sum(&|x| x.applied),
        messages_replayed: sum(&|x| x.replayed),
        messages_duplicated: sum(&|x| x.duplicated),
        messages_lost: sum(&|x| x.lost),
        late_messages: sum(&|x| x.late),
        resyncs: sum(&|x| x.resyncs),
        // Both ends count a connection; count each undirected link once, at its dialer (lower id).
        reconnects: e.iter().filter(|x| x.from < x.to).map(|x| x.connections.saturating_sub(1)).sum(),
        refused: Refused {
            bad_handshakes: fin.iter().map(|f| f.bad_handshakes).sum(),
            auth_failures: fin.iter().map(|f| f.auth_failures).sum(),
            coordinator_registrations: net.refused_registrations,
            decode_errors: fin.iter().map(|f| f.decode_errors).sum(),
        },
        tick_jitter: realtime.then(|| Jitter::of(&net.lateness_us)),
        coordinator_tick_jitter: realtime.then(|| Jitter::of(&net.coordinator_lateness_us)),
        startup_seconds: net.startup_seconds,
        tick_wall_seconds: net.tick_wall_seconds,
        ticks_per_wall_second: net.record.ticks as f64 / net.tick_wall_seconds.max(1e-9),
        peak_rss_kb: fin.iter().map(|f| (f.id, f.peak_rss_kb)).collect(),
        per_edge: e,
        decoder_agreement: agreement.decoder_agreement,
        audit: agreement,
        faults,
        missing_samples: net.missing_samples,
    }
}

/// The fault table `qnash run` prints.
pub fn fault_table(faults: &[FaultReport]) -> String {
    if faults.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "{:>12} {:>8} {:>6} {:>18} {:>16} {:>14}\n",
        "fault", "target", "tick", "window [wall s]", "recovered after", "recovery bits"
    );
    for f in faults {
        let target = f.target.to_string();
        let rec = match (f.recovered_after_ticks, f.recovered_after_s) {
            (Some(t), Some(w)) => format!("{t} ticks, {w:.3} s"),
            _ => "NOT RECOVERED".into(),
        };
        s += &format!(
            "{:>12} {:>8} {:>6} {:>8.3} - {:>7.3} {:>16} {:>14}\n",
            f.kind, target, f.at_tick, f.start_s, f.end_s, rec, f.recovery_bits
        );
    }
    s
}

/// Bit rate on the wire per directed edge over time (window of `window` ticks) against the bound.
pub fn bitrate_plot(dir: &std::path::Path, setup: &Setup, net: &NetRun, window: usize) -> Result<(), ReportError> {
    let (sc, sampling) = (&setup.scenario, setup.sampling());
    let bound = sampling.bound_bps();
    let mut series = Vec::new();
    let mut idx = 0;
    for (p, samples) in net.samples.iter().enumerate() {
        for slot in 0..sc.graph.degree(p) {
            let bytes = |k: usize| samples.get(k).and_then(|s| s.as_ref()).and_then(|s| s.wire_bytes.get(slot).copied());
            // A restarted player counts from zero again: the difference saturates rather than wrap.
            let pts: Vec<(f64, f64)> = (window..samples.len())
                .filter_map(|k| {
                    let bits = 8.0 * bytes(k)?.saturating_sub(bytes(k - window)?) as f64;
                    Some((sampling.time(k as u64), sampling.per_second(bits / window as f64)))
                })
                .collect();
            series.push(Series {
                label: (idx == 0).then(|| "wire bit rate, one line per directed edge".into()),
                points: pts,
                color: color(idx),
                dashed: false,
                width: 1,
            });
            idx += 1;
        }
    }
    let t_end = sampling.end();
    series.push(Series {
        label: Some(format!("bound n log2(2L+1)/T = {bound:.1} bit/s")),
        points: vec![(0.0, bound), (t_end, bound)],
        color: color(3),
        dashed: true,
        width: 2,
    });
    let title = format!("Bit rate per edge ({window}-tick window, simulated seconds)");
    write(dir, "bitrate", &[Panel { title, x_label: "t [s]".into(), y_label: "bit/s".into(), log_y: false, legend_low: true, series }])
}

/// The table `qnash run` prints.
pub fn table(edges: &[EdgeFigures]) -> String {
    let mut s = format!(
        "{:>5} {:>5} {:>9} {:>12} {:>12} {:>12} {:>7} {:>8} {:>6} {:>5} {:>5}\n",
        "from", "to", "messages", "payload b/s", "wire b/s", "tcp b/s", "segs", "overhead", "replay", "lost", "dup"
    );
    for e in edges {
        s += &format!(
            "{:>5} {:>5} {:>9} {:>12.2} {:>12.2} {:>12.2} {:>7} {:>8} {:>6} {:>5} {:>5}\n",
            e.from,
            e.to,
            e.messages,
            e.payload_bps,
            e.wire_bps,
            e.tcp_bytes_sent_bps,
            e.tcp_segs_out,
            e.overhead_bits,
            e.replayed,
            e.lost,
            e.duplicated
        );
    }
    s
}
