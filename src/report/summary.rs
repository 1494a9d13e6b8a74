//! summary.json and the short human summary.

use serde::Serialize;

use super::bits::BitsTo;
use super::network::NetFigures;
use crate::core::codec::Packer;
use crate::core::exact::Integrator;
use crate::record::{Plan, RunRecord};
use crate::scenario::{Mode, Setup};

/// Errors below this are round-off, not convergence, and are left out of the rate fit.
pub const FIT_FLOOR: f64 = 1e-12;
/// The rate is fitted on t in [FIT_START * duration, duration].
pub const FIT_START: f64 = 0.2;
/// summary.json's `schema_version`: raised when a key is removed or changes meaning or unit (a
/// key added leaves it), so a script can refuse a file it would misread (docs/outputs.md).
pub const SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    pub scenario: String,
    pub source: String,
    pub digest: String,
    pub mode: String,
    /// The game's kind: energy, quadratic, cournot, or a kind of one's own (`scenario::games`).
    pub game: String,
    pub players: usize,
    pub n: usize,
    pub ne: Vec<f64>,
    pub initial_error: f64,
    pub final_error: f64,
    /// -slope of a least-squares fit of ln(error) over `convergence_window`.
    pub convergence_rate: Option<f64>,
    pub convergence_window: [f64; 2],
    pub convergence_fit_points: usize,
    pub ticks: u64,
    pub period: f64,
    pub levels: u32,
    pub initial_levels: u32,
    pub scale0: f64,
    pub decay: f64,
    pub alpha: f64,
    pub epsilon: f64,
    /// How players stepped between samples: exact or rk4.
    pub integrator: &'static str,
    /// RK4 sub-steps per period (for an exact run: the step check's, at twice this).
    pub substeps: Option<usize>,
    /// The first period's step against RK4 at twice the sub-steps, relative to the motion.
    pub step_check: Option<f64>,
    pub payload_bits_per_message: Option<usize>,
    pub theoretical_bits_per_message: Option<f64>,
    pub bandwidth_bound_bps: Option<f64>,
    /// Max over directed edges of steady-state (k >= 1) payload bits per simulated second.
    pub measured_bandwidth_bps: Option<f64>,
    pub saturations: u64,
    /// Payload bits per edge until error/error(0) fell below 1e-3, 1e-6, 1e-9 and stayed there.
    pub bits_per_edge_to: BitsTo,
    /// Every player's final x^i, where N n is at most [`MAX_SUMMARY_STATES`]; else empty, and
    /// `final_states_sha256` alone tells two runs' final states apart.
    pub final_states: Vec<Vec<f64>>,
    /// SHA-256 of the final states (their count, then each one's length and f64 bits,
    /// little-endian): equal for two runs exactly where their final states are bit-identical,
    /// at any size; null for a run that ended without them.
    pub final_states_sha256: Option<String>,
    pub wall_seconds: f64,
    /// Every random seed the run used, by what it seeded.
    pub seeds: Vec<(String, u64)>,
    /// The trajectory file: its format and rows, and how often it keeps every estimate.
    pub trajectory: Option<super::trajectory::TrajectoryInfo>,
    /// Figures reduce a series to a min/max envelope of this many columns; Fig. 3 draws this many
    /// of the estimates.
    pub plot_columns: usize,
    pub plotted_estimates: usize,
    /// Per-edge channel figures, for a run over a `[channel]` (else absent).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channel: Option<super::channel::ChannelSummary>,
    /// Fields a networked run adds (bandwidth on the wire, per-edge figures, jitter, the audit).
    #[serde(flatten)]
    pub net: Option<NetFigures>,
}

pub use crate::scenario::limits::PLOT_COLUMNS;
/// Fig. 3 draws every player's estimate of every plotted action while there are at most this
/// many lines; beyond, each player's own action only (for the first ones).
pub const MAX_PLOTTED_ESTIMATES: usize = 400;

/// What a run's [`crate::record::Series`] keeps for this scenario's reports.
/// The most final-state values summary.json holds: a 1,000-firm ring's million, about 20 MB
/// of JSON; 10,000 firms would be 2 GB.
pub const MAX_SUMMARY_STATES: usize = 1 << 20;

/// SHA-256 of the number of states, then each state's length and f64 bits, little-endian; None
/// where the run has no final states (it ended early).
fn states_sha256(states: &[Vec<f64>]) -> Option<String> {
    use sha2::{Digest, Sha256};
    if states.is_empty() {
        return None;
    }
    let mut h = Sha256::new();
    h.update((states.len() as u64).to_le_bytes());
    for row in states {
        h.update((row.len() as u64).to_le_bytes());
        h.update(row.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect::<Vec<u8>>());
    }
    Some(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

pub fn plan(setup: &Setup) -> Plan {
    let end = setup.sampling().end();
    let blocks = setup.scenario.game().blocks();
    let (big_n, n) = (blocks.len(), blocks.iter().sum::<usize>());
    let offsets = crate::core::game::offsets(blocks);
    let dims = blocks.iter().copied().max().unwrap_or(0).min(6);
    let owned = (0..dims).flat_map(|r| (0..big_n).filter(move |&j| blocks[j] > r).map(move |j| (j, r)));
    let all = owned.clone().flat_map(|(j, r)| (0..big_n).map(move |i| (i, j, r)));
    let at = |(i, j, r): (usize, usize, usize)| (i, j, r, i * n + offsets[j] + r);
    // Counted before it is built: a thousand players have a million estimates.
    let estimates: Vec<_> = if owned.clone().count().saturating_mul(big_n) <= MAX_PLOTTED_ESTIMATES {
        all.map(at).collect()
    } else {
        owned.map(|(j, r)| (j, j, r)).take(MAX_PLOTTED_ESTIMATES).map(at).collect()
    };
    Plan { t_end: end, columns: PLOT_COLUMNS, fit: (FIT_START * end, end, FIT_FLOOR), estimates }
}

pub fn summarize(setup: &Setup, rec: &RunRecord) -> Summary {
    let (sc, ne, mode) = (&setup.scenario, &setup.ne, setup.mode);
    let sampling = setup.sampling();
    let window = rec.series.fit_window();
    let fit = rec.series.rate();
    let n = sc.game().dim();
    let (bits, bound) = match mode {
        Mode::Quantized => (Some(Packer::new(n, sc.levels).payload_bits()), Some(sampling.bound_bps())),
        Mode::SampledF64 => (Some(64 * n), Some(sampling.bound_bps())),
        Mode::Continuous => (None, None),
    };
    let measured = rec
        .edges
        .iter()
        .filter(|e| e.steady_messages > 0)
        .map(|e| sampling.per_second(e.steady_payload_bits as f64 / e.steady_messages as f64))
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
    Summary {
        schema_version: SCHEMA_VERSION,
        scenario: sc.name.clone(),
        source: sc.source.clone(),
        digest: sc.digest(),
        mode: mode.as_str().into(),
        game: sc.game_kind.clone(),
        players: sc.graph.players(),
        n,
        ne: ne.to_vec(),
        initial_error: rec.series.initial_error().unwrap_or(f64::NAN),
        final_error: rec.series.final_error().unwrap_or(f64::NAN),
        convergence_rate: fit.map(|f| f.0),
        convergence_window: window,
        convergence_fit_points: fit.map_or(0, |f| f.1),
        ticks: rec.ticks,
        period: sc.period,
        levels: sc.levels,
        initial_levels: sc.resolved_initial_levels(),
        scale0: sc.scale0,
        decay: sc.decay,
        alpha: sc.alpha,
        epsilon: sc.epsilon,
        // The continuous baseline couples every player into one ODE, which only RK4 steps.
        integrator: if mode == Mode::Continuous { Integrator::Rk4 } else { sc.integrator }.as_str(),
        substeps: sc.substeps(),
        step_check: rec.step_check,
        payload_bits_per_message: bits,
        theoretical_bits_per_message: bits.map(|_| sampling.message_bits),
        bandwidth_bound_bps: bound,
        measured_bandwidth_bps: measured,
        saturations: rec.saturations,
        bits_per_edge_to: BitsTo::of(rec, sc.period),
        final_states: if rec.final_states.iter().map(Vec::len).sum::<usize>() <= MAX_SUMMARY_STATES {
            rec.final_states.clone()
        } else {
            Vec::new()
        },
        final_states_sha256: states_sha256(&rec.final_states),
        wall_seconds: rec.wall_seconds,
        seeds: sc.seeds.clone(),
        trajectory: None,
        plot_columns: PLOT_COLUMNS,
        plotted_estimates: rec.series.estimates().count(),
        channel: super::channel::ChannelSummary::of(&rec.channels, sampling.end()),
        net: None,
    }
}

fn opt(v: Option<f64>, unit: &str) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.4} {unit}"))
}

impl Summary {
    /// A few lines for a person.
    pub fn human(&self) -> String {
        let mut s = String::new();
        s += &format!("scenario {} ({}), mode {}, N = {}, n = {}\n", self.scenario, self.source, self.mode, self.players, self.n);
        s += &format!(
            "  ticks {} x T = {} s, L = {}, L0 = {}, s0 = {}, gamma = {}\n",
            self.ticks, self.period, self.levels, self.initial_levels, self.scale0, self.decay
        );
        s += &format!(
            "  error {:.4e} -> {:.4e}, fitted rate {} on t in [{:.1}, {:.1}]\n",
            self.initial_error,
            self.final_error,
            opt(self.convergence_rate, "1/s"),
            self.convergence_window[0],
            self.convergence_window[1]
        );
        if let Some(b) = self.payload_bits_per_message {
            s += &format!(
                "  payload {} bits/message (theory {:.3}), measured {} vs bound {}\n",
                b,
                self.theoretical_bits_per_message.unwrap_or(f64::NAN),
                opt(self.measured_bandwidth_bps, "bit/s"),
                opt(self.bandwidth_bound_bps, "bit/s")
            );
        }
        if let Some(c) = &self.channel {
            s += &c.human();
        }
        s += &format!("  saturations {}, wall {:.3} s\n", self.saturations, self.wall_seconds);
        let b = &self.bits_per_edge_to;
        let f = |v: Option<u64>| v.map_or_else(|| "never".to_string(), |v| v.to_string());
        s += &format!("  bits per edge to error/error(0) 1e-3 / 1e-6 / 1e-9: {} / {} / {}\n", f(b.e3), f(b.e6), f(b.e9));
        for (what, seed) in &self.seeds {
            s += &format!("  seed {what}: {seed}\n");
        }
        s
    }
}
