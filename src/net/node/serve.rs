//! A player's event loop: ticks and commands from the coordinator, frames and resyncs from the
//! links, telemetry back.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::Instant;

use super::{register, Node, NodeError};
use crate::core::id::PlayerId;
use crate::net::link::{LinkCmd, LinkEvent, OutFrame};
use crate::net::proto::{Checkpoint, ClockMode, Sample, ToCoordinator, ToPlayer};
use crate::net::transport::Reader;
use crate::player::Arrival;

impl Node {
    /// Runs until the coordinator says Finish; returns the run's tick count.
    pub(super) async fn serve(&mut self, cr: &mut Reader, events: &mut mpsc::UnboundedReceiver<LinkEvent>) -> Result<u64, NodeError> {
        let id = self.id;
        loop {
            tokio::select! {
                msg = cr.recv::<ToPlayer>() => {
                    let msg = msg.map_err(|source| NodeError::Control { id, source })?;
                    if let Some(ticks) = self.on_control(msg).await? {
                        return Ok(ticks);
                    }
                }
                ev = events.recv() => match ev {
                    Some(ev) => self.on_link(ev),
                    None => return Err(NodeError::Setup { id, msg: "all links ended".into() }),
                },
            }
            self.maybe_done().await?;
        }
    }

    /// One coordinator message; Some(ticks) when it is Finish.
    async fn on_control(&mut self, msg: ToPlayer) -> Result<Option<u64>, NodeError> {
        match msg {
            ToPlayer::Tick { k } => self.on_tick(k).await?,
            ToPlayer::Finish { ticks } => {
                for (_, h) in &self.links {
                    let _ = h.cmds.send(LinkCmd::Finishing);
                }
                return Ok(Some(ticks));
            }
            ToPlayer::ResetLink { peer } => {
                tracing::info!(%peer, "resetting link on request");
                self.command(peer, LinkCmd::Reset);
            }
            ToPlayer::LinkFault { peer, fault } => self.command(peer, LinkCmd::Fault(fault)),
            ToPlayer::ShareState { of } => {
                let Some(copy) = self.player.peer_state(of) else {
                    tracing::warn!(%of, "asked to share the state of a non-neighbour");
                    return Ok(None);
                };
                let own = self.player.own_state();
                self.send(&ToCoordinator::StateShare { of, copy, own }).await?;
            }
            ToPlayer::PeerMoved { peer, addr } => self.command(peer, LinkCmd::Redirect(addr)),
            other => tracing::warn!(?other, "unexpected control message"),
        }
        Ok(None)
    }

    fn command(&self, peer: PlayerId, cmd: LinkCmd) {
        match self.index.get(&peer) {
            Some(&i) => {
                let _ = self.links[i].1.cmds.send(cmd);
            }
            None => tracing::warn!(%peer, ?cmd, "command for a link this player does not have"),
        }
    }

    fn period(&self) -> f64 {
        self.player.config().sampling.period
    }

    /// Simulated time now: the sampling instant of the last tick plus the wall time since,
    /// scaled, and never past the next sampling instant (whose tick has not been processed).
    fn sim_now(&self) -> f64 {
        let sampling = self.player.config().sampling;
        match (self.current, self.tick_at) {
            (Some(k), Some(at)) => (sampling.time(k) + at.elapsed().as_secs_f64() * self.welcome.time_scale).min(sampling.time(k + 1)),
            _ => 0.0,
        }
    }

    /// Real time: how late tick k is processed against this player's own schedule, in µs.
    fn lateness_us(&mut self, k: u64, now: Instant) -> Option<i64> {
        if self.welcome.clock != ClockMode::Realtime {
            return None;
        }
        let start = *self.schedule_start.get_or_insert(now);
        let due = start + Duration::from_secs_f64(k as f64 * self.period() / self.welcome.time_scale);
        Some(if now >= due { (now - due).as_micros() as i64 } else { -((due - now).as_micros() as i64) })
    }

    async fn on_tick(&mut self, k: u64) -> Result<(), NodeError> {
        let now = Instant::now();
        let lateness_us = self.lateness_us(k, now);
        if self.welcome.clock == ClockMode::Realtime && k > self.player.next_tick() && self.welcome.recovery.is_some() {
            tracing::warn!(k, expected = self.player.next_tick(), "restarted in real time: skipping the ticks missed while down");
            self.player.skip_to(k);
        }
        let t = self.player.config().sampling.time(k);
        let out = self.player.on_tick(k, t).map_err(|e| NodeError::Setup { id: self.id, msg: e.to_string() })?;
        self.current = Some(k);
        self.tick_at = Some(now);
        if out.refresh.is_some() {
            tracing::warn!(k, "sustained saturation: refreshing every decoder at full precision");
        }
        // Snapshot before this tick's frame is handed over, so the count is every frame before k
        // (in lockstep all of them are written by now) and does not race the link's write of k.
        let wire_bytes: Vec<u64> = self.links.iter().map(|(_, h)| h.report.lock().expect("report lock").wire_frame_bytes).collect();
        let frame = OutFrame {
            k: out.stream_k,
            next_k: out.next_stream_k,
            bytes: out.frame.into(),
            payload_bits: out.payload_bits as u64,
            state: Arc::new(self.player.own_state()),
        };
        for (_, h) in &self.links {
            let _ = h.out.send(frame.clone());
        }
        let sample = self.sample(k, wire_bytes, lateness_us);
        self.send(&ToCoordinator::Sample(Box::new(sample))).await?;
        if let Some(dir) = &self.checkpoint {
            let c = Checkpoint { id: self.id, x: self.player.state().to_vec(), time: self.player.time(), own: self.player.own_state() };
            register::write_checkpoint(dir, &c);
        }
        Ok(())
    }

    fn sample(&self, k: u64, wire_bytes: Vec<u64>, lateness_us: Option<i64>) -> Sample {
        let every = self.welcome.telemetry_every.max(1);
        Sample {
            id: self.id,
            k,
            error: self.player.error(),
            state: (k % every == 0).then(|| self.player.state().to_vec()),
            saturations: self.player.stats().saturations,
            wire_bytes,
            lateness_us,
            own: self.own_digest(),
            copies: self.copy_digests(),
            overhead_bytes: self
                .links
                .iter()
                .map(|(_, h)| {
                    let r = h.report.lock().expect("report lock");
                    r.handshake_bytes + r.replay_bytes + r.resync_bytes
                })
                .collect(),
        }
    }

    async fn maybe_done(&mut self) -> Result<(), NodeError> {
        if self.welcome.clock != ClockMode::Lockstep {
            return Ok(());
        }
        if let Some(k) = self.current {
            if self.done_sent != Some(k) && self.player.tick_complete(k) {
                self.done_sent = Some(k);
                self.send(&ToCoordinator::Done { k }).await?;
            }
        }
        Ok(())
    }

    fn arrival(&self) -> Arrival {
        match self.welcome.clock {
            ClockMode::Lockstep => Arrival::Sampled,
            ClockMode::Realtime => Arrival::At(self.sim_now()),
        }
    }

    pub(super) fn on_link(&mut self, ev: LinkEvent) {
        match ev {
            LinkEvent::Frame { peer, k, bytes } => self.on_frame(peer, k, &bytes),
            LinkEvent::Resync { peer, resync } => {
                let at = self.arrival();
                if let Some(&i) = self.index.get(&peer) {
                    let expected = self.player.peer_next_k(peer).unwrap_or(0);
                    self.recv[i].frames_skipped_by_resync += resync.next_k.saturating_sub(expected);
                }
                let next_k = resync.next_k;
                match self.player.resync_peer(peer, resync, at) {
                    Ok(()) => tracing::info!(%peer, next_k, "decoder resynchronised at full precision"),
                    Err(e) => tracing::error!("{e}"),
                }
            }
            LinkEvent::Up { peer } => tracing::info!(%peer, "link up"),
            LinkEvent::Down { peer, reason } => tracing::warn!(%peer, %reason, "link down"),
        }
    }

    fn on_frame(&mut self, peer: PlayerId, k: u64, bytes: &[u8]) {
        let Some(&i) = self.index.get(&peer) else { return };
        let expected = self.player.peer_next_k(peer).unwrap_or(0);
        match order(k, expected) {
            Order::Next => {}
            Order::Duplicate => {
                self.recv[i].frames_duplicated += 1;
                tracing::error!(%peer, k, expected, "duplicate frame dropped");
                return;
            }
            Order::Gap => {
                self.recv[i].frames_out_of_order += 1;
                tracing::error!(%peer, k, expected, "frame beyond the expected k: frames were lost");
                return;
            }
        }
        let at = self.arrival();
        match self.player.on_frame(peer, bytes, at) {
            Ok(_) => {
                self.recv[i].frames_applied += 1;
                // One frame per peer per tick: a frame that comes more than a tick after the
                // previous one was late (stream positions may be offset from ticks after a
                // restart or refresh, so compare arrivals, not k).
                let tick = self.player.next_tick();
                if self.last_arrival[i].is_some_and(|t| tick > t + 1) {
                    self.recv[i].late_frames += 1;
                }
                self.last_arrival[i] = Some(tick);
            }
            Err(e) => {
                self.decode_errors += 1;
                tracing::error!("{e}");
            }
        }
    }
}

/// Where a frame at stream position k stands against the next one a copy expects.
#[derive(Debug, PartialEq)]
enum Order {
    Next,
    /// Already applied: a second delivery.
    Duplicate,
    /// Past the next: frames in between were lost.
    Gap,
}

fn order(k: u64, expected: u64) -> Order {
    match k.cmp(&expected) {
        std::cmp::Ordering::Equal => Order::Next,
        std::cmp::Ordering::Less => Order::Duplicate,
        std::cmp::Ordering::Greater => Order::Gap,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_applied_only_in_stream_order() {
        assert_eq!(order(5, 5), Order::Next);
        assert_eq!(order(4, 5), Order::Duplicate);
        assert_eq!(order(6, 5), Order::Gap);
    }
}
