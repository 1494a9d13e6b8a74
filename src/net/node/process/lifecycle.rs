//! A [`Node`]'s life around the links: messages for the coordinator through the control link's
//! reliability, registering again after the control connection dropped, Ready once every link
//! came up, the drain bound, and the final report.

use tokio::time::Instant;

use super::{Node, NodeOutput, Reconnect};
use crate::net::proto::{Continuing, FinalReport, LinkReport, ToCoordinator};
use crate::net::retry::{Backoff, Policy};
use crate::net::timeouts;

impl Node {
    /// A message to the coordinator: a batch carries the links' overhead so far, and waits for
    /// a connection if none is up.
    pub(super) fn report(&mut self, mut msg: ToCoordinator) {
        if let ToCoordinator::Batch(b) = &mut msg {
            b.overhead_bytes = self.links.iter().map(|l| l.overhead()).collect();
        }
        if let Some(msg) = self.reports.report(msg) {
            self.out.push_back(NodeOutput::ToCoordinator(msg));
        }
    }

    /// Where this player stands, for a registration as a continuing player.
    pub fn continuing(&self) -> Continuing {
        let c = &self.core;
        Continuing { done: c.done(), grant: c.grant(), own_next_k: c.player().own_next_k(), acked: self.reports.acked() }
    }

    /// The control connection is gone: after the Final that is the coordinator hanging up;
    /// after the Finish (or with no grace) the end; before it, the player registers again.
    pub(super) fn control_lost(&mut self, why: String, now: Instant) {
        self.reports.lost();
        // Real time waits, as it did for a coordinator's ticks, until one anchors the clock again.
        self.core.hold_clock();
        if self.hang_up_by.is_some() {
            return self.end_ok();
        }
        if self.finishing || self.grace.is_zero() {
            return self.fail(why);
        }
        tracing::warn!(grace = ?self.grace, "{why}: keeping the state and waiting for a coordinator at the same address");
        // Jitter from the node's seed, apart from its links' draws.
        let t = crate::net::proto::mac(&self.seed, "register", &[]);
        let backoff = Backoff::new(Policy::REGISTER, u64::from_be_bytes([t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7]]));
        self.reconnect = Some(Reconnect { deadline: now + self.grace, retry_at: None, backoff });
        self.register(now);
    }

    pub(super) fn register(&mut self, now: Instant) {
        let Some(r) = &mut self.reconnect else { return };
        r.retry_at = None;
        let within = r.deadline.saturating_duration_since(now);
        let continuing = self.continuing();
        self.out.push_back(NodeOutput::Register { continuing, within });
    }

    pub(super) fn register_failed(&mut self, why: String, refused: bool, now: Instant) {
        let Some(r) = &mut self.reconnect else { return };
        if refused {
            return self.fail(why);
        }
        let wait = r.backoff.next_wait();
        if now + wait < r.deadline {
            tracing::debug!("no coordinator yet: {why}");
            r.retry_at = Some(now + wait);
        } else {
            let grace = self.grace;
            self.fail(format!("no coordinator came back within the grace time {grace:?}: {why}"));
        }
    }

    fn end_ok(&mut self) {
        if !self.ended {
            self.ended = true;
            tracing::info!(id = %self.id, "finished");
            self.out.push_back(NodeOutput::End(Ok(())));
        }
    }

    /// What the inputs so far decided about the run as a whole.
    pub(super) fn progress(&mut self, now: Instant) {
        if self.ended {
            return;
        }
        if !self.ready {
            if self.up.len() == self.links.len() {
                self.ready = true;
                let peers = self.links.len() as u32;
                tracing::info!(id = %self.id, peers, "all links up");
                self.report(ToCoordinator::Ready { peers });
            } else if now >= self.links_by {
                let missing: Vec<String> =
                    (0..self.links.len()).filter(|i| !self.up.contains(i)).map(|i| self.links[i].peer().to_string()).collect();
                return self.fail(format!("links to {} did not come up within {:?}", missing.join(", "), timeouts::LINKS_UP));
            }
        }
        match self.hang_up_by {
            // Wait for the coordinator to hang up, so our Final is read before we go. The links
            // serve until then: a neighbour whose connection broke before our stream's end
            // reached it comes back for it.
            Some(by) if now >= by || !self.reports.is_connected() => self.end_ok(),
            Some(_) => {}
            None if self.ready && self.core.finished() => self.final_report(now),
            None if self.core.ending() => {
                let by = *self.drain_by.get_or_insert(now + timeouts::DRAIN + self.drain_allowance);
                if now >= by && !self.drain_reset {
                    // An end can be lost on a connection that looks alive (its bytes changed on
                    // the way, so the reader waits for an item that never completes). The end is
                    // owed to every new connection: start the silent ones over, once.
                    self.drain_reset = true;
                    self.drain_by = Some(now + timeouts::DRAIN);
                    for peer in self.core.not_ended() {
                        tracing::warn!(%peer, "no stream end from this neighbour at the drain bound: starting its link over");
                        self.with_link(peer, |l| l.command(crate::net::link::LinkCmd::Distrust, now));
                    }
                } else if now >= by {
                    let bound = timeouts::DRAIN + self.drain_allowance;
                    self.fail(format!("neighbours' streams did not end within {bound:?} of the run's end"));
                }
            }
            None => {}
        }
    }

    /// Closes the core and sends the final report from its counts and the links'. The shell
    /// fills in what only the OS knows: peak RSS, control bytes written, TCP_INFO per link.
    fn final_report(&mut self, now: Instant) {
        let closing = self.core.close(now);
        let run_end = self.core.player().config().sampling.end();
        self.hang_up_by = Some(now + timeouts::HANG_UP);
        if let Some(b) = closing.batch.clone() {
            self.report(ToCoordinator::Batch(Box::new(b)));
        }
        let links = self
            .links
            .iter()
            .zip(&closing.recv)
            .map(|(link, recv)| {
                let mut l = link.stats().clone();
                l.frames_applied = recv.frames_applied;
                l.states_applied = recv.states_applied;
                l.frames_duplicated = recv.frames_duplicated;
                l.frames_out_of_order = recv.frames_out_of_order;
                l.superseded_by_resync = recv.superseded_by_resync;
                // Lowered where the copy was set back below where this process's started.
                l.start_position = recv.start_position;
                l.lateness_ticks = recv.lateness_ticks;
                l.channel = recv.channel.clone();
                l.send_channel = link.channel_stats(run_end);
                LinkReport { peer: link.peer(), stats: l }
            })
            .collect();
        let refused = self.links.iter().map(|l| l.refusals());
        let p = self.core.player();
        let report = FinalReport {
            id: self.id,
            state: p.state().to_vec(),
            error: p.error(),
            stats: p.stats().clone(),
            links,
            peak_rss_kb: 0,
            bad_handshakes: self.port.bad_handshakes + refused.clone().map(|r| r.bad_handshakes).sum::<u64>(),
            auth_failures: refused.map(|r| r.auth_failures).sum(),
            decode_errors: self.core.decode_errors,
            telemetry_bytes: 0,
            own: closing.own,
            copies: closing.copies,
            overruns: closing.overruns,
            tick_span_s: closing.tick_span_s,
            ticks_processed: closing.ticks_processed,
        };
        self.report(ToCoordinator::Final(Box::new(report)));
        if !self.reports.is_connected() {
            self.end_ok();
        }
    }
}
