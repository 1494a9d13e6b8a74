//! Payload bits per edge to an accuracy: how many bits a link carried before the relative error
//! error(t)/error(0) fell below a target and stayed there to the end of the run. summary.json
//! reports it for three targets, and `qnash tune` minimises it.

use serde::Serialize;

use crate::record::{EdgeCount, RunRecord, Trajectory};

pub use crate::record::series::TARGETS;

/// `bits_per_edge_to` in summary.json; null where the run never got there (or stayed there).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BitsTo {
    #[serde(rename = "1e-3")]
    pub e3: Option<u64>,
    #[serde(rename = "1e-6")]
    pub e6: Option<u64>,
    #[serde(rename = "1e-9")]
    pub e9: Option<u64>,
}

impl BitsTo {
    /// From the run's series, which tracked when it settled under each target.
    pub fn of(rec: &RunRecord, period: f64) -> Self {
        let [e3, e6, e9] = [0, 1, 2].map(|i| rec.series.settled_at(i).and_then(|t| bits_before(&rec.edges, t, period)));
        Self { e3, e6, e9 }
    }
}

/// The first sample from which error/error(0) <= target holds to the end of the run. A
/// non-finite error counts as above every target.
pub fn settle_index(errors: &[f64], target: f64) -> Option<usize> {
    let e0 = *errors.first()?;
    if !(e0.is_finite() && e0 > 0.0) {
        return None;
    }
    let settled = |e: &f64| (e / e0).is_finite() && e / e0 <= target;
    let last_above = errors.iter().rposition(|e| !settled(e));
    match last_above {
        None => Some(0),
        Some(i) if i + 1 < errors.len() => Some(i + 1),
        Some(_) => None,
    }
}

/// [`settle_index`] with the crossing placed between the two samples around it by log-linear
/// interpolation: a smooth figure for a search to descend, where whole samples are steps.
pub fn settle_point(errors: &[f64], target: f64) -> Option<f64> {
    let k = settle_index(errors, target)?;
    if k == 0 {
        return Some(0.0);
    }
    let e0 = errors[0];
    let (above, below) = ((errors[k - 1] / e0).ln(), (errors[k] / e0).ln());
    if !(above.is_finite() && below.is_finite()) || above <= below {
        return Some(k as f64);
    }
    Some(k as f64 - 1.0 + ((above - target.ln()) / (above - below)).clamp(0.0, 1.0))
}

/// Payload bits an edge carried over its first `messages` messages: the first (with its own L0)
/// then equal ones, as the edge's counts record them.
pub fn edge_bits(e: &EdgeCount, messages: f64) -> f64 {
    if messages <= 0.0 || e.messages == 0 {
        return 0.0;
    }
    let first = (e.payload_bits - e.steady_payload_bits) as f64;
    let rest = if e.steady_messages > 0 { e.steady_payload_bits as f64 / e.steady_messages as f64 } else { 0.0 };
    first + (messages.min(e.messages as f64) - 1.0).max(0.0) * rest
}

/// Messages sent before a sample at time t: ticks k with kT < t (samples sit on ticks).
fn messages_before(t: f64, period: f64) -> f64 {
    (t / period).round()
}

/// Bits per edge (the most over directed edges) sent before time t.
fn bits_before(edges: &[EdgeCount], t: f64, period: f64) -> Option<u64> {
    if edges.is_empty() {
        return None;
    }
    let m = messages_before(t, period);
    Some(edges.iter().map(|e| edge_bits(e, m)).fold(0.0, f64::max).round() as u64)
}

/// Bits per edge (the most over directed edges) until the run settled below `target`: the
/// payload of every message sent before the first sample of the settled stretch. For any
/// target, from every sample (`traj`, which a caller kept).
pub fn bits_to(rec: &RunRecord, traj: &Trajectory, period: f64, target: f64) -> Option<u64> {
    let k = settle_index(&traj.total_errors(), target)?;
    bits_before(&rec.edges, traj.times[k], period)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::id::PlayerId;
    use crate::record::{Sink, Trajectory};

    fn record(errors: &[f64]) -> (RunRecord, Trajectory) {
        let plan = crate::record::Plan { t_end: errors.len() as f64 * 0.5, columns: 10, fit: (0.0, 1.0, 0.0), estimates: vec![] };
        let (mut trajectory, mut series) = (Trajectory::default(), crate::record::Series::new(plan));
        for (k, e) in errors.iter().enumerate() {
            let s = crate::record::Sample { k: k as u64, t: k as f64 * 0.5, player_errors: &[*e], estimates: None };
            trajectory.sample(&s);
            series.sample(&s);
        }
        let ticks = errors.len() as u64 - 1;
        let mut e = EdgeCount::new(PlayerId::from_index(0), PlayerId::from_index(1));
        (e.messages, e.steady_messages) = (ticks, ticks - 1);
        (e.payload_bits, e.steady_payload_bits) = (35 + 24 * (ticks - 1), 24 * (ticks - 1));
        (
            RunRecord {
                series,
                edges: vec![e],
                channels: Vec::new(),
                saturations: 0,
                final_states: vec![],
                ticks,
                wall_seconds: 0.0,
                step_check: None,
            },
            trajectory,
        )
    }

    #[test]
    fn bits_count_the_messages_before_the_error_settles_below_the_target() {
        // Relative errors 1, 0.1, 1e-4, 1e-2 (back up), 1e-4, 1e-7, 5e-10.
        let (rec, t) = record(&[10.0, 1.0, 1e-3, 0.1, 1e-3, 1e-6, 5e-9]);
        // 1e-3 is first met at sample 2 but left again; it holds from sample 4: messages 0..=3.
        assert_eq!(bits_to(&rec, &t, 0.5, 1e-3), Some(35 + 3 * 24));
        assert_eq!(bits_to(&rec, &t, 0.5, 5e-7), Some(35 + 4 * 24));
        // Met at the last sample, it stayed to the end; a target never met has no bits.
        assert_eq!(bits_to(&rec, &t, 0.5, 1e-9), Some(35 + 5 * 24));
        assert_eq!(bits_to(&rec, &t, 0.5, 1e-10), None);
        // The series, which kept no sample, says the same for the reported targets.
        let b = BitsTo::of(&rec, 0.5);
        assert_eq!((b.e3, b.e6, b.e9), (Some(35 + 3 * 24), Some(35 + 4 * 24), Some(35 + 5 * 24)));
        let (diverged, _) = record(&[10.0, 1.0, 1e-3, 0.1, 1e-3, 1e-6, f64::NAN]);
        assert_eq!(BitsTo::of(&diverged, 0.5).e3, None, "a run that ends diverged never stayed anywhere");
    }

    #[test]
    fn settle_point_interpolates_between_the_samples_around_the_crossing() {
        let errs = [1.0, 1e-2, 1e-4];
        assert_eq!(settle_index(&errs, 1e-3), Some(2));
        let p = settle_point(&errs, 1e-3).unwrap();
        assert!((p - 1.5).abs() < 1e-12, "{p}");
        assert_eq!(settle_index(&[1.0, f64::NAN, 1e-4], 1e-3), Some(2));
        assert_eq!(settle_index(&[0.0, 0.0], 1e-3), None);
    }
}
