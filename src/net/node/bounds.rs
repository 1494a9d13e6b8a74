//! What a control message may name in this run. A tick or an end past the run would integrate for
//! as long as it says, and a wall duration past the run would overflow a deadline: a coordinator
//! of this run never sends them, so they are refused before they touch anything.

use std::time::Duration;

use crate::net::proto::{LinkFault, ToPlayer};

/// The longest peer address a PeerMoved may carry, or a player advertise (a host name and a port).
pub(super) const MAX_ADDR: usize = 256;

/// Why `msg` fits no run of `ticks` ticks lasting `wall_s` wall seconds, if it does not.
pub(super) fn refused(msg: &ToPlayer, ticks: u64, wall_s: f64) -> Option<String> {
    let too_long = |d: &Duration| d.as_secs_f64() > wall_s + 1.0;
    Some(match msg {
        ToPlayer::Clock { k, until, .. } if *k >= ticks || *until > ticks => {
            format!("a clock set at tick {k} up to {until} in a run of {ticks} ticks")
        }
        ToPlayer::Clock { due_in: d, .. } if too_long(d) => {
            format!("a tick due in {d:?}, later than the run's {wall_s:.3} wall seconds")
        }
        ToPlayer::Finish { ticks: t } if *t != ticks => format!("finish after {t} ticks in a run of {ticks}"),
        ToPlayer::LinkFault { fault: LinkFault::Cut { lasting }, .. }
        | ToPlayer::LinkFault { fault: LinkFault::Delay { lasting, .. }, .. }
            if too_long(lasting) =>
        {
            format!("a link fault of {lasting:?}, longer than the run's {wall_s:.3} wall seconds")
        }
        ToPlayer::LinkFault { fault: LinkFault::Delay { hold, .. }, .. } if too_long(hold) => {
            format!("a delay of {hold:?}, longer than the run's {wall_s:.3} wall seconds")
        }
        ToPlayer::PeerMoved { addr, .. } if addr.len() > MAX_ADDR => format!("a peer address of {} bytes", addr.len()),
        _ => return None,
    })
}
