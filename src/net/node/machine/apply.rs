//! What an item from a neighbour's stream does to this player's copy of it: a frame decoded
//! in stream order (its lateness counted), a full-precision state that sets the copy.

use tokio::time::Instant;

use crate::net::wire::{Control, Item};

use super::{lateness_bucket, Applied, LinkCmd, NodeCore, Output};
use crate::net::proto::ToCoordinator;

impl NodeCore {
    pub(super) fn apply(&mut self, i: usize, item: Item, now: Instant) {
        let peer = self.peers[i];
        let at = self.channel_arrival(i, &item).unwrap_or_else(|| self.arrival(now));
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
                let over_channel = self.inbound[i].channel.is_some() || self.inbound[i].shaped;
                let st = &mut self.inbound[i].stats;
                st.frames_applied += 1;
                // Over a channel a frame is applied where it arrives: on time by construction
                // (how late the channel made it is the channel's figure).
                let late = if over_channel { 0 } else { tick.saturating_sub(1).saturating_sub(k) };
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
}
