//! x^i(0) for every player, held as the file gave it: N rows of n when it listed them, else the
//! actions and the offset step, so that a 1,000-player file of `actions` costs n numbers in
//! every process rather than N n.

use std::borrow::Cow;

/// `[init]`: x^i(0) of every player, in the form the file gave it.
#[derive(Debug, Clone, PartialEq)]
pub enum Init {
    /// `init.estimates`: N rows of n.
    Rows(Vec<Vec<f64>>),
    /// `init.actions` (zeros by default): x^i(0) = actions + step (i - 1) 1.
    Shifted {
        /// `init.actions`: n values, x^1(0).
        actions: Vec<f64>,
        /// `init.offset_step` (0 by default): what each next player adds to every component.
        step: f64,
        /// N, the number of rows it stands for.
        players: usize,
    },
}

impl Init {
    /// N, the number of players (rows).
    pub fn players(&self) -> usize {
        match self {
            Self::Rows(r) => r.len(),
            Self::Shifted { players, .. } => *players,
        }
    }

    /// x^i(0) of player index `i`.
    pub fn row(&self, i: usize) -> Cow<'_, [f64]> {
        match self {
            Self::Rows(r) => Cow::Borrowed(&r[i]),
            Self::Shifted { actions, step, .. } => Cow::Owned(actions.iter().map(|a| a + step * i as f64).collect()),
        }
    }

    /// x^i(0) of every player, in index order.
    pub fn rows(&self) -> impl Iterator<Item = Cow<'_, [f64]>> + '_ {
        (0..self.players()).map(|i| self.row(i))
    }

    /// Numbers held.
    pub fn held_values(&self) -> usize {
        match self {
            Self::Rows(r) => r.iter().map(Vec::len).sum(),
            Self::Shifted { actions, .. } => actions.len(),
        }
    }

    /// max |x^i_r(0)| over every player and component.
    pub fn max_abs(&self) -> f64 {
        match self {
            Self::Rows(r) => r.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs())),
            // Each component moves linearly in i, so its largest magnitude is at an end.
            Self::Shifted { actions, step, players } => {
                let last = players.saturating_sub(1) as f64;
                actions.iter().fold(0.0f64, |m, a| m.max(a.abs()).max((a + step * last).abs()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shifted_rows_are_the_ones_written_out_and_their_largest_value_is_at_an_end() {
        let s = Init::Shifted { actions: vec![1.5, -2.0, 0.25], step: -0.75, players: 4 };
        let rows: Vec<Vec<f64>> = (0..4).map(|i| [1.5, -2.0, 0.25].iter().map(|a| a + -0.75 * i as f64).collect()).collect();
        assert!(s.rows().zip(&rows).all(|(a, b)| a.as_ref() == b.as_slice()));
        assert_eq!(s.max_abs(), Init::Rows(rows).max_abs());
    }
}
