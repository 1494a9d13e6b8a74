//! Why a player refuses an input or cannot be built.

use thiserror::Error;

use crate::core::codec::DecodeError;
use crate::core::exact::ExactError;
use crate::core::id::PlayerId;

/// Why a player refused an input or could not be built.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PlayerError {
    /// A frame, resync or rebuild named a sender that is not one of this player's neighbours.
    #[error("player {me}: frame from {from}, which is not a neighbour")]
    UnknownPeer {
        /// The refusing player.
        me: PlayerId,
        /// The sender named.
        from: PlayerId,
    },
    /// A frame did not decode; the player's state is unchanged.
    #[error("player {me}: bad frame k = {k} from player {from}: {source}")]
    Decode {
        /// The refusing player.
        me: PlayerId,
        /// The neighbour whose stream it was in.
        from: PlayerId,
        /// The stream position the frame was taken for.
        k: u64,
        /// What the codec found wrong.
        source: DecodeError,
    },
    /// A stream state (resync or rebuild) whose x_hat has the wrong length.
    #[error("player {me}: state from {from} has {got} values, expected {need}")]
    Resync {
        /// The refusing player.
        me: PlayerId,
        /// Whose stream the state is of (`me` for the player's own stream).
        from: PlayerId,
        /// Values the state carried.
        got: usize,
        /// Values expected: n, the length of x.
        need: usize,
    },
    /// [`Player::on_tick`](super::Player::on_tick) was asked for a tick other than the next one.
    #[error("player {me}: tick {got} out of order (expected {expected})")]
    TickOrder {
        /// The refusing player.
        me: PlayerId,
        /// The next tick, the only one it runs.
        expected: u64,
        /// The tick asked for.
        got: u64,
    },
    /// A stream state at a position no run of these ticks reaches ([`Sampling::max_position`](crate::core::sampling::Sampling::max_position)).
    #[error("player {me}: state from {from} at stream position {k}, past any this run reaches ({max})")]
    Position {
        /// The refusing player.
        me: PlayerId,
        /// Whose stream the state is of.
        from: PlayerId,
        /// The position it claimed.
        k: u64,
        /// The furthest position this run reaches.
        max: u64,
    },
    /// A control message that no coordinator of this run sends.
    #[error("player {me}: control message refused: {what}")]
    BadControl {
        /// The refusing player.
        me: PlayerId,
        /// What was wrong with it.
        what: String,
    },
    /// [`Stepping::Exact`](super::Stepping::Exact) cannot integrate this player's game.
    #[error("player {me}: {source}")]
    Stepping {
        /// The refusing player.
        me: PlayerId,
        /// Why the exact step was refused.
        source: ExactError,
    },
}
