//! One world run: the coordinator core and N player shells over in-memory pipes, on one
//! virtual clock, with the schedule's faults carried out where the launcher and the kernel
//! would carry them out. What it ends with is what `qnash run` would have written, judged by
//! the same checks.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;

use super::schedule::WorldSchedule;
use super::WorldError;
use crate::core::graph::Graph;
use crate::scenario::{Scenario, Setup};

/// What every run of a campaign shares: the fault-free scenario and its simulated run.
pub struct Ctx {
    scenario: Option<std::path::PathBuf>,
    overrides: Vec<String>,
    setup: Setup,
    baseline: Value,
}

impl Ctx {
    pub fn new(scenario: Option<&Path>, overrides: &[String]) -> Result<Self, WorldError> {
        let setup = Setup::new(Scenario::load(scenario, overrides)?).map_err(|e| WorldError::Setup(e.to_string()))?;
        let rec = crate::sim::simulate_with(&setup, crate::sim::Delivery::OnTime, false);
        let baseline = super::campaign::as_value(&crate::report::summary::summarize(&setup, &rec));
        Ok(Self { scenario: scenario.map(Path::to_path_buf), overrides: overrides.to_vec(), setup, baseline })
    }

    pub fn graph(&self) -> &Graph {
        &self.setup.scenario.graph
    }

    pub fn ticks(&self) -> u64 {
        self.setup.scenario.ticks()
    }

    pub fn period(&self) -> f64 {
        self.setup.scenario.period
    }

    pub fn baseline(&self) -> &Value {
        &self.baseline
    }

    /// The schedule's scenario: the campaign's, with the schedule's faults.
    fn scenario(&self, s: &WorldSchedule) -> Result<Scenario, String> {
        let mut ov = self.overrides.clone();
        ov.push(s.base.set());
        Scenario::load(self.scenario.as_deref(), &ov).map_err(|e| e.to_string())
    }
}

/// What one world run left: the same facts a process run leaves in its folder.
pub struct Ran {
    pub summary: Value,
    /// The exit status `qnash run` would have had; None when the run did not end in its bound.
    pub status: Option<i32>,
    pub error: String,
    pub started: bool,
    pub stopped_after: Option<Duration>,
    /// Failures only the world sees (a core panicked, an invariant broke as it ran).
    pub failures: Vec<String>,
    pub virtual_s: f64,
    pub events: u64,
}

impl Ran {
    fn refused(error: String) -> Self {
        Self {
            summary: Value::Null,
            status: Some(1),
            error,
            started: false,
            stopped_after: None,
            failures: vec![],
            virtual_s: 0.0,
            events: 0,
        }
    }
}

/// Runs one schedule. A panic in any core is caught and is the run's failure, with its message.
pub fn run(ctx: &Ctx, s: &WorldSchedule) -> Ran {
    let sc = match ctx.scenario(s) {
        Ok(sc) => sc,
        Err(e) => return Ran::refused(e),
    };
    let setup = match Setup::new(sc) {
        Ok(setup) => setup,
        Err(e) => return Ran::refused(e.to_string()),
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| super::world::World::new(&setup, s).run())) {
        Ok(ran) => ran,
        Err(p) => {
            let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
            Ran {
                summary: Value::Null,
                status: Some(101),
                error: msg.clone(),
                started: true,
                stopped_after: None,
                failures: vec![format!("a core panicked: {msg}")],
                virtual_s: 0.0,
                events: 0,
            }
        }
    }
}
