//! A Parquet trajectory's rows while the run goes: appended to `trajectory.spool` as they come,
//! and turned into the Parquet file at the end. A Parquet file can be neither continued nor cut
//! back (its footer comes last, and every offset in it counts from the first byte), and a
//! resumed coordinator must do both: cut the file back to what its snapshot vouches for, and go
//! on after it. The spool can.
//!
//! A row is a byte saying whether it keeps the estimates, then t, each player's error and (if it
//! keeps them) every estimate, as little-endian f64. Total error is computed again at the end,
//! from the players' errors, as the CSV writer computes it.

use std::fs::{File, OpenOptions};
use std::io::{BufReader, BufWriter, ErrorKind, Read, Write};
use std::path::{Path, PathBuf};

pub(super) struct Spool {
    pub(super) path: PathBuf,
    w: BufWriter<File>,
}

/// Opens `path` for appending after its first `keep` bytes (None: a new, empty spool). A file
/// shorter than `keep` is refused: rows the snapshot counts would be gone.
pub(super) fn open_at(path: &Path, keep: Option<u64>) -> std::io::Result<File> {
    let Some(keep) = keep else { return File::create(path) };
    let f = OpenOptions::new().write(true).open(path).map_err(|e| {
        let why = format!("{e}: it held the rows up to the record's snapshot (a Parquet run's spool goes once the run finished)");
        std::io::Error::new(e.kind(), why)
    })?;
    let len = f.metadata()?.len();
    if len < keep {
        let why = format!("it holds {len} bytes, and the record's snapshot says {keep} were written: the rows between are gone");
        return Err(std::io::Error::new(ErrorKind::InvalidData, why));
    }
    f.set_len(keep)?;
    drop(f);
    OpenOptions::new().append(true).open(path)
}

impl Spool {
    pub(super) fn open(path: &Path, keep: Option<u64>) -> std::io::Result<Self> {
        Ok(Self { path: path.to_path_buf(), w: BufWriter::with_capacity(1 << 16, open_at(path, keep)?) })
    }

    pub(super) fn row(&mut self, t: f64, errors: &[f64], estimates: Option<&[f64]>) -> std::io::Result<()> {
        self.w.write_all(&[estimates.is_some() as u8])?;
        for v in std::iter::once(&t).chain(errors).chain(estimates.unwrap_or_default()) {
            self.w.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    }

    /// Everything written handed to the kernel (and, with `sync`, to the disk); the spool's
    /// length.
    pub(super) fn flush(&mut self, sync: bool) -> std::io::Result<u64> {
        self.w.flush()?;
        if sync {
            self.w.get_ref().sync_data()?;
        }
        self.w.get_ref().metadata().map(|m| m.len())
    }
}

/// One row read back: t, each player's error, and the estimates if it keeps them.
pub(super) type RowRef<'a> = (f64, &'a [f64], Option<&'a [f64]>);

/// Reads a spool's rows back, in order: (t, errors, estimates). A torn last row (a crash
/// mid-write, never resumed) ends it.
pub(super) struct Rows {
    r: BufReader<File>,
    players: usize,
    width: usize,
    buf: Vec<f64>,
}

impl Rows {
    pub(super) fn open(path: &Path, players: usize, width: usize) -> std::io::Result<Self> {
        Ok(Self { r: BufReader::with_capacity(1 << 16, File::open(path)?), players, width, buf: Vec::new() })
    }

    /// The next row, or None at the end.
    pub(super) fn next_row(&mut self) -> std::io::Result<Option<RowRef<'_>>> {
        let mut flag = [0u8];
        if self.r.read(&mut flag)? == 0 {
            return Ok(None);
        }
        let keep = match flag[0] {
            0 => false,
            1 => true,
            b => return Err(std::io::Error::new(ErrorKind::InvalidData, format!("a row starts with byte {b}, not 0 or 1"))),
        };
        let n = 1 + self.players + if keep { self.width } else { 0 };
        self.buf.clear();
        let mut v = [0u8; 8];
        for _ in 0..n {
            match self.r.read_exact(&mut v) {
                Ok(()) => self.buf.push(f64::from_le_bytes(v)),
                Err(e) if e.kind() == ErrorKind::UnexpectedEof => return Ok(None),
                Err(e) => return Err(e),
            }
        }
        let (t, rest) = self.buf.split_first().expect("t");
        let (errors, estimates) = rest.split_at(self.players);
        Ok(Some((*t, errors, keep.then_some(estimates))))
    }
}
