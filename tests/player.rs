//! The sans-IO player in memory: random frames never panic it or change it, and the
//! full-precision refresh (zoom-out) recovers a stream the zoom-in scale can no longer follow.

use qnash::core::id::PlayerId;
use qnash::core::rng::SplitMix64;
use qnash::player::{Arrival, Player};
use qnash::scenario::{Scenario, Setup};

fn paper(overrides: &[&str]) -> Setup {
    let ov: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Setup::new(Scenario::load(None, &ov).unwrap()).unwrap()
}

fn id(i: usize) -> PlayerId {
    PlayerId::from_index(i)
}

/// Runs the players in memory like the simulator, delivering refreshes as resyncs; returns the
/// total error at the end.
fn drive(setup: &Setup, players: &mut [Player], mut between: impl FnMut(&mut [Player], u64)) -> f64 {
    let (sc, sampling) = (&setup.scenario, setup.sampling());
    for k in 0..sampling.ticks {
        let now = sampling.time(k);
        let out: Vec<_> = players.iter_mut().map(|p| p.on_tick(k, now).unwrap()).collect();
        for (i, o) in out.iter().enumerate() {
            for &(j, _) in sc.graph.neighbors(i) {
                players[j].on_frame(id(i), &o.frame, Arrival::Sampled).unwrap();
                if let Some(state) = &o.refresh {
                    players[j].resync_peer(id(i), state.clone(), Arrival::Sampled).unwrap();
                }
            }
        }
        between(players, k);
    }
    players
        .iter_mut()
        .map(|p| {
            p.advance_to(sampling.end());
            p.error() * p.error()
        })
        .sum::<f64>()
        .sqrt()
}

#[test]
fn ten_thousand_random_frames_never_panic_and_never_change_a_player() {
    let setup = paper(&["run.duration=10"]);
    let sc = &setup.scenario;
    let mut clean = setup.players();
    let reference = drive(&setup, &mut clean, |_, _| {});
    let mut players = setup.players();
    let mut rng = SplitMix64::new(0x5eed_f00d);
    let mut refused = 0;
    let faulted = drive(&setup, &mut players, |ps, k| {
        if k % 4 != 0 {
            return;
        }
        for _ in 0..100 {
            let target = (rng.next_u64() % ps.len() as u64) as usize;
            let from = id(sc.graph.neighbors(target)[0].0);
            // Wrong lengths only: a frame of the right length is indistinguishable from a real
            // one, which is why frames travel only on authenticated links.
            let mut len = (rng.next_u64() % 12) as usize;
            if len == 3 {
                len = 4;
            }
            let mut bytes = vec![0u8; len];
            rng.fill_bytes(&mut bytes);
            let before = (ps[target].own_digest(), ps[target].copy_digests(), ps[target].state().to_vec());
            assert!(ps[target].on_frame(from, &bytes, Arrival::Sampled).is_err());
            assert_eq!(before, (ps[target].own_digest(), ps[target].copy_digests(), ps[target].state().to_vec()));
            refused += 1;
        }
    });
    assert_eq!(refused, 25 * 100);
    assert_eq!(faulted.to_bits(), reference.to_bits(), "refused frames changed the run");
    // And frames that decode but come from a non-neighbour are refused too.
    assert!(players[0].on_frame(id(2), &[0, 0, 0], Arrival::Sampled).is_err());
    // The remaining 7,500 of the 10,000: arbitrary bytes into every decoder position.
    let mut p = setup.players().remove(0);
    for _ in 0..7500 {
        let mut bytes = vec![0u8; (rng.next_u64() % 8) as usize];
        rng.fill_bytes(&mut bytes);
        let _ = p.on_frame(id(1), &bytes, Arrival::Sampled);
    }
}

#[test]
fn refresh_zooms_out_a_stream_the_scale_can_no_longer_follow() {
    // A scale far too small for the estimates' motion: every message saturates.
    let setup = paper(&["quantizer.scale0=0.01", "quantizer.initial_levels=2000"]);
    let sc = &setup.scenario;
    let mut plain = setup.players();
    let stuck = drive(&setup, &mut plain, |_, _| {});
    let mut refreshed: Vec<Player> = PlayerId::all(sc.graph.players())
        .map(|i| {
            let mut cfg = setup.player_config(i);
            cfg.refresh_after = Some(3);
            Player::new(cfg, sc.init.row(i.index()).into_owned()).unwrap()
        })
        .collect();
    let recovered = drive(&setup, &mut refreshed, |_, _| {});
    let refreshes: u64 = refreshed.iter().map(|p| p.stats().refreshes).sum();
    assert!(refreshes > 0);
    assert!(stuck > 1.0, "without a zoom-out the run cannot converge: {stuck}");
    assert!(recovered < 1e-4, "with it, it does: {recovered} after {refreshes} refreshes");
    // Every copy still agrees with its owner after the refreshes.
    for (i, p) in refreshed.iter().enumerate() {
        for &(j, _) in sc.graph.neighbors(i) {
            assert_eq!(refreshed[j].peer_state(id(i)), Some(p.own_state()));
        }
    }
}
