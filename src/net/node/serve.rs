//! The player's event loop: it feeds the core control messages, link events and the time, and
//! carries out what the core asks: items to the links, telemetry to the coordinator.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::Instant;

use super::machine::{NodeCore, Output};
use super::{final_report, register, Links, NodeError};
use crate::core::id::PlayerId;
use crate::net::link::{LinkCmd, LinkEvent};
use crate::net::proto::{Checkpoint, ClockMode, FinalReport, RunParams, ToCoordinator, ToPlayer};
use crate::net::timeouts;
use crate::net::transport::{TransportError, Writer};
use crate::player::PlayerError;

/// Real time: wake the core this often when nothing happens, so telemetry goes out on time.
const IDLE_WAKE: Duration = Duration::from_millis(20);

pub(super) struct Shell {
    pub(super) id: PlayerId,
    pub(super) ctl_out: Writer,
    pub(super) links: Links,
    pub(super) checkpoint: Option<PathBuf>,
    pub(super) params: RunParams,
}

impl Shell {
    fn setup(&self, e: impl std::fmt::Display) -> NodeError {
        NodeError::Setup { id: self.id, msg: e.to_string() }
    }

    /// Runs until the core has ended its links and applied everything its neighbours sent.
    pub(super) async fn serve(
        &mut self,
        core: &mut NodeCore,
        ctl: &mut mpsc::UnboundedReceiver<Result<ToPlayer, TransportError>>,
    ) -> Result<(), NodeError> {
        let id = self.id;
        let mut drain_until: Option<Instant> = None;
        loop {
            self.flush(core).await?;
            if core.finished() {
                return Ok(());
            }
            if drain_until.is_none() && core.ending() {
                drain_until = Some(Instant::now() + timeouts::DRAIN);
            }
            core.idle(Instant::now());
            let wake = (self.params.clock == ClockMode::Realtime || drain_until.is_some()).then(|| Instant::now() + IDLE_WAKE);
            tokio::select! {
                m = ctl.recv() => {
                    let m = m.unwrap_or(Err(TransportError::Closed)).map_err(|source| NodeError::Control { id, source })?;
                    core.control(m, Instant::now()).map_err(|e| self.setup(e))?;
                }
                ev = self.links.events.recv() => match ev {
                    Some(ev) => self.on_link(core, ev).map_err(|e| self.setup(e))?,
                    None => return Err(self.setup("all links ended")),
                },
                _ = tokio::time::sleep_until(wake.unwrap_or_else(Instant::now)), if wake.is_some() => {
                    core.wake(Instant::now()).map_err(|e| self.setup(e))?;
                }
            }
            if drain_until.is_some_and(|d| Instant::now() > d) {
                return Err(self.setup(format!("neighbours' streams did not end within {:?} of the run's end", timeouts::DRAIN)));
            }
        }
    }

    pub(super) fn on_link(&mut self, core: &mut NodeCore, ev: LinkEvent) -> Result<(), PlayerError> {
        let now = Instant::now();
        match ev {
            LinkEvent::Item { peer, item } => core.item(peer, item, now)?,
            LinkEvent::Ended { peer } => core.ended(peer, now)?,
            LinkEvent::Up { peer } => tracing::info!(%peer, "link up"),
            LinkEvent::Down { peer, reason } => tracing::warn!(%peer, %reason, "link down"),
            LinkEvent::Tampered { peer, k } => tracing::error!(%peer, k, "tampered stream: link dropped, the copy will be resynchronised"),
        }
        Ok(())
    }

    fn link(&self, peer: PlayerId) -> Option<&crate::net::link::LinkHandles> {
        self.links.handles.iter().find(|(p, _)| *p == peer).map(|(_, h)| h)
    }

    /// Carries out everything the core asked for.
    async fn flush(&mut self, core: &mut NodeCore) -> Result<(), NodeError> {
        self.links.need.store(core.next_tick(), Ordering::Relaxed);
        while let Some(o) = core.pop() {
            match o {
                Output::Send { to: None, item } => {
                    for (_, h) in &self.links.handles {
                        let _ = h.cmds.send(LinkCmd::Send(item.clone()));
                    }
                }
                Output::Send { to: Some(peer), item } => {
                    if let Some(h) = self.link(peer) {
                        let _ = h.cmds.send(LinkCmd::Send(item));
                    }
                }
                Output::Link { peer, cmd } => {
                    if let Some(h) = self.link(peer) {
                        let _ = h.cmds.send(cmd);
                    }
                }
                Output::EndLinks => {
                    for (_, h) in &self.links.handles {
                        let _ = h.cmds.send(LinkCmd::Finish);
                    }
                }
                Output::Ticked => self.checkpoint(core),
                Output::Report(mut msg) => {
                    if let ToCoordinator::Batch(b) = &mut msg {
                        b.overhead_bytes = self.overhead();
                    }
                    self.ctl_out.send(&msg).await.map_err(|source| NodeError::Control { id: self.id, source })?;
                }
            }
        }
        Ok(())
    }

    /// Handshake, replay and control bytes per link so far.
    fn overhead(&self) -> Vec<u64> {
        self.links
            .handles
            .iter()
            .map(|(_, h)| {
                let r = h.report.lock().expect("link stats lock");
                r.handshake_bytes + r.replay_bytes + r.control_bytes.total()
            })
            .collect()
    }

    fn checkpoint(&self, core: &NodeCore) {
        if let Some(dir) = &self.checkpoint {
            let p = core.player();
            let c = Checkpoint { id: self.id, x: p.state().to_vec(), time: p.time(), own: p.own_state() };
            register::write_checkpoint(dir, &c);
        }
    }

    /// The last telemetry, then the links end, and the final report.
    pub(super) async fn close(mut self, core: &mut NodeCore) -> Result<(FinalReport, Writer), NodeError> {
        let closing = core.close(Instant::now());
        if let Some(b) = closing.batch.clone() {
            let mut b = b;
            b.overhead_bytes = self.overhead();
            self.ctl_out.send(&ToCoordinator::Batch(Box::new(b))).await.map_err(|source| NodeError::Control { id: self.id, source })?;
        }
        let telemetry_bytes = self.ctl_out.bytes_written();
        let recv = closing.recv.clone();
        let (links, refusals) = self.links.close(recv).await;
        Ok((final_report(self.id, core, closing, links, &refusals, telemetry_bytes), self.ctl_out))
    }
}
