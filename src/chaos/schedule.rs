//! Random fault schedules from a seed, in the manner of Jepsen's nemesis: 1 to 6 faults that
//! overlap in time, of every kind, with kills that go for neighbours, for a player again, and for
//! the coordinator. Pure: the same seed gives the same schedules.

use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;

/// One generated fault, as the `[[faults]]` entry that `--set` takes.
#[derive(Debug, Clone, PartialEq)]
pub enum Nemesis {
    Kill { at: u64, player: PlayerId, down: f64 },
    KillCoordinator { at: u64, down: f64 },
    Pause { at: u64, player: PlayerId, lasting: f64 },
    Partition { at: u64, link: (PlayerId, PlayerId), lasting: f64 },
    Delay { at: u64, link: (PlayerId, PlayerId), lasting: f64, ms: f64 },
    Garbage { at: u64, player: PlayerId, connections: u32, seed: u64 },
    OsPartition { at: u64, link: (PlayerId, PlayerId), lasting: f64 },
}

impl Nemesis {
    /// The TOML inline table of this fault.
    pub fn toml(&self) -> String {
        let link = |(i, j): (PlayerId, PlayerId)| format!("[{i},{j}]");
        match *self {
            Self::Kill { at, player, down } => format!("{{at={at},kind=\"kill\",target={player},duration={down}}}"),
            Self::KillCoordinator { at, down } => format!("{{at={at},kind=\"kill\",target=\"coordinator\",duration={down}}}"),
            Self::Pause { at, player, lasting } => format!("{{at={at},kind=\"pause\",target={player},duration={lasting}}}"),
            Self::Partition { at, link: l, lasting } => format!("{{at={at},kind=\"partition\",target={},duration={lasting}}}", link(l)),
            Self::Delay { at, link: l, lasting, ms } => format!("{{at={at},kind=\"delay\",target={},duration={lasting},ms={ms}}}", link(l)),
            Self::Garbage { at, player, connections, seed } => {
                format!("{{at={at},kind=\"garbage\",target={player},connections={connections},seed={seed}}}")
            }
            Self::OsPartition { at, link: l, lasting } => {
                format!("{{at={at},kind=\"os-partition\",target={},duration={lasting}}}", link(l))
            }
        }
    }

    pub fn is_player_kill(&self) -> bool {
        matches!(self, Self::Kill { .. })
    }
}

/// What a schedule may contain.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub ticks: u64,
    /// Kernel-level cuts need root and network namespaces.
    pub os_partitions: bool,
    /// Durations are simulated seconds; this keeps their wall time short at any time-scale.
    pub period: f64,
}

/// A schedule: its faults, sorted by tick, and whether the players keep checkpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    pub seed: u64,
    pub faults: Vec<Nemesis>,
    pub checkpoint: bool,
}

impl Schedule {
    /// The value of `--set faults=[...]`.
    pub fn set(&self) -> String {
        format!("faults=[{}]", self.faults.iter().map(Nemesis::toml).collect::<Vec<_>>().join(","))
    }

    pub fn describe(&self) -> String {
        let kinds: Vec<String> = self.faults.iter().map(short).collect();
        kinds.join(" ")
    }
}

fn short(f: &Nemesis) -> String {
    match f {
        Nemesis::Kill { at, player, .. } => format!("kill{player}@{at}"),
        Nemesis::KillCoordinator { at, .. } => format!("killC@{at}"),
        Nemesis::Pause { at, player, .. } => format!("pause{player}@{at}"),
        Nemesis::Partition { at, link, .. } => format!("cut{}-{}@{at}", link.0, link.1),
        Nemesis::Delay { at, link, .. } => format!("delay{}-{}@{at}", link.0, link.1),
        Nemesis::Garbage { at, player, .. } => format!("garbage{player}@{at}"),
        Nemesis::OsPartition { at, link, .. } => format!("oscut{}-{}@{at}", link.0, link.1),
    }
}

struct Draw<'a> {
    rng: SplitMix64,
    graph: &'a Graph,
}

impl Draw<'_> {
    fn below(&mut self, n: u64) -> u64 {
        self.rng.next_u64() % n.max(1)
    }

    fn player(&mut self) -> PlayerId {
        PlayerId::from_index(self.below(self.graph.players() as u64) as usize)
    }

    fn neighbour(&mut self, p: PlayerId) -> PlayerId {
        let n = self.graph.neighbors(p.index());
        PlayerId::from_index(n[self.below(n.len() as u64) as usize].0)
    }

    fn link(&mut self) -> (PlayerId, PlayerId) {
        let p = self.player();
        let q = self.neighbour(p);
        (p.min(q), p.max(q))
    }

    /// Simulated seconds in [lo, hi) periods, rounded to a millisecond.
    fn span(&mut self, period: f64, lo: f64, hi: f64) -> f64 {
        ((lo + (hi - lo) * self.rng.next_f64()) * period * 1000.0).round().max(1.0) / 1000.0
    }
}

/// The schedule number `index` of a campaign seeded with `seed`.
pub fn generate(seed: u64, index: u64, graph: &Graph, lim: Limits) -> Schedule {
    let s = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut d = Draw { rng: SplitMix64::new(s), graph };
    let n = 1 + d.below(6) as usize;
    // Faults cluster around one moment so they overlap, early enough that the dynamics have
    // the rest of the run to converge again (a lost state starts over from its initial estimate).
    let centre = lim.ticks / 10 + d.below(lim.ticks / 4);
    let mut faults: Vec<Nemesis> = Vec::new();
    let kinds = if lim.os_partitions { 9 } else { 8 };
    for _ in 0..n {
        let at = (centre + d.below(12)).min(lim.ticks - 1);
        let p = lim.period;
        let last_kill = faults.iter().rev().find_map(|f| if let Nemesis::Kill { player, .. } = f { Some(*player) } else { None });
        let f = match d.below(kinds) {
            0 => Nemesis::Kill { at, player: d.player(), down: d.span(p, 1.0, 5.0) },
            // A neighbour of the last player killed, or the same player again.
            1 => {
                let player = match last_kill {
                    Some(k) => d.neighbour(k),
                    None => d.player(),
                };
                Nemesis::Kill { at, player, down: d.span(p, 1.0, 5.0) }
            }
            2 => Nemesis::Kill { at, player: last_kill.unwrap_or_else(|| d.player()), down: d.span(p, 0.5, 3.0) },
            3 => Nemesis::KillCoordinator { at, down: d.span(p, 1.0, 5.0) },
            4 => Nemesis::Pause { at, player: d.player(), lasting: d.span(p, 1.0, 5.0) },
            5 => Nemesis::Partition { at, link: d.link(), lasting: d.span(p, 1.0, 8.0) },
            6 => Nemesis::Delay { at, link: d.link(), lasting: d.span(p, 1.0, 8.0), ms: (d.span(p, 0.05, 0.5) * 1000.0).max(1.0) },
            7 => Nemesis::Garbage { at, player: d.player(), connections: 5 + d.below(20) as u32, seed: d.rng.next_u64() >> 12 },
            _ => Nemesis::OsPartition { at, link: d.link(), lasting: d.span(p, 1.0, 8.0) },
        };
        faults.push(f);
    }
    faults.sort_by_key(at);
    Schedule { seed: s, faults, checkpoint: d.below(2) == 0 }
}

fn at(f: &Nemesis) -> u64 {
    match *f {
        Nemesis::Kill { at, .. }
        | Nemesis::KillCoordinator { at, .. }
        | Nemesis::Pause { at, .. }
        | Nemesis::Partition { at, .. }
        | Nemesis::Delay { at, .. }
        | Nemesis::Garbage { at, .. }
        | Nemesis::OsPartition { at, .. } => at,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_are_seeded_valid_and_cover_every_kind() {
        let g = Graph::ring(5).unwrap();
        let lim = Limits { ticks: 400, os_partitions: true, period: 0.1 };
        assert_eq!(generate(1, 3, &g, lim), generate(1, 3, &g, lim), "the same seed gives the same schedule");
        let all: Vec<Schedule> = (0..200).map(|i| generate(1, i, &g, lim)).collect();
        let mut seen = std::collections::HashSet::new();
        for s in &all {
            assert!((1..=6).contains(&s.faults.len()));
            for f in &s.faults {
                seen.insert(std::mem::discriminant(f));
                assert!(at(f) < 400);
            }
            // Every fault parses back as a scenario fault.
            let sc = crate::scenario::Scenario::load(None, &[s.set()]);
            assert!(sc.is_ok(), "{}: {:?}", s.set(), sc.err());
        }
        assert_eq!(seen.len(), 7, "every kind of fault appears in 200 schedules");
    }
}
