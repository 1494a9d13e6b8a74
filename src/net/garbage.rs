//! The garbage fault: connections to a player's data port that send random bytes, lying length
//! prefixes, handshakes with the wrong version, digest or ids, and well-formed handshakes with a
//! wrong MAC. Every one must be refused and counted, and change nothing.

use tokio::task::JoinSet;

use super::proto::{self, LinkMsg, Resume, PROTOCOL_VERSION};
use super::{timeouts, transport};
use crate::core::id::PlayerId;
use crate::core::rng::SplitMix64;

/// What one connection tries.
pub(crate) fn attempt(i: u32, rng: &mut SplitMix64, digest: &str, target: PlayerId, neighbour: PlayerId) -> Vec<Vec<u8>> {
    let hello = |version, digest: &str, from, to| {
        proto::encode(&LinkMsg::Hello { version, digest: digest.into(), from, to, nonce: [7; 32], resume: Resume::at(0, 0) })
    };
    match i % 6 {
        0 => {
            // A complete length-prefixed message of random bytes: refused at once, not waited on.
            let mut body = vec![0u8; 1 + (rng.next_u64() % 255) as usize];
            rng.fill_bytes(&mut body);
            let mut junk = (body.len() as u32).to_be_bytes().to_vec();
            junk.extend(body);
            vec![junk]
        }
        1 => vec![vec![0x7f, 0xff, 0xff, 0xff, 1, 2, 3]],
        2 => vec![hello(PROTOCOL_VERSION + 1 + (rng.next_u64() % 100) as u32, digest, neighbour, target)],
        3 => vec![hello(PROTOCOL_VERSION, "0000000000000000", neighbour, target)],
        4 => vec![hello(PROTOCOL_VERSION, digest, neighbour, PlayerId::from_index(target.index() + 1000))],
        _ => {
            let mut mac = [0u8; 32];
            rng.fill_bytes(&mut mac);
            vec![hello(PROTOCOL_VERSION, digest, neighbour, target), proto::encode(&LinkMsg::Response { mac })]
        }
    }
}

/// Opens `connections` bad connections to `addr`, 32 at a time; returns how many were made.
pub async fn flood(addr: String, digest: String, target: PlayerId, neighbour: PlayerId, connections: u32, seed: u64) -> u32 {
    tracing::info!(%addr, %target, connections, seed, "garbage fault: seed");
    let mut rng = SplitMix64::new(seed);
    let mut set = JoinSet::new();
    let mut made = 0;
    for i in 0..connections {
        let parts = attempt(i, &mut rng, &digest, target, neighbour);
        let addr = addr.clone();
        set.spawn(async move {
            let run = async {
                let (mut r, mut w) = transport::connect(&addr).await.ok()?;
                for (n, p) in parts.iter().enumerate() {
                    w.raw(p).await.ok()?;
                    if n + 1 < parts.len() {
                        // Wait for the Challenge before the forged Response.
                        let _ = r.recv_timeout::<LinkMsg>(timeouts::GARBAGE_REPLY).await;
                    }
                }
                let _ = r.recv_timeout::<LinkMsg>(timeouts::GARBAGE_REPLY).await;
                Some(())
            };
            tokio::time::timeout(timeouts::GARBAGE_ATTEMPT, run).await.ok().flatten().is_some()
        });
        while set.len() >= 32 {
            made += set.join_next().await.and_then(|r| r.ok()).map_or(0, |ok| ok as u32);
        }
    }
    while let Some(r) = set.join_next().await {
        made += r.map_or(0, |ok| ok as u32);
    }
    made
}
