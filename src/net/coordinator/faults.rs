//! Starting the scheduled faults at their tick: link faults go to both ends of the link,
//! process faults to the launcher.

use super::*;

impl Coord<'_> {
    pub(super) async fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
        let due: Vec<Fault> = self.sc().faults.iter().filter(|f| f.at_tick == k).cloned().collect();
        for f in due {
            let wall = Duration::from_secs_f64(f.duration / self.cfg.time_scale);
            let start_s = self.now_s();
            tracing::info!(kind = f.kind.as_str(), target = ?f.target, k, "fault starts");
            let proc_tx = self.cfg.proc_faults.clone();
            let to_launcher = |p: ProcFault| proc_tx.as_ref().map(|tx| tx.send(p));
            match (f.kind, f.target) {
                (FaultKind::Kill, Target::Player(id)) => {
                    self.slots[(id - 1) as usize].phase = Phase::Dying;
                    to_launcher(ProcFault::Kill { id, restart_after: wall });
                }
                (FaultKind::Pause, Target::Player(id)) => {
                    to_launcher(ProcFault::Pause { id, lasting: wall });
                }
                (FaultKind::Garbage, Target::Player(id)) => {
                    let addr = self.slots[(id - 1) as usize].listen.clone();
                    let neighbour = self.sc().graph.neighbors((id - 1) as usize)[0].0 as u32 + 1;
                    to_launcher(ProcFault::Garbage {
                        id,
                        addr,
                        digest: self.sc().digest(),
                        connections: f.connections,
                        seed: f.seed,
                        neighbour,
                    });
                }
                (FaultKind::OsPartition, Target::Link(i, j)) => {
                    to_launcher(ProcFault::OsCut { i, j, lasting: wall });
                }
                (FaultKind::Partition | FaultKind::Delay, Target::Link(i, j)) => {
                    let fault = if f.kind == FaultKind::Partition {
                        LinkFault::Cut { ms: wall.as_millis() as u64 }
                    } else {
                        LinkFault::Delay { hold_ms: f.delay_ms / self.cfg.time_scale, lasting_ms: wall.as_millis() as u64 }
                    };
                    self.send(i, &ToPlayer::LinkFault { peer: j, fault }).await?;
                    self.send(j, &ToPlayer::LinkFault { peer: i, fault }).await?;
                }
                (kind, target) => return Err(CoordError::Fault { kind: kind.as_str(), target, why: "wrong target".into() }),
            }
            let end_s = if f.kind == FaultKind::Kill { f64::INFINITY } else { start_s + wall.as_secs_f64() };
            self.records.push(FaultRecord { fault: f, start_s, end_s, state_bytes: 0 });
        }
        Ok(())
    }
}
