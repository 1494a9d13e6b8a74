//! Reporting: summary.json, the CSVs and the plots, from a [`crate::record::RunRecord`].

pub mod bits;
pub mod channel;
pub mod columnar;
pub mod figures;
pub mod network;
pub mod plots;
mod spool;
pub mod summary;
pub mod trajectory;

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::record::RunRecord;
use crate::scenario::{Scenario, Setup};
use summary::Summary;

#[derive(Debug, Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {source}")]
    Csv { path: String, source: csv::Error },
    #[error("plot {path}: {msg}")]
    Plot { path: String, msg: String },
}

/// `results/<scenario name>/`, where a run writes when no `--out` is given.
pub fn default_out(sc: &Scenario) -> PathBuf {
    PathBuf::from("results").join(&sc.name)
}

pub fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), ReportError> {
    let text = serde_json::to_string_pretty(v).expect("summaries serialise");
    std::fs::write(path, text + "\n").map_err(io_err(path))
}

/// Writes summary.json, edges.csv and Fig. 3 for one run (its trajectory file was written as it
/// ran: [`trajectory::TrajectoryWriter`]).
pub fn write_run(out: &Path, setup: &Setup, rec: &RunRecord, summary: &Summary) -> Result<(), ReportError> {
    let blocks = setup.scenario.game().blocks();
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    write_json(&out.join("summary.json"), summary)?;
    write_edges(&out.join("edges.csv"), rec)?;
    figures::fig3(out, rec, blocks, &setup.ne)
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io { path: path.display().to_string(), source }
}

pub(crate) fn csv_err(path: &Path) -> impl Fn(csv::Error) -> ReportError + '_ {
    move |source| ReportError::Csv { path: path.display().to_string(), source }
}

/// edges.csv: one row per directed edge.
pub fn write_edges(path: &Path, rec: &RunRecord) -> Result<(), ReportError> {
    let mut w = csv::Writer::from_path(path).map_err(csv_err(path))?;
    if rec.edges.is_empty() {
        w.write_record(["from", "to", "messages", "payload_bits", "steady_messages", "steady_payload_bits"]).map_err(csv_err(path))?;
    }
    for e in &rec.edges {
        w.serialize(e).map_err(csv_err(path))?;
    }
    w.flush().map_err(io_err(path))
}
