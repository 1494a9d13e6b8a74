//! Registered players that lie: arbitrary telemetry, digests and final reports, as an insider
//! holding the secret can send them, fed to the coordinator's sans-IO intake (`Telemetry`, the
//! `Auditor`). Nothing may panic, grow without bound, or move the clock past the run.

use proptest::prelude::*;

use super::telemetry::Telemetry;
use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::sampling::Sampling;
use crate::net::proto::{Batch, CopyDigest, FinalReport, LinkReport, LinkStats, PositionDigest, Row};
use crate::player::PlayerStats;

const PLAYERS: usize = 5;
const TICKS: u64 = 40;
const DIM: usize = 15;

/// Mostly ids of the run, sometimes any id the wire can carry.
pub(super) fn id() -> impl Strategy<Value = PlayerId> {
    prop_oneof![4 => 1u32..=7, 1 => 1u32..].prop_map(|n| PlayerId::from_number(n).expect("ids from 1"))
}

/// Mostly ticks and positions of the run, sometimes anything.
pub(super) fn tick() -> impl Strategy<Value = u64> {
    prop_oneof![4 => 0..TICKS + 3, 1 => any::<u64>()]
}

fn row() -> impl Strategy<Value = Row> {
    let state =
        proptest::option::of(prop_oneof![4 => Just(DIM), 1 => 0usize..40].prop_flat_map(|n| proptest::collection::vec(any::<f64>(), n)));
    (tick(), any::<f64>(), state, any::<u64>(), any::<u64>(), proptest::option::of(any::<i64>())).prop_map(
        |(k, error, state, saturations, frame_bytes, lateness_us)| Row {
            k,
            error,
            state,
            saturations,
            frame_bytes,
            lateness_us,
            overran: false,
            late_frames: 0,
        },
    )
}

pub(super) fn batch() -> impl Strategy<Value = Batch> {
    let digest =
        (id(), tick(), any::<u64>()).prop_map(|(owner, next_k, digest)| PositionDigest { owner, at: CopyDigest { next_k, digest } });
    (
        tick(),
        proptest::collection::vec(row(), 0..12),
        proptest::collection::vec(digest, 0..12),
        proptest::collection::vec(any::<u64>(), 0..4),
        any::<u64>(),
    )
        .prop_map(|(done, rows, digests, overhead_bytes, seq)| Batch { done, rows, digests, overhead_bytes, seq })
}

pub(super) fn final_report() -> impl Strategy<Value = FinalReport> {
    let state = prop_oneof![4 => Just(DIM), 1 => 0usize..40].prop_flat_map(|n| proptest::collection::vec(any::<f64>(), n));
    let copies =
        proptest::collection::vec((id(), tick(), any::<u64>()).prop_map(|(o, next_k, digest)| (o, CopyDigest { next_k, digest })), 0..4);
    let links = proptest::collection::vec(id().prop_map(|peer| LinkReport { peer, stats: LinkStats::default() }), 0..4);
    (id(), state, links, copies, tick(), any::<u64>()).prop_map(|(id, state, links, copies, next_k, digest)| FinalReport {
        id,
        state,
        error: 0.0,
        stats: PlayerStats::default(),
        links,
        peak_rss_kb: 0,
        bad_handshakes: 0,
        auth_failures: 0,
        decode_errors: 0,
        telemetry_bytes: 0,
        own: CopyDigest { next_k, digest },
        copies,
        overruns: 0,
        tick_span_s: 0.0,
        ticks_processed: 0,
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn lying_telemetry_and_final_reports_never_panic_the_coordinator(
        batches in proptest::collection::vec((0..PLAYERS, batch()), 0..16),
        finals in proptest::collection::vec((0..PLAYERS, final_report()), 0..8),
    ) {
        let g = Graph::ring(PLAYERS).unwrap();
        let sampling = Sampling { period: 0.1, ticks: TICKS, message_bits: 24.0 };
        let plan = crate::record::Plan { t_end: sampling.end(), columns: 20, fit: (0.0, sampling.end(), 0.0), estimates: vec![(0, 0, 0, 0)] };
        let mut t = Telemetry::new(&g, sampling, crate::record::Series::new(plan), DIM, 0);
        let mut released = Vec::new();
        for (from, b) in batches {
            // The connection says who sent it: ids in the batch are the liar's choice.
            let _ = t.batch(PlayerId::from_index(from), b);
            released.extend(t.take_samples());
        }
        prop_assert!(t.done.iter().all(|&d| d <= TICKS), "progress past the run: {:?}", t.done);
        let _ = t.missing_samples();
        for (from, f) in finals {
            let from = PlayerId::from_index(from);
            if t.final_report(from, f).is_ok() {
                let kept = t.finals[from.index()].as_ref().unwrap();
                prop_assert_eq!(kept.id, from, "the connection, not the message, names the player");
                prop_assert_eq!(kept.state.len(), DIM);
            }
        }
        let finals: Vec<FinalReport> = t.finals.iter().flatten().cloned().collect();
        t.auditor.finish(&finals, 10);
        let a = t.auditor.report();
        prop_assert!(a.decoder_agreement.is_finite() && a.agreed <= a.checks);
        if finals.len() == PLAYERS {
            let rec = t.record(&sampling, &finals, 1.0);
            released.extend(t.take_samples());
            prop_assert_eq!(rec.series.samples(), released.len() as u64);
            prop_assert!(t.missing_samples() <= TICKS * PLAYERS as u64);
        }
        // Each tick once, in order, whatever the rows said; every estimate the run's size.
        prop_assert!(released.windows(2).all(|w| w[0].k < w[1].k), "{:?}", released.iter().map(|s| s.k).collect::<Vec<_>>());
        prop_assert!(released.iter().all(|s| s.k <= TICKS && s.player_errors.len() == PLAYERS));
        prop_assert!(released.iter().filter_map(|s| s.estimates.as_ref()).all(|x| x.len() == PLAYERS * DIM));
    }
}
