//! Per directed edge: bandwidth (payload, wire, kernel), overhead by kind, and the accounts of
//! every stream position: sent = applied + refreshed + superseded + lost.

use serde::Serialize;

use crate::core::id::PlayerId;
use crate::net::coordinator::NetRun;
use crate::net::proto::{ClockMode, ControlCounts, FinalReport, LinkStats};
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
    /// Control frames sent, by kind.
    pub controls: ControlCounts,
    /// Handshake, replay and control bits, tags apart (`auth_bits`).
    pub overhead_bits: u64,
    pub auth_bits: u64,
    /// The accounts, in stream positions of `from`'s stream as `to` holds it: `sent` is the
    /// sender's position at the end; `applied` data frames and `refreshed` refresh positions
    /// were applied by the receiver; `superseded` positions were covered by a full-precision
    /// state instead (a resync after a gap, or the rebuild of a restarted receiver); `lost` is
    /// what the receiver's copy still lacks at the end. sent = applied + refreshed + superseded
    /// + lost, by construction of independent counters: `accounts_close` says whether it held.
    pub sent: u64,
    pub applied: u64,
    pub refreshed: u64,
    pub superseded: u64,
    pub superseded_by_resync: u64,
    pub superseded_by_rebuild: u64,
    pub lost: u64,
    pub accounts_close: bool,
    pub duplicated: u64,
    pub out_of_order: u64,
    pub repairs: u64,
    /// Frames applied at least a tick after their own tick.
    pub late: u64,
    pub tags_verified: u64,
    pub tampered: u64,
}

fn find(finals: &[FinalReport], holder: PlayerId, peer: PlayerId) -> Option<&LinkStats> {
    finals.iter().find(|g| g.id == holder)?.links.iter().find(|m| m.peer == peer).map(|m| &m.stats)
}

pub fn edges(setup: &Setup, net: &NetRun) -> Vec<EdgeFigures> {
    let sampling = setup.sampling();
    let secs = sampling.end();
    let wall = (net.params.clock == ClockMode::Realtime).then_some(net.tick_wall_seconds);
    let mut out = Vec::new();
    for f in &net.finals {
        for link in &f.links {
            let l = &link.stats;
            let empty = LinkStats::default();
            let rx = find(&net.finals, link.peer, f.id).unwrap_or(&empty);
            let sent = f.own.next_k;
            let held =
                net.finals.iter().find(|g| g.id == link.peer).and_then(|g| g.copies.iter().find(|c| c.0 == f.id)).map_or(0, |c| c.1.next_k);
            let superseded = rx.start_position + rx.superseded_by_resync;
            let (applied, refreshed, lost) = (rx.frames_applied, rx.states_applied.refresh, sent.saturating_sub(held));
            let controls = l.controls_sent;
            let auth = 8 * l.auth_bytes();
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
                controls,
                overhead_bits: 8 * l.overhead_bytes_besides_auth(),
                auth_bits: auth,
                sent,
                applied,
                refreshed,
                superseded,
                superseded_by_resync: rx.superseded_by_resync,
                superseded_by_rebuild: rx.start_position,
                lost,
                accounts_close: sent == applied + refreshed + superseded + lost,
                duplicated: rx.frames_duplicated,
                out_of_order: rx.frames_out_of_order,
                repairs: rx.states_applied.repair,
                late: rx.lateness_ticks[1..].iter().sum(),
                tags_verified: rx.tags_verified,
                tampered: rx.tampered,
            });
        }
    }
    out
}

/// The table `qnash run` prints.
pub fn table(edges: &[EdgeFigures]) -> String {
    let mut s = format!(
        "{:>5} {:>5} {:>9} {:>12} {:>12} {:>12} {:>7} {:>8} {:>6} {:>6} {:>5} {:>5}\n",
        "from", "to", "messages", "payload b/s", "wire b/s", "tcp b/s", "segs", "overhead", "auth", "replay", "lost", "dup"
    );
    for e in edges {
        s += &format!(
            "{:>5} {:>5} {:>9} {:>12.2} {:>12.2} {:>12.2} {:>7} {:>8} {:>6} {:>6} {:>5} {:>5}\n",
            e.from,
            e.to,
            e.messages,
            e.payload_bps,
            e.wire_bps,
            e.tcp_bytes_sent_bps,
            e.tcp_segs_out,
            e.overhead_bits,
            e.auth_bits,
            e.replayed,
            e.lost,
            e.duplicated
        );
    }
    s
}
