//! A world schedule: the process campaign's faults (the scenario's `[[faults]]`, which the
//! coordinator core carries out), the clock it runs in, and the world's own mischief that no
//! process campaign can aim as precisely: a byte flipped or forged on one link, a link held,
//! the delivery latencies. Drawn from (seed, index) alone, so any schedule is replayed by naming
//! them; a shrinker edits one into a smaller one that still fails.

use std::time::Duration;

use serde::Serialize;

use crate::chaos::schedule::{self as nemesis, Limits, Nemesis, Schedule};
use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;
use crate::net::proto::ClockMode;

/// What only the world can do to a run, at a tick the coordinator reaches.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Mischief {
    /// One bit of the bytes in flight from `from` to `to` flipped: the tag must catch it.
    Flip { at: u64, from: PlayerId, to: PlayerId, seed: u64 },
    /// Bytes a forger wrote into the stream from `from` to `to`.
    Forge { at: u64, from: PlayerId, to: PlayerId, bytes: u32, seed: u64 },
    /// Delivery on the link stops for `lasting` simulated seconds (wall seconds at the run's
    /// time-scale), then everything arrives: TCP under a congested path, nothing lost.
    Hold { at: u64, from: PlayerId, to: PlayerId, lasting: f64 },
}

impl Mischief {
    pub fn at(&self) -> u64 {
        match *self {
            Self::Flip { at, .. } | Self::Forge { at, .. } | Self::Hold { at, .. } => at,
        }
    }

    fn starting_at(mut self, tick: u64) -> Self {
        match &mut self {
            Self::Flip { at, .. } | Self::Forge { at, .. } | Self::Hold { at, .. } => *at = tick,
        }
        self
    }

    fn short(&self) -> String {
        match self {
            Self::Flip { at, from, to, .. } => format!("flip{from}>{to}@{at}"),
            Self::Forge { at, from, to, .. } => format!("forge{from}>{to}@{at}"),
            Self::Hold { at, from, to, .. } => format!("hold{from}>{to}@{at}"),
        }
    }
}

/// One world run's plan.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldSchedule {
    pub index: u64,
    pub clock: ClockMode,
    /// The scenario faults, checkpoints, placement, time-scale and the coordinator's stop.
    pub base: Schedule,
    pub mischief: Vec<Mischief>,
    /// One-way delivery latency on every connection, drawn per chunk in [min, max].
    pub latency: (Duration, Duration),
    /// The world's own RNG: delivery latencies, what a flip hits.
    pub world_seed: u64,
}

impl WorldSchedule {
    /// Schedule `index` of a world campaign seeded with `seed`.
    pub fn generate(seed: u64, index: u64, graph: &Graph, lim: Limits) -> Self {
        let base = nemesis::generate(seed, index, graph, lim);
        let mut rng = SplitMix64::new(base.seed ^ 0xD1B5_4A32_D192_ED03);
        let mut below = |n: u64| rng.next_u64() % n.max(1);
        let clock = if below(2) == 0 { ClockMode::Lockstep } else { ClockMode::Realtime };
        let last = lim.ticks.saturating_sub(2);
        let around = base.faults.first().map_or(lim.ticks / 3, Nemesis::at);
        let mut mischief = Vec::new();
        for _ in 0..below(3) {
            let from = PlayerId::from_index(below(graph.players() as u64) as usize);
            let n = graph.neighbors(from.index());
            let to = PlayerId::from_index(n[below(n.len() as u64) as usize].0);
            let at = (around + below(12)).min(last);
            let seed = below(u64::MAX);
            mischief.push(match below(3) {
                0 => Mischief::Flip { at, from, to, seed },
                1 => Mischief::Forge { at, from, to, bytes: 1 + below(64) as u32, seed },
                _ => Mischief::Hold { at, from, to, lasting: ((1 + below(8)) as f64 * lim.period * 1000.0).round() / 1000.0 },
            });
        }
        mischief.sort_by_key(Mischief::at);
        let lo = Duration::from_micros(20 + below(200));
        let latency = (lo, lo + Duration::from_micros(below(800)));
        Self { index, clock, base, mischief, latency, world_seed: below(u64::MAX) }
    }

    /// The latency the pipes draw from. In real time it is scaled down to at most half a wall
    /// period: the world checks the protocol over links that keep up with the clock. Links
    /// slower than the clock are a channel to model and report (their frames come late, which
    /// the pace counts), not a protocol fault, and a frame's lateness is known only while its
    /// stream's positions run with its sender's ticks.
    pub fn pipe_latency(&self, period: f64) -> (Duration, Duration) {
        let (lo, hi) = self.latency;
        let most = Duration::from_secs_f64(period / self.base.time_scale / 2.0);
        if self.clock == ClockMode::Lockstep || hi <= most {
            return (lo, hi);
        }
        let f = most.as_secs_f64() / hi.as_secs_f64();
        (lo.mul_f64(f), most)
    }

    /// Whether the schedule changes bytes of the data plane on the way.
    pub fn tampers(&self) -> bool {
        self.mischief.iter().any(|m| matches!(m, Mischief::Flip { .. } | Mischief::Forge { .. }))
    }

    /// Every fault of either kind, counted for shrinking.
    pub fn size(&self) -> usize {
        self.base.faults.len() + self.mischief.len() + usize::from(self.base.stop.is_some())
    }

    pub fn describe(&self) -> String {
        let mut d = self.base.describe();
        for m in &self.mischief {
            d += &format!(" {}", m.short());
        }
        d.trim().to_string()
    }

    /// The schedules one step smaller than this one: each with one fault left out, then each
    /// with one fault starting earlier (half-way to tick 0, or one tick). A shrinker keeps the
    /// first that still fails and starts again from it, so it ends at a schedule none of whose
    /// neighbours fail: the fewest faults, then the earliest ticks.
    pub fn smaller(&self) -> Vec<WorldSchedule> {
        let mut out = Vec::new();
        if self.base.stop.is_some() {
            out.push(WorldSchedule { base: Schedule { stop: None, ..self.base.clone() }, ..self.clone() });
        }
        for i in 0..self.base.faults.len() {
            let mut s = self.clone();
            s.base.faults.remove(i);
            out.push(s);
        }
        for i in 0..self.mischief.len() {
            let mut s = self.clone();
            s.mischief.remove(i);
            out.push(s);
        }
        for i in 0..self.base.faults.len() {
            for t in earlier(self.base.faults[i].at()) {
                let mut s = self.clone();
                s.base.faults[i] = s.base.faults[i].clone().starting_at(t);
                out.push(s);
            }
        }
        for i in 0..self.mischief.len() {
            for t in earlier(self.mischief[i].at()) {
                let mut s = self.clone();
                s.mischief[i] = s.mischief[i].clone().starting_at(t);
                out.push(s);
            }
        }
        out
    }
}

/// Delta debugging: from a schedule that fails, take the first one-step-smaller schedule that
/// still fails (`fails` says how, or None), until none does. Each step removes a fault or moves
/// one earlier, so it ends; the cap bounds its cost. The smallest schedule, how it fails, and
/// the steps taken.
pub fn shrink(s: &WorldSchedule, mut fails: impl FnMut(&WorldSchedule) -> Option<Vec<String>>) -> (WorldSchedule, Vec<String>, usize) {
    let (mut at, mut failures, mut steps) = (s.clone(), Vec::new(), 0);
    while steps < 200 {
        let Some((next, f)) = at.smaller().into_iter().find_map(|c| fails(&c).map(|f| (c, f))) else { break };
        (at, failures, steps) = (next, f, steps + 1);
    }
    if steps == 0 {
        failures = fails(&at).unwrap_or_default();
    }
    (at, failures, steps)
}

fn earlier(at: u64) -> Vec<u64> {
    let mut v = Vec::new();
    if at > 1 {
        v.push(at / 2);
    }
    if at > 0 {
        v.push(at - 1);
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn graph() -> Graph {
        crate::scenario::Scenario::load(None, &[]).unwrap().graph
    }

    #[test]
    fn schedules_repeat_from_seed_and_index_draw_both_clocks_and_mischief_of_every_kind() {
        let g = graph();
        let lim = Limits { ticks: 400, os_partitions: false, period: 0.1, time_scales: &[10.0, 100.0] };
        let all: Vec<WorldSchedule> = (0..300).map(|i| WorldSchedule::generate(5, i, &g, lim)).collect();
        assert_eq!(all[17], WorldSchedule::generate(5, 17, &g, lim));
        assert_ne!(all[17], WorldSchedule::generate(6, 17, &g, lim));
        for clock in [ClockMode::Lockstep, ClockMode::Realtime] {
            assert!(all.iter().any(|s| s.clock == clock));
        }
        let kinds = |k: &str| all.iter().flat_map(|s| &s.mischief).filter(|m| m.short().starts_with(k)).count();
        assert!(kinds("flip") > 0 && kinds("forge") > 0 && kinds("hold") > 0);
        for s in &all {
            assert!(s.latency.0 <= s.latency.1);
            assert!(s.mischief.iter().all(|m| m.at() < 400));
        }
    }

    #[test]
    fn every_smaller_schedule_has_a_fault_fewer_or_one_starting_earlier() {
        let g = graph();
        let lim = Limits { ticks: 400, os_partitions: false, period: 0.1, time_scales: &[10.0] };
        let s = (0..50).map(|i| WorldSchedule::generate(1, i, &g, lim)).find(|s| s.size() >= 3).unwrap();
        let ticks = |s: &WorldSchedule| s.base.faults.iter().map(Nemesis::at).chain(s.mischief.iter().map(Mischief::at)).sum::<u64>();
        for t in s.smaller() {
            assert!(t.size() < s.size() || (t.size() == s.size() && ticks(&t) < ticks(&s)), "{} from {}", t.describe(), s.describe());
        }
        assert!(s.smaller().len() >= s.size());
    }

    #[test]
    fn shrinking_keeps_only_the_fault_that_fails_moved_to_its_earliest_failing_tick() {
        let g = graph();
        let lim = Limits { ticks: 400, os_partitions: false, period: 0.1, time_scales: &[10.0] };
        let kills_2_after_5 = |s: &WorldSchedule| {
            s.base.faults.iter().any(|f| matches!(f, Nemesis::Kill { player, at, .. } if player.number() == 2 && *at >= 5))
        };
        let s = (0..500).map(|i| WorldSchedule::generate(3, i, &g, lim)).find(|s| s.size() >= 3 && kills_2_after_5(s)).unwrap();
        let (small, failures, steps) = shrink(&s, |c| kills_2_after_5(c).then(|| vec!["kills 2".to_string()]));
        assert_eq!(small.size(), 1, "{}", small.describe());
        assert!(small.base.faults[0].is_player_kill() && small.base.faults[0].at() == 5, "{}", small.describe());
        assert_eq!(failures, vec!["kills 2".to_string()]);
        assert!(steps >= s.size() - 1);
        let (same, _, none) = shrink(&small, |c| kills_2_after_5(c).then(Vec::new));
        assert_eq!((same, none), (small, 0));
    }
}
