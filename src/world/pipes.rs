//! The world's connections: each a pair of ordered byte streams, as TCP gives them. A chunk
//! written at t arrives after a latency drawn from the world's RNG, never before an earlier
//! chunk of the same direction (TCP keeps order); a held direction delivers nothing until it is
//! released, then everything; a closed connection takes no more bytes, but those its closer wrote
//! before still reach the far end (TCP sends them before its FIN). Flips and forgeries
//! change bytes in flight, which TCP's checksum would not catch from an attacker on the path.

use std::collections::BTreeMap;
use std::time::Duration;

use crate::core::rng::SplitMix64;

/// A connection's id, as the world hands it to both ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Conn(pub u64);

/// One direction of a connection: 0 from the dialer, 1 from the acceptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Dir(pub u8);

#[derive(Debug, Default)]
struct Half {
    /// The latest arrival scheduled: no chunk arrives before it.
    last_arrival: Duration,
    held_until: Option<Duration>,
    /// Mischief waiting for the next chunk: a bit to flip (seed), bytes to forge.
    flip: Option<u64>,
    forge: Option<Vec<u8>>,
}

#[derive(Debug)]
struct Pipe<End> {
    ends: [End; 2],
    halves: [Half; 2],
}

/// Every open connection, by id, in id order.
#[derive(Debug)]
pub struct Pipes<End> {
    open: BTreeMap<Conn, Pipe<End>>,
    /// Connections closed by one end, until the close reaches the other: that far end.
    draining: BTreeMap<Conn, End>,
    next: u64,
    latency: (Duration, Duration),
    rng: SplitMix64,
}

impl<End: Copy + PartialEq> Pipes<End> {
    pub fn new(latency: (Duration, Duration), seed: u64) -> Self {
        Self { open: BTreeMap::new(), draining: BTreeMap::new(), next: 1, latency, rng: SplitMix64::new(seed) }
    }

    pub fn open(&mut self, dialer: End, acceptor: End) -> Conn {
        let c = Conn(self.next);
        self.next += 1;
        self.open.insert(c, Pipe { ends: [dialer, acceptor], halves: Default::default() });
        c
    }

    pub fn is_open(&self, c: Conn) -> bool {
        self.open.contains_key(&c)
    }

    /// Closes `c` from `from`'s side: it takes no more bytes either way, and what `from` wrote
    /// before still arrives, until the close reaches the far end. The ends, to tell them.
    pub fn close(&mut self, c: Conn, from: End) -> Option<[End; 2]> {
        let p = self.open.remove(&c)?;
        self.draining.insert(c, if p.ends[0] == from { p.ends[1] } else { p.ends[0] });
        Some(p.ends)
    }

    /// Whether a chunk in flight on `c` to `to` is delivered: on an open connection, or from the
    /// end that closed it.
    pub fn delivers(&self, c: Conn, to: End) -> bool {
        self.open.contains_key(&c) || self.draining.get(&c) == Some(&to)
    }

    /// The close of `c` reached its far end: nothing more arrives on it.
    pub fn close_arrived(&mut self, c: Conn) {
        self.draining.remove(&c);
    }

    /// Every connection with `end` on one side.
    pub fn of(&self, end: End) -> Vec<Conn> {
        self.open.iter().filter(|(_, p)| p.ends.contains(&end)).map(|(c, _)| *c).collect()
    }

    /// The connection's direction from `from` (its far end), and the far end.
    pub fn direction(&self, c: Conn, from: End) -> Option<(Dir, End)> {
        let p = self.open.get(&c)?;
        let d = if p.ends[0] == from { 0 } else { 1 };
        Some((Dir(d), p.ends[1 - d as usize]))
    }

    /// When a chunk written now from `from` on `c` arrives, with its bytes after any mischief;
    /// None when `c` is closed.
    pub fn send(&mut self, c: Conn, from: End, mut bytes: Vec<u8>, now: Duration) -> Option<(Duration, End, Vec<u8>)> {
        let (lo, hi) = self.latency;
        let span = (hi - lo).as_nanos() as u64;
        let lat = lo + Duration::from_nanos(if span == 0 { 0 } else { self.rng.next_u64() % span });
        let (Dir(d), to) = self.direction(c, from)?;
        let h = &mut self.open.get_mut(&c)?.halves[d as usize];
        if let Some(seed) = h.flip.take().filter(|_| !bytes.is_empty()) {
            let bit = seed % (bytes.len() as u64 * 8);
            bytes[(bit / 8) as usize] ^= 1 << (bit % 8);
        }
        if let Some(forged) = h.forge.take() {
            let at = bytes.len() / 2;
            bytes.splice(at..at, forged);
        }
        let arrive = (now + lat).max(h.last_arrival).max(h.held_until.unwrap_or_default());
        h.last_arrival = arrive;
        Some((arrive, to, bytes))
    }

    /// The open connections between two ends, either way round.
    pub fn between(&self, a: End, b: End) -> Vec<(Conn, End)> {
        self.open.iter().filter(|(_, p)| p.ends.contains(&a) && p.ends.contains(&b)).map(|(c, p)| (*c, p.ends[0])).collect()
    }

    /// The next chunk from `from` on `c` has one bit flipped (chosen by `seed`).
    pub fn flip_next(&mut self, c: Conn, from: End, seed: u64) {
        if let Some((Dir(d), _)) = self.direction(c, from) {
            self.open.get_mut(&c).expect("direction found it").halves[d as usize].flip = Some(seed);
        }
    }

    /// The next chunk from `from` on `c` carries `bytes` a forger wrote into its middle.
    pub fn forge_next(&mut self, c: Conn, from: End, bytes: Vec<u8>) {
        if let Some((Dir(d), _)) = self.direction(c, from) {
            self.open.get_mut(&c).expect("direction found it").halves[d as usize].forge = Some(bytes);
        }
    }

    /// Nothing from `from` on `c` arrives before `until`.
    pub fn hold(&mut self, c: Conn, from: End, until: Duration) {
        if let Some((Dir(d), _)) = self.direction(c, from) {
            let h = &mut self.open.get_mut(&c).expect("direction found it").halves[d as usize];
            h.held_until = Some(h.held_until.unwrap_or_default().max(until));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_keep_their_order_a_hold_delays_all_and_a_closed_pipe_delivers_only_what_its_closer_wrote_before() {
        let ms = Duration::from_millis;
        let mut p: Pipes<u8> = Pipes::new((ms(1), ms(9)), 3);
        let c = p.open(1, 2);
        let mut last = Duration::ZERO;
        for k in 0..50u8 {
            let (at, to, b) = p.send(c, 1, vec![k], ms(k as u64 / 10)).unwrap();
            assert!(at >= last && to == 2 && b == vec![k]);
            last = at;
        }
        p.hold(c, 2, ms(100));
        assert!(p.send(c, 2, vec![0], ms(10)).unwrap().0 >= ms(100));
        assert!(p.send(c, 1, vec![0], ms(10)).unwrap().0 < ms(100));
        assert_eq!(p.close(c, 1), Some([1, 2]));
        assert!(p.send(c, 1, vec![0], ms(11)).is_none());
        // What the closer wrote before still arrives; nothing the far end wrote does, and
        // nothing once the close itself arrived.
        assert!(p.delivers(c, 2) && !p.delivers(c, 1));
        p.close_arrived(c);
        assert!(!p.delivers(c, 2));
    }

    #[test]
    fn a_flip_changes_one_bit_of_the_next_chunk_and_a_forgery_adds_its_bytes() {
        let mut p: Pipes<u8> = Pipes::new((Duration::ZERO, Duration::ZERO), 3);
        let c = p.open(1, 2);
        p.flip_next(c, 1, 12345);
        let (_, _, b) = p.send(c, 1, vec![0; 16], Duration::ZERO).unwrap();
        assert_eq!(b.iter().map(|x| x.count_ones()).sum::<u32>(), 1);
        assert_eq!(p.send(c, 1, vec![0; 16], Duration::ZERO).unwrap().2, vec![0; 16]);
        p.forge_next(c, 2, vec![7, 7]);
        assert_eq!(p.send(c, 2, vec![0; 4], Duration::ZERO).unwrap().2, vec![0, 0, 7, 7, 0, 0]);
    }
}
