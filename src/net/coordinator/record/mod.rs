//! The coordinator's append-only record, `<out>/record`: what it learnt as the run went, so a
//! coordinator that died can be rebuilt (`qnash coordinator --resume DIR`). Entries are
//! length-prefixed postcard, written as they happen and handed to the kernel at least every
//! `timeouts::WATCH`; players keep every batch until it is acknowledged as written, so a crash
//! loses nothing they sent. A torn last entry (the crash came mid-write) is ignored.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::core::id::PlayerId;
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::proto::{Batch, RunParams};
use crate::player::StreamState;
use crate::report::trajectory::Mark;

/// 3: [`Entry::Checkpoint`].
/// 4: a telemetry row says whether its tick overran.
/// 5: [`Entry::Finished`]: a finished run is not resumed.
/// 6: [`Entry::FaultEnded`], and the tick in [`Entry::Fault`]: a resumed coordinator knows
///    which faults were over, and when.
/// 7: a batch's rows count the frames applied late (protocol 6).
/// 8: the header's parameters name the trajectory file's format (protocol 7).
/// 9: [`Entry::Snapshot`]: the record starts again from one, and stays bounded; and
///    [`Entry::Continued`] and [`Entry::CopyReset`], whose effects a snapshot holds, so a replay
///    builds them too.
/// 10: [`CheckpointOutcome::Unchecked`] (protocol 8), and the streams a welcome handed out
///     from their owners' checkpoints.
/// 11: an envelope's columns allocated once its series outgrows its kept points (and their
///     count held), in every snapshot's series and bit rates.
///
/// A snapshot is the coordinator's own types as postcard: a change to any of them (the
/// telemetry, the audit, the series, a fault) changes the record, and this goes up with it.
pub const RECORD_VERSION: u32 = 11;

/// The record starts again from a snapshot once this much was appended after the last one, or
/// twice the snapshot's size if that is more: it stays under its header, a snapshot and this
/// (or two more snapshots' worth) at any run length.
pub const COMPACT_AFTER: u64 = 1 << 20;

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("record {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("record {path}: {why}")]
    Bad { path: String, why: String },
}

/// Everything a resumed coordinator needs besides the entries: the run as it was set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub version: u32,
    pub scenario: String,
    pub source: String,
    pub digest: String,
    pub params: RunParams,
    pub window: u64,
    pub max_lag: Option<u64>,
    pub wait_bound_ms: u64,
    pub checkpoints: bool,
    /// Where the coordinator listened (players come back to the same address).
    pub addr: String,
    /// Unix time in seconds of the coordinator's start: the origin of every entry's `t`.
    pub started_unix: f64,
    pub startup_seconds: f64,
    /// Per player: where it listens, its pid and its process's incarnation at registration.
    pub players: Vec<(String, u32, u64)>,
}

/// One thing the coordinator learnt; `t` is seconds since its start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Entry {
    Header(Box<Header>),
    Batch {
        from: PlayerId,
        incarnation: u64,
        t: f64,
        batch: Box<Batch>,
    },
    /// The scenario's fault number `index` started (or was coalesced into an earlier kill) at
    /// the clock's tick `tick`.
    Fault {
        index: u32,
        t: f64,
        tick: u64,
        coalesced: bool,
    },
    /// A restarted player was welcomed back: its new process, and where it listens.
    Welcomed {
        id: PlayerId,
        incarnation: u64,
        listen: String,
        pid: u32,
        t: f64,
        /// Bytes of state gathered to rebuild it (its kill's recovery bits count them).
        moved: u64,
        /// The streams it got from their owners' checkpoints, with no copy to check them.
        unchecked: Vec<(PlayerId, StreamState)>,
    },
    /// A restarted player is back (its links are up) at tick `tick`: its kill is over.
    Rejoined {
        id: PlayerId,
        t: f64,
        tick: u64,
    },
    /// A stream lost everywhere started again at `position`.
    Lost {
        stream: PlayerId,
        position: u64,
    },
    /// A coordinator resumed from this record.
    Resumed {
        t: f64,
    },
    /// What a restarted player did with its checkpoint (its kill's row shows it).
    Checkpoint {
        id: PlayerId,
        outcome: CheckpointOutcome,
    },
    /// The run ended with every final report in (`tick`: its tick count), at Unix time `unix`:
    /// there is nothing left to resume.
    Finished {
        t: f64,
        unix: f64,
        tick: u64,
    },
    /// The run's fault record number `record` (in the order they started) ended at `tick`.
    FaultEnded {
        record: u32,
        t: f64,
        tick: u64,
    },
    /// A running player registered again with its state, saying how far it got (bounded by the
    /// run already).
    Continued {
        id: PlayerId,
        done: u64,
        position: u64,
    },
    /// A player set its copy of `owner`'s stream back to `from` (what it said of later positions
    /// is not checked).
    CopyReset {
        holder: PlayerId,
        owner: PlayerId,
        from: u64,
    },
    /// What every entry before it built (the coordinator's own encoding), and how much of the
    /// trajectory file holds the samples released until then (None: the run writes none). The
    /// record starts again from it: header, snapshot, and what comes after.
    Snapshot {
        t: f64,
        trajectory: Option<Mark>,
        state: Vec<u8>,
    },
}

impl Entry {
    /// Seconds of run time at which it was learnt, for the entries that say.
    pub fn t(&self) -> Option<f64> {
        match *self {
            Entry::Batch { t, .. }
            | Entry::Fault { t, .. }
            | Entry::Welcomed { t, .. }
            | Entry::Rejoined { t, .. }
            | Entry::Resumed { t }
            | Entry::FaultEnded { t, .. }
            | Entry::Snapshot { t, .. }
            | Entry::Finished { t, .. } => Some(t),
            Entry::Header(_) | Entry::Lost { .. } | Entry::Checkpoint { .. } | Entry::Continued { .. } | Entry::CopyReset { .. } => None,
        }
    }

    /// The player it is about, if any.
    pub fn player(&self) -> Option<PlayerId> {
        match *self {
            Entry::Batch { from, .. } => Some(from),
            Entry::Welcomed { id, .. } | Entry::Rejoined { id, .. } | Entry::Checkpoint { id, .. } | Entry::Continued { id, .. } => {
                Some(id)
            }
            Entry::Lost { stream, .. } => Some(stream),
            Entry::CopyReset { holder, .. } => Some(holder),
            Entry::Header(_)
            | Entry::Fault { .. }
            | Entry::FaultEnded { .. }
            | Entry::Resumed { .. }
            | Entry::Finished { .. }
            | Entry::Snapshot { .. } => None,
        }
    }
}

/// The same entries, borrowed, for writing without a copy (postcard encodes both alike).
#[derive(Serialize)]
enum EntryRef<'a> {
    Header(&'a Header),
    Batch { from: PlayerId, incarnation: u64, t: f64, batch: &'a Batch },
}

pub struct RecordWriter {
    path: PathBuf,
    w: BufWriter<File>,
    /// The header as written (a compacted record starts with it again).
    header: Option<Vec<u8>>,
    /// Bytes appended since the record started, or started again from a snapshot.
    appended: u64,
    /// The size of the snapshot it started again from (0: none).
    snapshot_bytes: u64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io { path: path.display().to_string(), source }
}

impl RecordWriter {
    /// A resumed coordinator goes on with the same file, after its last whole entry: a torn tail
    /// is cut off first, or what follows it would be read as part of it.
    pub fn resume(path: &Path) -> Result<Self, RecordError> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        let (bodies, whole) = whole_entries(&bytes);
        let header = bodies.first().map(|(_, b)| b.to_vec());
        // A compacted record's snapshot is its second entry: what grew since is what comes after.
        let snapshot = bodies.get(1).filter(|(_, b)| matches!(postcard::from_bytes(b), Ok(Entry::Snapshot { .. })));
        let (after, snapshot_bytes) = snapshot.map_or((0, 0), |(at, b)| (at + 4 + b.len(), b.len() as u64));
        OpenOptions::new().write(true).open(path).and_then(|f| f.set_len(whole as u64)).map_err(io(path))?;
        Ok(Self { header, appended: (whole - after) as u64, snapshot_bytes, ..Self::open(path)? })
    }

    /// Appends to `path`.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let f = OpenOptions::new().create(true).append(true).open(path).map_err(io(path))?;
        Ok(Self { path: path.to_path_buf(), w: BufWriter::with_capacity(1 << 16, f), header: None, appended: 0, snapshot_bytes: 0 })
    }

    fn put(&mut self, bytes: &[u8]) -> Result<(), RecordError> {
        self.appended += 4 + bytes.len() as u64;
        put(&mut self.w, bytes).map_err(io(&self.path))
    }

    /// Bytes appended since the record started, or started again from a snapshot.
    pub fn appended(&self) -> u64 {
        self.appended
    }

    /// Whether it grew enough to start again from a snapshot: by [`COMPACT_AFTER`], or by twice
    /// its last snapshot if that is more (so that writing snapshots costs at most half again
    /// what the entries cost).
    pub fn due(&self) -> bool {
        self.appended >= COMPACT_AFTER.max(2 * self.snapshot_bytes)
    }

    /// The record starts again from `snapshot` (an [`Entry::Snapshot`] of everything appended so
    /// far): its header and the snapshot go to a new file, which is synced and then renamed over
    /// the record, so that a crash at any point leaves one whole record or the other.
    pub fn compact(&mut self, snapshot: &Entry) -> Result<(), RecordError> {
        let Some(header) = self.header.clone() else { return Ok(()) };
        self.flush()?;
        let mut name = self.path.file_name().unwrap_or_default().to_os_string();
        name.push(".new");
        let new = self.path.with_file_name(name);
        let body = postcard::to_stdvec(snapshot).expect("entries serialise");
        self.snapshot_bytes = body.len() as u64;
        let written = File::create(&new).and_then(|f| {
            let mut w = BufWriter::new(f);
            put(&mut w, &header)?;
            put(&mut w, &body)?;
            w.into_inner().map_err(|e| e.into_error())?.sync_all()
        });
        written.and_then(|()| std::fs::rename(&new, &self.path)).map_err(io(&new))?;
        // The rename itself is durable once the folder is.
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))?;
        }
        let f = OpenOptions::new().append(true).open(&self.path).map_err(io(&self.path))?;
        self.w = BufWriter::with_capacity(1 << 16, f);
        self.appended = 0;
        Ok(())
    }

    pub fn append(&mut self, e: &Entry) -> Result<(), RecordError> {
        self.put(&postcard::to_stdvec(e).expect("entries serialise"))
    }

    pub fn header(&mut self, h: &Header) -> Result<(), RecordError> {
        let body = postcard::to_stdvec(&EntryRef::Header(h)).expect("entries serialise");
        self.put(&body)?;
        self.header = Some(body);
        Ok(())
    }

    pub fn batch(&mut self, from: PlayerId, incarnation: u64, t: f64, batch: &Batch) -> Result<(), RecordError> {
        self.put(&postcard::to_stdvec(&EntryRef::Batch { from, incarnation, t, batch }).expect("entries serialise"))
    }

    /// Hands what is buffered to the kernel: a killed process loses none of it from here.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.w.flush().map_err(io(&self.path))
    }
}

/// One entry: its length, then its body.
fn put(w: &mut impl Write, body: &[u8]) -> std::io::Result<()> {
    w.write_all(&(body.len() as u32).to_be_bytes()).and_then(|()| w.write_all(body))
}

/// The entries' bodies, and the length of the whole entries: bounded by the file, an entry
/// longer than what is left (or a prefix cut short) is a torn tail, where reading stops.
fn whole_entries(bytes: &[u8]) -> (Vec<(usize, &[u8])>, usize) {
    let (mut bodies, mut at) = (Vec::new(), 0usize);
    while at + 4 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[at..at + 4].try_into().expect("4 bytes")) as usize;
        let Some(body) = bytes.get(at + 4..at + 4 + len) else { break };
        bodies.push((at, body));
        at += 4 + len;
    }
    if at < bytes.len() {
        tracing::warn!(at, torn = bytes.len() - at, "record ends in a torn entry (the coordinator died mid-write): ignored");
    }
    (bodies, at)
}

/// The start of a header in any version: the version comes first, so it is read before the rest
/// of an entry whose shape may be another version's.
#[derive(Deserialize)]
enum FirstEntry {
    Header(VersionOnly),
}

#[derive(Deserialize)]
struct VersionOnly {
    version: u32,
}

/// Reads a record: its header (the first entry) and everything after it. A record of another
/// version is refused, naming both, before any of its entries is read.
pub fn read(path: &Path) -> Result<(Header, Vec<Entry>), RecordError> {
    let bad = |why: String| RecordError::Bad { path: path.display().to_string(), why };
    let mut bytes = Vec::new();
    File::open(path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io(path))?;
    let bodies = whole_entries(&bytes).0;
    let no_header = || bad("no header: the coordinator died before every player registered".into());
    let first = bodies.first().ok_or_else(no_header)?;
    let Ok((FirstEntry::Header(VersionOnly { version }), _)) = postcard::take_from_bytes::<FirstEntry>(first.1) else {
        return Err(no_header());
    };
    if version != RECORD_VERSION {
        return Err(bad(format!(
            "written in record version {version}, and this qnash reads version {RECORD_VERSION} only: resume it with the qnash that wrote it"
        )));
    }
    let mut entries = Vec::new();
    for (at, body) in bodies {
        match postcard::take_from_bytes::<Entry>(body) {
            Ok((e, [])) => entries.push(e),
            Ok((_, rest)) => return Err(bad(format!("entry at byte {at}: {} bytes after its end", rest.len()))),
            Err(e) => return Err(bad(format!("entry at byte {at}: {e}"))),
        }
    }
    let mut it = entries.into_iter();
    match it.next() {
        Some(Entry::Header(h)) => Ok((*h, it.collect())),
        _ => Err(no_header()),
    }
}

/// Unix time as a UTC date and time, for messages (days to a civil date as in H. Hinnant's
/// `civil_from_days`).
pub fn utc(unix: f64) -> String {
    let secs = unix.max(0.0) as i64;
    let (days, rest) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let (era, doe) = (z.div_euclid(146_097), z.rem_euclid(146_097));
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let (d, m) = (doy - (153 * mp + 2) / 5 + 1, if mp < 10 { mp + 3 } else { mp - 9 });
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC", rest / 3600, rest / 60 % 60, rest % 60)
}

#[cfg(test)]
mod tests;
