//! Which copy a rebuild takes of a stream whose owner died.
//!
//! A holder's copy is right up to the last tag its link verified; the frames it applied after
//! that are its owner's only if nothing changed them on the way, and the owner, dead, can no
//! longer tag them. Bytes forged into the link in that window move a copy past every honest
//! one. So a copy further along than another wins only where a tag proved its lead. Two honest
//! copies a frame or two apart (one still in flight at the kill) then rebuild from the lesser,
//! and the other is set back to it; a holder cut off long before (its copy sealed by a tag when
//! its link closed) loses to one that a tag proved past it.

use crate::core::id::PlayerId;
use crate::player::StreamState;

/// One holder's answer for a stream a rejoin asked for.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Offer {
    pub(crate) holder: PlayerId,
    pub(crate) state: StreamState,
    /// Its link from the owner was never found tampered with since its last resync.
    pub(crate) proven: bool,
    /// How far a tag proved the copy (exclusive, as a position is; at most `state.next_k`).
    pub(crate) proven_to: u64,
}

/// What a rebuild takes of a stream.
#[derive(Debug, PartialEq)]
pub(crate) enum Choice<'a> {
    Copy(&'a Offer),
    /// The owner's own checkpoint, where every copy was found tampered with and none is proven
    /// past it.
    Checkpoint(&'a StreamState),
}

/// What a rebuild takes: the copy equal to the owner's own checkpoint, which vouches for it;
/// else, among the proven offers, the furthest one whose lead over every offer behind it a tag
/// proved. Where every copy was found tampered with: the checkpoint if a tag proved none past
/// it, else the same rule among them. None only when there are no offers.
pub(crate) fn choose<'a>(offers: &'a [Offer], checkpoint: Option<&'a StreamState>) -> Option<Choice<'a>> {
    if let Some(o) = checkpoint.and_then(|c| offers.iter().find(|o| o.state == *c)) {
        return Some(Choice::Copy(o));
    }
    let any_proven = offers.iter().any(|o| o.proven);
    if let Some(c) = checkpoint.filter(|c| !any_proven && offers.iter().all(|o| o.proven_to <= c.next_k)) {
        return Some(Choice::Checkpoint(c));
    }
    furthest_proven(offers, any_proven).map(Choice::Copy)
}

fn furthest_proven(offers: &[Offer], any_proven: bool) -> Option<&Offer> {
    let mut pool: Vec<&Offer> = offers.iter().filter(|o| o.proven || !any_proven).collect();
    // At one position, the copy proven furthest first.
    pool.sort_by_key(|o| (o.state.next_k, std::cmp::Reverse(o.proven_to), o.holder));
    let mut chosen = *pool.first()?;
    // The furthest position strictly behind the offers at `at` (the pool is in order).
    let (mut behind, mut at) = (None, chosen.state.next_k);
    for o in pool {
        if o.state.next_k > at {
            (behind, at) = (Some(at), o.state.next_k);
        }
        // Positions are exclusive: proven to b proves what the copy at b holds, none of a lead.
        if o.state.next_k > chosen.state.next_k && behind.is_none_or(|b| o.proven_to > b) {
            chosen = o;
        }
    }
    Some(chosen)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::quantizer::Epoch;

    fn offer(holder: u32, next_k: u64, proven_to: u64, proven: bool) -> Offer {
        let state = StreamState { next_k, xhat: vec![next_k as f64 + f64::from(holder) / 10.0], epoch: Epoch { k0: 0, scale: 1.0 } };
        Offer { holder: PlayerId::from_number(holder).expect("ids from 1"), state, proven, proven_to }
    }

    fn chosen(offers: &[Offer]) -> (u32, u64) {
        match choose(offers, None) {
            Some(Choice::Copy(o)) => (o.holder.number(), o.state.next_k),
            other => panic!("a copy, not {other:?}"),
        }
    }

    fn holder(c: Option<Choice>) -> Option<u32> {
        match c {
            Some(Choice::Copy(o)) => Some(o.holder.number()),
            _ => None,
        }
    }

    #[test]
    fn a_lead_counts_only_where_a_tag_proved_it() {
        // Forged frames moved holder 2's copy from 122 to 128 after its last tag at 64.
        assert_eq!(chosen(&[offer(2, 128, 64, true), offer(5, 122, 64, true)]), (5, 122));
        // Two honest copies a frame apart: the lesser, and the other is set back to it.
        assert_eq!(chosen(&[offer(2, 122, 64, true), offer(5, 121, 64, true)]), (5, 121));
        // A holder cut off at 50 (sealed there) against one that a tag proved to 64.
        assert_eq!(chosen(&[offer(2, 50, 50, true), offer(5, 122, 64, true)]), (5, 122));
        // All three: the stale one is passed, the forged lead is not taken.
        assert_eq!(chosen(&[offer(1, 50, 50, true), offer(2, 128, 64, true), offer(5, 122, 64, true)]), (5, 122));
        // Equal positions: the first holder, whatever order the answers came in.
        assert_eq!(chosen(&[offer(5, 122, 64, true), offer(2, 122, 64, true)]), (2, 122));
        // ...unless another is proven further there.
        assert_eq!(chosen(&[offer(2, 122, 64, true), offer(5, 122, 122, true)]), (5, 122));
        // Both proven to 128, one then cut off there, the other six frames further, unproven.
        assert_eq!(chosen(&[offer(2, 128, 128, true), offer(5, 134, 128, true)]), (2, 128));
        // The owner's own answer is proven all the way and wins over a copy forged past it.
        assert_eq!(chosen(&[offer(3, 130, 64, true), offer(4, 125, 125, true)]), (4, 125));
    }

    #[test]
    fn a_proven_copy_wins_over_an_unproven_one_and_an_unproven_one_serves_alone() {
        assert_eq!(chosen(&[offer(2, 5, 5, true), offer(4, 20, 0, false)]), (2, 5));
        assert_eq!(chosen(&[offer(4, 20, 0, false)]), (4, 20));
        assert!(choose(&[], None).is_none());
    }

    #[test]
    fn the_owners_checkpoint_vouches_for_the_copy_equal_to_it() {
        let offers = [offer(2, 122, 64, true), offer(5, 121, 64, true)];
        let own = offers[0].state.clone();
        assert_eq!(holder(choose(&offers, Some(&own))), Some(2));
        // A checkpoint equal to no copy (stale, or older than both) vouches for nothing.
        let stale = StreamState { next_k: 121, ..own };
        assert_eq!(holder(choose(&offers, Some(&stale))), Some(5));
    }

    #[test]
    fn a_checkpoint_wins_over_copies_all_found_tampered_with_unless_a_tag_proved_one_past_it() {
        let own = offer(4, 10, 10, true).state;
        let forged = [offer(3, 12, 8, false)];
        assert_eq!(choose(&forged, Some(&own)), Some(Choice::Checkpoint(&own)));
        let proven_past = [offer(3, 12, 11, false)];
        assert_eq!(holder(choose(&proven_past, Some(&own))), Some(3));
        // One copy not found tampered with: the copies decide, and the checkpoint is refused
        // unless it equals the one taken.
        assert_eq!(holder(choose(&[offer(3, 12, 8, false), offer(5, 11, 8, true)], Some(&own))), Some(5));
    }
}
