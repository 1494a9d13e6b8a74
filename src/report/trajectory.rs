//! The trajectory file, written as the samples come, in tick order: every sample's t, total
//! error and per-player errors, and every estimate at the samples that keep them (each
//! `estimates_every`-th tick and the end). Memory is the writer's buffer, at any run length.

use std::fmt::Write as _;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{csv_err, io_err, ReportError};
use crate::record::{total_error, Sample, Sink};

/// What summary.json says of the trajectory file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrajectoryInfo {
    pub file: String,
    pub format: &'static str,
    /// Rows, one a sample (t = kT for every tick the run kept, then the end).
    pub rows: u64,
    /// Rows that hold every estimate.
    pub estimate_rows: u64,
    pub estimates_every: u64,
}

pub struct TrajectoryWriter {
    path: PathBuf,
    w: csv::Writer<BufWriter<File>>,
    every: u64,
    ticks: u64,
    width: usize,
    rows: u64,
    estimate_rows: u64,
    /// The first write that failed; later samples are not written, and `finish` reports it.
    failed: Option<ReportError>,
    buf: String,
}

impl TrajectoryWriter {
    /// `blocks` are the players' action sizes; estimates are kept every `every` ticks of a run
    /// of `ticks` ticks, and at its end.
    pub fn create(path: &Path, blocks: &[usize], every: u64, ticks: u64) -> Result<Self, ReportError> {
        let file = File::create(path).map_err(io_err(path))?;
        let mut w = csv::WriterBuilder::new().flexible(false).from_writer(BufWriter::with_capacity(1 << 16, file));
        let big_n = blocks.len();
        let mut header = vec!["t".to_string(), "error".to_string()];
        header.extend((1..=big_n).map(|i| format!("error_{i}")));
        for i in 1..=big_n {
            for (j, &nj) in blocks.iter().enumerate() {
                header.extend((1..=nj).map(|r| format!("x{i}_{}_{r}", j + 1)));
            }
        }
        w.write_record(&header).map_err(csv_err(path))?;
        let width = big_n * blocks.iter().sum::<usize>();
        Ok(Self {
            path: path.to_path_buf(),
            w,
            every: every.max(1),
            ticks,
            width,
            rows: 0,
            estimate_rows: 0,
            failed: None,
            buf: String::new(),
        })
    }

    fn field(&mut self, v: Option<f64>) -> Result<(), csv::Error> {
        self.buf.clear();
        if let Some(v) = v {
            // The shortest text that parses back to the same f64.
            let _ = write!(self.buf, "{v:?}");
        }
        self.w.write_field(&self.buf)
    }

    fn row(&mut self, s: &Sample) -> Result<(), csv::Error> {
        self.field(Some(s.t))?;
        self.field(Some(total_error(s.player_errors)))?;
        for &e in s.player_errors {
            self.field(Some(e))?;
        }
        let keep = s.estimates.filter(|x| x.len() == self.width && (s.k % self.every == 0 || s.k >= self.ticks));
        for c in 0..self.width {
            self.field(keep.map(|x| x[c]))?;
        }
        self.estimate_rows += keep.is_some() as u64;
        self.rows += 1;
        self.w.write_record(None::<&[u8]>)
    }

    /// Whether a write failed.
    pub fn failed(&self) -> bool {
        self.failed.is_some()
    }

    /// The first failure, naming the file.
    pub fn error(&self) -> Option<String> {
        self.failed.as_ref().map(ToString::to_string)
    }

    /// Flushes what was written; the first failure, naming the file, if any write failed.
    pub fn finish(mut self) -> Result<TrajectoryInfo, ReportError> {
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        self.w.flush().map_err(io_err(&self.path))?;
        Ok(self.info())
    }

    pub fn info(&self) -> TrajectoryInfo {
        TrajectoryInfo {
            file: self.path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
            format: "csv",
            rows: self.rows,
            estimate_rows: self.estimate_rows,
            estimates_every: self.every,
        }
    }
}

impl Sink for TrajectoryWriter {
    fn sample(&mut self, s: &Sample) {
        if self.failed.is_some() {
            return;
        }
        if let Err(e) = self.row(s) {
            self.failed = Some(csv_err(&self.path)(e));
        }
    }
}

/// About how many bytes the estimates take in a trajectory file by default.
pub const ESTIMATES_BUDGET: u64 = 30_000_000;

/// Every estimate every this many ticks, so that they take about [`ESTIMATES_BUDGET`] bytes (a
/// value is about 20 bytes of CSV): every tick for a short run, fewer the longer it is.
pub fn auto_every(ticks: u64, blocks: &[usize]) -> u64 {
    let width = (blocks.len() * blocks.iter().sum::<usize>()).max(1) as u64;
    let rows = (ESTIMATES_BUDGET / (20 * width)).max(1);
    ticks.div_ceil(rows).max(1)
}
