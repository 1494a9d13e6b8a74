//! The sans-IO player in memory: random frames never panic it or change it, and the
//! full-precision refresh (zoom-out) recovers a stream the zoom-in scale can no longer follow.

use qnash::core::ne;
use qnash::core::rng::SplitMix64;
use qnash::player::{Arrival, Player};
use qnash::scenario::{Mode, Scenario};
use qnash::sim::{build_players, player_config};

fn paper(overrides: &[&str]) -> (Scenario, Vec<f64>) {
    let ov: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let sc = Scenario::load(None, &ov).unwrap();
    let eq = ne::solve(sc.game(), &sc.init[0]).unwrap();
    (sc, eq.ne)
}

/// Runs the players in memory like the simulator, delivering refreshes as resyncs; returns the
/// total error at the end.
fn drive(sc: &Scenario, players: &mut [Player], mut between: impl FnMut(&mut [Player], u64)) -> f64 {
    for k in 0..sc.ticks() {
        let now = k as f64 * sc.period;
        let out: Vec<_> = players.iter_mut().map(|p| p.on_tick(k, now).unwrap()).collect();
        for (i, o) in out.iter().enumerate() {
            for &(j, _) in sc.graph.neighbors(i) {
                players[j].on_frame(i, &o.frame, Arrival::Sampled).unwrap();
                if let Some(state) = &o.refresh {
                    players[j].resync_peer(i, state.clone(), Arrival::Sampled).unwrap();
                }
            }
        }
        between(players, k);
    }
    let end = sc.ticks() as f64 * sc.period;
    players
        .iter_mut()
        .map(|p| {
            p.advance_to(end);
            p.error() * p.error()
        })
        .sum::<f64>()
        .sqrt()
}

#[test]
fn ten_thousand_random_frames_never_panic_and_never_change_a_player() {
    let (sc, ne) = paper(&["run.duration=10"]);
    let mut clean = build_players(&sc, &ne, Mode::Quantized);
    let reference = drive(&sc, &mut clean, |_, _| {});
    let mut players = build_players(&sc, &ne, Mode::Quantized);
    let mut rng = SplitMix64::new(0x5eed_f00d);
    let mut refused = 0;
    let faulted = drive(&sc, &mut players, |ps, k| {
        if k % 4 != 0 {
            return;
        }
        for _ in 0..100 {
            let target = (rng.next_u64() % ps.len() as u64) as usize;
            let from = sc.graph.neighbors(target)[0].0;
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
    assert!(players[0].on_frame(2, &[0, 0, 0], Arrival::Sampled).is_err());
    // The remaining 7,500 of the 10,000: arbitrary bytes into every decoder position.
    let mut p = build_players(&sc, &ne, Mode::Quantized).remove(0);
    for _ in 0..7500 {
        let mut bytes = vec![0u8; (rng.next_u64() % 8) as usize];
        rng.fill_bytes(&mut bytes);
        let _ = p.on_frame(1, &bytes, Arrival::Sampled);
    }
}

#[test]
fn refresh_zooms_out_a_stream_the_scale_can_no_longer_follow() {
    // A scale far too small for the estimates' motion: every message saturates.
    let set = ["quantizer.scale0=0.01", "quantizer.initial_levels=2000"];
    let (sc, ne) = paper(&set);
    let mut plain = build_players(&sc, &ne, Mode::Quantized);
    let stuck = drive(&sc, &mut plain, |_, _| {});
    let mut refreshed: Vec<Player> = (0..sc.graph.players())
        .map(|i| {
            let mut cfg = player_config(&sc, i, &ne, Mode::Quantized);
            cfg.refresh_after = Some(3);
            Player::new(cfg, sc.init[i].clone())
        })
        .collect();
    let recovered = drive(&sc, &mut refreshed, |_, _| {});
    let refreshes: u64 = refreshed.iter().map(|p| p.stats().refreshes).sum();
    assert!(refreshes > 0);
    assert!(stuck > 1.0, "without a zoom-out the run cannot converge: {stuck}");
    assert!(recovered < 1e-4, "with it, it does: {recovered} after {refreshes} refreshes");
    // Every copy still agrees with its owner after the refreshes.
    for (i, p) in refreshed.iter().enumerate() {
        for &(j, _) in sc.graph.neighbors(i) {
            assert_eq!(refreshed[j].peer_state(i), Some(p.own_state()));
        }
    }
}
