//! A link's catch-up on a real loopback socket, with a host that only holds the send side: what
//! the peer reads on a connection that comes up after this end's stream ended.

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;

use super::{Host, Link, LinkEvent, LinkSpec, LinkStart, OutItem, OutKind, Refusals, SendSide};
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::net::proto::{LinkSession, Resume, Resync};
use crate::net::transport::{connect, Listener, READ_CHUNK};
use crate::net::wire::{Control, Item, StreamReader, Wire};
use crate::player::LinkCodec;

struct SendOnly {
    side: SendSide,
}

impl Host for SendOnly {
    fn side(&mut self, _: usize) -> &mut SendSide {
        &mut self.side
    }
    fn deliver(&mut self, _: usize, _: Item) {}
    fn event(&mut self, _: usize, _: LinkEvent) {}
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

fn data(k: u64) -> OutItem {
    let state = Resync { next_k: k + 1, xhat: vec![k as f64], epoch: Epoch { k0: 0, scale: 1.0 } };
    let bytes = crate::core::codec::encode_f64(&[k as f64]).into();
    OutItem { k, kind: OutKind::Data { payload_bits: 64 }, bytes, state: Arc::new(state) }
}

/// Six frames (the history keeps the last three) and the stream's end, all sent while the link
/// was down; then a connection comes up with the peer at `resume`, and the run ends.
async fn read_by_a_peer_resuming_at(resume: Resume) -> Vec<Item> {
    let wire = Wire::new(LinkCodec::Float64 { n: 1 }, 4);
    let secret: Arc<[u8]> = Arc::from(&b"secret"[..]);
    let spec = LinkSpec {
        me: id(1),
        peer: id(2),
        peer_addr: String::new(),
        secret: secret.clone(),
        digest: "run".into(),
        wire: wire.clone(),
        history: 3,
        tag_every: 4,
        start: LinkStart::default(),
    };
    let host = Rc::new(RefCell::new(SendOnly { side: spec.send_side() }));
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
