//! How a run ends: the finish (floods done, everyone back, final reports), the full result, or
//! on any failure what was measured until then, with every player told to stop.

use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::time::Instant;

use super::coord::Coord;
use super::record::{Header, RecordWriter, RECORD_VERSION};
use super::recovery::{self, FaultRecord};
use super::{CoordError, NetRun, Partial};
use crate::core::id::PlayerId;
use crate::net::proto::ToPlayer;
use crate::net::timeouts;

impl Coord<'_> {
    /// Registration, the clock and the finish; returns (startup, ticking) wall seconds.
    pub(super) async fn drive(&mut self, own_addr: &str) -> Result<(f64, f64), CoordError> {
        if self.cfg.proc_faults.is_none() {
            if let Some(f) = self.sc().faults.iter().find(|f| f.needs_launcher()) {
                return Err(CoordError::Fault { kind: f.name(), target: f.target(), why: "it needs the launcher; use qnash run".into() });
            }
        }
        self.register_all().await?;
        let startup_seconds = self.cfg.launched.unwrap_or(self.started).elapsed().as_secs_f64();
        self.open_record(own_addr, startup_seconds)?;
        if let Some(path) = &self.cfg.run_file {
            self.write_run_info(path, own_addr)?;
        }
        tracing::info!(startup_seconds, "all players ready");
        let tick_started = Instant::now();
        self.run_clock().await?;
        self.finish().await?;
        Ok((startup_seconds, tick_started.elapsed().as_secs_f64()))
    }

    /// A coordinator that died, going on: the record replayed, every running player back,
    /// then the clock from where it was.
    pub(super) async fn drive_resumed(
        &mut self,
        header: Header,
        entries: Vec<crate::net::coordinator::Entry>,
    ) -> Result<(f64, f64), CoordError> {
        self.replay(&header, entries).await?;
        if let Some(path) = &self.cfg.record {
            let mut w = RecordWriter::resume(path)?;
            w.append(&crate::net::coordinator::Entry::Resumed { t: self.now_s() })?;
            w.flush()?;
            self.record = Some(w);
        }
        let tick_started = Instant::now();
        self.await_resumed().await?;
        self.run_clock().await?;
        self.finish().await?;
        Ok((header.startup_seconds, tick_started.elapsed().as_secs_f64()))
    }

    /// Starts the record with everything a resumed coordinator needs to set the run up again.
    fn open_record(&mut self, addr: &str, startup_seconds: f64) -> Result<(), CoordError> {
        let Some(path) = &self.cfg.record else { return Ok(()) };
        let _ = std::fs::remove_file(path);
        let mut w = RecordWriter::open(path)?;
        let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let sc = self.sc();
        let header = Header {
            version: RECORD_VERSION,
            scenario: sc.text.clone(),
            source: sc.source.clone(),
            digest: sc.digest(),
            params: self.cfg.params,
            window: self.cfg.window,
            max_lag: self.cfg.max_lag,
            wait_bound_ms: self.cfg.wait_bound.as_millis() as u64,
            checkpoints: self.cfg.checkpoints,
            addr: addr.to_string(),
            started_unix: unix - self.started.elapsed().as_secs_f64(),
            startup_seconds,
            players: self.roster.ids().map(|i| self.roster.slot(i)).map(|s| (s.listen.clone(), s.pid, s.incarnation)).collect(),
        };
        w.header(&header)?;
        w.flush()?;
        self.record = Some(w);
        Ok(())
    }

    /// Hands the record to the kernel, then tells each player which of its batches are in it.
    pub(super) async fn flush_record(&mut self) -> Result<(), CoordError> {
        let Some(r) = self.record.as_mut() else { return Ok(()) };
        r.flush()?;
        for id in self.roster.ids().collect::<Vec<_>>() {
            let slot = self.roster.slot(id);
            if slot.batches_seen > slot.acked_sent && slot.conn.is_some() {
                let through = slot.batches_seen;
                self.roster.slot_mut(id).acked_sent = through;
                self.send(id, &ToPlayer::Ack { through }).await?;
            }
        }
        Ok(())
    }

    /// Tells every player with a connection that the run is over, each send bounded.
    pub(super) async fn abort_players(&mut self, reason: &str) {
        let msg = ToPlayer::Abort { reason: reason.to_string() };
        for id in self.roster.ids().collect::<Vec<_>>() {
            if let Some(w) = self.roster.slot_mut(id).conn.as_mut() {
                let _ = tokio::time::timeout(Duration::from_secs(1), w.send(&msg)).await;
            }
            self.roster.slot_mut(id).conn = None;
        }
    }

    /// What the run measured until it ended early.
    pub(super) fn partial(&self, refused_registrations: u64) -> Partial {
        let sampling = self.cfg.setup.sampling();
        let trajectory = self.telemetry.trajectory(&sampling, self.cfg.params.telemetry_every);
        Partial {
            reached: self.telemetry.done.clone(),
            not_live: self.roster.not_live(),
            faults: self.telemetry.faults.iter().map(FaultRecord::report).collect(),
            repairs: self.telemetry.repairs.clone(),
            agreement: self.telemetry.auditor.report(),
            record: crate::record::RunRecord {
                trajectory,
                edges: Vec::new(),
                saturations: 0,
                final_states: Vec::new(),
                ticks: sampling.ticks,
                wall_seconds: self.started.elapsed().as_secs_f64(),
                rk4_step_check: None,
            },
            refused_registrations,
        }
    }

    pub(super) async fn finish(&mut self) -> Result<(), CoordError> {
        let deadline = Instant::now() + timeouts::FLOODS;
        while self.cfg.pending_floods.load(Ordering::SeqCst) > 0 {
            if Instant::now() > deadline {
                return Err(CoordError::Timeout { what: "garbage floods to finish".into() });
            }
            self.wait_until(Instant::now() + timeouts::POLL_FLOODS).await?;
        }
        if !self.roster.all_live() {
            let missing: Vec<String> = self.roster.not_live().iter().map(|i| i.to_string()).collect();
            return Err(CoordError::Timeout { what: format!("players {} to rejoin before the end", missing.join(", ")) });
        }
        let ticks = self.cfg.setup.sampling().ticks;
        self.broadcast(&ToPlayer::Finish { ticks }).await?;
        let deadline = Instant::now() + timeouts::FINAL_REPORTS;
        while !self.telemetry.all_final() {
            let ev = tokio::time::timeout_at(deadline, self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: format!("final reports from players {}", self.telemetry.without_final()) })??;
            self.handle(ev).await?;
        }
        // Before the summary is written: a coordinator asked to resume this run refuses at once.
        let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        self.log(&super::record::Entry::Finished { t: self.now_s(), unix, tick: ticks })?;
        self.flush_record().await?;
        for id in self.roster.ids().collect::<Vec<_>>() {
            self.roster.slot_mut(id).conn = None;
        }
        Ok(())
    }

    pub(super) fn into_run(mut self, startup_seconds: f64, tick_wall_seconds: f64, refused_registrations: u64) -> NetRun {
        let sampling = self.cfg.setup.sampling();
        let finals: Vec<_> = self.telemetry.finals.drain(..).map(|f| f.expect("all reported")).collect();
        self.telemetry.auditor.finish(&finals);
        let agreement = self.telemetry.auditor.report();
        let all_agreed = agreement.final_agreed == agreement.final_checks;
        let (now, g) = (self.now_s(), &self.cfg.setup.scenario.graph);
        for r in &mut self.telemetry.faults {
            let overhead = overhead_at_end(&finals, &recovery::touching(g, &r.fault.players(g.players())));
            r.at_end(all_agreed, sampling.ticks, now, overhead);
        }
        let record = self.telemetry.record(&sampling, self.cfg.params.telemetry_every, &finals, self.started.elapsed().as_secs_f64());
        let t = self.telemetry;
        NetRun {
            params: self.cfg.params,
            record,
            missing_samples: t.missing_samples(),
            finals,
            rows: t.rows,
            lateness_us: t.lateness_us,
            coordinator_lateness_us: t.coordinator_lateness_us,
            clock_floor_us: t.clock_floor_us,
            refused_registrations,
            startup_seconds,
            tick_wall_seconds,
            faults: t.faults.iter().map(FaultRecord::report).collect(),
            repairs: t.repairs,
            agreement,
            pids: self.roster.pids(),
            achieved_period_s: self.achieved_period_s,
            coordinator_stalls: self.stalls.stalls,
            clock_wall_seconds: self.clock_seconds,
        }
    }
}

/// Handshake, replay and control bytes on the links (holder side) of `pairs`, from the finals.
fn overhead_at_end(finals: &[crate::net::proto::FinalReport], pairs: &[(PlayerId, PlayerId)]) -> u64 {
    pairs
        .iter()
        .filter_map(|&(h, o)| {
            let l = finals.iter().find(|f| f.id == h)?.links.iter().find(|l| l.peer == o)?;
            Some(l.stats.handshake_bytes + l.stats.replay_bytes + l.stats.control_bytes.total())
        })
        .sum()
}
