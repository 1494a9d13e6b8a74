//! Authenticated registration, forwarding each player's messages, and the run record.

use super::*;

pub(super) async fn forward(
    id: u32,
    gen: u32,
    mut r: Reader,
    tx: mpsc::UnboundedSender<(u32, u32, Result<ToCoordinator, TransportError>)>,
) {
    loop {
        let m = r.recv::<ToCoordinator>().await;
        let end = m.is_err();
        if tx.send((id, gen, m)).is_err() || end {
            return;
        }
    }
}

/// Challenges every connection; authenticated registrations go to the coordinator, the rest are
/// refused with a log line and counted.
pub(super) async fn accept_registrations(
    listener: Listener,
    big_n: u32,
    secret: Arc<[u8]>,
    tx: mpsc::Sender<Registered>,
    refused: Arc<AtomicU64>,
    open: Arc<AtomicBool>,
) {
    loop {
        let Ok((mut reader, mut writer, addr)) = listener.accept().await else { continue };
        let (secret, tx, refused, open) = (secret.clone(), tx.clone(), refused.clone(), open.clone());
        tokio::spawn(async move {
            let nonce: Nonce = random_bytes();
            if writer.send(&ToPlayer::Challenge { version: PROTOCOL_VERSION, nonce }).await.is_err() {
                return;
            }
            let reason = match reader.recv_timeout::<ToCoordinator>(Duration::from_secs(10)).await {
                Ok(ToCoordinator::Register { version, id, listen, pid, nonce: pn, mac }) => {
                    if version != PROTOCOL_VERSION {
                        format!("protocol version {version}, the coordinator speaks {PROTOCOL_VERSION}")
                    } else if !proto::verify(&secret, "register", &[&nonce, &id.to_be_bytes(), listen.as_bytes()], &mac) {
                        format!("registration as player {id} failed HMAC authentication")
                    } else if id == 0 || id > big_n {
                        format!("player id {id} is outside 1..={big_n}")
                    } else if !open.load(Ordering::Relaxed) {
                        "registration is closed".to_string()
                    } else {
                        let _ = tx.send(Registered { id, listen, pid, nonce: pn, reader, writer }).await;
                        return;
                    }
                }
                Ok(other) => format!("expected Register, got {other:?}"),
                Err(e) => format!("bad registration: {e}"),
            };
            refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%addr, %reason, "refused control connection");
            let _ = writer.send(&ToPlayer::Refused { reason }).await;
        });
    }
}

pub(super) fn build_record(cfg: &CoordinatorConfig, samples: &[Vec<Option<Sample>>], finals: &[FinalReport], wall: f64) -> RunRecord {
    let sc = &cfg.scenario;
    let mut traj = Trajectory::default();
    let ticks = sc.ticks();
    let every = cfg.telemetry_every.max(1);
    for k in (0..ticks).step_by(every as usize) {
        let row: Option<Vec<&Sample>> = samples.iter().map(|v| v[k as usize].as_ref()).collect();
        let Some(row) = row else { continue };
        let Some(states) = row.iter().map(|s| s.state.clone()).collect::<Option<Vec<_>>>() else { continue };
        traj.push(k as f64 * sc.period, row.iter().map(|s| s.error).collect(), states.concat());
    }
    traj.push(
        ticks as f64 * sc.period,
        finals.iter().map(|f| f.error).collect(),
        finals.iter().flat_map(|f| f.state.iter().cloned()).collect(),
    );
    let edges = finals
        .iter()
        .flat_map(|f| {
            f.links.iter().map(move |l| EdgeCount {
                from: f.id as usize,
                to: l.peer as usize,
                messages: l.frames_queued,
                payload_bits: l.payload_bits,
                steady_payload_bits: l.steady_payload_bits,
                steady_messages: l.steady_frames,
            })
        })
        .collect();
    // Saturations are cumulative per process; a restarted player's earlier count is in its samples.
    let saturations = samples
        .iter()
        .zip(finals)
        .map(|(v, f)| v.iter().flatten().map(|s| s.saturations).max().unwrap_or(0).max(f.stats.saturations))
        .sum();
    RunRecord {
        trajectory: traj,
        edges,
        saturations,
        final_states: finals.iter().map(|f| f.state.clone()).collect(),
        ticks,
        wall_seconds: wall,
        rk4_step_check: None,
    }
}
