//! The networked system: player processes linked by TCP along the graph's edges, and a coordinator
//! that keeps the sampling clock and collects telemetry.
//!
//! - [`proto`]: message types, framing and HMACs (pure bytes);
//! - [`transport`]: the only module that opens sockets;
//! - [`wire`]: the data plane's stream format (data frames, escape-coded control frames), pure;
//! - [`link`]: one graph edge's connection life as a sans-IO machine ([`link::LinkCore`]):
//!   handshake, replay, resync, tags, faults, reconnects with backoff;
//! - [`node`]: a player process: the sans-IO [`node::Node`] (the player's logic, its links, its
//!   port and its control link) and the shell that owns its sockets;
//! - [`coordinator`]: registration, the clock, faults, rejoins, telemetry, results;
//! - [`launch`]: `qnash run`, which is the coordinator plus N supervised `qnash player` children;
//! - [`audit`]: after the run, do all copies of every x_hat agree, and when did they again;
//! - [`checkpoint`]: a player's on-disk checkpoint, and why a restarted player refuses one;
//! - [`garbage`]: the garbage fault's bad connections; [`netns`]: players in network namespaces;
//! - [`settings`]: the run settings, in one shape the flags parse into and the launcher passes on;
//! - [`retry`]: the one retry policy (backoff with seeded jitter); [`timeouts`]: every bound on a wait, by name; [`timer`]: absolute deadlines at the OS's precision;
//! - [`fdlimit`]: the file descriptors a run needs, and the soft RLIMIT_NOFILE raised to them.

pub mod audit;
pub mod checkpoint;
pub mod coordinator;
pub mod fdlimit;
pub mod garbage;
pub mod launch;
pub mod link;
pub mod netns;
pub mod node;
pub mod proto;
pub mod retry;
pub mod settings;
pub mod timeouts;
pub mod timer;
pub mod transport;
pub mod wire;

use std::path::Path;

/// Bytes from the kernel's CSPRNG, for nonces and run secrets.
pub fn random_bytes<const N: usize>() -> [u8; N] {
    let mut out = [0u8; N];
    let mut filled = 0;
    while filled < N {
        match rustix::rand::getrandom(&mut out[filled..], rustix::rand::GetRandomFlags::empty()) {
            Ok(n) => filled += n,
            Err(rustix::io::Errno::INTR) => {}
            // Only on a kernel without getrandom(2) (before 3.17) or a seccomp filter that
            // forbids it: nothing secret can be made then, and nothing should go on.
            Err(e) => panic!("getrandom failed: {e}"),
        }
    }
    out
}

/// The shortest run secret accepted: a MAC key of fewer bytes is guessable.
pub const MIN_SECRET_BYTES: usize = 16;

/// The run secret: from QNASH_SECRET_FILE (or `file`), else QNASH_SECRET as hex. Never argv.
/// A secret shorter than [`MIN_SECRET_BYTES`], or a file that others may read, is refused with
/// how to fix it.
pub fn load_secret(file: Option<&Path>) -> Result<Vec<u8>, String> {
    let from_env = std::env::var_os("QNASH_SECRET_FILE").map(std::path::PathBuf::from);
    let (secret, source) = if let Some(p) = file.map(Path::to_path_buf).or(from_env) {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&p).map_err(|e| format!("secret file {}: {e}", p.display()))?.permissions().mode();
        if mode & 0o077 != 0 {
            return Err(format!(
                "secret file {} has mode {:o}: others may read it; make it private with chmod 600 {}",
                p.display(),
                mode & 0o777,
                p.display()
            ));
        }
        let text = std::fs::read_to_string(&p).map_err(|e| format!("secret file {}: {e}", p.display()))?;
        (hex_decode(text.trim()).ok_or_else(|| format!("secret file {}: not hex", p.display()))?, format!("secret file {}", p.display()))
    } else if let Ok(hex) = std::env::var("QNASH_SECRET") {
        (hex_decode(hex.trim()).ok_or_else(|| "QNASH_SECRET: not hex".to_string())?, "QNASH_SECRET".to_string())
    } else {
        return Err("no run secret: set QNASH_SECRET_FILE (a file with the hex secret, mode 0600) or QNASH_SECRET".into());
    };
    if secret.len() < MIN_SECRET_BYTES {
        return Err(format!(
            "{source}: a secret of {} bytes is too short; use at least {MIN_SECRET_BYTES} random bytes, e.g. \
             head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \\n'",
            secret.len()
        ));
    }
    Ok(secret)
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn hex_decode(s: &str) -> Option<Vec<u8>> {
    if s.len() % 2 != 0 || s.is_empty() {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect()
}

/// Writes a fresh secret to `path` with mode 0600, created exclusively so no one else's file is reused.
pub fn write_secret(path: &Path) -> std::io::Result<Vec<u8>> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let secret = random_bytes::<32>().to_vec();
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path)?;
    f.write_all(hex(&secret).as_bytes())?;
    Ok(secret)
}

/// Peak resident set size of this process, from /proc/self/status (VmHWM), in KiB.
pub fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok()))
        .unwrap_or(0)
}

/// A string from elsewhere, safe to log: at most `max` characters, control characters escaped,
/// and a mark when it was cut.
pub fn printable(s: &str, max: usize) -> String {
    let mut out: String =
        s.chars().take(max).flat_map(|c| if c.is_control() { c.escape_default().collect::<Vec<_>>() } else { vec![c] }).collect();
    if s.chars().count() > max {
        out.push('…');
    }
    out
}
