//! The network figures of a run: per-edge bandwidth (payload, wire, kernel), overhead, audit
//! counts and tick jitter, for summary.json; the bit-rate plot; the summary table.

use serde::Serialize;
use serde_json::{json, Map, Value};

use super::audit;
use super::coordinator::NetRun;
use super::proto::ClockMode;
use crate::core::codec::Packer;
use crate::report::plots::{color, write, Panel, Series};
use crate::report::ReportError;
use crate::scenario::{Mode, Scenario};

#[derive(Debug, Clone, Serialize)]
pub struct EdgeFigures {
    pub from: u32,
    pub to: u32,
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

/// p50, p99 and max of |lateness|, from microseconds, in milliseconds.
pub fn jitter(v: &[i64]) -> Value {
    let mut s: Vec<i64> = v.iter().map(|x| x.abs()).collect();
    s.sort_unstable();
    json!({ "samples": s.len(), "p50_ms": percentile(&s, 0.5) as f64 / 1e3, "p99_ms": percentile(&s, 0.99) as f64 / 1e3, "max_ms": s.last().copied().unwrap_or(0) as f64 / 1e3 })
}

pub fn edges(sc: &Scenario, net: &NetRun, clock: ClockMode) -> Vec<EdgeFigures> {
    let secs = net.record.ticks as f64 * sc.period;
    let wall = (clock == ClockMode::Realtime).then_some(net.tick_wall_seconds);
    let mut out = Vec::new();
    for f in &net.finals {
        for l in &f.links {
            let rx = net.finals.iter().find(|g| g.id == l.peer).and_then(|g| g.links.iter().find(|m| m.peer == f.id));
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
            let held =
                net.finals.iter().find(|g| g.id == l.peer).and_then(|g| g.copies.iter().find(|c| c.0 == f.id)).map_or(0, |c| c.1.next_k);
            let overhead = 8 * (l.handshake_bytes + l.replay_bytes + l.resync_bytes);
            out.push(EdgeFigures {
                from: f.id,
                to: l.peer,
                messages: l.frames_queued,
                payload_bits: l.payload_bits,
                payload_bps: if l.steady_frames > 0 { l.steady_payload_bits as f64 / (l.steady_frames as f64 * sc.period) } else { 0.0 },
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
                overhead_bits: overhead,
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

/// What the report derives from a run, computed once and shared by summary.json and the tables.
pub struct Figures {
    pub edges: Vec<EdgeFigures>,
    pub agreement: audit::Agreement,
    pub faults: Vec<audit::FaultReport>,
}

pub fn figures(sc: &Scenario, net: &NetRun, clock: ClockMode) -> Figures {
    Figures {
        edges: edges(sc, net, clock),
        agreement: audit::agreement(&net.samples, &net.finals, net.telemetry_every.max(1)),
        faults: audit::faults(&sc.graph, &net.samples, &net.finals, &net.tick_wall, &net.faults),
    }
}

/// The fields `qnash run` adds to summary.json.
pub fn fields(sc: &Scenario, net: &NetRun, fig: &Figures, clock: ClockMode, time_scale: f64) -> Map<String, Value> {
    let e = &fig.edges;
    let bound = match sc.mode {
        Mode::SampledF64 => 64.0 * sc.game().dim() as f64 / sc.period,
        _ => Packer::new(sc.game().dim(), sc.levels).theoretical_bits() / sc.period,
    };
    let measured = max_of(e, |x| x.payload_bps);
    let sum = |f: &dyn Fn(&EdgeFigures) -> u64| e.iter().map(f).sum::<u64>();
    let fin = &net.finals;
    let mut m = Map::new();
    m.insert("clock".into(), json!(clock));
    m.insert("time_scale".into(), json!(time_scale));
    m.insert("wire_bandwidth_bps".into(), json!(max_of(e, |x| x.wire_bps)));
    m.insert("tcp_bytes_sent_bps".into(), json!(max_of(e, |x| x.tcp_bytes_sent_bps)));
    m.insert("bound_ratio".into(), json!(measured / bound));
    if clock == ClockMode::Realtime {
        m.insert("measured_bandwidth_bps_wall".into(), json!(max_of(e, |x| x.payload_bps_wall.unwrap_or(0.0))));
        m.insert("wire_bandwidth_bps_wall".into(), json!(max_of(e, |x| x.wire_bps_wall.unwrap_or(0.0))));
        m.insert("tcp_bytes_sent_bps_wall".into(), json!(max_of(e, |x| x.tcp_bytes_sent_bps_wall.unwrap_or(0.0))));
    }
    let handshake: u64 = fin.iter().flat_map(|f| &f.links).map(|l| 8 * l.handshake_bytes).sum();
    let replay: u64 = fin.iter().flat_map(|f| &f.links).map(|l| 8 * l.replay_bytes).sum();
    let resync: u64 = fin.iter().flat_map(|f| &f.links).map(|l| 8 * l.resync_bytes).sum();
    m.insert(
        "overhead_bits".into(),
        json!({ "handshake": handshake, "replay": replay, "resync": resync, "total": handshake + replay + resync }),
    );
    m.insert("telemetry_bytes".into(), json!(fin.iter().map(|f| f.telemetry_bytes).sum::<u64>()));
    m.insert("messages_sent".into(), json!(sum(&|x| x.sent)));
    m.insert("messages_applied".into(), json!(sum(&|x| x.applied)));
    m.insert("messages_replayed".into(), json!(sum(&|x| x.replayed)));
    m.insert("messages_duplicated".into(), json!(sum(&|x| x.duplicated)));
    m.insert("messages_lost".into(), json!(sum(&|x| x.lost)));
    m.insert("late_messages".into(), json!(sum(&|x| x.late)));
    m.insert("resyncs".into(), json!(sum(&|x| x.resyncs)));
    // Both ends count a connection; count each undirected link once, at its dialer (lower id).
    m.insert("reconnects".into(), json!(e.iter().filter(|x| x.from < x.to).map(|x| x.connections.saturating_sub(1)).sum::<u64>()));
    m.insert(
        "refused".into(),
        json!({
            "bad_handshakes": fin.iter().map(|f| f.bad_handshakes).sum::<u64>(),
            "auth_failures": fin.iter().map(|f| f.auth_failures).sum::<u64>(),
            "coordinator_registrations": net.refused_registrations,
            "decode_errors": fin.iter().map(|f| f.decode_errors).sum::<u64>(),
        }),
    );
    if clock == ClockMode::Realtime {
        m.insert("tick_jitter".into(), jitter(&net.lateness_us));
        m.insert("coordinator_tick_jitter".into(), jitter(&net.coordinator_lateness_us));
    }
    m.insert("startup_seconds".into(), json!(net.startup_seconds));
    m.insert("tick_wall_seconds".into(), json!(net.tick_wall_seconds));
    m.insert("ticks_per_wall_second".into(), json!(net.record.ticks as f64 / net.tick_wall_seconds.max(1e-9)));
    m.insert("peak_rss_kb".into(), json!(fin.iter().map(|f| (f.id, f.peak_rss_kb)).collect::<Vec<_>>()));
    m.insert("per_edge".into(), serde_json::to_value(e).expect("edges serialise"));
    m.insert("decoder_agreement".into(), json!(fig.agreement.decoder_agreement));
    m.insert("audit".into(), serde_json::to_value(&fig.agreement).expect("audit serialises"));
    m.insert("faults".into(), serde_json::to_value(&fig.faults).expect("faults serialise"));
    m.insert("missing_samples".into(), json!(net.missing_samples));
    m
}

/// The fault table `qnash run` prints.
pub fn fault_table(faults: &[audit::FaultReport]) -> String {
    if faults.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "{:>12} {:>8} {:>6} {:>18} {:>16} {:>14}\n",
        "fault", "target", "tick", "window [wall s]", "recovered after", "recovery bits"
    );
    for f in faults {
        let target = match f.target {
            crate::faults::Target::Player(i) => format!("{i}"),
            crate::faults::Target::Link(i, j) => format!("{i}-{j}"),
        };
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
pub fn bitrate_plot(dir: &std::path::Path, sc: &Scenario, net: &NetRun, window: usize) -> Result<(), ReportError> {
    let bound = Packer::new(sc.game().dim(), sc.levels).theoretical_bits() / sc.period;
    let mut series = Vec::new();
    let mut idx = 0;
    for (p, samples) in net.samples.iter().enumerate() {
        for slot in 0..sc.graph.degree(p) {
            let bytes = |k: usize| samples.get(k).and_then(|s| s.as_ref()).and_then(|s| s.wire_bytes.get(slot).copied());
            // A restarted player counts from zero again: the difference saturates rather than wrap.
            let pts: Vec<(f64, f64)> = (window..samples.len())
                .filter_map(|k| {
                    let bits = 8.0 * bytes(k)?.saturating_sub(bytes(k - window)?) as f64;
                    Some((k as f64 * sc.period, bits / (window as f64 * sc.period)))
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
    let t_end = sc.ticks() as f64 * sc.period;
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
