//! What a run produced, in one shape whether it ran in memory or over the network.
//!
//! Memory never grows with the number of ticks here: a run's samples stream to the trajectory
//! file ([`crate::report::trajectory`]) and into a [`Series`], which keeps what the reports
//! need. A [`Trajectory`] holds every sample, for the callers that ask for one (the tuner's
//! short runs, tests).

pub mod envelope;
pub mod series;

pub use series::{Estimates, Plan, Sample, Series};

use serde::Serialize;

use crate::core::id::PlayerId;

/// The trajectory file's format. CSV is handy for a short run; Parquet (columnar, zstd) keeps a
/// long one small, and pandas, polars, MATLAB and R read it as they read CSV. `auto` is CSV up to
/// [`CSV_UP_TO`] ticks and Parquet beyond (CSV for a file of very many columns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryFormat {
    Auto,
    Csv,
    Parquet,
}

/// The longest run `auto` writes as CSV (about 50 MB of the paper scenario's).
pub const CSV_UP_TO: u64 = 100_000;

impl TrajectoryFormat {
    /// `auto` made a format for a run of `ticks` ticks whose file has `columns` columns (CSV
    /// for a wide one too: see [`crate::report::columnar::MAX_COLUMNS`]).
    pub fn resolved(self, ticks: u64, columns: usize) -> Self {
        match self {
            Self::Auto if ticks <= CSV_UP_TO || columns > crate::report::columnar::MAX_COLUMNS => Self::Csv,
            Self::Auto => Self::Parquet,
            f => f,
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Csv => "csv",
            Self::Parquet => "parquet",
        }
    }

    /// The file's name in the run's folder.
    pub fn file_name(&self) -> &'static str {
        match self {
            Self::Parquet => "trajectory.parquet",
            _ => "trajectory.csv",
        }
    }
}

/// Every sample's time and total error, in memory (16 bytes a tick): what a search over short
/// runs reads at any target. Estimates are never kept here.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    pub times: Vec<f64>,
    errors: Vec<f64>,
}

/// |x - 1 (x) x*| from the per-player errors; one formula so every driver computes the same bits.
pub fn total_error(player_errors: &[f64]) -> f64 {
    player_errors.iter().map(|e| e * e).sum::<f64>().sqrt()
}

/// Where a run's samples go, in tick order, as they are made.
pub trait Sink {
    fn sample(&mut self, s: &Sample);
}

impl Sink for Series {
    fn sample(&mut self, s: &Sample) {
        self.push(s);
    }
}

impl Sink for Trajectory {
    fn sample(&mut self, s: &Sample) {
        self.times.push(s.t);
        self.errors.push(total_error(s.player_errors));
    }
}

/// Samples nobody keeps (a run whose reports need only its [`Series`]).
pub struct Discard;

impl Sink for Discard {
    fn sample(&mut self, _: &Sample) {}
}

impl Trajectory {
    pub fn total_errors(&self) -> Vec<f64> {
        self.errors.clone()
    }
}

/// Counts for one directed edge, at the encoder.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EdgeCount {
    pub from: PlayerId,
    pub to: PlayerId,
    pub messages: u64,
    pub payload_bits: u64,
    /// Bits of messages k >= 1: the steady state the bandwidth definition takes the limit of.
    pub steady_payload_bits: u64,
    pub steady_messages: u64,
}

impl EdgeCount {
    pub fn new(from: PlayerId, to: PlayerId) -> Self {
        Self { from, to, messages: 0, payload_bits: 0, steady_payload_bits: 0, steady_messages: 0 }
    }
}

/// What one directed edge's channel measured (a run over a `[channel]`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EdgeChannel {
    pub from: PlayerId,
    pub to: PlayerId,
    pub spec: crate::core::channel::ChannelSpec,
    pub stats: crate::core::channel::ChannelStats,
}

#[derive(Debug, Clone)]
pub struct RunRecord {
    pub series: Series,
    pub edges: Vec<EdgeCount>,
    /// Per directed edge, where the run had a channel (else empty).
    pub channels: Vec<EdgeChannel>,
    pub saturations: u64,
    pub final_states: Vec<Vec<f64>>,
    pub ticks: u64,
    pub wall_seconds: f64,
    /// Over the first period: max |x(n substeps) - x(2n substeps)| / max |x(2n) - x(0)|.
    pub step_check: Option<f64>,
}

/// Least-squares slope of ln(error) on [from, to], negated, with samples under `floor` left out
/// (they sit at round-off and would bend the fit). Returns (rate, points used).
pub fn fit_rate(times: &[f64], errors: &[f64], from: f64, to: f64, floor: f64) -> Option<(f64, usize)> {
    let pts: Vec<(f64, f64)> = times
        .iter()
        .zip(errors)
        .filter(|(t, e)| **t >= from && **t <= to && **e > floor && e.is_finite())
        .map(|(t, e)| (*t, e.ln()))
        .collect();
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let mt = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mt).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mt) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| (-sxy / sxx, pts.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_an_exponential_rate_and_skips_the_floor() {
        let times: Vec<f64> = (0..100).map(|k| k as f64 * 0.1).collect();
        let errors: Vec<f64> = times.iter().map(|t| (3.0 * (-0.7 * t).exp()).max(1e-2)).collect();
        let (rate, used) = fit_rate(&times, &errors, 0.0, 10.0, 1.01e-2).unwrap();
        assert!((rate - 0.7).abs() < 1e-9);
        assert!(used < 100);
        assert!(fit_rate(&times, &errors, 20.0, 30.0, 0.0).is_none());
    }
}
