//! What the coordinator learns as the run goes: every player's samples, tick lateness, the
//! release time of every tick, the executed faults, and the final reports; and the run record
//! built from them.

use crate::core::id::PlayerId;
use crate::core::sampling::Sampling;
use crate::net::audit::FaultRecord;
use crate::net::proto::{FinalReport, Sample};
use crate::record::{total_error, EdgeCount, RunRecord, Trajectory};
use crate::scenario::faults::Fault;

pub(super) struct Telemetry {
    /// samples[i][k]: player i's telemetry for tick k.
    pub(super) samples: Vec<Vec<Option<Sample>>>,
    pub(super) lateness_us: Vec<i64>,
    pub(super) coordinator_lateness_us: Vec<i64>,
    /// Wall seconds since the run began at which each tick was released.
    pub(super) tick_wall: Vec<f64>,
    pub(super) finals: Vec<Option<FinalReport>>,
    pub(super) faults: Vec<FaultRecord>,
}

impl Telemetry {
    pub(super) fn new(players: usize, ticks: u64) -> Self {
        Self {
            samples: vec![vec![None; ticks as usize]; players],
            lateness_us: Vec::new(),
            coordinator_lateness_us: Vec::new(),
            tick_wall: Vec::new(),
            finals: (0..players).map(|_| None).collect(),
            faults: Vec::new(),
        }
    }

    /// A sample from the connection registered as `from`; the connection, not the message, says
    /// whose it is.
    pub(super) fn sample(&mut self, from: PlayerId, mut s: Sample) {
        s.id = from;
        if let Some(l) = s.lateness_us {
            self.lateness_us.push(l);
        }
        if let Some(slot) = self.samples.get_mut(from.index()).and_then(|v| v.get_mut(s.k as usize)) {
            *slot = Some(s);
        }
    }

    pub(super) fn final_report(&mut self, from: PlayerId, mut f: FinalReport) {
        f.id = from;
        self.finals[from.index()] = Some(f);
    }

    pub(super) fn all_final(&self) -> bool {
        self.finals.iter().all(Option::is_some)
    }

    /// Total error and wire bit rate at tick k, once every player reported it.
    pub(super) fn progress(&self, k: u64, sampling: &Sampling) -> Option<(f64, f64)> {
        let row: Option<Vec<&Sample>> = self.samples.iter().map(|v| v.get(k as usize).and_then(Option::as_ref)).collect();
        let row = row?;
        let errors: Vec<f64> = row.iter().map(|s| s.error).collect();
        let bits: u64 = row.iter().flat_map(|s| s.wire_bytes.iter()).sum();
        Some((total_error(&errors), bits as f64 * 8.0 / sampling.time(k + 1)))
    }

    /// The open kill record of `id`, closed when the restarted player is back.
    pub(super) fn kill_record(&mut self, id: PlayerId) -> Option<&mut FaultRecord> {
        self.faults.iter_mut().rev().find(|r| matches!(r.fault, Fault::Kill { player, .. } if player == id))
    }

    pub(super) fn missing_samples(&self) -> u64 {
        self.samples.iter().flatten().filter(|s| s.is_none()).count() as u64
    }

    /// The trajectory (every `every` ticks where all players reported a state, then the finals),
    /// the edges' payload counts and the saturations.
    pub(super) fn record(&self, sampling: &Sampling, every: u64, finals: &[FinalReport], wall: f64) -> RunRecord {
        let mut traj = Trajectory::default();
        for k in (0..sampling.ticks).step_by(every.max(1) as usize) {
            let row: Option<Vec<&Sample>> = self.samples.iter().map(|v| v[k as usize].as_ref()).collect();
            let Some(row) = row else { continue };
            let Some(states) = row.iter().map(|s| s.state.clone()).collect::<Option<Vec<_>>>() else { continue };
            traj.push(sampling.time(k), row.iter().map(|s| s.error).collect(), states.concat());
        }
        traj.push(sampling.end(), finals.iter().map(|f| f.error).collect(), finals.iter().flat_map(|f| f.state.iter().cloned()).collect());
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
        // Saturations are cumulative per process; a restarted player's earlier count is in its samples.
        let saturations = self
            .samples
            .iter()
            .zip(finals)
            .map(|(v, f)| v.iter().flatten().map(|s| s.saturations).max().unwrap_or(0).max(f.stats.saturations))
            .sum();
        RunRecord {
            trajectory: traj,
            edges,
            saturations,
            final_states: finals.iter().map(|f| f.state.clone()).collect(),
            ticks: sampling.ticks,
            wall_seconds: wall,
            rk4_step_check: None,
        }
    }
}
