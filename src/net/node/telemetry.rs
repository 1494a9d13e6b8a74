//! A player's telemetry: a row per tick, digests of every stream at the positions the audit
//! checks, batched; and, in real time, its own schedule, lateness and overruns.

use std::time::Duration;

use tokio::time::Instant;

use crate::core::id::PlayerId;
use crate::core::sampling::Sampling;
use crate::net::proto::{Batch, ClockMode, CopyDigest, PositionDigest, Row, RunParams};
use crate::player::{xhat_digest, Player, StreamState};

/// Real time: send telemetry at least this often, so the coordinator sees progress.
const FLUSH_EVERY: Duration = Duration::from_millis(50);

pub(super) struct Telemetry {
    params: RunParams,
    rows: Vec<Row>,
    digests: Vec<PositionDigest>,
    /// Data frame bytes handed to each link so far.
    frame_bytes: u64,
    last_flush: Instant,
    reported_done: u64,
    /// Real time: the tick running now, when it began, and when the player's clock had it due.
    current: Option<(u64, Instant)>,
    current_due: Option<Instant>,
    /// Whether the tick running now overran (its due came before the last tick's work was done).
    overran: bool,
    /// Frames applied late since the last row.
    pub(super) late_frames: u32,
    /// When the work of the last tick was done, and whether a tick ran since the last idle.
    work_done: Option<Instant>,
    ticked: bool,
    pub(super) overruns: u64,
    first_tick: Option<Instant>,
    last_tick: Option<Instant>,
    pub(super) ticks_processed: u64,
}

impl Telemetry {
    pub(super) fn new(params: RunParams, now: Instant) -> Self {
        Self {
            params,
            rows: Vec::new(),
            digests: Vec::new(),
            frame_bytes: 0,
            last_flush: now,
            reported_done: 0,
            current: None,
            current_due: None,
            overran: false,
            late_frames: 0,
            work_done: None,
            ticked: false,
            overruns: 0,
            first_tick: None,
            last_tick: None,
            ticks_processed: 0,
        }
    }

    /// Real time: tick k starts now; the player's clock had it due at `due`.
    pub(super) fn tick_started(&mut self, k: u64, now: Instant, due: Instant) {
        self.current_due = Some(due);
        self.overran = self.work_done.is_some_and(|w| w > due);
        self.overruns += self.overran as u64;
        self.current = Some((k, now));
    }

    pub(super) fn idle(&mut self, now: Instant) {
        if self.ticked {
            self.work_done = Some(now);
            self.ticked = false;
        }
    }

    /// Real time: simulated time now, from the tick running and the wall time since it began,
    /// never past the next sampling instant (whose tick has not run).
    pub(super) fn sim_now(&self, now: Instant, sampling: &Sampling, time_scale: f64) -> f64 {
        match self.current {
            Some((k, at)) => (sampling.time(k) + now.saturating_duration_since(at).as_secs_f64() * time_scale).min(sampling.time(k + 1)),
            None => 0.0,
        }
    }

    fn lateness_us(&self, now: Instant) -> Option<i64> {
        let due = self.current_due?;
        Some(if now >= due { (now - due).as_micros() as i64 } else { -((due - now).as_micros() as i64) })
    }

    /// The row of tick k, just after it ran.
    pub(super) fn row(&mut self, k: u64, player: &Player, frame_len: u64, now: Instant) {
        let every = self.params.telemetry_every.max(1);
        let lateness_us = if self.params.clock == ClockMode::Realtime { self.lateness_us(now) } else { None };
        self.rows.push(Row {
            k,
            error: player.error(),
            state: (k % every == 0).then(|| player.state().to_vec()),
            saturations: player.stats().saturations,
            frame_bytes: self.frame_bytes,
            lateness_us,
            overran: std::mem::take(&mut self.overran),
            late_frames: std::mem::take(&mut self.late_frames),
        });
        self.frame_bytes += frame_len;
        self.first_tick.get_or_insert(now);
        self.last_tick = Some(now);
        self.ticks_processed += 1;
        self.ticked = true;
    }

    /// Whether the audit checks stream position k.
    pub(super) fn audits(&self, k: u64) -> bool {
        k % self.params.audit_every.max(1) == 0
    }

    /// This player's own stream reached a position.
    pub(super) fn own_moved(&mut self, me: PlayerId, s: &StreamState) {
        if self.audits(s.next_k) {
            self.digests.push(PositionDigest { owner: me, at: CopyDigest { next_k: s.next_k, digest: xhat_digest(s) } });
        }
    }

    /// The copy of `owner` went back to `from`: its digests from there on, not sent yet, were
    /// of frames the owner's stream does not have. They are dropped here; the coordinator
    /// forgets those it already has when the reset reaches it, which can be before this batch.
    pub(super) fn copy_set_back(&mut self, owner: PlayerId, from: u64) {
        self.digests.retain(|d| d.owner != owner || d.at.next_k < from);
    }

    /// Its copy of `owner`'s stream reached position k, with this digest.
    pub(super) fn copy_moved(&mut self, owner: PlayerId, next_k: u64, digest: u64) {
        self.digests.push(PositionDigest { owner, at: CopyDigest { next_k, digest } });
    }

    /// A batch when enough rows wait, when the coordinator must hear of progress (`urgent`, and
    /// there is news), or in real time when the last one is old.
    pub(super) fn flush_if_due(&mut self, now: Instant, done: u64, urgent: bool) -> Option<Batch> {
        let news = !self.rows.is_empty() || !self.digests.is_empty() || done > self.reported_done;
        let full = self.rows.len() as u64 >= self.params.batch.max(1);
        let old = self.params.clock == ClockMode::Realtime && now.saturating_duration_since(self.last_flush) >= FLUSH_EVERY;
        if news && (full || urgent || old) {
            self.flush(now, done)
        } else {
            None
        }
    }

    /// Real time: when the last batch gets old, if there is news to send then (lockstep sends
    /// only when batches fill or the coordinator must hear).
    pub(super) fn next_flush(&self, done: u64) -> Option<Instant> {
        let news = !self.rows.is_empty() || !self.digests.is_empty() || done > self.reported_done;
        (self.params.clock == ClockMode::Realtime && news).then(|| self.last_flush + FLUSH_EVERY)
    }

    pub(super) fn flush(&mut self, now: Instant, done: u64) -> Option<Batch> {
        if self.rows.is_empty() && self.digests.is_empty() && done <= self.reported_done {
            return None;
        }
        self.last_flush = now;
        self.reported_done = done;
        Some(Batch {
            seq: 0,
            done,
            rows: std::mem::take(&mut self.rows),
            digests: std::mem::take(&mut self.digests),
            overhead_bytes: Vec::new(),
        })
    }

    /// Wall time from the first tick this process ran to the last.
    pub(super) fn tick_span(&self) -> Duration {
        match (self.first_tick, self.last_tick) {
            (Some(a), Some(b)) => b - a,
            _ => Duration::ZERO,
        }
    }
}
