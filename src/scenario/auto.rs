//! Keys a scenario may leave to `qnash tune`: absent, or written as `"auto"`. A file with only
//! `[game]` and `[graph]` is a valid scenario whose every tunable key is auto.
//!
//! An auto key's field in [`super::Scenario`] holds a placeholder until the scenario is tuned, so
//! that `qnash ne` and `qnash design` (which need none of them, or only epsilon's scale) work on a
//! bare file. Nothing runs a scenario whose [`super::Scenario::auto`] is not empty: `qnash sim` and
//! `qnash run` tune it first and load the complete text the tuner writes.

use serde::de::{self, Deserializer, Visitor};
use serde::{Deserialize, Serialize};

/// One tunable key. `quantizer.initial_levels = "auto"` is not among them: it has meant "the least
/// L0 that does not saturate the first message" from the start, and a file that says so is complete.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Tunable {
    /// `dynamics.alpha`, the consensus gain.
    Alpha,
    /// `dynamics.epsilon`, the gradient gain.
    Epsilon,
    /// `quantizer.period`, T in seconds.
    Period,
    /// `quantizer.levels`, L.
    Levels,
    /// `quantizer.scale0`, s0.
    Scale0,
    /// `quantizer.decay`, gamma in 1/s.
    Decay,
    /// `run.duration`, in seconds.
    Duration,
}

impl Tunable {
    /// Every tunable key, in their sort order (the order of [`super::Scenario::auto`]).
    pub const ALL: [Tunable; 7] =
        [Tunable::Alpha, Tunable::Epsilon, Tunable::Period, Tunable::Levels, Tunable::Scale0, Tunable::Decay, Tunable::Duration];

    /// The key as written in a scenario file.
    pub fn key(self) -> &'static str {
        match self {
            Tunable::Alpha => "dynamics.alpha",
            Tunable::Epsilon => "dynamics.epsilon",
            Tunable::Period => "quantizer.period",
            Tunable::Levels => "quantizer.levels",
            Tunable::Scale0 => "quantizer.scale0",
            Tunable::Decay => "quantizer.decay",
            Tunable::Duration => "run.duration",
        }
    }

    /// The value an auto key holds until it is tuned. Epsilon's 1 is what `qnash design` scales
    /// the theory's gains by; the others only need to pass validation.
    pub fn placeholder(self) -> f64 {
        match self {
            Tunable::Alpha | Tunable::Epsilon | Tunable::Levels | Tunable::Scale0 => 1.0,
            Tunable::Period => 0.1,
            Tunable::Decay => 0.0,
            Tunable::Duration => 10.0,
        }
    }
}

/// A tunable number as written: a number, or a word that must be "auto".
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Param {
    Num(f64),
    Word(String),
}

impl<'de> Deserialize<'de> for Param {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Param;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number or \"auto\"")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Param, E> {
                Ok(Param::Num(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Param, E> {
                Ok(Param::Num(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Param, E> {
                Ok(Param::Num(v as f64))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Param, E> {
                Ok(Param::Word(v.to_string()))
            }
        }
        d.deserialize_any(V)
    }
}
