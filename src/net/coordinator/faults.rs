//! What a scheduled fault turns into when its tick comes: commands to both ends of a link, or a
//! process fault for the launcher. Durations become wall time here, once.

use std::time::Duration;

use super::ProcFault;
use crate::core::id::PlayerId;
use crate::net::proto::LinkFault;
use crate::scenario::faults::Fault;

/// One step of carrying a fault out.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Step {
    /// The player is about to be killed: its connection dropping is expected.
    Dying(PlayerId),
    /// To the launcher.
    Process(ProcFault),
    /// To `to`, about its link to `peer`.
    Link { to: PlayerId, peer: PlayerId, fault: LinkFault },
}

/// Simulated time to wall time at `time_scale`; a duration too long for a `Duration` saturates.
pub fn wall(d: Duration, time_scale: f64) -> Duration {
    Duration::try_from_secs_f64(d.as_secs_f64() / time_scale).unwrap_or(Duration::MAX)
}

/// The steps of `f`. `listen` is where the target player accepts links, `neighbour` one of its
/// neighbours (whose identity garbage handshakes claim).
pub(super) fn steps(f: &Fault, time_scale: f64, listen: &str, neighbour: PlayerId, digest: &str) -> Vec<Step> {
    let both =
        |i: PlayerId, j: PlayerId, fault: LinkFault| vec![Step::Link { to: i, peer: j, fault }, Step::Link { to: j, peer: i, fault }];
    match *f {
        Fault::Kill { player, down, checkpoint, .. } => {
            let kill = ProcFault::Kill { id: player, restart_after: wall(down, time_scale), damage: checkpoint };
            vec![Step::Dying(player), Step::Process(kill)]
        }
        Fault::KillCoordinator { down, .. } => vec![Step::Process(ProcFault::KillCoordinator { restart_after: wall(down, time_scale) })],
        Fault::Pause { player, lasting, .. } => vec![Step::Process(ProcFault::Pause { id: player, lasting: wall(lasting, time_scale) })],
        Fault::Garbage { player, connections, seed, .. } => vec![Step::Process(ProcFault::Garbage {
            id: player,
            addr: listen.to_string(),
            digest: digest.to_string(),
            connections,
            seed,
            neighbour,
        })],
        Fault::OsPartition { link, lasting, .. } => {
            vec![Step::Process(ProcFault::OsCut { i: link.0, j: link.1, lasting: wall(lasting, time_scale) })]
        }
        Fault::Partition { link, lasting, .. } => both(link.0, link.1, LinkFault::Cut { lasting: wall(lasting, time_scale) }),
        Fault::Delay { link, lasting, hold, .. } => {
            both(link.0, link.1, LinkFault::Delay { hold: wall(hold, time_scale), lasting: wall(lasting, time_scale) })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::faults::{CheckpointDamage, Edge};

    fn id(n: u32) -> PlayerId {
        PlayerId::from_number(n).unwrap()
    }

    #[test]
    fn a_partition_goes_to_both_ends_in_wall_time() {
        let f = Fault::Partition { at: 5, link: Edge(id(1), id(2)), lasting: Duration::from_secs(2) };
        let s = steps(&f, 10.0, "", id(2), "");
        let cut = LinkFault::Cut { lasting: Duration::from_millis(200) };
        assert_eq!(s, vec![Step::Link { to: id(1), peer: id(2), fault: cut }, Step::Link { to: id(2), peer: id(1), fault: cut }]);
    }

    #[test]
    fn a_kill_marks_the_player_dying_before_the_launcher_acts() {
        let f = Fault::Kill { at: 1, player: id(3), down: Duration::from_secs(1), checkpoint: Some(CheckpointDamage::Stale) };
        let s = steps(&f, 1.0, "", id(2), "");
        assert_eq!(s[0], Step::Dying(id(3)));
        assert!(
            matches!(s[1], Step::Process(ProcFault::Kill { id: i, restart_after, damage: Some(CheckpointDamage::Stale) }) if i == id(3) && restart_after == Duration::from_secs(1)),
            "the launcher learns the damage with the kill: {:?}",
            s[1]
        );
        assert_eq!(wall(Duration::from_secs(1), 1e-300), Duration::MAX, "a huge wall time saturates instead of panicking");
    }
}
