//! Players in network namespaces, so a link can be cut by the kernel rather than by our own
//! fault layer: each player gets a namespace with a veth into a bridge in the root namespace, and
//! an `os-partition` fault adds an nft drop rule between two players' addresses.
//! Needs root, `ip` and `nft`; everything is torn down when the run ends.

use std::process::Command;

use thiserror::Error;

use crate::core::id::PlayerId;

#[derive(Debug, Error)]
pub enum NetnsError {
    #[error("network namespaces need {0}")]
    Missing(String),
    #[error("`{cmd}` failed: {stderr}")]
    Command { cmd: String, stderr: String },
}

/// Why namespaces cannot be used here, if they cannot.
pub fn unavailable() -> Option<String> {
    if !rustix::process::geteuid().is_root() {
        return Some("root".into());
    }
    for tool in ["ip", "nft"] {
        if Command::new(tool).arg("-V").output().map_or(true, |o| !o.status.success())
            && Command::new(tool).arg("--version").output().map_or(true, |o| !o.status.success())
        {
            return Some(format!("the `{tool}` command (apt-get install iproute2 nftables)"));
        }
    }
    None
}

fn run(args: &[&str]) -> Result<(), NetnsError> {
    let out =
        Command::new(args[0]).args(&args[1..]).output().map_err(|e| NetnsError::Command { cmd: args.join(" "), stderr: e.to_string() })?;
    if out.status.success() {
        Ok(())
    } else {
        Err(NetnsError::Command { cmd: args.join(" "), stderr: String::from_utf8_lossy(&out.stderr).trim().to_string() })
    }
}

/// One run's namespaces: `qn<tag>-<i>` for player i at `10.201.<net>.<i>`, the coordinator on
/// the bridge at `10.201.<net>.254`.
/// One cut in force: its namespace and its own nft table.
#[derive(Debug, Clone)]
pub struct Cut {
    ns: String,
    table: String,
}

pub struct Netns {
    tag: u32,
    net: u8,
    players: u32,
    up: bool,
}

impl Netns {
    pub fn create(players: u32) -> Result<Self, NetnsError> {
        if let Some(m) = unavailable() {
            return Err(NetnsError::Missing(m));
        }
        if players > 250 {
            return Err(NetnsError::Missing("at most 250 players per bridge".into()));
        }
        let tag = std::process::id() % 100_000;
        let mut me = Self { tag, net: (20 + tag % 200) as u8, players, up: true };
        if let Err(e) = me.build() {
            me.destroy();
            return Err(e);
        }
        Ok(me)
    }

    fn bridge(&self) -> String {
        format!("qnbr{}", self.tag)
    }

    pub fn name(&self, i: PlayerId) -> String {
        format!("qn{}-{i}", self.tag)
    }

    pub fn player_ip(&self, i: PlayerId) -> String {
        format!("10.201.{}.{i}", self.net)
    }

    pub fn coordinator_ip(&self) -> String {
        format!("10.201.{}.254", self.net)
    }

    fn build(&mut self) -> Result<(), NetnsError> {
        let br = self.bridge();
        run(&["ip", "link", "add", &br, "type", "bridge"])?;
        run(&["ip", "addr", "add", &format!("{}/24", self.coordinator_ip()), "dev", &br])?;
        run(&["ip", "link", "set", &br, "up"])?;
        for i in PlayerId::all(self.players as usize) {
            let ns = self.name(i);
            let (host, inner) = (format!("qh{}-{i}", self.tag), format!("qp{}-{i}", self.tag));
            run(&["ip", "netns", "add", &ns])?;
            run(&["ip", "link", "add", &host, "type", "veth", "peer", "name", &inner])?;
            run(&["ip", "link", "set", &inner, "netns", &ns])?;
            run(&["ip", "link", "set", &host, "master", &br])?;
            run(&["ip", "link", "set", &host, "up"])?;
            run(&["ip", "-n", &ns, "addr", "add", &format!("{}/24", self.player_ip(i)), "dev", &inner])?;
            run(&["ip", "-n", &ns, "link", "set", &inner, "up"])?;
            run(&["ip", "-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(())
    }

    /// Drops every packet between players i and j, in i's namespace (both directions). Each cut
    /// has a table of its own, so cuts that overlap in one namespace (the same link twice, or
    /// two of i's links) end each at its own time, and a repair never races another cut.
    pub fn cut(&self, i: PlayerId, j: PlayerId) -> Result<Cut, NetnsError> {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let cut = Cut { ns: self.name(i), table: format!("qnash{}", NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)) };
        let (ns, t, peer) = (&cut.ns, &cut.table, self.player_ip(j));
        run(&["ip", "netns", "exec", ns, "nft", "add", "table", "inet", t])?;
        run(&["ip", "netns", "exec", ns, "nft", "add", "chain", "inet", t, "out", "{ type filter hook output priority 0 ; }"])?;
        run(&["ip", "netns", "exec", ns, "nft", "add", "chain", "inet", t, "in", "{ type filter hook input priority 0 ; }"])?;
        run(&["ip", "netns", "exec", ns, "nft", "add", "rule", "inet", t, "out", "ip", "daddr", &peer, "drop"])?;
        run(&["ip", "netns", "exec", ns, "nft", "add", "rule", "inet", t, "in", "ip", "saddr", &peer, "drop"])?;
        Ok(cut)
    }

    pub fn repair(&self, cut: &Cut) -> Result<(), NetnsError> {
        run(&["ip", "netns", "exec", &cut.ns, "nft", "delete", "table", "inet", &cut.table])
    }

    pub fn destroy(&mut self) {
        if !self.up {
            return;
        }
        self.up = false;
        for i in PlayerId::all(self.players as usize) {
            let _ = run(&["ip", "netns", "delete", &self.name(i)]);
        }
        let _ = run(&["ip", "link", "delete", &self.bridge()]);
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        self.destroy();
    }
}
