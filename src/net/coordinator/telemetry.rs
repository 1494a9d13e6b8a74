//! What the coordinator learns as the run goes: every player's rows, tick lateness, progress and
//! link overhead, the audit's checks, the executed faults and repairs, and the final reports;
//! and the run record built from them.

use serde::{Deserialize, Serialize};

use super::recovery::FaultRecord;
use super::samples::{Assembler, OwnedSample};
use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::sampling::Sampling;
use crate::net::audit::{Auditor, Checked};
use crate::net::proto::{Batch, FinalReport};
use crate::record::{EdgeCount, RunRecord, Series};
use crate::report::network::Lateness;
use crate::scenario::faults::Fault;

/// A repair the coordinator ordered: `owner` sent `holder` its state at full precision.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Repair {
    pub tick: u64,
    pub holder: PlayerId,
    pub owner: PlayerId,
}

#[derive(Serialize, Deserialize)]
pub(super) struct Telemetry {
    /// The players' rows, assembled into samples tick by tick.
    pub(super) samples: Assembler,
    pub(super) lateness_us: Lateness,
    /// Measured by this process's own clock: a replay does not rebuild it, and a snapshot
    /// (which holds what a replay builds) leaves it out.
    #[serde(skip)]
    pub(super) coordinator_lateness_us: Lateness,
    /// Each player's progress, and its latest cumulative overhead bytes per link.
    pub(super) done: Vec<u64>,
    /// The furthest position of each player's own stream any digest reported.
    pub(super) positions: Vec<u64>,
    overhead: Vec<Vec<u64>>,
    pub(super) finals: Vec<Option<FinalReport>>,
    pub(super) faults: Vec<FaultRecord>,
    pub(super) auditor: Auditor,
    pub(super) repairs: Vec<Repair>,
    /// Rows and digests refused: ticks outside the run, states of another dimension, digests of
    /// streams the sender holds no copy of.
    pub(super) refused_rows: u64,
    /// Each player's neighbours, and the dimension of a state: what a player's reports may name.
    neighbours: Vec<Vec<PlayerId>>,
    dim: usize,
}

/// The largest count a player may report: far above what the longest run the limits allow can
/// count (10^7 ticks of 16 KiB frames is under 2^38 bytes), and low enough that the summary's sums
/// of N players' counters never overflow.
const MAX_COUNTER: u64 = 1 << 48;

/// The largest unsigned integer anywhere in a report's counters.
fn largest_count(v: &serde_json::Value) -> Option<u64> {
    match v {
        serde_json::Value::Number(n) => n.as_u64(),
        serde_json::Value::Array(a) => a.iter().filter_map(largest_count).max(),
        serde_json::Value::Object(o) => o.values().filter_map(largest_count).max(),
        _ => None,
    }
}

impl Telemetry {
    /// Whether it was built for this graph and game (a snapshot's, before it is taken back).
    pub(super) fn fits(&self, graph: &Graph, dim: usize) -> bool {
        let players = graph.players();
        let per_player = [self.done.len(), self.positions.len(), self.overhead.len(), self.finals.len()];
        self.dim == dim
            && per_player.iter().all(|&l| l == players)
            && (0..players).all(|i| self.overhead[i].len() == graph.degree(i))
            && self.samples.fits(players)
            && self.neighbours.len() == players
            && (0..players).all(|i| self.neighbours[i].iter().map(|p| p.index()).eq(graph.neighbors(i).iter().map(|&(j, _)| j)))
    }

    pub(super) fn new(graph: &Graph, sampling: Sampling, series: Series, dim: usize, untagged: u64) -> Self {
        let players = graph.players();
        let neighbours: Vec<Vec<PlayerId>> =
            (0..players).map(|i| graph.neighbors(i).iter().map(|&(j, _)| PlayerId::from_index(j)).collect()).collect();
        Self {
            samples: Assembler::new(sampling, players, series),
            lateness_us: Lateness::default(),
            coordinator_lateness_us: Lateness::default(),
            done: vec![0; players],
            positions: vec![0; players],
            overhead: (0..players).map(|i| vec![0; graph.degree(i)]).collect(),
            finals: (0..players).map(|_| None).collect(),
            faults: Vec::new(),
            auditor: Auditor::with_holders(&neighbours, untagged),
            repairs: Vec::new(),
            refused_rows: 0,
            neighbours,
            dim,
        }
    }

    fn ticks(&self) -> u64 {
        self.samples.ticks()
    }

    /// Whether `from` holds a copy of `owner`'s stream (its own, or a neighbour's).
    fn holds(&self, from: PlayerId, owner: PlayerId) -> bool {
        owner == from || self.neighbours[from.index()].contains(&owner)
    }

    /// A batch from the connection registered as `from`; the connection, not the message, says
    /// whose it is. Returns the checks it resolved.
    pub(super) fn batch(&mut self, from: PlayerId, b: Batch) -> Vec<Checked> {
        let (i, ticks, dim) = (from.index(), self.ticks(), self.dim);
        // Progress past the run's end would push the lockstep grant past any tick.
        self.done[i] = self.done[i].max(b.done.min(ticks));
        if b.overhead_bytes.len() == self.overhead[i].len() && b.overhead_bytes.iter().all(|&v| v <= MAX_COUNTER) {
            self.overhead[i] = b.overhead_bytes;
        }
        let tick = b.rows.last().map_or(b.done, |r| r.k).min(ticks);
        let refused = self.refused_rows;
        for r in b.rows {
            if r.state.as_ref().is_some_and(|s| s.len() != dim) {
                self.refused_rows += 1;
                continue;
            }
            if r.k >= ticks {
                self.refused_rows += 1;
                continue;
            }
            let late = r.lateness_us;
            // A row of a tick already released (a lying or very late sender) is not taken.
            if !self.samples.row(i, r) {
                self.refused_rows += 1;
            } else if let Some(l) = late {
                self.lateness_us.push(l);
            }
        }
        let mut checks = Vec::new();
        let max_position = self.samples.max_position();
        for d in b.digests {
            if !self.holds(from, d.owner) || d.at.next_k > max_position {
                self.refused_rows += 1;
                continue;
            }
            if let Some(p) = self.positions.get_mut(d.owner.index()) {
                *p = (*p).max(d.at.next_k);
            }
            if d.owner == from {
                checks.extend(self.auditor.owner(from, d.at));
            } else {
                checks.extend(self.auditor.copy(from, d.owner, d.at, tick));
            }
        }
        if self.refused_rows > refused {
            tracing::warn!(%from, refused = self.refused_rows - refused, "telemetry that fits no tick, dimension or stream of this run, or came after its tick was released, ignored");
        }
        checks
    }

    /// A final report from the connection registered as `from`; refused (with why) when its
    /// state, links or copies fit no player of this run.
    pub(super) fn final_report(&mut self, from: PlayerId, mut f: FinalReport) -> Result<(), String> {
        let nb = &self.neighbours[from.index()];
        let each_once = |ids: Vec<PlayerId>| {
            ids.len() <= nb.len() && ids.iter().all(|j| nb.contains(j)) && {
                let mut s = ids.clone();
                s.sort();
                s.dedup();
                s.len() == ids.len()
            }
        };
        if f.state.len() != self.dim {
            return Err(format!("its final state has {} values, the run's dimension is {}", f.state.len(), self.dim));
        }
        if !each_once(f.links.iter().map(|l| l.peer).collect()) || !each_once(f.copies.iter().map(|c| c.0).collect()) {
            return Err("its final report names links or copies of players that are not its neighbours".into());
        }
        // Counters only: the digests in `own` and `copies` are hashes and may be any u64.
        let counted = serde_json::json!([
            f.stats,
            f.links,
            f.peak_rss_kb,
            f.bad_handshakes,
            f.auth_failures,
            f.decode_errors,
            f.telemetry_bytes,
            f.overruns,
            f.ticks_processed
        ]);
        if let Some(v) = largest_count(&counted).filter(|&v| v > MAX_COUNTER) {
            return Err(format!("its final report counts {v}, more than any run can (at most {MAX_COUNTER})"));
        }
        f.id = from;
        self.finals[from.index()] = Some(f);
        Ok(())
    }

    pub(super) fn all_final(&self) -> bool {
        self.finals.iter().all(Option::is_some)
    }

    /// The players whose final report is not in, as "1, 4".
    pub(super) fn without_final(&self) -> String {
        let ids: Vec<String> =
            self.finals.iter().enumerate().filter(|f| f.1.is_none()).map(|f| PlayerId::from_index(f.0).to_string()).collect();
        ids.join(", ")
    }

    pub(super) fn min_done(&self) -> u64 {
        self.done.iter().copied().min().unwrap_or(0)
    }

    /// Cumulative overhead bytes on the links (holder side) of `pairs`.
    pub(super) fn overhead_on(&self, graph: &Graph, pairs: &[(PlayerId, PlayerId)]) -> u64 {
        pairs
            .iter()
            .filter_map(|&(h, o)| {
                let slot = graph.neighbors(h.index()).iter().position(|&(j, _)| j == o.index())?;
                self.overhead[h.index()].get(slot).copied()
            })
            .sum()
    }

    /// The open kill record of `id`, closed when the restarted player is back.
    pub(super) fn kill_record(&mut self, id: PlayerId) -> Option<&mut FaultRecord> {
        self.faults.iter_mut().rev().find(|r| !r.coalesced && matches!(r.fault, Fault::Kill { player, .. } if player == id))
    }

    pub(super) fn missing_samples(&self) -> u64 {
        self.samples.missing_at_end()
    }

    /// The samples released since the shell last took them.
    pub(super) fn take_samples(&mut self) -> Vec<OwnedSample> {
        std::mem::take(&mut self.samples.out)
    }

    /// The run's record: every tick still held released, then the finals' sample at the end;
    /// the edges' payload counts and the saturations.
    pub(super) fn record(&mut self, sampling: &Sampling, finals: &[FinalReport], wall: f64) -> RunRecord {
        self.samples.release(true);
        self.samples.push(OwnedSample {
            k: sampling.ticks,
            t: sampling.end(),
            player_errors: finals.iter().map(|f| f.error).collect(),
            estimates: Some(finals.iter().flat_map(|f| f.state.iter().cloned()).collect()),
        });
        let edges = finals
            .iter()
            .flat_map(|f| {
                f.links.iter().map(move |l| EdgeCount {
                    from: f.id,
                    to: l.peer,
                    messages: l.stats.frames_queued,
                    payload_bits: l.stats.payload_bits,
                    steady_payload_bits: l.stats.steady_payload_bits,
                    steady_messages: l.stats.steady_frames,
                })
            })
            .collect();
        // Saturations are cumulative per process; a restarted player's earlier count is in its rows.
        let saturations = self.samples.players().iter().zip(finals).map(|(p, f)| p.saturations.max(f.stats.saturations)).sum();
        RunRecord {
            series: self.samples.series.clone(),
            edges,
            channels: Vec::new(),
            saturations,
            final_states: finals.iter().map(|f| f.state.clone()).collect(),
            ticks: sampling.ticks,
            wall_seconds: wall,
            step_check: None,
        }
    }
}
