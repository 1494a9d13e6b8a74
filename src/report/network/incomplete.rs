//! summary.json of a run that ended early: why, how far each player got, what the audit and the
//! faults showed until then; the verdict is `incomplete`, last.

use serde::Serialize;

use super::Verdict;
use crate::core::id::PlayerId;
use crate::net::audit::Agreement;
use crate::net::coordinator::{FaultReport, Partial, Repair};
use crate::scenario::Setup;

#[derive(Debug, Serialize)]
pub struct IncompleteSummary<'a> {
    /// [`crate::report::summary::SCHEMA_VERSION`], as a whole run's.
    pub schema_version: u32,
    pub scenario: &'a str,
    pub digest: String,
    pub players: usize,
    pub ticks: u64,
    /// The error that ended the run.
    pub error: &'a str,
    /// The tick each player reported reaching.
    pub reached: Vec<(PlayerId, u64)>,
    /// Players down, rejoining or never registered at the end.
    pub missing: &'a [PlayerId],
    /// Rows of the trajectory file (ticks every player reported).
    pub trajectory_samples: usize,
    pub audit: &'a Agreement,
    pub faults: &'a [FaultReport],
    pub repairs: &'a [Repair],
    pub refused_registrations: u64,
    pub wall_seconds: f64,
    pub verdict_reasons: Vec<String>,
    pub verdict: Verdict,
}

pub fn incomplete<'a>(setup: &'a Setup, error: &'a str, p: &'a Partial) -> IncompleteSummary<'a> {
    IncompleteSummary {
        schema_version: crate::report::summary::SCHEMA_VERSION,
        scenario: &setup.scenario.name,
        digest: setup.scenario.digest(),
        players: setup.scenario.graph.players(),
        ticks: p.record.ticks,
        error,
        reached: p.reached.iter().enumerate().map(|(i, &k)| (PlayerId::from_index(i), k)).collect(),
        missing: &p.not_live,
        trajectory_samples: p.record.series.samples() as usize,
        audit: &p.agreement,
        faults: &p.faults,
        repairs: &p.repairs,
        refused_registrations: p.refused_registrations,
        wall_seconds: p.record.wall_seconds,
        verdict_reasons: vec![format!("the run ended early: {error}")],
        verdict: Verdict::Incomplete,
    }
}
