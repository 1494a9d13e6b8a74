//! What the run measured: the players' acknowledgements of what is in the record, the full
//! result of a finished run, and what an aborted one measured until it ended.

use super::CoordinatorCore;
use crate::core::id::PlayerId;
use crate::net::coordinator::recovery::{self, FaultRecord};
use crate::net::coordinator::{NetRun, Partial};
use crate::net::proto::{FinalReport, ToPlayer};

impl CoordinatorCore {
    /// Tells each player which of its batches are in the record (the shell flushes the record
    /// before it sends these).
    pub(super) fn flush_record(&mut self) {
        if !self.cfg.record {
            return;
        }
        for id in self.roster.ids().collect::<Vec<_>>() {
            let slot = self.roster.slot(id);
            if slot.batches_seen > slot.acked_sent && slot.conn.is_some() {
                let through = slot.batches_seen;
                self.roster.slot_mut(id).acked_sent = through;
                self.send(id, &ToPlayer::Ack { through });
            }
        }
    }

    /// The samples released since the last call, in tick order, for the trajectory file. They
    /// come during a replay too: a resumed coordinator writes the file again from its start.
    pub fn take_samples(&mut self) -> Vec<crate::net::coordinator::samples::OwnedSample> {
        self.telemetry.take_samples()
    }

    /// What the run measured until now.
    pub fn partial(&self) -> Partial {
        let sampling = self.cfg.setup.sampling();
        Partial {
            reached: self.telemetry.done.clone(),
            not_live: self.roster.not_live(),
            faults: self.telemetry.faults.iter().map(FaultRecord::report).collect(),
            repairs: self.telemetry.repairs.clone(),
            agreement: self.telemetry.auditor.report(),
            record: crate::record::RunRecord {
                series: self.telemetry.samples.series.clone(),
                edges: Vec::new(),
                channels: Vec::new(),
                saturations: 0,
                final_states: Vec::new(),
                ticks: sampling.ticks,
                wall_seconds: self.now_s(),
                step_check: None,
            },
            refused_registrations: self.refused,
        }
    }

    /// The full result; every final report is in.
    pub(super) fn into_run(mut self) -> NetRun {
        let sampling = self.cfg.setup.sampling();
        let finals: Vec<_> = self.telemetry.finals.drain(..).flatten().collect();
        self.telemetry.auditor.finish(&finals, sampling.ticks);
        let agreement = self.telemetry.auditor.report();
        let all_agreed = agreement.final_agreed == agreement.final_checks;
        let (now, g) = (self.now_s(), &self.cfg.setup.scenario.graph);
        for r in &mut self.telemetry.faults {
            let overhead = overhead_at_end(&finals, &recovery::touching(g, &r.fault.players(g.players())));
            r.at_end(all_agreed, sampling.ticks, now, overhead);
        }
        let mut record = self.telemetry.record(&sampling, &finals, now);
        record.channels = channels(self.cfg.setup.scenario.channel.as_ref(), &finals);
        let missing_samples = self.telemetry.missing_samples();
        let tail = self.telemetry.take_samples();
        let t = self.telemetry;
        NetRun {
            params: self.cfg.params,
            record,
            missing_samples,
            finals,
            rows: t.samples.players().to_vec(),
            tail,
            trajectory: None,
            lateness_us: t.lateness_us,
            coordinator_lateness_us: t.coordinator_lateness_us,
            clock_floor_us: Default::default(),
            refused_registrations: self.refused,
            startup_seconds: self.startup_seconds,
            tick_wall_seconds: self.now.saturating_sub(self.tick_started).as_secs_f64(),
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
fn overhead_at_end(finals: &[FinalReport], pairs: &[(PlayerId, PlayerId)]) -> u64 {
    pairs
        .iter()
        .filter_map(|&(h, o)| {
            let l = finals.iter().find(|f| f.id == h)?.links.iter().find(|l| l.peer == o)?;
            Some(l.stats.handshake_bytes + l.stats.replay_bytes + l.stats.control_bytes.total())
        })
        .sum()
}

/// What each link's channel measured, from its receiver's final report, in the simulator's
/// edge order (sender, then receiver); empty without a channel.
fn channels(plan: Option<&crate::scenario::ChannelPlan>, finals: &[crate::net::proto::FinalReport]) -> Vec<crate::record::EdgeChannel> {
    let Some(plan) = plan else { return Vec::new() };
    let mut out: Vec<_> = finals
        .iter()
        .flat_map(|f| {
            // Lockstep: each receiver's model of the channel into it; real time: each sender's
            // channel out of it, which held the bytes.
            f.links.iter().filter_map(move |l| {
                let edge = |from, to, stats| crate::record::EdgeChannel { from, to, spec: plan.spec(from, to), stats };
                match (&l.stats.channel, &l.stats.send_channel) {
                    (Some(s), _) => Some(edge(l.peer, f.id, s.clone())),
                    (None, Some(s)) => Some(edge(f.id, l.peer, s.clone())),
                    (None, None) => None,
                }
            })
        })
        .collect();
    out.sort_by_key(|c| (c.from, c.to));
    out
}
