//! `qnash coordinator`: the coordinator alone, for players launched by hand, on other hosts or by
//! srun, or as the launcher's child when the coordinator itself is to be killed; and
//! `qnash coordinator --resume DIR`, the same coordinator rebuilt from the record in DIR.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::flock::io;
use super::side::{self, LauncherSide};
use super::{incomplete, LaunchError, Launched, NetOptions};
use crate::net::coordinator::{record, Aborted, Coordinator, CoordinatorConfig, Entry};
use crate::net::settings::RunSettings;
use crate::scenario::{Scenario, Setup};

pub struct CoordinatorOptions {
    pub net: NetOptions,
    pub listen: String,
    pub addr_file: Option<PathBuf>,
    pub secret_file: Option<PathBuf>,
    pub progress: bool,
    /// Players keep checkpoints (the launcher's --checkpoint): rejoins may wait for them.
    pub checkpoints: bool,
    /// A socket to the launcher that started this coordinator as its child (process faults go
    /// there, and its aborts come from there).
    pub launcher_fd: Option<i32>,
}

/// Writes the coordinator's address to `f`, atomically, for `qnash player --coordinator-file`.
fn write_addr(f: &Path, addr: &str) -> Result<(), LaunchError> {
    let tmp = f.with_extension("tmp");
    std::fs::write(&tmp, addr).map_err(io(format!("write {}", tmp.display())))?;
    std::fs::rename(&tmp, f).map_err(io(format!("rename to {}", f.display())))
}

/// `qnash coordinator`. It prints its address and, with `addr_file`, writes it there.
pub async fn coordinate(o: CoordinatorOptions) -> Result<Launched, LaunchError> {
    let (setup, out) = o.net.prepare(crate::scenario::limits::Footprint::Coordinator)?;
    super::damage_needs_checkpoints(&setup.scenario, o.checkpoints)?;
    let players = setup.scenario.graph.players();
    crate::net::fdlimit::ensure(crate::net::fdlimit::coordinator_need(players), &format!("a coordinator of {players} players"))?;
    let secret = crate::net::load_secret(o.secret_file.as_deref()).map_err(LaunchError::Usage)?;
    let coord = Coordinator::bind(&o.listen).await.map_err(io(format!("bind {}", o.listen)))?;
    let addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    if o.progress {
        println!("coordinator listening on {addr} for {} players", setup.scenario.graph.players());
    }
    if let Some(f) = &o.addr_file {
        write_addr(f, &addr)?;
    }
    let side = o.launcher_fd.map(side::coordinator_end).transpose()?;
    let cfg = CoordinatorConfig { checkpoints: o.checkpoints, ..with_side(o.net.coordinator(&setup, secret, &out, o.progress), &side) };
    let abort = side.map(|s| s.abort);
    match coord.run(cfg, abort).await {
        Ok(net) => Ok(o.net.launched(setup, out, net)),
        Err(a) => {
            let Aborted { error, partial } = *a;
            Err(incomplete(&setup, &out, error.to_string(), partial))
        }
    }
}

fn with_side(cfg: CoordinatorConfig, side: &Option<LauncherSide>) -> CoordinatorConfig {
    match side {
        Some(s) => CoordinatorConfig { proc_faults: Some(s.faults.clone()), pending_floods: s.floods.clone(), ..cfg },
        None => cfg,
    }
}

pub struct ResumeOptions {
    /// The output folder of the run whose coordinator died (its `record` and `.secret`).
    pub dir: PathBuf,
    pub secret_file: Option<PathBuf>,
    pub progress: bool,
    pub launcher_fd: Option<i32>,
    /// `--wait-bound` given to the resuming coordinator: it replaces the record's.
    pub wait_bound: Option<Duration>,
}

/// `qnash coordinator --resume DIR`: the run as the record set it up, at the address it had.
pub async fn resume(o: ResumeOptions) -> Result<Launched, LaunchError> {
    let (header, entries) = record::read(&o.dir.join("record"))?;
    // Resuming a finished run would wait for players that are gone, then overwrite its summary.
    if let Some(&Entry::Finished { t, unix, tick }) = entries.iter().rev().find(|e| matches!(e, Entry::Finished { .. })) {
        return Err(LaunchError::Finished { dir: o.dir.display().to_string(), tick, when: record::utc(unix), after: t });
    }
    let sc = Scenario::from_str(&header.scenario, &header.source, &[])?;
    if sc.digest() != header.digest {
        return Err(LaunchError::Usage(format!("{}: the recorded scenario does not match its digest", o.dir.display())));
    }
    let setup = Setup::new(sc)?;
    let secret_file = o.secret_file.clone().or_else(|| Some(o.dir.join(".secret")).filter(|p| p.exists()));
    let secret = crate::net::load_secret(secret_file.as_deref()).map_err(LaunchError::Usage)?;
    let coord =
        Coordinator::bind(&header.addr).await.map_err(io(format!("bind {} (the address the players come back to)", header.addr)))?;
    tracing::info!(addr = %header.addr, entries = entries.len(), "resuming the coordinator from its record");
    let side = o.launcher_fd.map(side::coordinator_end).transpose()?;
    let wait_bound = o.wait_bound.unwrap_or(Duration::from_millis(header.wait_bound_ms));
    let settings = RunSettings::recorded(header.params, header.window, header.max_lag, wait_bound);
    let net = NetOptions { scenario: None, overrides: Vec::new(), out: Some(o.dir.clone()), settings };
    let cfg = CoordinatorConfig {
        checkpoints: header.checkpoints,
        run_file: None,
        ..with_side(net.coordinator(&setup, secret, &o.dir, o.progress), &side)
    };
    let abort = side.map(|s| s.abort);
    match coord.resume(cfg, abort, header, entries).await {
        Ok(run) => Ok(net.launched(setup, o.dir, run)),
        Err(a) => {
            let Aborted { error, partial } = *a;
            Err(incomplete(&setup, &o.dir, error.to_string(), partial))
        }
    }
}
