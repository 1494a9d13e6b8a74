//! Reporting: summary.json, the CSVs and the plots, from a [`crate::record::RunRecord`].

pub mod bits;
pub mod figures;
pub mod network;
pub mod plots;
pub mod summary;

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

/// Writes summary.json, trajectory.csv, edges.csv and Fig. 3 for one run.
pub fn write_run(out: &Path, setup: &Setup, rec: &RunRecord, summary: &Summary) -> Result<(), ReportError> {
    let blocks = setup.scenario.game().blocks();
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    write_json(&out.join("summary.json"), summary)?;
    write_trajectory(&out.join("trajectory.csv"), rec, blocks)?;
    write_edges(&out.join("edges.csv"), rec)?;
    figures::fig3(out, rec, blocks, &setup.ne)
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io { path: path.display().to_string(), source }
}

fn csv_err(path: &Path) -> impl Fn(csv::Error) -> ReportError + '_ {
    move |source| ReportError::Csv { path: path.display().to_string(), source }
}

/// trajectory.csv: t, total error, per-player errors, then every estimate `x^i_j[r]`.
pub fn write_trajectory(path: &Path, rec: &RunRecord, blocks: &[usize]) -> Result<(), ReportError> {
    let mut w = csv::Writer::from_path(path).map_err(csv_err(path))?;
    let big_n = blocks.len();
    let mut header = vec!["t".to_string(), "error".to_string()];
    header.extend((1..=big_n).map(|i| format!("error_{i}")));
    for i in 1..=big_n {
        for (j, &nj) in blocks.iter().enumerate() {
            header.extend((1..=nj).map(|r| format!("x{i}_{}_{r}", j + 1)));
        }
    }
    w.write_record(&header).map_err(csv_err(path))?;
    let totals = rec.trajectory.total_errors();
    for (s, t) in rec.trajectory.times.iter().enumerate() {
        let mut row = vec![fmt(*t), fmt(totals[s])];
        row.extend(rec.trajectory.player_errors[s].iter().map(|v| fmt(*v)));
        row.extend(rec.trajectory.estimates[s].iter().map(|v| fmt(*v)));
        w.write_record(&row).map_err(csv_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

/// Shortest text that parses back to the same f64.
fn fmt(v: f64) -> String {
    format!("{v:?}")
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
