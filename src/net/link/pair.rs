//! Two [`LinkCore`]s, a dialer and an acceptor, moving bytes in memory with a clock the test
//! advances (quinn-proto's `Pair`): the handshake, a reconnect that replays what the peer
//! missed, a resync once the replay window is gone, a tampered tag, a cut, the redial backoff,
//! and a stream's end owed to every connection after it.

use std::collections::{BTreeSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::{ConnId, LinkCmd, LinkCore, LinkEvent, LinkSpec, LinkStart, OutItem, OutKind};
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::net::proto::{LinkFault, Resync};
use crate::net::wire::{Control, Item, Wire};
use crate::player::LinkCodec;

/// What one end was told.
#[derive(Default)]
struct Told {
    items: Vec<Item>,
    ups: usize,
    downs: Vec<String>,
    tampered: Vec<u64>,
    /// The position the last tag proved.
    proven: Option<u64>,
    ends: usize,
    dials: Vec<String>,
    restarts: usize,
}

struct Pair {
    ends: [LinkCore; 2],
    told: [Told; 2],
    now: Instant,
    open: BTreeSet<ConnId>,
    next_conn: u64,
    /// Bytes in flight: the connection, the receiving end (0 dialer, 1 acceptor), the bytes.
    flight: VecDeque<(ConnId, usize, Vec<u8>)>,
    /// Dials that fail before one connects.
    refuse_dials: usize,
    /// Flip this byte of the next transmit to the acceptor once the link is up.
    tamper: Option<usize>,
}

fn id(n: u32) -> PlayerId {
    PlayerId::from_number(n).expect("ids from 1")
}

fn spec(me: u32, peer: u32, history: usize, start: LinkStart) -> LinkSpec {
    LinkSpec {
        me: id(me),
        peer: id(peer),
        peer_addr: format!("player-{peer}"),
        secret: Arc::from(&b"pair secret"[..]),
        digest: "run".into(),
        wire: Wire::new(LinkCodec::Float64 { n: 1 }, 4),
        history,
        tag_every: 2,
        start,
        shaping: None,
    }
}

fn data(k: u64) -> OutItem {
    let state = Resync { next_k: k + 1, xhat: vec![k as f64], epoch: Epoch { k0: 0, scale: 1.0 } };
    let bytes = crate::core::codec::encode_f64(&[k as f64]).into();
    OutItem { k, kind: OutKind::Data { payload_bits: 64 }, bytes, state: Arc::new(state) }
}

/// A refresh at position k setting the copy to `x`, as the node hands it to the link.
fn refresh(k: u64, x: f64) -> OutItem {
    let state = Resync { next_k: k + 1, xhat: vec![x], epoch: Epoch { k0: 0, scale: 1.0 } };
    let bytes = Wire::new(LinkCodec::Float64 { n: 1 }, 4).encode_state(k, Control::Refresh, &state).into();
    OutItem { k, kind: OutKind::State(Control::Refresh), bytes, state: Arc::new(state) }
}

impl Pair {
    fn new(history: usize) -> Self {
        Self::with(history, LinkStart::default())
    }

    /// The acceptor starts its streams where `acceptor` says.
    fn with(history: usize, acceptor: LinkStart) -> Self {
        let now = Instant::now();
        let d = LinkCore::new(spec(1, 2, history, LinkStart::default()), [1; 32], now);
        let a = LinkCore::new(spec(2, 1, history, acceptor), [2; 32], now);
        Self {
            ends: [d, a],
            told: Default::default(),
            now,
            open: BTreeSet::new(),
            next_conn: 0,
            flight: VecDeque::new(),
            refuse_dials: 0,
            tamper: None,
        }
    }

    fn events(&mut self, e: usize) -> bool {
        let mut moved = false;
        while let Some(ev) = self.ends[e].poll_event() {
            moved = true;
            let now = self.now;
            match ev {
                LinkEvent::Dial { addr } if self.refuse_dials > 0 => {
                    self.refuse_dials -= 1;
                    self.told[e].dials.push(addr);
                    self.ends[e].dial_failed("refused", now);
                }
                LinkEvent::Dial { addr } => {
                    self.told[e].dials.push(addr);
                    self.next_conn += 1;
                    let conn = ConnId(self.next_conn);
                    self.open.insert(conn);
                    self.ends[e].connected(conn, now);
                    self.ends[1 - e].connected(conn, now);
                }
                LinkEvent::Close { conn } => {
                    if self.open.remove(&conn) {
                        self.flight.retain(|f| f.0 != conn);
                        self.ends[1 - e].closed(conn, now);
                    }
                }
                LinkEvent::Item(item) => self.told[e].items.push(item),
                LinkEvent::Up => self.told[e].ups += 1,
                LinkEvent::Down { reason } => self.told[e].downs.push(reason),
                LinkEvent::Tampered { k } => self.told[e].tampered.push(k),
                LinkEvent::Proven { k } => self.told[e].proven = Some(k),
                LinkEvent::Ended => self.told[e].ends += 1,
                LinkEvent::PeerRestarted => {
                    self.told[e].restarts += 1;
                    self.ends[e].resume_peer_at(0);
                }
            }
        }
        while let Some(t) = self.ends[e].poll_transmit(self.now) {
            moved = true;
            let mut bytes = t.bytes;
            if e == 0 && self.told[0].ups > 0 {
                if let Some(i) = self.tamper.take() {
                    bytes[i] ^= 1;
                }
            }
            if self.open.contains(&t.conn) {
                self.flight.push_back((t.conn, 1 - e, bytes));
            }
        }
        moved
    }

    /// Moves everything until nothing moves at this instant.
    /// Carries bytes and events until nothing moves; two links that redial each other forever
    /// (a catch-up the reader refuses, say) fail the test instead of hanging it.
    fn settle(&mut self) {
        for _ in 0..100_000 {
            let moved = self.events(0) | self.events(1);
            match self.flight.pop_front() {
                Some((conn, to, bytes)) => self.ends[to].received(conn, &bytes, self.now),
                None if !moved => return,
                None => {}
            }
        }
        panic!("the pair never settled: {:?} and {:?}", self.told[0].downs.last(), self.told[1].downs.last());
    }

    /// Settles, then lets time run to each timeout until `done` holds (or a bound passes).
    fn run_until(&mut self, mut done: impl FnMut(&Self) -> bool) {
        for _ in 0..1000 {
            self.settle();
            if done(self) {
                return;
            }
            let next = self.ends.iter().filter_map(LinkCore::poll_timeout).min();
            let Some(at) = next else { panic!("nothing left to happen") };
            self.now = self.now.max(at);
            let now = self.now;
            self.ends.iter_mut().for_each(|l| l.timeout(now));
        }
        panic!("the pair did not get there");
    }

    fn up(&mut self) {
        self.run_until(|p| p.ends[0].live_conn().is_some() && p.ends[1].live_conn().is_some());
    }

    /// Every connection breaks at once, with whatever was in flight lost.
    fn sever(&mut self) {
        self.flight.clear();
        let now = self.now;
        for conn in std::mem::take(&mut self.open) {
            self.ends.iter_mut().for_each(|l| l.closed(conn, now));
        }
    }

    fn send(&mut self, ks: std::ops::Range<u64>) {
        let now = self.now;
        ks.for_each(|k| self.ends[0].send(data(k), now));
    }

    fn data_ks(&self) -> Vec<u64> {
        self.told[1].items.iter().filter_map(|i| if let Item::Data { k, .. } = i { Some(*k) } else { None }).collect()
    }
}

#[test]
fn the_handshake_brings_both_ends_up_and_items_cross_with_their_tags_verified() {
    let mut p = Pair::new(8);
    p.up();
    assert_eq!((p.told[0].ups, p.told[1].ups), (1, 1));
    assert!(p.ends[0].stats().handshake_bytes > 0 && p.ends[1].stats().handshake_bytes > 0);
    p.send(0..5);
    p.settle();
    assert_eq!(p.data_ks(), vec![0, 1, 2, 3, 4]);
    assert_eq!(p.ends[1].stats().tags_verified, 2, "tags at positions 2 and 4");
    assert_eq!(p.ends[1].stats().frames_received, 5);
    p.ends[0].end(p.now);
    p.settle();
    assert_eq!(p.told[1].ends, 1);
}

#[test]
fn a_reconnect_replays_exactly_what_the_peer_missed() {
    let mut p = Pair::new(8);
    p.up();
    p.send(0..4);
    p.settle();
    // Two frames go out and are lost with the connection.
    p.send(4..6);
    p.events(0);
    p.sever();
    p.up();
    assert_eq!(p.told[0].downs.len(), 1, "the dialer saw it go");
    assert_eq!(p.told[1].ups, 2);
    assert_eq!(p.data_ks(), vec![0, 1, 2, 3, 4, 5], "each once, in order");
    assert_eq!(p.ends[0].stats().frames_replayed, 2);
    assert_eq!(p.ends[0].stats().controls_sent.resync, 0);
}

#[test]
fn a_gap_older_than_the_history_is_resynchronised_to_the_newest_state() {
    let mut p = Pair::new(2);
    // Six frames before the link ever came up; only the last two are kept.
    p.send(0..6);
    p.up();
    p.settle();
    let got: Vec<_> = p.told[1]
        .items
        .iter()
        .map(|i| if let Item::State { kind, state } = i { (*kind, state.next_k) } else { (Control::Tag, 0) })
        .collect();
    assert_eq!(got, vec![(Control::Resync, 6)]);
    assert_eq!(p.ends[0].stats().controls_sent.resync, 1);
    p.send(6..7);
    p.settle();
    assert_eq!(p.data_ks(), vec![6], "the stream goes on after the resync");
}

#[test]
fn a_tampered_frame_fails_its_tag_and_the_copy_is_resynchronised() {
    let mut p = Pair::new(8);
    p.up();
    // The last byte of frame 0 (a float's low bit: still a data frame) flips on the way.
    p.tamper = Some(7);
    p.send(0..2);
    p.settle();
    assert_eq!(p.told[1].tampered, vec![2]);
    assert_eq!(p.ends[1].stats().tampered, 1);
    p.up();
    p.settle();
    let resynced = p.told[1].items.iter().any(|i| matches!(i, Item::State { kind: Control::Resync, state } if state.next_k == 2));
    assert!(resynced, "the distrusted copy was reset at full precision: {:?}", p.told[1].items);
    p.send(2..3);
    p.settle();
    assert_eq!(p.data_ks().last(), Some(&2));
}

#[test]
fn an_end_after_items_no_tag_proved_is_tampering_and_the_copy_is_resynchronised() {
    let mut p = Pair::new(8);
    p.up();
    // Two frames and the end, with the tag an honest sender writes before its end gone (a flip
    // that turned it into frames, say).
    let wire = Wire::new(LinkCodec::Float64 { n: 1 }, 4);
    let mut bytes: Vec<u8> = (0..2).flat_map(|k| data(k).bytes.to_vec()).collect();
    bytes.extend(wire.encode_end(2));
    let conn = p.ends[0].live_conn().expect("up");
    p.flight.push_back((conn, 1, bytes));
    p.settle();
    assert_eq!((p.told[1].tampered.clone(), p.told[1].ends), (vec![2], 0), "the end is not taken");
    // The honest sender's own end, after the resync its distrust asks for, is.
    p.send(0..2);
    p.ends[0].end(p.now);
    p.run_until(|p| p.told[1].ends == 1);
}

#[test]
fn a_state_is_delivered_only_once_the_tag_right_after_it_proves_it() {
    let states = |p: &Pair| -> Vec<f64> {
        p.told[1].items.iter().filter_map(|i| if let Item::State { state, .. } = i { Some(state.xhat[0]) } else { None }).collect()
    };
    let mut p = Pair::new(8);
    p.up();
    p.send(0..2);
    p.settle();
    let now = p.now;
    // Honest: the tag goes out right after the state, so nothing waits for the next frame.
    p.ends[0].send(refresh(2, 5.0), now);
    p.settle();
    assert_eq!(states(&p).last(), Some(&5.0), "{:?}", p.told[1].items);
    // Changed on the way (the last byte of its value: still a state that parses): refused
    // with its tag, never applied, and the stream starts over from its last proof.
    let item = refresh(3, 7.0);
    p.tamper = Some(item.bytes.len() - 1);
    p.ends[0].send(item, now);
    p.settle();
    assert_eq!(p.told[1].tampered.len(), 1);
    let forged = f64::from_bits(7.0f64.to_bits() ^ 1);
    assert!(!states(&p).contains(&forged), "a state no tag proved was applied: {:?}", states(&p));
    // The resync that follows brings the sender's own state.
    p.up();
    p.settle();
    assert_eq!(states(&p).last(), Some(&7.0), "{:?}", p.told[1].items);
}

#[test]
fn a_state_never_followed_by_a_tag_is_forged_and_what_waits_behind_it_stays_bounded() {
    let mut p = Pair::new(8);
    p.up();
    p.send(0..2);
    p.settle();
    // Bytes forged into the stream: a state, then frames without end and no tag.
    let mut forged = refresh(2, 1e300).bytes.to_vec();
    for k in 3..1000u64 {
        forged.extend_from_slice(&crate::core::codec::encode_f64(&[k as f64]));
    }
    let (conn, now) = (p.ends[1].live_conn().expect("up"), p.now);
    p.ends[1].received(conn, &forged, now);
    p.settle();
    assert_eq!(p.told[1].tampered.len(), 1, "{:?}", p.told[1].downs);
    assert!(!p.told[1].items.iter().any(|i| matches!(i, Item::State { state, .. } if state.xhat[0] == 1e300)));
    assert!(p.data_ks().iter().all(|&k| k < 3), "nothing behind the unproven state was delivered");
}

#[test]
fn a_cut_closes_the_link_until_it_ends_and_then_it_comes_back() {
    let mut p = Pair::new(8);
    p.up();
    let start = p.now;
    let cut = LinkCmd::Fault(LinkFault::Cut { lasting: Duration::from_millis(300) });
    p.ends[0].command(cut, p.now);
    p.settle();
    assert!(p.ends[0].live_conn().is_none() && p.ends[1].live_conn().is_none());
    p.send(0..3);
    p.up();
    assert!(p.now >= start + Duration::from_millis(300), "no connection during the cut");
    p.settle();
    assert_eq!(p.data_ks(), vec![0, 1, 2]);
}

#[test]
fn failed_dials_back_off_within_the_redial_policy() {
    let mut p = Pair::new(8);
    p.refuse_dials = 4;
    let mut at = vec![];
    for _ in 0..4 {
        p.settle();
        at.push(p.now);
        let next = p.ends[0].poll_timeout().expect("a redial is scheduled");
        p.now = next;
        p.ends[0].timeout(next);
    }
    let waits: Vec<Duration> = at.windows(2).map(|w| w[1] - w[0]).collect();
    let policy = crate::net::retry::Policy::REDIAL;
    for (n, w) in waits.iter().enumerate() {
        assert!(*w >= policy.window(n as u32) / 2 && *w <= policy.window(n as u32), "wait {n}: {w:?}");
    }
    p.up();
    assert_eq!(p.told[0].dials.len(), 5);
}

#[test]
fn a_delay_fault_holds_every_frame_while_it_lasts_and_then_lets_them_go_at_once() {
    let mut p = Pair::new(8);
    p.up();
    let start = p.now;
    let delay = LinkFault::Delay { hold: Duration::from_millis(100), lasting: Duration::from_secs(1) };
    p.ends[0].command(LinkCmd::Fault(delay), start);
    p.send(0..2);
    p.settle();
    assert!(p.data_ks().is_empty(), "held");
    p.run_until(|p| p.data_ks().len() == 2);
    assert_eq!(p.now, start + Duration::from_millis(100));
    // Past its end a frame goes out at the instant it is sent.
    p.now = start + Duration::from_secs(2);
    p.send(2..3);
    p.settle();
    assert_eq!(p.data_ks(), vec![0, 1, 2]);
}

#[test]
fn a_redirect_makes_the_dialer_dial_the_new_address_and_a_reminder_changes_nothing() {
    let mut p = Pair::new(8);
    p.up();
    let (now, conn) = (p.now, p.ends[0].live_conn());
    p.ends[0].command(LinkCmd::Redirect("player-2".into()), now);
    p.settle();
    assert_eq!((p.ends[0].live_conn(), p.told[0].restarts), (conn, 0), "already there: nothing");
    p.ends[0].command(LinkCmd::Redirect("player-2-again".into()), now);
    p.up();
    assert_eq!(p.told[0].restarts, 1);
    assert_eq!(p.told[0].dials, vec!["player-2".to_string(), "player-2-again".to_string()]);
    assert_ne!(p.ends[0].live_conn(), conn, "a new connection to the restarted peer");
    assert!(p.ends[1].live_conn() == p.ends[0].live_conn(), "which the acceptor took");
}

/// Six frames (the history keeps the last three) and the stream's end, all sent while the link
/// was down; then the link comes up with the acceptor at `recv_next`. What the acceptor gets:
/// the items, the tags it verified, and the ends.
fn read_by_a_peer_resuming_at(recv_next: u64) -> (Vec<(&'static str, u64)>, u64, usize) {
    let mut p = Pair::with(3, LinkStart { recv_next, ..LinkStart::default() });
    p.send(0..6);
    p.ends[0].end(p.now);
    p.up();
    p.settle();
    let items = p.told[1]
        .items
        .iter()
        .map(|i| match i {
            Item::Data { k, .. } => ("data", *k),
            Item::State { kind, state } => (kind.name(), state.next_k),
            other => panic!("a link delivers data and states only: {other:?}"),
        })
        .collect();
    (items, p.ends[1].stats().tags_verified, p.told[1].ends)
}

#[test]
fn a_stream_that_ended_while_the_link_was_down_ends_on_the_next_connection() {
    // Older than the history: resynchronised, tagged, then ended.
    assert_eq!(read_by_a_peer_resuming_at(2), (vec![("resync", 6)], 1, 1));
    // Inside it: replayed (data frames 4 and 5), tagged, then ended.
    assert_eq!(read_by_a_peer_resuming_at(4), (vec![("data", 4), ("data", 5)], 1, 1));
    // It has every frame; the end may have gone out on a connection that died before it arrived.
    assert_eq!(read_by_a_peer_resuming_at(6), (vec![], 0, 1));
    // Ahead of it (forged frames it never proved, or copies of a dead process this one was not
    // rebuilt from): set back to the stream at its newest state, and tagged.
    assert_eq!(read_by_a_peer_resuming_at(9), (vec![("resync", 6)], 1, 1));
}

#[test]
fn links_whose_streams_both_ended_still_come_up_and_end_again() {
    let mut p = Pair::new(8);
    p.up();
    let now = p.now;
    p.ends.iter_mut().for_each(|l| l.end(now));
    p.settle();
    assert_eq!((p.told[0].ends, p.told[1].ends), (1, 1));
    // Both ends arrived; at the run's end a cut like this one can cost the peer the end still
    // in flight, and only a new connection brings it.
    p.ends[0].command(LinkCmd::Reset, now);
    p.run_until(|p| p.told[0].ends == 2 && p.told[1].ends == 2);
    assert!(p.told[0].downs.is_empty() && p.told[1].downs.is_empty(), "a hang-up after both ends is no news");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

    /// Whatever a peer sends, in the handshake or (holding the secret) on the live stream, the
    /// link neither panics nor stops answering: it refuses, drops the connection or delivers.
    #[test]
    fn arbitrary_bytes_in_the_handshake_or_the_stream_never_panic_a_link(
        chunks in proptest::collection::vec(proptest::collection::vec(proptest::prelude::any::<u8>(), 0..64), 0..12),
        live in proptest::prelude::any::<bool>(),
    ) {
        let mut p = Pair::new(4);
        let conn = if live {
            p.up();
            p.ends[1].live_conn().expect("up")
        } else {
            let conn = ConnId(99);
            p.ends[1].connected(conn, p.now);
            conn
        };
        for c in &chunks {
            let now = p.now;
            p.ends[1].received(conn, c, now);
            while p.ends[1].poll_event().is_some() {}
            while p.ends[1].poll_transmit(now).is_some() {}
        }
        let later = p.now + Duration::from_secs(10);
        p.ends[1].timeout(later);
        proptest::prop_assert!(p.ends[1].greeting_count() <= 1);
    }
}
