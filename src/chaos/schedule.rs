//! Random fault schedules from a seed, in the manner of Jepsen's nemesis: 1 to 6 faults that
//! overlap in time, of every kind, with kills that go for neighbours, for a player again, and for
//! the coordinator. They cluster at the run's start (tick 0), its middle, or its last ticks,
//! where one in eight schedules has a fault that outlasts the run (the scenario must refuse it
//! up front). A schedule also draws its real-time time-scale from the campaign's list (some
//! faster than the machine holds), and may stop the coordinator's process from outside.
//! Pure: the same seed gives the same schedules.

use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;
use crate::scenario::faults::CheckpointDamage;

/// One generated fault, as the `[[faults]]` entry that `--set` takes.
#[derive(Debug, Clone, PartialEq)]
pub enum Nemesis {
    /// `damage`: the launcher damages its checkpoint before the restart (with --checkpoint).
    Kill {
        at: u64,
        player: PlayerId,
        down: f64,
        damage: Option<CheckpointDamage>,
    },
    KillCoordinator {
        at: u64,
        down: f64,
    },
    Pause {
        at: u64,
        player: PlayerId,
        lasting: f64,
    },
    Partition {
        at: u64,
        link: (PlayerId, PlayerId),
        lasting: f64,
    },
    Delay {
        at: u64,
        link: (PlayerId, PlayerId),
        lasting: f64,
        ms: f64,
    },
    Garbage {
        at: u64,
        player: PlayerId,
        connections: u32,
        seed: u64,
    },
    OsPartition {
        at: u64,
        link: (PlayerId, PlayerId),
        lasting: f64,
    },
}

impl Nemesis {
    /// The TOML inline table of this fault.
    pub fn toml(&self) -> String {
        let link = |(i, j): (PlayerId, PlayerId)| format!("[{i},{j}]");
        match *self {
            Self::Kill { at, player, down, damage: None } => format!("{{at={at},kind=\"kill\",target={player},duration={down}}}"),
            Self::Kill { at, player, down, damage: Some(d) } => {
                format!("{{at={at},kind=\"kill\",target={player},duration={down},checkpoint=\"{}\"}}", d.name())
            }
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

    /// A kill that damages the player's checkpoint: it can only be rebuilt from its neighbours.
    pub fn damages_checkpoint(&self) -> bool {
        matches!(self, Self::Kill { damage: Some(_), .. })
    }
}

/// What a schedule may contain.
#[derive(Debug, Clone, Copy)]
pub struct Limits<'a> {
    pub ticks: u64,
    /// Kernel-level cuts need root and network namespaces.
    pub os_partitions: bool,
    /// Durations are simulated seconds; this keeps their wall time short at any time-scale.
    pub period: f64,
    /// The real-time time-scales to draw from.
    pub time_scales: &'a [f64],
}

/// Where in the run a schedule's faults cluster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// From tick 0, before any frame.
    Start,
    Middle,
    /// The last ticks: every fault ends by the last tick, or one outlasts it.
    End,
}

/// A SIGSTOP of the coordinator's process, `after` the run's clock started, for `lasting`;
/// the campaign sends it from outside, as an operator's or a scheduler's stop would come.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stop {
    pub after: std::time::Duration,
    pub lasting: std::time::Duration,
}

/// A schedule: its faults, sorted by tick, and whether the players keep checkpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    pub seed: u64,
    pub faults: Vec<Nemesis>,
    pub checkpoint: bool,
    pub placement: Placement,
    /// A fault reaches past the last tick: the run must be refused before it starts.
    pub outlasts: bool,
    pub time_scale: f64,
    pub stop: Option<Stop>,
}

impl Schedule {
    /// The value of `--set faults=[...]`.
    pub fn set(&self) -> String {
        format!("faults=[{}]", self.faults.iter().map(Nemesis::toml).collect::<Vec<_>>().join(","))
    }

    pub fn describe(&self) -> String {
        let mut kinds: Vec<String> = self.faults.iter().map(short).collect();
        if let Some(s) = self.stop {
            kinds.push(format!("stopC{:.1}s", s.lasting.as_secs_f64()));
        }
        if self.outlasts {
            kinds.push("(outlasts)".into());
        }
        kinds.join(" ")
    }
}

/// The short name of one fault, as the campaign's table shows it.
pub fn describe_one(f: &Nemesis) -> String {
    short(f)
}

fn short(f: &Nemesis) -> String {
    match f {
        Nemesis::Kill { at, player, damage: Some(d), .. } => format!("kill{player}@{at}+{}", d.name()),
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
    // Faults cluster around one moment so they overlap: at the start, early enough in the
    // middle that the dynamics have the rest of the run to converge again, or at the end.
    let placement = match d.below(4) {
        0 => Placement::Start,
        // The last ticks need room: 40 ticks of cluster, and a period of 2 ms for a delay's
        // millisecond length and hold.
        1 if lim.ticks >= 60 && lim.period >= 0.002 => Placement::End,
        _ => Placement::Middle,
    };
    let last = lim.ticks.saturating_sub(1);
    let centre = match placement {
        Placement::Start => 0,
        Placement::Middle => lim.ticks / 10 + d.below(lim.ticks / 4),
        Placement::End => last.saturating_sub(16 + d.below(24)),
    };
    let mut faults: Vec<Nemesis> = Vec::new();
    let kinds = if lim.os_partitions { 9 } else { 8 };
    for _ in 0..n {
        let at = (centre + d.below(12)).min(last.saturating_sub(1));
        let f = nemesis(&mut d, &faults, at, kinds, lim.period);
        faults.push(fit(f, (last - at) as f64 * lim.period));
    }
    faults.sort_by_key(Nemesis::at);
    let outlasts = placement == Placement::End && d.below(2) == 0 && outlast(&mut faults, last, lim.period);
    let time_scale = lim.time_scales[d.below(lim.time_scales.len() as u64) as usize];
    let stop = (d.below(6) == 0).then(|| Stop {
        after: std::time::Duration::from_millis(d.below(400)),
        lasting: std::time::Duration::from_millis(700 + d.below(1800)),
    });
    let checkpoint = d.below(2) == 0;
    // With checkpoints, one kill in three damages the one it will restart from.
    for f in faults.iter_mut().filter(|_| checkpoint) {
        if let Nemesis::Kill { damage, .. } = f {
            *damage = (d.below(3) == 0).then(|| CheckpointDamage::ALL[d.below(4) as usize]);
        }
    }
    Schedule { seed: s, faults, checkpoint, placement, outlasts, time_scale, stop }
}

fn nemesis(d: &mut Draw, faults: &[Nemesis], at: u64, kinds: u64, p: f64) -> Nemesis {
    let last_kill = faults.iter().rev().find_map(|f| if let Nemesis::Kill { player, .. } = f { Some(*player) } else { None });
    match d.below(kinds) {
        0 => Nemesis::Kill { at, player: d.player(), down: d.span(p, 1.0, 5.0), damage: None },
        // A neighbour of the last player killed, or the same player again.
        1 => {
            let player = match last_kill {
                Some(k) => d.neighbour(k),
                None => d.player(),
            };
            Nemesis::Kill { at, player, down: d.span(p, 1.0, 5.0), damage: None }
        }
        2 => Nemesis::Kill { at, player: last_kill.unwrap_or_else(|| d.player()), down: d.span(p, 0.5, 3.0), damage: None },
        3 => Nemesis::KillCoordinator { at, down: d.span(p, 1.0, 5.0) },
        4 => Nemesis::Pause { at, player: d.player(), lasting: d.span(p, 1.0, 5.0) },
        5 => Nemesis::Partition { at, link: d.link(), lasting: d.span(p, 1.0, 8.0) },
        6 => Nemesis::Delay { at, link: d.link(), lasting: d.span(p, 1.0, 8.0), ms: (d.span(p, 0.05, 0.5) * 1000.0).max(1.0) },
        7 => Nemesis::Garbage { at, player: d.player(), connections: 5 + d.below(20) as u32, seed: d.rng.next_u64() >> 12 },
        _ => Nemesis::OsPartition { at, link: d.link(), lasting: d.span(p, 1.0, 8.0) },
    }
}

/// The simulated seconds a fault reaches from its start (a delay's hold included).
fn reach(f: &Nemesis) -> f64 {
    match *f {
        Nemesis::Kill { down, .. } | Nemesis::KillCoordinator { down, .. } => down,
        Nemesis::Pause { lasting, .. } | Nemesis::Partition { lasting, .. } | Nemesis::OsPartition { lasting, .. } => lasting,
        Nemesis::Delay { lasting, ms, .. } => lasting + ms / 1e3,
        Nemesis::Garbage { .. } => 0.0,
    }
}

/// Shortens a fault to end within `room` simulated seconds (to a millisecond, at least one).
fn fit(mut f: Nemesis, room: f64) -> Nemesis {
    let ms = |v: f64| (v * 1000.0).floor().max(1.0) / 1000.0;
    match &mut f {
        Nemesis::Kill { down: v, .. }
        | Nemesis::KillCoordinator { down: v, .. }
        | Nemesis::Pause { lasting: v, .. }
        | Nemesis::Partition { lasting: v, .. }
        | Nemesis::OsPartition { lasting: v, .. } => *v = ms(v.min(room)),
        Nemesis::Delay { lasting, ms: hold, .. } if *lasting + *hold / 1e3 > room => {
            *lasting = ms(room / 2.0);
            *hold = (room / 2.0 * 1000.0).floor().max(1.0);
        }
        _ => {}
    }
    f
}

/// Makes the first fault with a duration reach one period past the last tick.
fn outlast(faults: &mut [Nemesis], last: u64, period: f64) -> bool {
    let Some(f) = faults.iter_mut().find(|f| !matches!(f, Nemesis::Garbage { .. })) else { return false };
    let past = (last - f.at()) as f64 * period + period - reach(f);
    match f {
        Nemesis::Kill { down: v, .. }
        | Nemesis::KillCoordinator { down: v, .. }
        | Nemesis::Pause { lasting: v, .. }
        | Nemesis::Partition { lasting: v, .. }
        | Nemesis::OsPartition { lasting: v, .. }
        | Nemesis::Delay { lasting: v, .. } => *v = ((*v + past) * 1000.0).ceil() / 1000.0,
        Nemesis::Garbage { .. } => {}
    }
    true
}

impl Nemesis {
    /// The tick the fault starts at.
    pub fn at(&self) -> u64 {
        match *self {
            Self::Kill { at, .. }
            | Self::KillCoordinator { at, .. }
            | Self::Pause { at, .. }
            | Self::Partition { at, .. }
            | Self::Delay { at, .. }
            | Self::Garbage { at, .. }
            | Self::OsPartition { at, .. } => at,
        }
    }

    /// The same fault starting at another tick (a shrinker moves faults earlier).
    pub fn starting_at(mut self, tick: u64) -> Self {
        match &mut self {
            Self::Kill { at, .. }
            | Self::KillCoordinator { at, .. }
            | Self::Pause { at, .. }
            | Self::Partition { at, .. }
            | Self::Delay { at, .. }
            | Self::Garbage { at, .. }
            | Self::OsPartition { at, .. } => *at = tick,
        }
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_are_seeded_valid_and_cover_every_kind_every_placement_and_the_edges() {
        let g = Graph::ring(5).unwrap();
        let scales = [10.0, 1000.0];
        let lim = Limits { ticks: 400, os_partitions: true, period: 0.1, time_scales: &scales };
        assert_eq!(generate(1, 3, &g, lim), generate(1, 3, &g, lim), "the same seed gives the same schedule");
        let all: Vec<Schedule> = (0..200).map(|i| generate(1, i, &g, lim)).collect();
        let mut seen = std::collections::HashSet::new();
        let (mut tick0, mut last_ticks, mut refused, mut stops, mut fast, mut damaged) = (0, 0, 0, 0, 0, 0);
        for s in &all {
            assert!((1..=6).contains(&s.faults.len()));
            for f in &s.faults {
                seen.insert(std::mem::discriminant(f));
                assert!(f.at() < 400);
                tick0 += (f.at() == 0) as u32;
                last_ticks += (f.at() >= 360 && f.at() as f64 * 0.1 + reach(f) >= 39.0) as u32;
            }
            // Every fault parses back as a scenario fault, unless one outlasts the run.
            let sc = crate::scenario::Scenario::load(None, &[s.set()]);
            assert_eq!(sc.is_err(), s.outlasts, "{}: {:?}", s.set(), sc.err());
            if let Err(e) = sc {
                assert!(e.to_string().contains("after the run's last tick"), "{e}");
            }
            refused += s.outlasts as u32;
            stops += s.stop.is_some() as u32;
            fast += (s.time_scale == 1000.0) as u32;
            damaged += s.faults.iter().filter(|f| f.damages_checkpoint()).count() as u32;
            assert!(s.checkpoint || damaged == 0 || !s.faults.iter().any(Nemesis::damages_checkpoint));
        }
        assert_eq!(seen.len(), 7, "every kind of fault appears in 200 schedules");
        assert!(
            tick0 > 10 && last_ticks > 10 && refused > 5 && stops > 10 && fast > 50 && damaged > 10,
            "{tick0} {last_ticks} {refused} {stops} {fast} {damaged}"
        );
    }
}
