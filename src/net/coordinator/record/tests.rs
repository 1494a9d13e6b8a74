use super::*;
use crate::net::proto::ClockMode;
use crate::report::trajectory::Mark;

fn header() -> Header {
    Header {
        version: RECORD_VERSION,
        scenario: "s".into(),
        source: "f".into(),
        digest: "d".into(),
        params: RunParams::defaults(ClockMode::Lockstep, 1.0),
        window: 8,
        max_lag: None,
        wait_bound_ms: 1000,
        checkpoints: false,
        addr: "127.0.0.1:1".into(),
        started_unix: 1.5,
        startup_seconds: 0.1,
        players: vec![("a".into(), 7, 9)],
    }
}

#[test]
fn a_record_of_an_older_version_is_refused_by_its_version() {
    let path = std::env::temp_dir().join(format!("qnash-record-v5-{}", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let mut w = RecordWriter::open(&path).unwrap();
    w.header(&Header { version: 5, ..header() }).unwrap();
    // An entry this version would read otherwise (or not at all): never looked at.
    w.put(&[9, 9, 9]).unwrap();
    w.flush().unwrap();
    let e = read(&path).unwrap_err().to_string();
    assert!(e.contains("record version 5") && e.contains(&format!("reads version {RECORD_VERSION} only")), "{e}");
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn utc_dates_are_the_calendar_s() {
    assert_eq!(utc(0.0), "1970-01-01 00:00:00 UTC");
    assert_eq!(utc(951_782_400.0), "2000-02-29 00:00:00 UTC");
    assert_eq!(utc(1_700_000_000.5), "2023-11-14 22:13:20 UTC");
}

#[test]
fn borrowed_and_owned_entries_read_back_alike_and_a_torn_tail_is_ignored_then_cut_off() {
    let dir = std::env::temp_dir().join(format!("qnash-record-{}", std::process::id()));
    let _ = std::fs::remove_file(&dir);
    let mut w = RecordWriter::open(&dir).unwrap();
    w.header(&header()).unwrap();
    let b = Batch { seq: 3, done: 5, rows: vec![], digests: vec![], overhead_bytes: vec![1, 2] };
    let id = PlayerId::from_number(2).unwrap();
    w.batch(id, 9, 0.5, &b).unwrap();
    w.append(&Entry::Fault { index: 1, t: 0.6, tick: 4, coalesced: true }).unwrap();
    let refused = CheckpointOutcome::Refused(crate::net::checkpoint::CheckpointError::Stale { have: 3, want: 4 });
    w.append(&Entry::Checkpoint { id, outcome: refused.clone() }).unwrap();
    w.flush().unwrap();
    drop(w);
    // A torn entry at the end: a length with half its bytes.
    let mut f = OpenOptions::new().append(true).open(&dir).unwrap();
    f.write_all(&[0, 0, 0, 9, 1, 2]).unwrap();
    let (h, e) = read(&dir).unwrap();
    assert_eq!(h, header());
    assert_eq!(
        e,
        vec![
            Entry::Batch { from: id, incarnation: 9, t: 0.5, batch: Box::new(b.clone()) },
            Entry::Fault { index: 1, t: 0.6, tick: 4, coalesced: true },
            Entry::Checkpoint { id, outcome: refused }
        ]
    );
    // A resumed coordinator cuts the torn tail off before it appends, so a second resume
    // reads what the first one wrote.
    let mut w = RecordWriter::resume(&dir).unwrap();
    w.append(&Entry::Resumed { t: 2.0 }).unwrap();
    w.flush().unwrap();
    let (_, e) = read(&dir).unwrap();
    assert_eq!(e.last(), Some(&Entry::Resumed { t: 2.0 }));
    assert_eq!(e.len(), 4);
    std::fs::remove_file(&dir).unwrap();
}

#[test]
fn a_compacted_record_is_its_header_its_snapshot_and_what_came_after_and_a_resume_compacts_again() {
    let path = std::env::temp_dir().join(format!("qnash-record-compact-{}", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let id = PlayerId::from_number(1).unwrap();
    let b = Batch { seq: 1, done: 1, rows: vec![], digests: vec![], overhead_bytes: vec![] };
    let mut w = RecordWriter::open(&path).unwrap();
    w.header(&header()).unwrap();
    for t in 0..100 {
        w.batch(id, 9, t as f64, &b).unwrap();
    }
    let before = w.appended();
    assert!(before > 100, "counted as written: {before}");
    let mark = Mark { bytes: 10, rows: 2, estimate_rows: 1 };
    let snap = |t: f64| Entry::Snapshot { t, trajectory: Some(mark), state: vec![1, 2, 3] };
    w.compact(&snap(1.0)).unwrap();
    assert_eq!(w.appended(), 0);
    w.append(&Entry::Resumed { t: 2.0 }).unwrap();
    w.flush().unwrap();
    drop(w);
    let (h, e) = read(&path).unwrap();
    assert_eq!((h, e.clone()), (header(), vec![snap(1.0), Entry::Resumed { t: 2.0 }]));
    assert!(!path.with_file_name(format!("{}.new", path.file_name().unwrap().to_string_lossy())).exists());
    // A resumed writer knows the header from the file, and compacts again.
    let mut w = RecordWriter::resume(&path).unwrap();
    w.compact(&snap(3.0)).unwrap();
    w.flush().unwrap();
    assert_eq!(read(&path).unwrap(), (header(), vec![snap(3.0)]));
    std::fs::remove_file(&path).unwrap();
}
