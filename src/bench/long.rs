//! `qnash bench long`: what a run costs as it gets longer. Each length is a `qnash run` of the
//! embedded paper scenario in its own process (lockstep, `run.duration` = ticks x T), whose peak
//! resident set is read from `wait4` (the largest of it and its players, which it waits for),
//! with its wall time and the size of what it wrote; then the growth fitted between the lengths.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::Serialize;

use crate::app::AppError;
use crate::net::launch::LaunchError;

#[derive(Debug, Clone, Serialize)]
pub struct LongRow {
    pub ticks: u64,
    pub wall_seconds: f64,
    /// The largest process's peak RSS (the run's own or a player's).
    pub peak_rss_kb: u64,
    pub folder_bytes: u64,
    /// The largest file and its size.
    pub largest_file: String,
    pub largest_bytes: u64,
    /// The largest figure (PNG or SVG).
    pub largest_figure_bytes: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LongBench {
    pub rows: Vec<LongRow>,
    /// Least-squares slopes of log(peak RSS) and log(folder size) on log(ticks): 0 is flat,
    /// 1 is linear in the run's length.
    pub rss_exponent: Option<f64>,
    pub folder_exponent: Option<f64>,
    /// Peak RSS of the longest run over the shortest's.
    pub rss_ratio: Option<f64>,
}

pub(super) fn io(what: String) -> impl FnOnce(std::io::Error) -> AppError {
    move |source| AppError::Launch(LaunchError::Io { what, source })
}

/// Runs the child and waits for it with `wait4`, which says how much memory it and its waited
/// children took at most. Returns (exit status, peak RSS in KiB).
pub(super) fn run_measured(cmd: &mut Command) -> std::io::Result<(i32, u64)> {
    let child = cmd.spawn()?;
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: `rusage` is plain data that wait4 fills; the pid is our own child, not waited yet.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    if r != pid {
        return Err(std::io::Error::last_os_error());
    }
    let code = if libc::WIFEXITED(status) { libc::WEXITSTATUS(status) } else { -1 };
    Ok((code, usage.ru_maxrss.max(0) as u64))
}

/// (bytes of every file under `dir`, the largest file and its size, the largest figure's size).
fn sizes(dir: &Path) -> (u64, String, u64, u64) {
    let (mut total, mut largest, mut figure) = (0, (String::new(), 0), 0);
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let Ok(m) = e.metadata() else { continue };
            if m.is_dir() {
                stack.push(e.path());
                continue;
            }
            total += m.len();
            let name = e.file_name().to_string_lossy().into_owned();
            if m.len() > largest.1 {
                largest = (name.clone(), m.len());
            }
            if name.ends_with(".png") || name.ends_with(".svg") {
                figure = figure.max(m.len());
            }
        }
    }
    (total, largest.0, largest.1, figure)
}

/// Least-squares slope of log(y) on log(x).
pub(super) fn exponent(pts: &[(f64, f64)]) -> Option<f64> {
    let pts: Vec<(f64, f64)> = pts.iter().filter(|p| p.0 > 0.0 && p.1 > 0.0).map(|p| (p.0.ln(), p.1.ln())).collect();
    let n = pts.len() as f64;
    if pts.len() < 2 {
        return None;
    }
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    (sxx > 0.0).then(|| pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx)
}

pub fn long(ticks: &[u64], dir: &Path) -> Result<LongBench, AppError> {
    let exe = std::env::current_exe().map_err(io("find the qnash binary".into()))?;
    let period = crate::scenario::Scenario::load(None, &[])?.period;
    let mut rows = Vec::new();
    for &t in ticks {
        let out: PathBuf = dir.join(format!("long-{t}"));
        let _ = std::fs::remove_dir_all(&out);
        let duration = format!("run.duration={:?}", t as f64 * period);
        let mut cmd = Command::new(&exe);
        cmd.args(["run", "--quiet", "--set", &duration, "--out"]).arg(&out).stdout(std::process::Stdio::null());
        let started = Instant::now();
        let (code, rss) = run_measured(&mut cmd).map_err(io(format!("run {t} ticks")))?;
        let wall = started.elapsed().as_secs_f64();
        if code != 0 {
            return Err(AppError::Launch(LaunchError::Usage(format!(
                "the {t}-tick run exited with status {code} (see {})",
                out.display()
            ))));
        }
        let (folder, name, bytes, figure) = sizes(&out);
        rows.push(LongRow {
            ticks: t,
            wall_seconds: wall,
            peak_rss_kb: rss,
            folder_bytes: folder,
            largest_file: name,
            largest_bytes: bytes,
            largest_figure_bytes: figure,
        });
    }
    let pts = |f: fn(&LongRow) -> f64| rows.iter().map(|r| (r.ticks as f64, f(r))).collect::<Vec<_>>();
    Ok(LongBench {
        rss_exponent: exponent(&pts(|r| r.peak_rss_kb as f64)),
        folder_exponent: exponent(&pts(|r| r.folder_bytes as f64)),
        rss_ratio: rows.first().zip(rows.last()).map(|(a, b)| b.peak_rss_kb as f64 / a.peak_rss_kb.max(1) as f64),
        rows,
    })
}

pub fn table(b: &LongBench) -> String {
    let mb = |v: u64| v as f64 / 1e6;
    let mut s = format!(
        "{:>9} {:>9} {:>13} {:>11} {:>24} {:>13}\n",
        "ticks", "wall s", "peak RSS MB", "folder MB", "largest file (MB)", "figure MB"
    );
    for r in &b.rows {
        s += &format!(
            "{:>9} {:>9.1} {:>13.1} {:>11.1} {:>24} {:>13.2}\n",
            r.ticks,
            r.wall_seconds,
            r.peak_rss_kb as f64 / 1e3,
            mb(r.folder_bytes),
            format!("{} ({:.1})", r.largest_file, mb(r.largest_bytes)),
            mb(r.largest_figure_bytes)
        );
    }
    let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
    s += &format!(
        "growth in ticks: peak RSS ~ ticks^{}, folder ~ ticks^{}; peak RSS longest/shortest {}\n",
        f(b.rss_exponent),
        f(b.folder_exponent),
        f(b.rss_ratio)
    );
    s
}
