//! The floor under a lockstep tick: N processes on the same graph exchanging frames of the same
//! size over TCP loopback in neighbour-synchronous rounds, with no coordinator and no
//! computation. Each round a node writes its frame to every neighbour, then reads every
//! neighbour's frame. Blocking sockets, TCP_NODELAY: as little between the rounds and the kernel
//! as this machine allows.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::time::Instant;

use crate::core::graph::Graph;
use crate::net::retry::{Backoff, Policy};

/// What one floor node needs: its index, the graph's edges, every node's port, rounds and frame.
#[derive(Debug, Clone)]
pub struct FloorNode {
    pub id: usize,
    pub edges: Vec<(usize, usize)>,
    pub ports: Vec<u16>,
    pub rounds: u64,
    pub frame: usize,
}

impl FloorNode {
    pub fn args(&self) -> Vec<String> {
        let edges = self.edges.iter().map(|(a, b)| format!("{a}-{b}")).collect::<Vec<_>>().join(",");
        let ports = self.ports.iter().map(u16::to_string).collect::<Vec<_>>().join(",");
        vec![self.id.to_string(), edges, ports, self.rounds.to_string(), self.frame.to_string()]
    }

    pub fn parse(a: &[String]) -> Result<Self, String> {
        let bad = || "floor node: expected ID EDGES PORTS ROUNDS FRAME".to_string();
        let [id, edges, ports, rounds, frame] = a else { return Err(bad()) };
        let num = |s: &str| s.parse::<usize>().map_err(|_| bad());
        let edges = edges
            .split(',')
            .filter(|s| !s.is_empty())
            .map(|e| e.split_once('-').ok_or_else(bad).and_then(|(x, y)| Ok((num(x)?, num(y)?))))
            .collect::<Result<_, _>>()?;
        let ports = ports.split(',').map(|p| p.parse::<u16>().map_err(|_| bad())).collect::<Result<_, _>>()?;
        Ok(Self { id: num(id)?, edges, ports, rounds: rounds.parse().map_err(|_| bad())?, frame: num(frame)? })
    }
}

/// Runs one node: connect (the lower index dials), say "ready", wait for "go" on stdin, run the
/// rounds, print the seconds they took.
pub fn node(n: &FloorNode) -> std::io::Result<()> {
    let listener = TcpListener::bind(("127.0.0.1", n.ports[n.id]))?;
    let mut peers: Vec<TcpStream> = Vec::new();
    for &(a, b) in n.edges.iter().filter(|(a, b)| *a == n.id || *b == n.id) {
        let s = if a == n.id && a < b || b == n.id && b < a {
            let other = if a == n.id { b } else { a };
            let mut backoff = Backoff::from_os(Policy::REDIAL);
            loop {
                match TcpStream::connect(("127.0.0.1", n.ports[other])) {
                    Ok(s) => break s,
                    Err(_) => std::thread::sleep(backoff.next_wait()),
                }
            }
        } else {
            listener.accept()?.0
        };
        s.set_nodelay(true)?;
        peers.push(s);
    }
    println!("ready");
    std::io::stdout().flush()?;
    let mut go = String::new();
    std::io::stdin().read_line(&mut go)?;
    let frame = vec![0x5au8; n.frame];
    let mut buf = vec![0u8; n.frame];
    let t0 = Instant::now();
    for _ in 0..n.rounds {
        for p in &mut peers {
            p.write_all(&frame)?;
        }
        for p in &mut peers {
            p.read_exact(&mut buf)?;
        }
    }
    println!("{}", t0.elapsed().as_secs_f64());
    Ok(())
}

/// Free loopback ports, one per node (bound and released; a bench, not a server).
fn ports(n: usize) -> std::io::Result<Vec<u16>> {
    let ls: Vec<TcpListener> = (0..n).map(|_| TcpListener::bind("127.0.0.1:0")).collect::<Result<_, _>>()?;
    ls.iter().map(|l| l.local_addr().map(|a| a.port())).collect()
}

/// Rounds per second of `graph` with `frame`-byte frames: all nodes start together, the slowest
/// sets the rate.
pub fn floor(graph: &Graph, rounds: u64, frame: usize) -> std::io::Result<f64> {
    let exe = std::env::current_exe()?;
    let edges: Vec<(usize, usize)> = graph.edges().iter().map(|&(a, b, _)| (a, b)).collect();
    let ports = ports(graph.players())?;
    let mut kids = Vec::new();
    for id in 0..graph.players() {
        let spec = FloorNode { id, edges: edges.clone(), ports: ports.clone(), rounds, frame };
        let child =
            Command::new(&exe).args(["bench", "floor-node"]).args(spec.args()).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn()?;
        kids.push(child);
    }
    let mut outs = Vec::new();
    for k in &mut kids {
        let mut r = BufReader::new(k.stdout.take().expect("piped"));
        let mut line = String::new();
        r.read_line(&mut line)?;
        if line.trim() != "ready" {
            return Err(std::io::Error::other(format!("floor node did not get ready: {line:?}")));
        }
        outs.push(r);
    }
    for k in &mut kids {
        k.stdin.as_mut().expect("piped").write_all(b"go\n")?;
    }
    let mut slowest: f64 = 0.0;
    for (k, mut r) in kids.iter_mut().zip(outs) {
        let mut line = String::new();
        r.read_line(&mut line)?;
        k.wait()?;
        slowest = slowest.max(line.trim().parse::<f64>().map_err(|_| std::io::Error::other(format!("floor node said {line:?}")))?);
    }
    Ok(rounds as f64 / slowest.max(1e-9))
}
