//! The two clocks. Lockstep grants windows of ticks and holds them at every fault's tick and
//! while a player is down; real time releases tick k at start + k T / time-scale, stretched
//! only when --max-lag asks.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::coord::Coord;
use super::watch::Progress;
use super::CoordError;
use crate::net::proto::{ClockMode, ToPlayer};
use crate::net::timeouts;

impl Coord<'_> {
    pub(super) async fn run_clock(&mut self) -> Result<(), CoordError> {
        self.stalls.arm(true);
        let started = Instant::now();
        match self.cfg.params.clock {
            ClockMode::Lockstep => self.lockstep().await?,
            ClockMode::Realtime => self.realtime().await?,
        }
        self.clock_seconds += started.elapsed().as_secs_f64();
        self.stalls.arm(false);
        self.bar.finish_and_clear();
        Ok(())
    }

    /// The next tick with a fault or a reset not yet carried out, if any.
    fn next_event_tick(&self) -> Option<u64> {
        let faults = self.sc().faults.iter().map(|f| f.at());
        let resets = self.cfg.resets.iter().map(|r| r.at);
        faults.chain(resets).filter(|&t| t >= self.events_done_to).min()
    }

    /// Grants up to `window` ticks past the slowest player, never past the next fault (which is
    /// started once every player reached it) and never while a player is down or rejoining.
    async fn lockstep(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        let (mut watch, mut progress) = (watcher(), Progress::new());
        loop {
            let done = self.telemetry.min_done();
            while self.next_tick < done {
                self.telemetry.tick_wall.push(self.now_s());
                self.show(self.next_tick);
                self.next_tick += 1;
            }
            if done >= ticks {
                return Ok(());
            }
            if self.next_event_tick().is_some_and(|t| t <= done) {
                self.tick_events(done).await?;
            }
            self.end_faults();
            if self.roster.all_live() {
                let mut until = (done + self.cfg.window.max(1)).min(ticks);
                if let Some(t) = self.next_event_tick() {
                    until = until.min(t);
                }
                // Grants are sent when they move by a good part of the window, not every batch.
                let granted = self.granted;
                if until > granted && (until >= granted + self.cfg.window / 4 || until == ticks || Some(until) == self.next_event_tick()) {
                    self.granted = until;
                    self.broadcast(&ToPlayer::Grant { until }).await?;
                }
            }
            self.next_watched(&mut watch, Some(&mut progress)).await?;
        }
    }

    /// Serves the next event, or wakes after `timeouts::WATCH` without one, and looks at the
    /// bounds at most every `timeouts::WATCH`.
    pub(super) async fn next_watched(
        &mut self,
        watch: &mut tokio::time::Interval,
        progress: Option<&mut Progress>,
    ) -> Result<(), CoordError> {
        tokio::select! {
            ev = self.next_event() => { let ev = ev?; self.handle(ev).await?; }
            _ = watch.tick() => { self.look_at_clock(); self.watch(progress).await? }
        }
        self.look_at_clock();
        Ok(())
    }

    async fn realtime(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        let wall_period = Duration::from_secs_f64(self.sc().period / self.cfg.params.time_scale);
        // A resumed coordinator goes on from the tick it was at, as if that tick were due now.
        let k0 = self.next_tick;
        let mut start = Instant::now() - wall_period.mul_f64(k0 as f64);
        let first = Instant::now();
        let mut watch = watcher();
        let mut last_watch = start;
        self.heard.start(Instant::now());
        // The OS floor, measured beside the ticks on this same machine and load.
        let stop = Arc::new(AtomicBool::new(false));
        let floor = crate::net::timer::os_floor(wall_period, stop.clone(), ticks as usize);
        for k in k0..ticks {
            self.next_tick = k;
            if let Some(lag) = self.cfg.max_lag {
                // Stretch the clock: wait until the slowest player is within `lag` ticks.
                let held = Instant::now();
                let mut progress = Progress::new();
                while k.saturating_sub(self.telemetry.min_done()) > lag {
                    self.next_watched(&mut watch, Some(&mut progress)).await?;
                }
                start += held.elapsed();
            }
            let due = start + wall_period.mul_f64(k as f64);
            self.wait_until(due).await?;
            self.telemetry.coordinator_lateness_us.push(Instant::now().saturating_duration_since(due).as_micros() as i64);
            self.tick_events(k).await?;
            self.end_faults();
            if last_watch.elapsed() >= timeouts::WATCH {
                last_watch = Instant::now();
                self.watch(None).await?;
            }
            self.telemetry.tick_wall.push(self.now_s());
            self.broadcast(&ToPlayer::Tick { k }).await?;
            self.show(k);
        }
        self.next_tick = ticks;
        self.achieved_period_s = Some(first.elapsed().as_secs_f64() / (ticks - k0.min(ticks)).max(1) as f64);
        stop.store(true, Ordering::Relaxed);
        self.telemetry.clock_floor_us = floor.join().unwrap_or_default();
        // The join waits out the floor's last sleep, up to a wall period: not a stall.
        self.stalls.arm(true);
        // Let the last period run out, and any restarted player come back, before the end.
        self.wait_until(start + wall_period.mul_f64(ticks as f64)).await?;
        let deadline = Instant::now() + timeouts::REJOIN_AT_END;
        while !self.roster.all_live() && Instant::now() < deadline {
            self.wait_until((Instant::now() + timeouts::WATCH).min(deadline)).await?;
            self.watch(None).await?;
        }
        self.end_faults();
        Ok(())
    }

    /// Serves events until `due`, which the timerfd meets to the OS's precision.
    pub(super) async fn wait_until(&mut self, due: Instant) -> Result<(), CoordError> {
        let timer = self.timer.clone();
        let mut flush = watcher();
        loop {
            self.look_at_clock();
            tokio::select! {
                r = timer.sleep_until(due) => { self.look_at_clock(); return r.map_err(CoordError::Io) }
                ev = self.next_event() => { let ev = ev?; self.handle(ev).await?; }
                // A long wait still hands the record to the kernel on time.
                _ = flush.tick() => self.flush_record().await?,
            }
        }
    }
}

pub(super) fn watcher() -> tokio::time::Interval {
    // Not at once: the first look is one period away.
    let mut i = tokio::time::interval_at(Instant::now() + timeouts::WATCH, timeouts::WATCH);
    i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    i
}
