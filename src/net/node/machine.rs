//! A player process's logic with no I/O and no clock of its own: control messages, link items
//! and the wall time they happen at go in; items to send, link commands and telemetry come out.
//! The shell (`serve`) moves bytes; an in-memory harness can drive N of these with a virtual
//! clock (`harness`).
//!
//! Lockstep is neighbour-synchronous: tick t runs once it is granted and every neighbour's frame
//! t-1 is applied, and a frame k is applied only after this player's own tick k ran, so every
//! integration step sees exactly the decoded estimates the simulator's does.

use std::collections::VecDeque;
use std::sync::Arc;

use tokio::time::Instant;

use super::inbound::{lateness_bucket, Applied, Inbound};
use super::telemetry::Telemetry;
use crate::core::id::PlayerId;
use crate::net::link::{LinkCmd, OutItem, OutKind};
use crate::net::proto::{Batch, ClockMode, CopyDigest, LinkStats, RunParams, ToCoordinator, ToPlayer};
use crate::net::wire::{Control, Item, Wire};
use crate::player::{Arrival, Player, PlayerError, StreamState};

mod apply;
mod channel;
mod clock;
mod recovery;

use self::clock::OwnClock;

/// What the core asks its shell to do.
#[derive(Debug)]
pub enum Output {
    /// To one neighbour's link, or to every link.
    Send {
        to: Option<PlayerId>,
        item: OutItem,
    },
    Link {
        peer: PlayerId,
        cmd: LinkCmd,
    },
    Report(ToCoordinator),
    /// End every link's stream: this player sends nothing more.
    EndLinks,
    /// A tick ran (the shell writes a checkpoint if it keeps them).
    Ticked,
}

pub struct NodeCore {
    id: PlayerId,
    player: Player,
    params: RunParams,
    wire: Wire,
    peers: Vec<PlayerId>,
    inbound: Vec<Inbound>,
    /// Lockstep: ticks below this may run.
    grant: u64,
    /// Real time: this player's own clock.
    clock: OwnClock,
    finish: Option<u64>,
    ended_links: bool,
    /// Restarted in real time: the first tick may skip the ones missed while down.
    restarted: bool,
    telemetry: Telemetry,
    out: VecDeque<Output>,
    pub(super) decode_errors: u64,
}

impl NodeCore {
    pub fn new(player: Player, params: RunParams, wire: Wire, restarted: bool, now: Instant) -> Self {
        let id = player.id();
        let peers: Vec<PlayerId> = player.config().neighbors.iter().map(|p| p.0).collect();
        let inbound = peers
            .iter()
            .map(|&j| Inbound {
                stats: LinkStats { start_position: player.peer_next_k(j).unwrap_or(0), ..Default::default() },
                // A restarted process goes on from the clock's tick, its neighbours' streams
                // from where its copies stood.
                unaligned: restarted,
                // Where it starts, the coordinator chose (or the run began).
                proven_to: player.peer_next_k(j).unwrap_or(0),
                ..Default::default()
            })
            .collect();
        let clock = OwnClock::new(player.config().sampling.period / params.time_scale);
        let mut telemetry = Telemetry::new(params, now);
        if restarted {
            // A rebuilt stream starts at a position its dead process may never have moved to
            // (0, where a holder ahead is set back to): the audit checks a holder there against
            // this.
            telemetry.own_moved(id, &player.own_state());
        }
        Self {
            id,
            player,
            params,
            wire,
            peers,
            inbound,
            grant: 0,
            clock,
            finish: None,
            ended_links: false,
            restarted,
            telemetry,
            out: VecDeque::new(),
            decode_errors: 0,
        }
    }

    pub fn player(&self) -> &Player {
        &self.player
    }

    #[cfg(test)]
    pub(crate) fn player_mut(&mut self) -> &mut Player {
        &mut self.player
    }

    pub fn clock(&self) -> ClockMode {
        self.params.clock
    }

    pub fn peers(&self) -> &[PlayerId] {
        &self.peers
    }

    /// The next tick this player runs: what a lockstep resync aims at.
    pub fn next_tick(&self) -> u64 {
        self.player.next_tick()
    }

    /// When real time next needs a look even if nothing else happens: telemetry due to go out,
    /// or the next tick on the player's clock (call [`NodeCore::wake`] then).
    pub fn poll_timeout(&self) -> Option<Instant> {
        let tick = match self.params.clock {
            ClockMode::Realtime => self.clock.next_wake(self.player.next_tick(), self.run_ticks()),
            _ => None,
        };
        let flush = self.telemetry.next_flush(self.done());
        flush.into_iter().chain(tick).min()
    }

    /// The coordinator is gone: real time stops until one anchors the clock again.
    pub fn hold_clock(&mut self) {
        self.clock.hold();
    }

    pub fn pop(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    fn slot(&self, peer: PlayerId) -> Option<usize> {
        self.peers.iter().position(|&p| p == peer)
    }

    /// A control message that no coordinator of this run sends is refused before it touches
    /// anything (see `bounds`).
    fn check(&self, msg: &ToPlayer) -> Result<(), PlayerError> {
        let wall_s = self.player.config().sampling.end() / self.params.time_scale;
        match super::bounds::refused(msg, self.run_ticks(), wall_s) {
            Some(what) => Err(PlayerError::BadControl { me: self.id, what }),
            None => Ok(()),
        }
    }

    pub fn control(&mut self, msg: ToPlayer, now: Instant) -> Result<(), PlayerError> {
        self.check(&msg)?;
        match msg {
            ToPlayer::Grant { until } => self.grant = self.grant.max(until),
            ToPlayer::Clock { k, due_in, until, epoch } => self.clock.set(k, due_in, until, epoch, now),
            ToPlayer::Finish { ticks } => {
                self.finish = Some(ticks);
                self.clock.end();
            }
            ToPlayer::ShareState { stream } => self.share_state(stream),
            ToPlayer::Repair { peer } if self.slot(peer).is_some() => {
                let s = self.player.own_state();
                tracing::warn!(%peer, next_k = s.next_k, "ordered to repair a neighbour's copy at full precision");
                let item = self.state_item(s.next_k, Control::Repair, s);
                self.out.push_back(Output::Send { to: Some(peer), item });
            }
            ToPlayer::Probe { seq } => {
                let t = self.player.next_tick();
                let waiting_on = match self.over_channels() {
                    true => (0..self.peers.len()).filter(|&i| self.frame_due(i, t)).map(|i| self.peers[i]).collect(),
                    false => self.peers.iter().copied().filter(|&j| self.player.peer_next_k(j).is_some_and(|n| n < t)).collect(),
                };
                self.out.push_back(Output::Report(ToCoordinator::Alive { seq, done: self.done(), waiting_on }));
            }
            ToPlayer::RefreshAfter { after } => self.player.enable_refresh(after),
            ToPlayer::ResetLink { peer } => self.link(peer, LinkCmd::Reset),
            ToPlayer::LinkFault { peer, fault } => self.link(peer, LinkCmd::Fault(fault)),
            ToPlayer::PeerMoved { peer, addr } => self.link(peer, LinkCmd::Redirect(addr)),
            // A second Welcome or Challenge, or a refusal: nothing to do now (never echoed).
            _ => tracing::warn!("unexpected control message ignored"),
        }
        self.advance(now)
    }

    fn link(&mut self, peer: PlayerId, cmd: LinkCmd) {
        match self.slot(peer) {
            Some(_) => self.out.push_back(Output::Link { peer, cmd }),
            None => tracing::warn!(%peer, ?cmd, "command for a link this player does not have"),
        }
    }

    pub fn item(&mut self, peer: PlayerId, item: Item, now: Instant) -> Result<(), PlayerError> {
        if let Some(i) = self.slot(peer) {
            self.inbound[i].queue.push_back(item);
        }
        self.advance(now)
    }

    pub fn ended(&mut self, peer: PlayerId, now: Instant) -> Result<(), PlayerError> {
        if let Some(i) = self.slot(peer) {
            self.inbound[i].ended = true;
        }
        self.advance(now)
    }

    /// Time passes: real-time telemetry goes out on time even when nothing else happens.
    pub fn wake(&mut self, now: Instant) -> Result<(), PlayerError> {
        self.advance(now)
    }

    /// The shell sent everything the core asked for and waits for the next event.
    pub fn idle(&mut self, now: Instant) {
        self.telemetry.idle(now);
    }

    /// This player ran its last tick and ended its links; it waits for its neighbours' ends.
    pub fn ending(&self) -> bool {
        self.ended_links
    }

    /// The neighbours whose stream's end has not arrived.
    pub fn not_ended(&self) -> Vec<PlayerId> {
        self.peers.iter().zip(&self.inbound).filter(|(_, l)| !l.ended).map(|(p, _)| *p).collect()
    }

    /// Every neighbour's stream ended and every item it sent is applied.
    pub fn finished(&self) -> bool {
        self.ended_links && self.inbound.iter().all(|l| l.ended && l.queue.is_empty())
    }

    fn state_item(&self, k: u64, kind: Control, s: StreamState) -> OutItem {
        let bytes = self.wire.encode_state(k, kind, &s).into();
        OutItem { k, kind: OutKind::State(kind), bytes, state: Arc::new(s) }
    }

    fn run_ticks(&self) -> u64 {
        self.player.config().sampling.ticks
    }

    /// Runs everything that can run now: items the clock allows, then ticks, until nothing moves.
    fn advance(&mut self, now: Instant) -> Result<(), PlayerError> {
        loop {
            let over = self.over_channels();
            let mut moved = over && self.apply_over_channels(now);
            for i in (0..self.inbound.len()).filter(|_| !over) {
                // A distrusted link waits for nothing: its frames are dropped, and the resync that
                // ends the distrust is taken at once (it may be ahead of this player's tick, and
                // the frames up to it will not come).
                while self.inbound[i].queue.front().is_some_and(|item| self.inbound[i].distrusted || self.allowed(item)) {
                    let item = self.inbound[i].queue.pop_front().expect("front exists");
                    self.apply(i, item, now);
                    moved = true;
                }
            }
            if let Some(k) = self.runnable(now) {
                self.tick(k, now)?;
                moved = true;
            }
            if !moved {
                break;
            }
        }
        self.maybe_end(now);
        let stalled = self.params.clock == ClockMode::Lockstep && self.done() >= self.grant.min(self.run_ticks());
        if let Some(b) = self.telemetry.flush_if_due(now, self.done(), stalled || self.finish.is_some()) {
            self.out.push_back(Output::Report(ToCoordinator::Batch(Box::new(b))));
        }
        Ok(())
    }

    /// Lockstep holds an item until this player's own tick of it ran; real time applies on arrival.
    fn allowed(&self, item: &Item) -> bool {
        if self.params.clock == ClockMode::Realtime {
            return true;
        }
        let t = self.player.next_tick();
        // Every tick ran: what is left only drains (after refreshes a stream's positions run
        // ahead of the ticks, and its last frames are past the last tick).
        if t >= self.run_ticks() {
            return true;
        }
        match item {
            Item::Data { k, .. } => *k < t,
            Item::State { state, .. } => state.next_k <= t,
            Item::Tag { .. } | Item::End { .. } => true,
        }
    }

    /// The highest lockstep grant this player holds.
    pub fn grant(&self) -> u64 {
        self.grant
    }

    /// Lockstep: every tick below `done` ran and every frame below it was applied.
    pub fn done(&self) -> u64 {
        let t = self.player.next_tick();
        match self.params.clock {
            // Over a channel, the frames below t not yet due are not waited for.
            ClockMode::Lockstep if self.over_channels() => {
                (0..self.peers.len()).filter(|&i| self.frame_due(i, t)).filter_map(|i| self.inbound[i].due.map(|d| d.0)).fold(t, u64::min)
            }
            ClockMode::Lockstep => self.peers.iter().filter_map(|&j| self.player.peer_next_k(j)).fold(t, u64::min),
            ClockMode::Realtime => t,
        }
    }

    fn runnable(&mut self, now: Instant) -> Option<u64> {
        match self.params.clock {
            ClockMode::Lockstep => {
                let t = self.player.next_tick();
                let limit = self.grant.min(self.run_ticks());
                let ready = match self.over_channels() {
                    true => self.player.next_tick() == t && !(0..self.inbound.len()).any(|i| self.frame_due(i, t)),
                    false => self.player.ready_for(t),
                };
                (t < limit && ready).then_some(t)
            }
            ClockMode::Realtime => {
                let next = self.player.next_tick();
                let latest = self.clock.latest_due(now, self.run_ticks()).filter(|&l| l >= next)?;
                // A player behind its clock runs every tick it missed, late; a restarted one, or
                // one whose coordinator was gone, goes on from the clock's tick (see `tick`).
                let k = if self.clock.take_skip() || self.restarted { latest } else { next };
                self.telemetry.tick_started(k, now, self.clock.due(k).unwrap_or(now));
                Some(k)
            }
        }
    }

    fn arrival(&self, now: Instant) -> Arrival {
        match self.params.clock {
            ClockMode::Lockstep => Arrival::Sampled,
            ClockMode::Realtime => Arrival::At(self.telemetry.sim_now(now, &self.player.config().sampling, self.params.time_scale)),
        }
    }

    fn tick(&mut self, k: u64, now: Instant) -> Result<(), PlayerError> {
        // Real time goes on while this player is down, or while its coordinator restarts: the
        // ticks it missed are skipped.
        if self.params.clock == ClockMode::Realtime && k > self.player.next_tick() {
            // The first row is the audit's proof of the initial state: a first grant that came
            // late (a coordinator killed before it arrived) runs tick 0 late, never skips it. A
            // restarted process may hold a rebuilt state, not the initial one: it skips.
            if self.player.next_tick() == 0 && !self.restarted {
                self.tick(0, now)?;
            }
            tracing::warn!(k, expected = self.player.next_tick(), restarted = self.restarted, "real time: skipping the ticks missed");
            self.player.skip_to(k);
            self.inbound.iter_mut().for_each(|b| b.unaligned = true);
        }
        self.restarted = false;
        let t = self.player.config().sampling.time(k);
        let out = self.player.on_tick(k, t)?;
        let data = OutItem {
            k: out.stream_k,
            kind: OutKind::Data { payload_bits: out.payload_bits as u64 },
            bytes: out.frame.into(),
            state: Arc::new(out.before_refresh.clone().unwrap_or_else(|| self.player.own_state())),
        };
        let frame_len = data.bytes.len() as u64;
        self.telemetry.own_moved(self.id, &data.state);
        let refresh = out.refresh.map(|after| {
            tracing::warn!(k, "sustained saturation: refreshing every decoder at full precision");
            self.telemetry.own_moved(self.id, &after);
            self.state_item(out.stream_k + 1, Control::Refresh, after)
        });
        self.telemetry.row(k, &self.player, frame_len, now);
        if self.params.clock == ClockMode::Realtime {
            // The owner's digests go out before its frames: a frame that reached a neighbour has
            // its owner's digest in the kernel's buffers even if this process dies right after,
            // so no check of it is left unverifiable.
            if let Some(b) = self.telemetry.flush(now, self.done()) {
                self.out.push_back(Output::Report(ToCoordinator::Batch(Box::new(b))));
            }
        }
        self.out.push_back(Output::Send { to: None, item: data });
        if let Some(item) = refresh {
            self.out.push_back(Output::Send { to: None, item });
        }
        self.out.push_back(Output::Ticked);
        Ok(())
    }

    /// Once the last tick ran, end every link's stream.
    fn maybe_end(&mut self, now: Instant) {
        let Some(ticks) = self.finish else { return };
        let all_ran = match self.params.clock {
            ClockMode::Lockstep => self.player.next_tick() >= ticks,
            // Every tick due ran: once the Finish came, every tick of the run.
            ClockMode::Realtime => self.clock.latest_due(now, ticks).is_none_or(|l| l < self.player.next_tick()),
        };
        if all_ran && !self.ended_links {
            self.ended_links = true;
            self.out.push_back(Output::EndLinks);
        }
    }

    /// The last telemetry, the final state at the end of the run, and what the core counted.
    pub fn close(&mut self, now: Instant) -> Closing {
        let ticks = self.finish.unwrap_or_else(|| self.player.next_tick());
        // Real time: ticks this player never ran (it came back after them) are skipped, as in
        // `tick`; integrating them with the consensus drive of its last tick would move x^i far
        // off along a drive nobody sent.
        if self.params.clock == ClockMode::Realtime && self.player.next_tick() < ticks {
            tracing::warn!(
                missed = ticks - self.player.next_tick(),
                "real time: the run ended before this player ran its last ticks; skipped"
            );
            self.player.skip_to(ticks);
        }
        self.player.advance_to(self.player.config().sampling.time(ticks));
        let run_end = self.player.config().sampling.end();
        let batch = self.telemetry.flush(now, self.done());
        let own = self.player.own_digest();
        let copies = self.player.copy_digests().into_iter().map(|(j, next_k, digest)| (j, CopyDigest { next_k, digest })).collect();
        Closing {
            batch,
            own: CopyDigest { next_k: own.0, digest: own.1 },
            copies,
            recv: self
                .inbound
                .iter_mut()
                .map(|l| LinkStats { channel: l.channel.as_mut().map(|m| m.finish(run_end)), ..l.stats.clone() })
                .collect(),
            overruns: self.telemetry.overruns,
            tick_span_s: self.telemetry.tick_span().as_secs_f64(),
            ticks_processed: self.telemetry.ticks_processed,
        }
    }
}

/// What the core knows at the end, for the final report.
pub struct Closing {
    pub batch: Option<Batch>,
    pub own: CopyDigest,
    pub copies: Vec<(PlayerId, CopyDigest)>,
    /// Receive-side counters per link, in neighbour order.
    pub recv: Vec<LinkStats>,
    pub overruns: u64,
    pub tick_span_s: f64,
    pub ticks_processed: u64,
}
