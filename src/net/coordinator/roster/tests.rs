//! Rejoin decisions under kills in any number and order.

use super::*;
use crate::core::graph::Graph;

fn id(n: u32) -> PlayerId {
    PlayerId::from_number(n).unwrap()
}

fn state(next_k: u64) -> StreamState {
    StreamState { next_k, xhat: vec![next_k as f64], epoch: Epoch { k0: 0, scale: 1.0 } }
}

fn roster(players: usize) -> Roster {
    let mut r = Roster::new(players);
    for i in r.ids().collect::<Vec<_>>() {
        r.slot_mut(i).phase = Phase::Live;
    }
    r
}

fn rejoining(r: &mut Roster, i: PlayerId, checkpoint: Option<StreamState>) {
    r.slot_mut(i).phase = Phase::Rejoining(Box::new(Rejoin::new(String::new(), checkpoint, Duration::ZERO)));
}

#[test]
fn a_stream_comes_from_its_owner_else_from_any_live_neighbour() {
    let g = Graph::ring(5).unwrap();
    let mut r = roster(5);
    assert_eq!(r.source(&g, id(1), false), Source::Ask(vec![id(1)]));
    r.slot_mut(id(1)).phase = Phase::Down;
    assert_eq!(r.source(&g, id(1), false), Source::Ask(vec![id(2), id(5)]));
    // Adjacent kills: 1's copy survives at 5 alone.
    r.slot_mut(id(2)).phase = Phase::Down;
    assert_eq!(r.source(&g, id(1), false), Source::Ask(vec![id(5)]));
    assert_eq!(r.source(&g, id(2), false), Source::Ask(vec![id(3)]));
}

#[test]
fn on_a_path_a_stream_whose_holders_are_all_down_is_lost_or_waited_for() {
    let g = Graph::path(5).unwrap();
    let mut r = roster(5);
    r.slot_mut(id(1)).phase = Phase::Down;
    r.slot_mut(id(2)).phase = Phase::Down;
    assert_eq!(r.source(&g, id(1), false), Source::Lost);
    assert_eq!(r.source(&g, id(1), true), Source::Wait, "with checkpoints, the owner may bring it back");
    assert_eq!(r.source(&g, id(2), false), Source::Ask(vec![id(3)]));
    // The owner rejoins with its checkpoint: that is the source.
    rejoining(&mut r, id(1), Some(state(100)));
    assert_eq!(r.source(&g, id(1), true), Source::Checkpoint(state(100)));
    rejoining(&mut r, id(2), None);
    assert_eq!(r.source(&g, id(2), true), Source::Ask(vec![id(3)]));
}

#[test]
fn a_welcomed_player_holds_its_streams_and_a_dying_one_does_not() {
    let g = Graph::ring(3).unwrap();
    let mut r = roster(3);
    r.slot_mut(id(1)).phase = Phase::Welcomed;
    r.slot_mut(id(2)).phase = Phase::Dying;
    assert!(r.holds(id(1)) && !r.holds(id(2)));
    assert_eq!(r.source(&g, id(2), false), Source::Ask(vec![id(1), id(3)]));
    assert!(r.may_rejoin(id(2)), "a new process may register before the old connection is seen closing");
    assert!(!r.may_rejoin(id(1)) && !r.may_rejoin(id(3)));
}

#[test]
fn answers_go_to_every_rejoin_that_asked_and_the_furthest_proven_wins() {
    let mut r = roster(5);
    rejoining(&mut r, id(1), None);
    rejoining(&mut r, id(2), None);
    r.rejoin_mut(id(1)).unwrap().asked.insert(id(3), vec![id(3), id(4)]);
    r.rejoin_mut(id(2)).unwrap().asked.insert(id(3), vec![id(3)]);
    r.answer(&offer(id(4), 7, true), id(3));
    // The owner's own copy: proven all the way.
    r.answer(&offer(id(3), 9, true), id(3));
    r.answer(&offer(id(3), 1, true), id(3)); // a second answer from a holder no longer asked: ignored
    for i in [id(1), id(2)] {
        let j = r.rejoin_mut(i).unwrap();
        assert_eq!(j.got[&id(3)], state(9));
        assert!(j.asked[&id(3)].is_empty());
    }
}

fn offer(holder: PlayerId, next_k: u64, proven: bool) -> Offer {
    Offer { holder, state: state(next_k), proven, proven_to: next_k }
}

#[test]
fn a_proven_copy_wins_over_an_unproven_one_however_far_along_and_an_unproven_one_serves_alone() {
    for order in [[false, true], [true, false]] {
        let mut r = roster(5);
        rejoining(&mut r, id(1), None);
        r.rejoin_mut(id(1)).unwrap().asked.insert(id(3), vec![id(2), id(4)]);
        for (h, proven) in [id(2), id(4)].into_iter().zip(order) {
            // The unproven copy is further along: forged frames moved it.
            r.answer(&offer(h, if proven { 5 } else { 20 }, proven), id(3));
        }
        let j = r.rejoin_mut(id(1)).unwrap();
        assert_eq!(&j.got[&id(3)], &state(5), "answers {order:?}");
    }
    let mut r = roster(5);
    rejoining(&mut r, id(1), None);
    r.rejoin_mut(id(1)).unwrap().asked.insert(id(3), vec![id(2)]);
    r.answer(&offer(id(2), 20, false), id(3));
    assert_eq!(r.rejoin_mut(id(1)).unwrap().got[&id(3)], state(20), "no proven copy came: the unproven one serves");
}

#[test]
fn a_rejoin_takes_a_copy_that_forged_frames_moved_past_another_only_where_a_tag_proved_its_lead() {
    let mut r = roster(5);
    rejoining(&mut r, id(1), None);
    r.rejoin_mut(id(1)).unwrap().asked.insert(id(1), vec![id(2), id(5)]);
    r.answer(&Offer { proven_to: 64, ..offer(id(2), 128, true) }, id(1));
    assert_eq!(r.rejoin_mut(id(1)).unwrap().got[&id(1)], state(128), "one answer so far");
    r.answer(&Offer { proven_to: 64, ..offer(id(5), 122, true) }, id(1));
    assert_eq!(r.rejoin_mut(id(1)).unwrap().got[&id(1)], state(122));
}

#[test]
fn a_holder_that_goes_down_is_no_longer_waited_for() {
    let mut r = roster(4);
    rejoining(&mut r, id(1), None);
    r.rejoin_mut(id(1)).unwrap().asked.insert(id(2), vec![id(2), id(4)]);
    r.holder_gone(id(2));
    assert_eq!(r.rejoin_mut(id(1)).unwrap().asked[&id(2)], vec![id(4)]);
    r.holder_gone(id(4));
    assert!(r.rejoin_mut(id(1)).unwrap().asked[&id(2)].is_empty(), "the plan asks again, elsewhere");
}

#[test]
fn every_player_down_at_once_is_every_stream_lost_without_checkpoints() {
    let g = Graph::ring(4).unwrap();
    let mut r = roster(4);
    for i in r.ids().collect::<Vec<_>>() {
        r.slot_mut(i).phase = Phase::Down;
    }
    for i in r.ids().collect::<Vec<_>>() {
        assert_eq!(r.source(&g, i, false), Source::Lost);
    }
    let s = restarted_stream(&[1.0, 2.0], 40, 3.0);
    assert_eq!((s.next_k, s.epoch.k0, s.epoch.scale, s.xhat.clone()), (40, 40, 3.0, vec![1.0, 2.0]));
}
