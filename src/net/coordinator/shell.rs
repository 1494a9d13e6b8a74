//! The coordinator's shell: everything the OS gives, around a `CoordinatorCore`. It owns the
//! port and its intake (authentication), each registered connection's reader task and writer,
//! the timerfd, the record file, the progress bar, run.json, the launcher's channels and the
//! real-time clock's OS-floor thread. Its loop: wait for I/O or the core's timeout, feed the
//! core, carry out its outputs in order.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::core::{ConnId, CoordinatorCore, CoreConfig, Input, Output};
use super::intake::{accept_registrations, forward, Inbound, Registered, RunShape};
use super::record::{Entry, Header, RecordWriter};
use super::{files, Aborted, CoordError, CoordinatorConfig, NetRun};
use crate::core::id::PlayerId;
use crate::net::proto::{ClockMode, Sealer, ToPlayer};
use crate::net::transport::{Listener, Writer};
use crate::record::Sink;
use crate::report::trajectory::TrajectoryWriter;

/// run.json: where everything listens, for tests and operators.
#[derive(Debug, Serialize)]
struct RunInfo<'a> {
    coordinator: &'a str,
    coordinator_pid: u32,
    digest: String,
    players: Vec<PlayerInfo<'a>>,
}

#[derive(Debug, Serialize)]
struct PlayerInfo<'a> {
    id: PlayerId,
    pid: u32,
    listen: &'a str,
}

/// One registered connection: its write half, the key that seals for it, and its reader task.
struct Conn {
    writer: Writer,
    sealer: Sealer,
    reader: JoinHandle<()>,
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// Unix seconds now.
pub(super) fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// When the run began, on this process's clock: times in the record count from the first
/// coordinator's start.
fn started_at(h: &Header) -> Instant {
    Instant::now().checked_sub(Duration::from_secs_f64((unix_now() - h.started_unix).clamp(0.0, 1e9))).unwrap_or_else(Instant::now)
}

struct Shell<'a> {
    cfg: &'a CoordinatorConfig,
    origin: Instant,
    conns: BTreeMap<ConnId, Conn>,
    next_conn: u64,
    in_tx: mpsc::UnboundedSender<Inbound>,
    record: Option<RecordWriter>,
    bar: ProgressBar,
    own_addr: String,
    /// Garbage floods this shell handed to the launcher and has not reported done.
    floods: usize,
    floor: Option<(Arc<AtomicBool>, std::thread::JoinHandle<crate::report::network::Lateness>)>,
    trajectory: Option<TrajectoryWriter>,
}

/// Runs a coordinator to its end on `listener`: a fresh run, or (`resume`) one whose coordinator died.
pub(super) async fn drive(
    listener: Listener,
    cfg: &CoordinatorConfig,
    abort: Option<mpsc::UnboundedReceiver<String>>,
    resume: Option<(Header, Vec<Entry>)>,
) -> Result<NetRun, Box<Aborted>> {
    let failed = |error: CoordError| Box::new(Aborted { error, partial: files::empty_partial(cfg) });
    let own_addr = listener.local_addr().map_err(|e| failed(CoordError::Io(e)))?.to_string();
    let timer = crate::net::timer::Deadline::new().map_err(|e| failed(CoordError::Io(e)))?;
    let (origin, started_unix) = match &resume {
        Some((h, _)) => (started_at(h), h.started_unix),
        None => (Instant::now(), unix_now()),
    };
    let lead = cfg.launched.map_or(Duration::ZERO, |l| origin.saturating_duration_since(l));
    let graph = &cfg.setup.scenario.graph;
    let refused = Arc::new(AtomicU64::new(0));
    let (reg_tx, reg_rx) = mpsc::channel::<Registered>(64);
    let shape = RunShape { players: graph.players(), dim: cfg.setup.scenario.game().dim(), digest: cfg.setup.scenario.digest().into() };
    let acceptor = tokio::spawn(accept_registrations(listener, shape, cfg.secret.clone().into(), reg_tx, refused.clone()));
    let (in_tx, inbox) = mpsc::unbounded_channel();
    let bar = if cfg.progress { ProgressBar::new(cfg.setup.sampling().ticks) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("{bar:30} tick {pos}/{len} {msg} {elapsed}").expect("static template"));
    // A resumed coordinator cuts the file back to what the record vouches for: the replay
    // releases every sample after it, once.
    let mark = resume.as_ref().map_or(Ok(None), |(_, entries)| files::resumed_mark(cfg, entries)).map_err(failed)?;
    let trajectory = files::trajectory_file(cfg, mark).map_err(failed)?;
    let (next_conn, floods, floor, conns) = (0, 0, None, BTreeMap::new());
    let mut sh = Shell { cfg, origin, conns, next_conn, in_tx, record: None, bar, own_addr, floods, floor, trajectory };
    let mut core = CoordinatorCore::new(CoreConfig::from_config(cfg, sh.own_addr.clone(), started_unix, lead), sh.now());
    if let Some((header, entries)) = resume {
        sh.replay(&mut core, header, entries);
        sh.start_floor();
    }
    let mut events = Events { inbox, reg_rx, abort, timer, flood_poll: tokio::time::interval(crate::net::timeouts::POLL_FLOODS) };
    while !core.is_ended() {
        sh.carry_out(&mut core).await;
        if core.is_ended() {
            break;
        }
        if let Some(record) = &mut sh.record {
            if let Err(e) = files::compact(record, sh.trajectory.as_mut(), &core, sh.origin.elapsed()) {
                core.handle(Input::Failed(e), sh.now());
                continue;
            }
        }
        let due = core.poll_timeout().map(|d| origin + d);
        if let Some(input) = events.next(&mut sh, due).await {
            core.handle(input, sh.now());
        }
    }
    sh.carry_out(&mut core).await;
    acceptor.abort();
    let floor = sh.stop_floor();
    let intake_refused = refused.load(Ordering::Relaxed);
    sh.write_samples(&mut core);
    let mut file = sh.trajectory.take();
    match core.outcome() {
        Ok(mut run) => {
            sh.bar.finish_and_clear();
            run.clock_floor_us = floor;
            run.refused_registrations += intake_refused;
            if let Some(mut w) = file {
                run.tail.iter().for_each(|s| w.sample(&s.sample()));
                match w.finish() {
                    Ok(info) => run.trajectory = Some(info),
                    Err(e) => return Err(Box::new(Aborted { error: CoordError::Trajectory(e.to_string()), partial: run.partial() })),
                }
            }
            Ok(run)
        }
        Err(mut aborted) => {
            sh.bar.abandon();
            aborted.partial.refused_registrations += intake_refused;
            // What the run measured until it ended stays readable.
            if let Some(Err(e)) = file.take().map(TrajectoryWriter::finish_unfinished) {
                tracing::error!("{e}");
            }
            Err(aborted)
        }
    }
}

/// Where the core's inputs come from: the connections, the port, the launcher, the timer.
struct Events {
    inbox: mpsc::UnboundedReceiver<Inbound>,
    reg_rx: mpsc::Receiver<Registered>,
    abort: Option<mpsc::UnboundedReceiver<String>>,
    timer: crate::net::timer::Deadline,
    /// The launcher counts floods down; looked at while any runs.
    flood_poll: tokio::time::Interval,
}

impl Events {
    /// The next input, or None for a wake-up that brought none; `due` is the core's deadline.
    async fn next(&mut self, sh: &mut Shell<'_>, due: Option<Instant>) -> Option<Input> {
        let abort = async {
            match self.abort.as_mut() {
                Some(rx) => rx.recv().await,
                None => std::future::pending().await,
            }
        };
        let timer = async {
            match due {
                Some(d) => self.timer.sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            Some((conn, m)) = self.inbox.recv() => Some(match m {
                Ok(msg) => Input::Message { conn, msg },
                Err(e) => Input::Closed { conn, reason: e.to_string() },
            }),
            Some(r) = self.reg_rx.recv() => Some(sh.registered(r)),
            Some(why) = abort => Some(Input::Abort(why)),
            r = timer => Some(r.map_or_else(|e| Input::Failed(CoordError::Io(e)), |()| Input::Timeout)),
            _ = self.flood_poll.tick(), if sh.floods > 0 => sh.flood_done(),
        }
    }
}

impl Shell<'_> {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }

    /// The record fed back into the core, every output dropped; then it goes on live.
    fn replay(&mut self, core: &mut CoordinatorCore, header: Header, entries: Vec<Entry>) {
        let now = self.now();
        core.handle(Input::Replay(Entry::Header(Box::new(header))), now);
        for e in entries {
            core.handle(Input::Replay(e), now);
            while core.poll().is_some() {}
            self.write_samples(core);
        }
        if let Some(path) = &self.cfg.record {
            match RecordWriter::resume(path) {
                Ok(w) => self.record = Some(w),
                Err(e) => return core.handle(Input::Failed(CoordError::Record(e)), now),
            }
        }
        core.handle(Input::Resume, self.now());
    }

    /// An authenticated registration: its connection gets a number and a reader.
    fn registered(&mut self, r: Registered) -> Input {
        let conn = ConnId(self.next_conn);
        self.next_conn += 1;
        let reader = tokio::spawn(forward(conn, r.reader, r.opener, self.in_tx.clone()));
        self.conns.insert(conn, Conn { writer: r.writer, sealer: r.sealer, reader });
        Input::Registered { conn, id: r.id, reg: Box::new(r.reg) }
    }

    /// The launcher reports floods done by counting them down.
    fn flood_done(&mut self) -> Option<Input> {
        let running = self.cfg.pending_floods.load(Ordering::SeqCst);
        (running < self.floods).then(|| {
            self.floods -= 1;
            Input::FloodDone
        })
    }

    /// The core's outputs, in order; the record goes to the kernel before anything it decided
    /// is carried out. A send that fails is that connection closing.
    async fn carry_out(&mut self, core: &mut CoordinatorCore) {
        loop {
            let mut failed = Vec::new();
            let mut unflushed = false;
            while let Some(out) = core.poll() {
                if let Output::Record(e) = out {
                    unflushed = true;
                    if let Err(e) = self.append(e) {
                        failed.push(Input::Failed(e));
                    }
                    continue;
                }
                if std::mem::take(&mut unflushed) {
                    if let Err(e) = self.flush() {
                        failed.push(Input::Failed(e));
                    }
                }
                if let Some(i) = self.act(out).await {
                    failed.push(i);
                }
            }
            if unflushed {
                if let Err(e) = self.flush() {
                    failed.push(Input::Failed(e));
                }
            }
            if let Some(e) = self.write_samples(core) {
                failed.push(Input::Failed(e));
            }
            if failed.is_empty() {
                return;
            }
            let now = self.now();
            for i in failed {
                core.handle(i, now);
            }
        }
    }

    /// The samples the core released, to the trajectory file; the file's first failure, once.
    fn write_samples(&mut self, core: &mut CoordinatorCore) -> Option<CoordError> {
        let samples = core.take_samples();
        let w = self.trajectory.as_mut()?;
        let before = w.failed();
        for s in &samples {
            w.sample(&s.sample());
        }
        (!before).then(|| w.error()).flatten().map(CoordError::Trajectory)
    }

    fn append(&mut self, e: Entry) -> Result<(), CoordError> {
        if let Entry::Header(h) = &e {
            let Some(path) = &self.cfg.record else { return Ok(()) };
            let _ = std::fs::remove_file(path);
            let mut w = RecordWriter::open(path)?;
            w.header(h)?;
            self.record = Some(w);
            return Ok(());
        }
        match (&mut self.record, e) {
            (Some(w), Entry::Batch { from, incarnation, t, batch }) => Ok(w.batch(from, incarnation, t, &batch)?),
            (Some(w), e) => Ok(w.append(&e)?),
            (None, _) => Ok(()),
        }
    }

    fn flush(&mut self) -> Result<(), CoordError> {
        match &mut self.record {
            Some(w) => Ok(w.flush()?),
            None => Ok(()),
        }
    }

    /// Carries out one output; a failed send comes back as the connection's end.
    async fn act(&mut self, out: Output) -> Option<Input> {
        match out {
            Output::Send { conn, msg } => {
                let c = self.conns.get_mut(&conn)?;
                let sent = if matches!(msg, ToPlayer::Abort { .. }) {
                    // The run is over anyway: a player that does not read is not waited for.
                    tokio::time::timeout(Duration::from_secs(1), c.writer.send_sealed(&mut c.sealer, &msg)).await.unwrap_or(Ok(0))
                } else {
                    c.writer.send_sealed(&mut c.sealer, &msg).await
                };
                let e = sent.err()?;
                self.conns.remove(&conn);
                Some(Input::Closed { conn, reason: e.to_string() })
            }
            Output::Close { conn } => {
                self.conns.remove(&conn);
                None
            }
            Output::Proc(p) => {
                if let Some(tx) = &self.cfg.proc_faults {
                    if matches!(p, super::ProcFault::Garbage { .. }) {
                        // Counted down by the launcher when the flood is over.
                        self.cfg.pending_floods.fetch_add(1, Ordering::SeqCst);
                        self.floods += 1;
                    }
                    let _ = tx.send(p);
                }
                None
            }
            Output::Progress { tick, error, bps } => {
                if let (Some(error), Some(bps)) = (error, bps) {
                    self.bar.set_message(format!("error {error:.3e}, {bps:.1} bit/s on the wire (all links)"));
                }
                self.bar.set_position(tick + 1);
                None
            }
            Output::RunInfo { players } => {
                self.start_floor();
                let path = self.cfg.run_file.as_ref()?;
                self.write_run_info(path, &players).err().map(Input::Failed)
            }
            Output::Record(_) | Output::Ended => None,
        }
    }

    fn write_run_info(&self, path: &std::path::Path, players: &[(PlayerId, u32, String)]) -> Result<(), CoordError> {
        let players = players.iter().map(|(id, pid, listen)| PlayerInfo { id: *id, pid: *pid, listen }).collect();
        let info =
            RunInfo { coordinator: &self.own_addr, coordinator_pid: std::process::id(), digest: self.cfg.setup.scenario.digest(), players };
        let text = serde_json::to_string_pretty(&info).map_err(|e| CoordError::Io(std::io::Error::other(e)))?;
        std::fs::write(path, text + "\n")?;
        Ok(())
    }

    /// Real time: the OS floor, measured beside the ticks on this same machine and load.
    fn start_floor(&mut self) {
        if self.cfg.params.clock != ClockMode::Realtime || self.floor.is_some() {
            return;
        }
        let sc = &self.cfg.setup.scenario;
        let period = Duration::try_from_secs_f64(sc.period / self.cfg.params.time_scale).unwrap_or(Duration::from_millis(1));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = crate::net::timer::os_floor(period, stop.clone(), self.cfg.setup.sampling().ticks as usize);
        self.floor = Some((stop, thread));
    }

    fn stop_floor(&mut self) -> crate::report::network::Lateness {
        let Some((stop, thread)) = self.floor.take() else { return Default::default() };
        stop.store(true, Ordering::Relaxed);
        thread.join().unwrap_or_default()
    }
}
