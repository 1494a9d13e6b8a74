//! The receive side of one link as the core sees it: what was delivered and not yet applied, and
//! a short ledger of what was applied, so a stream set back to an older position (its sender was
//! rebuilt) can undo the counts of what never happened.

use std::collections::VecDeque;

use crate::net::proto::LinkStats;
use crate::net::wire::{Control, Item};

/// The receive side of one link, as the core sees it.
#[derive(Debug, Default)]
pub(super) struct Inbound {
    /// Delivered and not yet applied (lockstep holds a frame until its tick).
    pub(super) queue: VecDeque<Item>,
    pub(super) ended: bool,
    pub(super) stats: LinkStats,
    /// The last items applied, with the position each filled, so a stream set back can undo
    /// their counts.
    pub(super) applied: VecDeque<(u64, Applied)>,
    /// Bytes from this link were changed on the way (a tag failed, an item did not parse, a frame
    /// did not decode): its stream is not trusted, its frames are dropped and its copy is shared
    /// as unproven, until the resync the link gets sets the copy again.
    pub(super) distrusted: bool,
    /// The stream's positions no longer run with its sender's ticks (a state item took a
    /// position or jumped, the sender restarted, or this player skipped ticks): how late a
    /// frame is, in ticks, is not known from its position any more.
    pub(super) unaligned: bool,
    /// How far the last tag proved this stream: applied frames past it are the sender's only if
    /// nothing changed them on the way, which a rebuild must not take on trust.
    pub(super) proven_to: u64,
    /// The copy was handed to this restarted player from one found tampered with: shared as
    /// unproven until a state from its owner sets it.
    pub(super) handed_unproven: bool,
    /// Lockstep over a channel: the link's model, and its next position with the arrival of
    /// that frame.
    pub(super) channel: Option<crate::core::channel::StreamModel>,
    pub(super) due: Option<(u64, f64)>,
    /// Real time over a channel: the sender holds frames until they arrive, so how late they
    /// come is the channel's figure, not this player's pace.
    pub(super) shaped: bool,
}

/// What applying one item counted.
#[derive(Debug, Clone, Copy)]
pub(super) enum Applied {
    Frame,
    State { kind: Control, jumped: u64 },
}

/// Items remembered for undoing; a stream is set back by at most what was in flight.
const APPLIED_KEPT: usize = 1024;

impl Inbound {
    pub(super) fn remember(&mut self, position: u64, a: Applied) {
        if self.applied.len() == APPLIED_KEPT {
            self.applied.pop_front();
        }
        self.applied.push_back((position, a));
    }

    /// The stream goes back to position `to`: what was applied from there on never counted, and
    /// a start past it (a copy handed to a restarted player) covers only the positions before.
    pub(super) fn set_back(&mut self, to: u64) {
        self.stats.start_position = self.stats.start_position.min(to);
        while let Some(&(_, a)) = self.applied.back().filter(|(p, _)| *p >= to) {
            self.applied.pop_back();
            match a {
                Applied::Frame => self.stats.frames_applied -= 1,
                Applied::State { kind, jumped } => {
                    *self.stats.states_applied.of(kind) -= 1;
                    self.stats.superseded_by_resync -= jumped;
                }
            }
        }
    }
}

/// [0 or early, 1, 2, 3, 4-7, 8-15, 16+] ticks late.
pub fn lateness_bucket(late: u64) -> usize {
    match late {
        0..=3 => late as usize,
        4..=7 => 4,
        8..=15 => 5,
        _ => 6,
    }
}
