//! Links on real loopback sockets, with hosts that hold only the send side and what they were
//! told: what a peer reads on a connection that comes up after this end's stream ended, and two
//! links whose streams both ended that lose their connection.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;
use std::sync::Arc;

use tokio::sync::Notify;

use super::{accept_loop, Host, Link, LinkCmd, LinkEvent, LinkHandles, LinkSpec, LinkStart, OutItem, OutKind, Refusals, Route, SendSide};
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::net::proto::{LinkSession, Resume, Resync};
use crate::net::transport::{connect, Listener, READ_CHUNK};
use crate::net::wire::{Control, Item, StreamReader, Wire};
use crate::player::LinkCodec;

struct SendOnly {
    side: SendSide,
    /// Ups and ends the link told of.
    ups: usize,
    ends: usize,
    news: Rc<Notify>,
}

impl SendOnly {
    fn new(side: SendSide) -> Rc<RefCell<Self>> {
        Rc::new(RefCell::new(Self { side, ups: 0, ends: 0, news: Rc::new(Notify::new()) }))
    }
}

impl Host for SendOnly {
    fn side(&mut self, _: usize) -> &mut SendSide {
        &mut self.side
    }
    fn deliver(&mut self, _: usize, _: Item) {}
    fn event(&mut self, _: usize, ev: LinkEvent) {
        match ev {
            LinkEvent::Up => self.ups += 1,
            LinkEvent::Ended => self.ends += 1,
            _ => {}
        }
        self.news.notify_one();
    }
    fn need(&self) -> u64 {
        u64::MAX
    }
    fn peer_restarted(&mut self, _: usize) -> u64 {
        0
    }
}

fn id(n: u32) -> PlayerId {
    PlayerId::from_number(n).unwrap()
}

fn spec(me: u32, peer: u32, peer_addr: String, history: usize) -> LinkSpec {
    LinkSpec {
        me: id(me),
        peer: id(peer),
        peer_addr,
        secret: Arc::from(&b"secret"[..]),
        digest: "run".into(),
        wire: Wire::new(LinkCodec::Float64 { n: 1 }, 4),
        history,
        tag_every: 4,
        start: LinkStart::default(),
    }
}

fn data(k: u64) -> OutItem {
    let state = Resync { next_k: k + 1, xhat: vec![k as f64], epoch: Epoch { k0: 0, scale: 1.0 } };
    let bytes = crate::core::codec::encode_f64(&[k as f64]).into();
    OutItem { k, kind: OutKind::Data { payload_bits: 64 }, bytes, state: Arc::new(state) }
}

/// Six frames (the history keeps the last three) and the stream's end, all sent while the link
/// was down; then a connection comes up with the peer at `resume`, and the run ends.
async fn read_by_a_peer_resuming_at(resume: Resume) -> Vec<Item> {
    let spec = spec(1, 2, String::new(), 3);
    let (wire, secret) = (spec.wire.clone(), spec.secret.clone());
    let host = SendOnly::new(spec.send_side());
    {
        let side = &mut host.borrow_mut().side;
        (0..6).for_each(|k| side.send(data(k)));
        side.end();
    }
    let (mut link, _handles) = Link::new(host.clone(), 0, spec, Arc::new(Refusals::default()));
    let listener = Listener::bind("127.0.0.1:0").await.unwrap();
    let (mut peer, _peer_writer) = connect(&listener.local_addr().unwrap().to_string()).await.unwrap();
    let (r, w, _) = listener.accept().await.unwrap();
    let session = LinkSession::new(&secret, "run", id(1), id(2), &[1; 32], &resume, &[2; 32]);
    let conn = link.established(r, w, session, resume).await.unwrap();
    // The run is over: the connection closes, so the peer reads to its end.
    drop(conn);
    host.borrow_mut().side.drop_live();
    let mut bytes = Vec::new();
    while peer.read_some(&mut bytes, READ_CHUNK).await.is_ok() {}
    let mut reader = StreamReader::new(wire, resume.next_k);
    reader.push(&bytes);
    std::iter::from_fn(|| reader.next(|_| {}).unwrap()).collect()
}

/// Each item as its kind and the stream position it leaves the reader at.
fn outline(items: &[Item]) -> Vec<(&'static str, u64)> {
    items
        .iter()
        .map(|it| match it {
            Item::Data { k, .. } => ("data", k + 1),
            Item::State { kind, state } => (kind.name(), state.next_k),
            Item::Tag { k, .. } => ("tag", *k),
            Item::End { k } => ("end", *k),
        })
        .collect()
}

#[tokio::test]
async fn a_stream_that_ended_while_the_link_was_down_ends_on_the_next_connection() {
    let resync = Resume { next_k: 2, need: u64::MAX, resync: false };
    let got = read_by_a_peer_resuming_at(resync).await;
    assert!(matches!(got[0], Item::State { kind: Control::Resync, .. }), "older than the history: {got:?}");
    assert_eq!(outline(&got), vec![("resync", 6), ("tag", 6), ("end", 6)], "resynchronised, then ended");
    let replay = read_by_a_peer_resuming_at(Resume::at(4, u64::MAX)).await;
    assert_eq!(outline(&replay), vec![("data", 5), ("data", 6), ("tag", 6), ("end", 6)], "replayed, then ended");
    // It has every frame; the end may have gone out on a connection that died before it arrived.
    let caught_up = read_by_a_peer_resuming_at(Resume::at(6, u64::MAX)).await;
    assert_eq!(outline(&caught_up), vec![("end", 6)]);
}

/// Waits until `host` was told what `told` looks for.
async fn until(host: &Rc<RefCell<SendOnly>>, told: impl Fn(&SendOnly) -> bool) {
    let news = host.borrow().news.clone();
    while !told(&host.borrow()) {
        news.notified().await;
    }
}

#[tokio::test]
async fn links_whose_streams_both_ended_still_come_up_and_end_again() {
    let local = tokio::task::LocalSet::new();
    local
        .run_until(async {
            let listener = Listener::bind("127.0.0.1:0").await.unwrap();
            let (dialer, acceptor) = (spec(1, 2, listener.local_addr().unwrap().to_string(), 8), spec(2, 1, String::new(), 8));
            let (d, a) = (SendOnly::new(dialer.send_side()), SendOnly::new(acceptor.send_side()));
            let refusals = Arc::new(Refusals::default());
            // Both command senders live to the end: a link whose sender is dropped takes the run
            // as over.
            let (d_link, LinkHandles { cmds: d_cmds, .. }) = Link::new(d.clone(), 0, dialer, refusals.clone());
            let (a_link, LinkHandles { cmds: _a_cmds, accepted }) = Link::new(a.clone(), 0, acceptor, refusals.clone());
            let routes = HashMap::from([(id(1), Route { tx: accepted })]);
            tokio::spawn(accept_loop(listener, id(2), "run".into(), Arc::from(&b"secret"[..]), routes, refusals));
            let (d_task, a_task) = (tokio::task::spawn_local(d_link.run()), tokio::task::spawn_local(a_link.run()));
            until(&d, |h| h.ups == 1).await;
            until(&a, |h| h.ups == 1).await;
            d.borrow_mut().side.end();
            a.borrow_mut().side.end();
            until(&d, |h| h.ends == 1).await;
            until(&a, |h| h.ends == 1).await;
            // Both ends arrived; at the run's end a cut like this one can cost the peer the end
            // still in flight, and only a new connection brings it.
            d_cmds.send(LinkCmd::Reset).unwrap();
            tokio::select! {
                _ = async { until(&d, |h| h.ends == 2).await; until(&a, |h| h.ends == 2).await } => {}
                _ = d_task => panic!("the dialer's link stopped once both streams ended"),
                _ = a_task => panic!("the acceptor's link stopped once both streams ended"),
            }
        })
        .await;
}
