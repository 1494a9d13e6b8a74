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

mod recovery;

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
    /// Real time: ticks that came, in order.
    due: VecDeque<u64>,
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
            due: VecDeque::new(),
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

    /// When real-time telemetry is next due to go out even if nothing else happens (call
    /// [`NodeCore::wake`] then).
    pub fn poll_timeout(&self) -> Option<Instant> {
        self.telemetry.next_flush(self.done())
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
            // A tick already run (sent again by a coordinator that resumed) is ignored.
            ToPlayer::Tick { k } if k >= self.player.next_tick() => self.due.push_back(k),
            ToPlayer::Tick { .. } => {}
            ToPlayer::Finish { ticks } => self.finish = Some(ticks),
            ToPlayer::ShareState { stream } => self.share_state(stream),
            ToPlayer::Repair { peer } if self.slot(peer).is_some() => {
                let s = self.player.own_state();
                tracing::warn!(%peer, next_k = s.next_k, "ordered to repair a neighbour's copy at full precision");
                let item = self.state_item(s.next_k, Control::Repair, s);
                self.out.push_back(Output::Send { to: Some(peer), item });
            }
            ToPlayer::Probe { seq } => {
                let t = self.player.next_tick();
                let waiting_on = self.peers.iter().copied().filter(|&j| self.player.peer_next_k(j).is_some_and(|n| n < t)).collect();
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
            let mut moved = false;
            for i in 0..self.inbound.len() {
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
        self.maybe_end();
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
            ClockMode::Lockstep => self.peers.iter().filter_map(|&j| self.player.peer_next_k(j)).fold(t, u64::min),
            ClockMode::Realtime => t,
        }
    }

    fn runnable(&mut self, now: Instant) -> Option<u64> {
        match self.params.clock {
            ClockMode::Lockstep => {
                let t = self.player.next_tick();
                let limit = self.grant.min(self.run_ticks());
                (t < limit && self.player.ready_for(t)).then_some(t)
            }
            ClockMode::Realtime => {
                let next = self.player.next_tick();
                let k = std::iter::from_fn(|| self.due.pop_front()).find(|&k| k >= next)?;
                self.telemetry.tick_started(k, now, self.player.config().sampling.period / self.params.time_scale);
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

    fn apply(&mut self, i: usize, item: Item, now: Instant) {
        let peer = self.peers[i];
        let at = self.arrival(now);
        let expected = self.player.peer_next_k(peer).unwrap_or(0);
        let tick = self.player.next_tick();
        match item {
            Item::Data { .. } if self.inbound[i].distrusted => return,
            Item::Data { k, bytes } => {
                let st = &mut self.inbound[i].stats;
                if k != expected {
                    if k < expected {
                        st.frames_duplicated += 1
                    } else {
                        st.frames_out_of_order += 1
                    }
                    tracing::error!(%peer, k, expected, "frame out of stream order dropped");
                    return;
                }
                if let Err(e) = self.player.on_frame(peer, &bytes, at) {
                    // Changed on the way: the link starts over from its last verified tag with a
                    // resync, and the frames until then are not trusted (nor counted).
                    self.decode_errors += 1;
                    tracing::error!("{e}: the link resumes from its last verified tag");
                    self.tampered(peer);
                    self.out.push_back(Output::Link { peer, cmd: LinkCmd::Distrust });
                    return;
                }
                let st = &mut self.inbound[i].stats;
                st.frames_applied += 1;
                let late = tick.saturating_sub(1).saturating_sub(k);
                st.lateness_ticks[lateness_bucket(late)] += 1;
                if !self.inbound[i].unaligned && late > 0 {
                    self.telemetry.late_frames = self.telemetry.late_frames.saturating_add(1);
                }
                self.inbound[i].remember(k, Applied::Frame);
            }
            Item::State { kind, state } => {
                self.inbound[i].distrusted = false;
                self.inbound[i].handed_unproven = false;
                self.inbound[i].unaligned = true;
                if kind == Control::Refresh {
                    self.refresh_from_now(peer, "a neighbour refreshed");
                }
                let next_k = state.next_k;
                if let Err(e) = self.player.resync_peer(peer, state, at) {
                    tracing::error!("{e}");
                    return;
                }
                if next_k < expected {
                    self.inbound[i].set_back(next_k);
                    self.inbound[i].proven_to = self.inbound[i].proven_to.min(next_k);
                    tracing::warn!(%peer, next_k, expected, "copy set back to the owner's rebuilt stream");
                    self.telemetry.copy_set_back(peer, next_k);
                    self.out.push_back(Output::Report(ToCoordinator::CopyReset { owner: peer, from: next_k }));
                }
                let jumped = if kind == Control::Resync { next_k.saturating_sub(expected) } else { 0 };
                let st = &mut self.inbound[i].stats;
                *st.states_applied.of(kind) += 1;
                st.superseded_by_resync += jumped;
                self.inbound[i].remember(expected, Applied::State { kind, jumped });
                tracing::info!(%peer, next_k, kind = kind.name(), "decoder set at full precision");
            }
            Item::Tag { .. } | Item::End { .. } => return,
        }
        let telemetry = &self.telemetry;
        if let Some((k, Some(d))) = self.player.peer_digest(peer, |k| telemetry.audits(k)) {
            self.telemetry.copy_moved(peer, k, d);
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
    fn maybe_end(&mut self) {
        let Some(ticks) = self.finish else { return };
        let all_ran = match self.params.clock {
            ClockMode::Lockstep => self.player.next_tick() >= ticks,
            ClockMode::Realtime => self.due.is_empty(),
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
        let batch = self.telemetry.flush(now, self.done());
        let own = self.player.own_digest();
        let copies = self.player.copy_digests().into_iter().map(|(j, next_k, digest)| (j, CopyDigest { next_k, digest })).collect();
        Closing {
            batch,
            own: CopyDigest { next_k: own.0, digest: own.1 },
            copies,
            recv: self.inbound.iter().map(|l| l.stats.clone()).collect(),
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
