//! The coordinator's two files, as the shell keeps them: the trajectory (opened afresh, or
//! continued from where the record's snapshot says it reached) and the record, which starts
//! again from a snapshot of the core whenever it grew enough; and what a dead coordinator's
//! record says the run measured.

use std::time::Duration;

use super::core::{CoordinatorCore, CoreConfig, Input};
use super::record::{Entry, Header, RecordWriter};
use super::{CoordError, CoordinatorConfig, Partial};
use crate::record::Sink;
use crate::report::trajectory::{Mark, TrajectoryWriter};

/// The run's trajectory file (None: the run writes none), in the format and with the estimates
/// its resolved parameters say: new, or continued after `mark`.
pub(super) fn trajectory_file(cfg: &CoordinatorConfig, mark: Option<Mark>) -> Result<Option<TrajectoryWriter>, CoordError> {
    let Some(dir) = &cfg.trajectory else { return Ok(None) };
    let p = crate::net::settings::resolved(cfg.params, &cfg.setup);
    let (blocks, ticks) = (cfg.setup.scenario.game().blocks(), cfg.setup.sampling().ticks);
    TrajectoryWriter::open(dir, p.trajectory, blocks, p.telemetry_every, ticks, mark)
        .map(Some)
        .map_err(|e| CoordError::Trajectory(e.to_string()))
}

/// Where a replayed record leaves the trajectory file: at its last snapshot's mark (the replay
/// releases only the samples after it), or at its start without a snapshot (the replay releases
/// them all again). A snapshot that vouches for no file, where one is kept, would leave a gap.
pub(super) fn resumed_mark(cfg: &CoordinatorConfig, entries: &[Entry]) -> Result<Option<Mark>, CoordError> {
    let last = entries.iter().rev().find_map(|e| match e {
        Entry::Snapshot { trajectory, .. } => Some(*trajectory),
        _ => None,
    });
    match last {
        Some(None) if cfg.trajectory.is_some() => Err(CoordError::Trajectory(
            "the record's snapshot was taken while no trajectory file was written, so the samples before it are in no file: it cannot be continued".into(),
        )),
        Some(mark) => Ok(mark),
        None => Ok(None),
    }
}

/// Starts the record again from a snapshot of `core` once it is due ([`RecordWriter::due`]):
/// the trajectory is synced first, and the snapshot says how far it reached. Nothing happens
/// while the core cannot take one, or while the trajectory file is failing (that failure is
/// reported already).
pub(super) fn compact(
    record: &mut RecordWriter,
    trajectory: Option<&mut TrajectoryWriter>,
    core: &CoordinatorCore,
    now: Duration,
) -> Result<(), CoordError> {
    if !record.due() {
        return Ok(());
    }
    let Some(state) = core.snapshot() else { return Ok(()) };
    let mark = match trajectory.map(TrajectoryWriter::mark) {
        Some(Err(_)) => return Ok(()),
        Some(Ok(m)) => Some(m),
        None => None,
    };
    tracing::debug!(bytes = state.len(), tick = core.tick(), "the record starts again from a snapshot");
    Ok(record.compact(&Entry::Snapshot { t: now.as_secs_f64(), trajectory: mark, state })?)
}

/// What a run measured before its core existed: nothing.
pub(super) fn empty_partial(cfg: &CoordinatorConfig) -> Partial {
    CoordinatorCore::new(CoreConfig::from_config(cfg, String::new(), 0.0, Duration::ZERO), Duration::ZERO).partial()
}

/// What a run whose coordinator died had measured, read from its record (`None`: it died
/// before the record began) by the replay a resumed coordinator does, with nothing sent; and
/// the tick the run was at.
pub fn measured(cfg: &CoordinatorConfig, record: Option<(Header, Vec<Entry>)>) -> (Partial, u64) {
    let started_unix = record.as_ref().map_or(0.0, |(h, _)| h.started_unix);
    let now = Duration::try_from_secs_f64((super::shell::unix_now() - started_unix).max(0.0)).unwrap_or_default();
    // Never live, so never refused for want of a launcher.
    let core_cfg = CoreConfig { launcher: true, ..CoreConfig::from_config(cfg, String::new(), started_unix, Duration::ZERO) };
    let mut core = CoordinatorCore::new(core_cfg, now);
    // The dead process's trajectory file stops where its buffers did (mid-row, perhaps): it is
    // cut back to what the record vouches for, and written on from the samples the record
    // holds, as a resume would.
    let mark = record.as_ref().map_or(Ok(None), |(_, entries)| resumed_mark(cfg, entries));
    let mut file = mark.and_then(|m| trajectory_file(cfg, m)).unwrap_or_else(|e| {
        tracing::error!("{e}");
        None
    });
    if let Some((header, entries)) = record {
        core.handle(Input::Replay(Entry::Header(Box::new(header))), now);
        for e in entries {
            core.handle(Input::Replay(e), now);
            // Nothing is sent or recorded: the outputs are for nobody.
            while core.poll().is_some() {}
            for s in core.take_samples() {
                if let Some(w) = &mut file {
                    w.sample(&s.sample());
                }
            }
        }
    }
    if let Some(Err(e)) = file.map(TrajectoryWriter::finish_unfinished) {
        tracing::error!("{e}");
    }
    (core.partial(), core.tick())
}
