//! The trajectory file, written as the samples come, in tick order: every sample's t, total
//! error and per-player errors, and every estimate at the samples that keep them (each
//! `estimates_every`-th tick and the end), as CSV or Parquet ([`super::columnar`], through a
//! spool while the run goes). Memory is the writer's buffer (a Parquet row group at most), at
//! any run length. A resumed run goes on from what its record's snapshot vouches for ([`Mark`]).

use std::fmt::Write as _;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::columnar::ParquetTrajectory;
use super::spool::{self, Spool};
use super::{csv_err, io_err, ReportError};
use crate::record::{total_error, Sample, Sink, TrajectoryFormat};

/// What summary.json says of the trajectory file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrajectoryInfo {
    pub file: String,
    pub format: &'static str,
    /// Rows, one a sample (t = kT for every tick the run kept, then the end).
    pub rows: u64,
    /// Rows that hold the estimates.
    pub estimate_rows: u64,
    pub estimates_every: u64,
    /// Which estimates those rows hold: "all" (every player's x^i, N n columns) or "own" (each
    /// player's estimate of its own action: n columns, where N n is more than
    /// [`MAX_ESTIMATE_COLUMNS`]).
    pub estimates: &'static str,
}

/// The most estimate columns a row holds: beyond, each player's own action alone. A row of
/// every estimate of 1,000 players would be a million fields, empty ones included, every tick.
pub const MAX_ESTIMATE_COLUMNS: usize = 1 << 16;

/// Every estimate, or each player's own where every estimate would be too wide.
fn own_only(blocks: &[usize]) -> bool {
    blocks.len().saturating_mul(blocks.iter().sum::<usize>()) > MAX_ESTIMATE_COLUMNS
}

/// A row's columns: t, the error, each player's, and the estimates kept.
pub fn columns(blocks: &[usize]) -> usize {
    2 + blocks.len() + estimate_width(blocks)
}

/// The estimate columns of a row.
fn estimate_width(blocks: &[usize]) -> usize {
    let n: usize = blocks.iter().sum();
    if own_only(blocks) {
        n
    } else {
        blocks.len() * n
    }
}

/// How much of the trajectory a snapshot of the record vouches for: the file's (or the spool's)
/// first `bytes`, which hold `rows` rows, `estimate_rows` of them with every estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mark {
    pub bytes: u64,
    pub rows: u64,
    pub estimate_rows: u64,
}

enum Backend {
    Csv {
        w: Box<csv::Writer<BufWriter<File>>>,
        buf: String,
    },
    /// Rows go to the spool as they come, and become the Parquet file at the end.
    Parquet {
        spool: Spool,
        header: Vec<String>,
        players: usize,
    },
}

pub struct TrajectoryWriter {
    path: PathBuf,
    format: TrajectoryFormat,
    backend: Backend,
    every: u64,
    ticks: u64,
    width: usize,
    /// Each player's block and its offset, where a row keeps each player's own estimate alone.
    own: Option<(Vec<usize>, Vec<usize>)>,
    rows: u64,
    estimate_rows: u64,
    /// The first write that failed; later samples are not written, and `finish` reports it.
    failed: Option<ReportError>,
    /// Closed: a Parquet file made from its spool.
    closed: bool,
    /// The kept estimates, concatenated.
    flat: Vec<f64>,
}

/// The columns: t, error, error_i, then every estimate `x{i}_{j}_{r}` (player i's of player
/// j's action r), or only the `x{i}_{i}_{r}` where every estimate would be too wide.
fn header(blocks: &[usize]) -> Vec<String> {
    let big_n = blocks.len();
    let mut header = vec!["t".to_string(), "error".to_string()];
    header.extend((1..=big_n).map(|i| format!("error_{i}")));
    let own = own_only(blocks);
    for i in 1..=big_n {
        for (j, &nj) in blocks.iter().enumerate().filter(|(j, _)| !own || *j + 1 == i) {
            header.extend((1..=nj).map(|r| format!("x{i}_{}_{r}", j + 1)));
        }
    }
    header
}

impl TrajectoryWriter {
    /// `dir/trajectory.csv` or `dir/trajectory.parquet` (`format` resolved for `ticks`), for
    /// players of action sizes `blocks`; estimates are kept every `every` ticks of a run of
    /// `ticks` ticks, and at its end.
    pub fn create(dir: &Path, format: TrajectoryFormat, blocks: &[usize], every: u64, ticks: u64) -> Result<Self, ReportError> {
        Self::open(dir, format, blocks, every, ticks, None)
    }

    /// The same file continued after `mark` (a resumed run's): what was written past it is cut
    /// off, and rows go on from there. None: a new file.
    pub fn open(
        dir: &Path,
        format: TrajectoryFormat,
        blocks: &[usize],
        every: u64,
        ticks: u64,
        mark: Option<Mark>,
    ) -> Result<Self, ReportError> {
        let header = header(blocks);
        let format = format.resolved(ticks, header.len());
        let path = dir.join(format.file_name());
        if format == TrajectoryFormat::Parquet && header.len() > super::columnar::MAX_COLUMNS {
            let why = format!(
                "{} columns (N n estimates) are more than the {} a Parquet trajectory holds: its writer keeps every column's metadata of every row group to the end; use --trajectory csv",
                header.len(),
                super::columnar::MAX_COLUMNS
            );
            return Err(ReportError::Io { path: path.display().to_string(), source: std::io::Error::other(why) });
        }
        let keep = mark.map(|m| m.bytes);
        let backend = match format {
            TrajectoryFormat::Parquet => {
                let spool_path = dir.join(SPOOL);
                let spool = Spool::open(&spool_path, keep).map_err(io_err(&spool_path))?;
                Backend::Parquet { spool, header, players: blocks.len() }
            }
            _ => {
                let file = spool::open_at(&path, keep).map_err(io_err(&path))?;
                let mut w = csv::WriterBuilder::new().flexible(false).from_writer(BufWriter::with_capacity(1 << 16, file));
                if mark.is_none() {
                    w.write_record(&header).map_err(csv_err(&path))?;
                }
                Backend::Csv { w: Box::new(w), buf: String::new() }
            }
        };
        let width = estimate_width(blocks);
        let own = own_only(blocks).then(|| (blocks.to_vec(), crate::core::game::offsets(blocks)));
        let (rows, estimate_rows) = mark.map_or((0, 0), |m| (m.rows, m.estimate_rows));
        Ok(Self {
            path,
            format,
            backend,
            every: every.max(1),
            ticks,
            width,
            own,
            rows,
            estimate_rows,
            failed: None,
            closed: false,
            flat: Vec::new(),
        })
    }

    fn row(&mut self, s: &Sample) -> Result<(), ReportError> {
        let mut flat = std::mem::take(&mut self.flat);
        let full = self.own.as_ref().map_or(self.width, |(b, _)| b.len() * self.width);
        let keep = s.estimates.filter(|x| x.len() == full && (s.k % self.every == 0 || s.k >= self.ticks)).map(|x| {
            match &self.own {
                Some((blocks, offsets)) => x.own_into(blocks, offsets, &mut flat),
                None => x.flatten_into(&mut flat),
            }
            &flat[..]
        });
        match &mut self.backend {
            Backend::Csv { w, buf } => {
                let error = total_error(s.player_errors);
                let mut field = |v: Option<f64>| {
                    buf.clear();
                    if let Some(v) = v {
                        // The shortest text that parses back to the same f64.
                        let _ = write!(buf, "{v:?}");
                    }
                    w.write_field(&*buf)
                };
                let mut row = || -> Result<(), csv::Error> {
                    field(Some(s.t))?;
                    field(Some(error))?;
                    for &e in s.player_errors {
                        field(Some(e))?;
                    }
                    (0..self.width).try_for_each(|c| field(keep.map(|x| x[c])))
                };
                row().map_err(csv_err(&self.path))?;
                w.write_record(None::<&[u8]>).map_err(csv_err(&self.path))?;
            }
            Backend::Parquet { spool, .. } => spool.row(s.t, s.player_errors, keep).map_err(io_err(&spool.path))?,
        }
        self.estimate_rows += keep.is_some() as u64;
        self.flat = flat;
        self.rows += 1;
        Ok(())
    }

    /// Hands every row written to the disk, and says how far they reach: what a snapshot of the
    /// record vouches for (synced, since the record it replaces could have written them again).
    /// A write that failed before fails this.
    pub fn mark(&mut self) -> Result<Mark, ReportError> {
        if let Some(e) = &self.failed {
            return Err(ReportError::Io { path: self.path.display().to_string(), source: std::io::Error::other(e.to_string()) });
        }
        let bytes = match &mut self.backend {
            Backend::Csv { w, .. } => {
                let synced = w.flush().and_then(|()| w.get_ref().get_ref().sync_data());
                synced.and_then(|()| w.get_ref().get_ref().metadata()).map(|m| m.len()).map_err(io_err(&self.path))?
            }
            Backend::Parquet { spool, .. } => spool.flush(true).map_err(io_err(&spool.path))?,
        };
        Ok(Mark { bytes, rows: self.rows, estimate_rows: self.estimate_rows })
    }

    /// Whether a write failed.
    pub fn failed(&self) -> bool {
        self.failed.is_some()
    }

    /// The first failure, naming the file.
    pub fn error(&self) -> Option<String> {
        self.failed.as_ref().map(ToString::to_string)
    }

    /// Flushes what was written (a Parquet file made from its spool, which goes); the first
    /// failure, naming the file, if any write failed.
    pub fn finish(self) -> Result<TrajectoryInfo, ReportError> {
        self.finish_as(true)
    }

    /// The same for a run that ended early: a Parquet file is made, and the spool stays, so a
    /// resume can still cut it back and go on.
    pub fn finish_unfinished(self) -> Result<TrajectoryInfo, ReportError> {
        self.finish_as(false)
    }

    fn finish_as(mut self, finished: bool) -> Result<TrajectoryInfo, ReportError> {
        // Closed even after a failed write, so that what was written before it stays readable.
        let closed = self.close(finished);
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        closed.map(|()| self.info())
    }

    fn close(&mut self, finished: bool) -> Result<(), ReportError> {
        self.closed = true;
        match &mut self.backend {
            Backend::Csv { w, .. } => w.flush().map_err(io_err(&self.path)),
            Backend::Parquet { spool, header, players } => {
                spool.flush(false).map_err(io_err(&spool.path))?;
                let made = to_parquet(&spool.path, &self.path, header, *players, self.width);
                // The spool stays where the Parquet file could not be made: the rows are there.
                if made.is_ok() && finished {
                    let _ = std::fs::remove_file(&spool.path);
                }
                made
            }
        }
    }

    pub fn info(&self) -> TrajectoryInfo {
        TrajectoryInfo {
            file: self.path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
            format: self.format.as_str(),
            rows: self.rows,
            estimate_rows: self.estimate_rows,
            estimates_every: self.every,
            estimates: if self.own.is_some() { "own" } else { "all" },
        }
    }
}

/// A Parquet run's rows, while it goes (raw f64 rows, see the spool module of `report::trajectory`).
pub const SPOOL: &str = "trajectory.spool";

/// The spool's rows, in order, as a Parquet file at `path`.
fn to_parquet(spool: &Path, path: &Path, header: &[String], players: usize, width: usize) -> Result<(), ReportError> {
    let mut rows = spool::Rows::open(spool, players, width).map_err(io_err(spool))?;
    let file = File::create(path).map_err(io_err(path))?;
    let mut p = ParquetTrajectory::create(file, header, players).map_err(|e| parquet_err(path, e))?;
    while let Some((t, errors, estimates)) = rows.next_row().map_err(io_err(spool))? {
        p.row(t, total_error(errors), errors, estimates).map_err(|e| parquet_err(path, e))?;
    }
    p.finish().map_err(|e| parquet_err(path, e))
}

impl Drop for TrajectoryWriter {
    /// A writer dropped unfinished (an early return, a panic unwinding) still leaves a readable
    /// file: a Parquet one is made from its spool, which stays.
    fn drop(&mut self) {
        if !self.closed {
            let _ = self.close(false);
        }
    }
}

fn parquet_err(path: &Path, e: parquet::errors::ParquetError) -> ReportError {
    ReportError::Io { path: path.display().to_string(), source: std::io::Error::other(e.to_string()) }
}

impl Sink for TrajectoryWriter {
    fn sample(&mut self, s: &Sample) {
        if self.failed.is_some() {
            return;
        }
        if let Err(e) = self.row(s) {
            self.failed = Some(e);
        }
    }
}

/// About how many bytes the estimates take in a trajectory file by default.
pub const ESTIMATES_BUDGET: u64 = 30_000_000;

/// Every estimate every this many ticks, so that they take about [`ESTIMATES_BUDGET`] bytes (a
/// value is about 20 bytes of CSV): every tick for a short run, fewer the longer it is.
pub fn auto_every(ticks: u64, blocks: &[usize]) -> u64 {
    // Every estimate, N n, even where a row keeps each player's own: a networked player sends
    // its whole state at this rate, and the coordinator holds it until the others' come.
    let width = (blocks.len() * blocks.iter().sum::<usize>()).max(1) as u64;
    let rows = (ESTIMATES_BUDGET / (20 * width)).max(1);
    ticks.div_ceil(rows).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::Field;

    #[test]
    fn a_parquet_trajectory_holds_every_row_once_in_order_with_estimates_every_m_ticks() {
        let dir = std::env::temp_dir().join(format!("qnash-traj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Two players of one action each: width 4. Enough rows for several row groups.
        let ticks = 400_000u64;
        let mut w = TrajectoryWriter::create(&dir, TrajectoryFormat::Parquet, &[1, 1], 1000, ticks).unwrap();
        for k in 0..=ticks {
            let (e, x) = ([k as f64, 1.0], [k as f64, 1.0, 2.0, 3.0]);
            w.sample(&Sample { k, t: k as f64 * 0.1, player_errors: &e, estimates: Some((&x[..]).into()) });
        }
        let info = w.finish().unwrap();
        assert_eq!((info.rows, info.estimate_rows, info.format), (ticks + 1, ticks / 1000 + 1, "parquet"));
        let r = SerializedFileReader::new(File::open(dir.join("trajectory.parquet")).unwrap()).unwrap();
        assert!(r.metadata().num_row_groups() > 1, "row groups are flushed as they fill");
        assert_eq!(r.metadata().file_metadata().num_rows() as u64, ticks + 1);
        for (k, row) in r.get_row_iter(None).unwrap().enumerate().step_by(997) {
            let row = row.unwrap();
            let cols: Vec<&Field> = row.get_column_iter().map(|c| c.1).collect();
            assert_eq!(cols[0], &Field::Double(k as f64 * 0.1));
            assert_eq!(cols[2], &Field::Double(k as f64));
            let kept = k % 1000 == 0 || k as u64 == ticks;
            let want = if kept { Field::Double(k as f64) } else { Field::Null };
            assert_eq!(cols[4], &want, "row {k}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_parquet_writer_dropped_unfinished_leaves_a_readable_file_and_a_wide_one_is_refused_or_csv() {
        let dir = std::env::temp_dir().join(format!("qnash-traj-drop-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        {
            let mut w = TrajectoryWriter::create(&dir, TrajectoryFormat::Parquet, &[1], 1, 10).unwrap();
            for k in 0..7 {
                w.sample(&Sample { k, t: k as f64, player_errors: &[1.0], estimates: Some((&[2.0][..]).into()) });
            }
            // Dropped as a panic or an early return would drop it.
        }
        let r = SerializedFileReader::new(File::open(dir.join("trajectory.parquet")).unwrap()).unwrap();
        assert_eq!(r.metadata().file_metadata().num_rows(), 7);
        // 40 players of 40 actions: 2 + 40 + 40 x 1,600 = 64,042 columns.
        let wide = [40usize; 40];
        let err = TrajectoryWriter::create(&dir, TrajectoryFormat::Parquet, &wide, 1, 1_000_000).err().unwrap().to_string();
        assert!(err.contains("64042 columns") && err.contains("--trajectory csv"), "{err}");
        let auto = TrajectoryWriter::create(&dir, TrajectoryFormat::Auto, &wide, 1, 1_000_000).unwrap();
        assert_eq!(auto.info().format, "csv");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A run whose writer died after a mark (its buffers lost, rows past the mark half written),
    /// continued from the mark, leaves the same file as a run that never died, in both formats.
    #[test]
    fn a_trajectory_continued_from_a_mark_is_the_file_of_a_run_that_never_died() {
        let dir = std::env::temp_dir().join(format!("qnash-traj-mark-{}", std::process::id()));
        for format in [TrajectoryFormat::Csv, TrajectoryFormat::Parquet] {
            let (whole, cut) = (dir.join("whole"), dir.join("cut"));
            for d in [&whole, &cut] {
                std::fs::create_dir_all(d).unwrap();
            }
            let ticks = 3000u64;
            let sample = |w: &mut TrajectoryWriter, k: u64| {
                let (e, x) = ([k as f64, 0.5 / (k + 1) as f64], [k as f64, -1.0, 2.0, 3.0]);
                w.sample(&Sample { k, t: k as f64 * 0.1, player_errors: &e, estimates: Some((&x[..]).into()) });
            };
            let mut w = TrajectoryWriter::create(&whole, format, &[1, 1], 7, ticks).unwrap();
            (0..=ticks).for_each(|k| sample(&mut w, k));
            let info = w.finish().unwrap();
            let mut w = TrajectoryWriter::create(&cut, format, &[1, 1], 7, ticks).unwrap();
            (0..1200).for_each(|k| sample(&mut w, k));
            let mark = w.mark().unwrap();
            // Rows past the mark, some of them flushed: the crash comes, and no Drop runs.
            (1200..1900).for_each(|k| sample(&mut w, k));
            let _ = w.mark();
            (1900..1950).for_each(|k| sample(&mut w, k));
            std::mem::forget(w);
            let mut w = TrajectoryWriter::open(&cut, format, &[1, 1], 7, ticks, Some(mark)).unwrap();
            (1200..=ticks).for_each(|k| sample(&mut w, k));
            assert_eq!(w.finish().unwrap(), info);
            let name = format.resolved(ticks, 8).file_name();
            assert!(std::fs::read(whole.join(name)).unwrap() == std::fs::read(cut.join(name)).unwrap(), "{name}");
            // A file shorter than its mark lost rows (a Parquet run's spool is gone once the file
            // is made): refused, naming the file.
            let short = Mark { bytes: mark.bytes * 100, ..mark };
            let e = TrajectoryWriter::open(&cut, format, &[1, 1], 7, ticks, Some(short)).err().unwrap().to_string();
            let (file, why) = if format == TrajectoryFormat::Csv {
                (name, "the rows between are gone")
            } else {
                (SPOOL, "spool goes once the run finished")
            };
            assert!(e.contains(file) && e.contains(why), "{e}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}
