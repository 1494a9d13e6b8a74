//! The numeric core: no I/O, no async, no clock. Everything here is deterministic.

pub mod channel;
pub mod codec;
pub mod design;
pub mod dynamics;
pub mod exact;
pub mod game;
pub mod graph;
pub mod id;
pub mod ne;
pub mod quantizer;
pub mod rng;
pub mod sampling;
