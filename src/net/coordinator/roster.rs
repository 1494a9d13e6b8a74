//! Registration, kills and rejoins: who is live, and rebuilding a restarted player from its
//! neighbours' copies of its stream.

use super::*;

impl Coord<'_> {
    /// First registration of every player, Welcome, and Ready from all.
    pub(super) async fn register_all(&mut self) -> Result<(), CoordError> {
        let big_n = self.slots.len();
        let mut nonces: Vec<Option<Nonce>> = vec![None; big_n];
        while nonces.iter().any(Option::is_none) {
            let r = tokio::time::timeout(Duration::from_secs(120), self.reg_rx.recv()).await.map_err(|_| CoordError::Timeout {
                what: format!(
                    "players {:?} to register",
                    nonces.iter().enumerate().filter(|s| s.1.is_none()).map(|s| s.0 + 1).collect::<Vec<_>>()
                ),
            })?;
            let Some(mut r) = r else { break };
            let i = (r.id - 1) as usize;
            if nonces[i].is_some() {
                self.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = r.id, "second registration for the same id refused");
                let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                continue;
            }
            tracing::info!(id = r.id, listen = %r.listen, pid = r.pid, "player registered");
            nonces[i] = Some(r.nonce);
            self.attach(r);
        }
        for (i, nonce) in nonces.iter().enumerate() {
            let w = self.welcome(i as u32 + 1, nonce.as_ref().expect("registered"), None);
            self.send(i as u32 + 1, &ToPlayer::Welcome(Box::new(w))).await?;
            self.slots[i].phase = Phase::Welcomed;
        }
        while self.slots.iter().any(|s| !matches!(s.phase, Phase::Live)) {
            let ev = tokio::time::timeout(Duration::from_secs(120), self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: "every player's links to come up".into() })??;
            self.handle(ev).await?;
        }
        Ok(())
    }

    pub(super) fn live(&self) -> bool {
        self.slots.iter().all(|s| matches!(s.phase, Phase::Live))
    }

    pub(super) async fn handle(&mut self, ev: Event) -> Result<(), CoordError> {
        match ev {
            Event::Reg(mut r) => {
                let i = (r.id - 1) as usize;
                if !matches!(self.slots[i].phase, Phase::Down) {
                    self.refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(id = r.id, "registration for a player that is not down refused");
                    let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                    return Ok(());
                }
                tracing::info!(id = r.id, pid = r.pid, "player re-registered after a kill");
                let (nonce, listen) = (r.nonce, r.listen.clone());
                let id = self.attach(r);
                let asked: Vec<u32> = self
                    .sc()
                    .graph
                    .neighbors(i)
                    .iter()
                    .map(|&(j, _)| j as u32 + 1)
                    .filter(|&j| matches!(self.slots[(j - 1) as usize].phase, Phase::Live))
                    .collect();
                if asked.is_empty() {
                    return Err(CoordError::Fault {
                        kind: "kill",
                        target: Target::Player(id),
                        why: "no neighbour is alive to rebuild it from".into(),
                    });
                }
                for &j in &asked {
                    self.send(j, &ToPlayer::ShareState { of: id }).await?;
                }
                self.slots[i].phase = Phase::Rejoining { nonce, asked, shares: Vec::new(), listen };
            }
            Event::Msg(id, gen, m) => {
                let i = (id - 1) as usize;
                if gen != self.slots[i].gen {
                    return Ok(());
                }
                match m {
                    Err(e) => {
                        if matches!(self.slots[i].phase, Phase::Dying) {
                            tracing::info!(id, "killed player connection closed, as expected");
                            self.slots[i].phase = Phase::Down;
                            self.slots[i].writer = None;
                            return Ok(());
                        }
                        return Err(lost(id, self.next_tick, e));
                    }
                    Ok(ToCoordinator::Sample(s)) => self.sample(*s),
                    Ok(ToCoordinator::Done { k }) => self.done[i] = Some(k),
                    Ok(ToCoordinator::Ready { .. }) => {
                        if let Phase::Welcomed = self.slots[i].phase {
                            self.slots[i].phase = Phase::Live;
                            let now = self.now_s();
                            if let Some(r) = self
                                .records
                                .iter_mut()
                                .rev()
                                .find(|r| r.fault.kind == FaultKind::Kill && r.fault.target == Target::Player(id))
                            {
                                r.end_s = now;
                            }
                        }
                    }
                    Ok(ToCoordinator::StateShare { of, copy, own }) => self.share(id, of, copy, own).await?,
                    Ok(ToCoordinator::Final(f)) => self.finals[i] = Some(*f),
                    Ok(ToCoordinator::Failed { reason }) => return Err(CoordError::PlayerFailed { id, reason }),
                    Ok(ToCoordinator::Register { .. }) => tracing::warn!(id, "registration on an open connection ignored"),
                }
            }
        }
        Ok(())
    }

    /// A neighbour's state for a rejoining player; once all asked have answered, welcome it.
    pub(super) async fn share(&mut self, from: u32, of: u32, copy: StreamState, own: StreamState) -> Result<(), CoordError> {
        let o = (of - 1) as usize;
        let bytes = proto::encode(&ToCoordinator::StateShare { of, copy: copy.clone(), own: own.clone() }).len() as u64;
        let Phase::Rejoining { asked, shares, .. } = &mut self.slots[o].phase else { return Ok(()) };
        shares.push((from, copy, own));
        if shares.len() < asked.len() {
            return Ok(());
        }
        let Phase::Rejoining { nonce, shares, listen, .. } = std::mem::replace(&mut self.slots[o].phase, Phase::Welcomed) else {
            unreachable!()
        };
        // The copy furthest along is the owner's newest x_hat; in lockstep they are all equal.
        let best = shares.iter().max_by_key(|s| s.1.next_k).expect("at least one share");
        let recovery = if best.1.next_k == 0 {
            None
        } else {
            let time = match self.cfg.clock {
                ClockMode::Lockstep => best.1.next_k.saturating_sub(1) as f64 * self.sc().period,
                // The clock went on while it was down; it resumes at the tick to come.
                ClockMode::Realtime => self.next_tick as f64 * self.sc().period,
            };
            Some(Recovery {
                own: best.1.clone(),
                peers: shares.iter().map(|(j, _, own)| (*j, own.clone())).collect(),
                next_tick: self.next_tick,
                time,
            })
        };
        let recovery_bytes = recovery.as_ref().map_or(0, |r| proto::encode(r).len() as u64);
        if let Some(r) = self.records.iter_mut().rev().find(|r| r.fault.kind == FaultKind::Kill && r.fault.target == Target::Player(of)) {
            r.state_bytes += bytes * shares.len() as u64 + recovery_bytes;
        }
        let w = self.welcome(of, &nonce, recovery);
        self.send(of, &ToPlayer::Welcome(Box::new(w))).await?;
        for &(j, _) in self.sc().graph.neighbors(o).to_vec().iter() {
            self.send(j as u32 + 1, &ToPlayer::PeerMoved { peer: of, addr: listen.clone() }).await?;
        }
        Ok(())
    }
}
