//! Player ids. Arrays are indexed from 0 inside the library; people and the wire count players
//! from 1, as the paper does. [`PlayerId`] holds the index and is the one place that converts.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A player: 0-based inside, 1-based when printed, serialised or parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PlayerId(u32);

impl PlayerId {
    /// From a 0-based array index.
    pub fn from_index(i: usize) -> Self {
        Self(u32::try_from(i).expect("player counts are capped far below u32::MAX"))
    }

    /// From the 1-based number a person or the wire uses; None for 0.
    pub fn from_number(n: u32) -> Option<Self> {
        n.checked_sub(1).map(Self)
    }

    /// From a 1-based number, checked against the run's N players.
    pub fn checked(n: u32, players: usize) -> Option<Self> {
        Self::from_number(n).filter(|p| p.index() < players)
    }

    /// The 0-based array index.
    pub fn index(self) -> usize {
        self.0 as usize
    }

    /// The 1-based number.
    pub fn number(self) -> u32 {
        self.0 + 1
    }

    /// Every id of a run of `players`.
    pub fn all(players: usize) -> impl Iterator<Item = PlayerId> {
        (0..players).map(Self::from_index)
    }
}

impl fmt::Display for PlayerId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Forward to the number's own Display so width and alignment (the edge tables' `{:>5}`)
        // apply; write! would drop them.
        fmt::Display::fmt(&self.number(), f)
    }
}

impl Serialize for PlayerId {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u32(self.number())
    }
}

impl<'de> Deserialize<'de> for PlayerId {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let n = u32::deserialize(d)?;
        Self::from_number(n).ok_or_else(|| serde::de::Error::custom("player ids start at 1"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_based_outside_zero_based_inside() {
        let p = PlayerId::from_index(4);
        assert_eq!((p.index(), p.number(), p.to_string()), (4, 5, "5".to_string()));
        assert_eq!(PlayerId::from_number(5), Some(p));
        assert_eq!(PlayerId::from_number(0), None);
        assert_eq!(PlayerId::checked(6, 5), None);
        assert_eq!(serde_json::to_string(&p).unwrap(), "5");
        assert_eq!(serde_json::from_str::<PlayerId>("5").unwrap(), p);
        assert!(serde_json::from_str::<PlayerId>("0").is_err());
        assert_eq!(format!("[{p:>3}]"), "[  5]", "tables pad ids");
        let bytes = postcard::to_stdvec(&p).unwrap();
        assert_eq!(postcard::from_bytes::<PlayerId>(&bytes).unwrap(), p);
    }
}
