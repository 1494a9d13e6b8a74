//! The largest scenario and run qnash accepts. Each limit keeps one command's memory and time
//! within what a 24 GiB machine has, and each is checked before anything is allocated or
//! converted, so a hostile file is refused in milliseconds with the key and the limit.
//!
//! | what | limit |
//! |---|---|
//! | the scenario text | [`MAX_SCENARIO_BYTES`] (4 MiB) |
//! | `name` (the folder `results/<name>/`) | [`MAX_NAME_BYTES`] (255), one plain path component |
//! | elements of one array, counted before parsing | [`MAX_ARRAY_LEN`] (499,500: `graph.edges` of a complete graph of 1,000 players, about what 4 MiB of text holds) |
//! | keys and table headers, counted before parsing | [`MAX_KEYS`] (65,536: about 9,000 faults) |
//! | arrays and inline tables nested | [`MAX_NESTING`] (8; a scenario needs 3) |
//! | players N | [`MAX_PLAYERS`] (10,000; `qnash run` on one machine: what [`MAX_MEMORY`] holds, about 1,300) |
//! | dimension n (all actions) | [`MAX_DIM`] (20,000; a quadratic game's H, written out, is bounded by the text's size) |
//! | dimension n of a kind of one's own ([`super::games`]) | [`MAX_ESTIMATED_DIM`] (100: its constants come from n x n Jacobians or its dense H, in every process) |
//! | ticks (duration / T) | [`MAX_TICKS`] (10,000,000) |
//! | period T | [`MAX_PERIOD`] (3,600 s) |
//! | RK4 sub-steps per period | [`MAX_SUBSTEPS`] (100,000) |
//! | L and L0 | [`MAX_LEVELS`] (2^20), the automatic L0 too |
//! | a fault's duration | the run's duration, and a kill must end before the run does |
//! | a delay's ms | the run's duration |
//! | a garbage fault's connections | [`MAX_GARBAGE`] (100,000) |
//! | the run's estimated memory | [`MAX_MEMORY`] (16 GiB, see [`memory`]): one process at load, N + 1 for `qnash run`, the coordinator alone for `qnash coordinator` |
//! | `--time-scale` | [`TIME_SCALE`] (1e-3 to 1e6) |

/// Bytes of scenario text: a file, or the text after `--set` overrides.
pub const MAX_SCENARIO_BYTES: usize = 4 << 20;
/// Before parsing (see `scan.rs`): the TOML parser keeps about 200 bytes a value and 1.7 KB a
/// key, so these keep it within about 110 MB for the longest array and 110 MB for the keys
/// (peak RSS of `qnash sim`), where 4 MiB of one array or of keys cost it 420 and 520 MB. The
/// longest array a scenario needs is the edge list of the complete graph on 1,000 players,
/// about as long as 4 MiB of text holds (larger graphs are given by kind); the others (H's rows and columns, the estimates, the per-player lists) hold at most
/// [`MAX_DIM`] values each, and a scenario needs about 6 keys a fault and 40 besides. What the
/// scan cannot bound is a text of many legitimate rows: H written out at n = 1,414 is 2 million
/// values and costs the parser 360 MB, as it did before.
pub const MAX_ARRAY_LEN: usize = 1000 * 999 / 2;
/// Keys and table headers, counted before parsing: enough for about 9,000 faults.
pub const MAX_KEYS: usize = 1 << 16;
/// Depth of nested arrays and inline tables, counted before parsing; a scenario needs 3.
pub const MAX_NESTING: usize = 8;
/// A file name's longest on Linux (NAME_MAX).
pub const MAX_NAME_BYTES: usize = 255;
/// Players N of a game.
pub const MAX_PLAYERS: usize = 10_000;
/// Dimension n of a game: all players' actions together.
pub const MAX_DIM: usize = 20_000;
/// A kind of one's own that is not affine has its constants estimated from 64 central-difference
/// Jacobians (2n gradients, an n x n eigen-solve and SVD each) and its equilibrium from Newton
/// steps on them; an affine one without closed forms, from its dense n x n H. Every process of a
/// run does this when it parses the scenario: each player at its Welcome, the tuner for each
/// candidate. The cost grows as n^3; at n = 100 it is a fraction of a second.
pub const MAX_ESTIMATED_DIM: usize = 100;
/// Ticks of a run: `run.duration` / `quantizer.period`.
pub const MAX_TICKS: u64 = 10_000_000;
/// Seconds.
pub const MAX_PERIOD: f64 = 3600.0;
/// RK4 sub-steps per period: `dynamics.substeps`, or the default the gains need.
pub const MAX_SUBSTEPS: usize = 100_000;
/// L (`quantizer.levels`) and L0 (`quantizer.initial_levels`, the automatic one too).
pub const MAX_LEVELS: i64 = 1 << 20;
/// Connections one garbage fault opens (`connections`).
pub const MAX_GARBAGE: u32 = 100_000;
/// The largest magnitude of any number in a scenario: a game's products of such numbers stay
/// finite.
pub const MAX_MAGNITUDE: f64 = 1e100;
/// The longest error message about a scenario's text (the parser quotes the line it failed on).
pub const MAX_ERROR_CHARS: usize = 2000;
/// Bytes, the estimate of [`memory`].
pub const MAX_MEMORY: u64 = 16 << 30;
/// The range of `--time-scale`: from a thousand times slower than simulated time to a million
/// times faster.
pub const TIME_SCALE: (f64, f64) = (1e-3, 1e6);

/// Checks a time-scale against [`TIME_SCALE`] before anything divides by it.
pub fn time_scale(what: &str, v: f64) -> Result<f64, String> {
    let (lo, hi) = TIME_SCALE;
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{what} must be a number in [{lo}, {hi}], got {v}"))
    }
}

/// The largest parts of a run's memory, in bytes, across its processes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Memory {
    /// The game as its structure holds it (O(n) for energy and Cournot, H's nonzeros for a
    /// quadratic game) and the initial estimates as the file gave them, in each player process
    /// and the coordinator.
    pub game: u64,
    /// Each player's x, its integrator's stages and its copies of its neighbours' x_hat.
    pub copies: u64,
    /// The coordinator's rows held until every player reported their tick (at most
    /// [`HELD_ROWS`], whatever the run's length), the figures' envelopes and the final states.
    /// Samples stream to the trajectory file; nothing keeps every tick.
    pub telemetry: u64,
    /// What each process costs whatever the scenario.
    pub base: u64,
}

impl Memory {
    /// The sum of the parts, bytes (saturating).
    pub fn total(&self) -> u64 {
        self.game.saturating_add(self.copies).saturating_add(self.telemetry).saturating_add(self.base)
    }
}

/// The most rows (one player's telemetry for one tick) the coordinator holds while it waits for
/// the other players' rows of their ticks; beyond, the oldest tick is released without the rows
/// it lacks (a player paused that long, or silent). At least 4096 ticks are held: more than a
/// lockstep window and a batch behind the slowest player, at the defaults.
pub const HELD_ROWS: u64 = 1 << 18;

/// Ticks held of a run of `players`.
pub fn held_ticks(players: usize) -> u64 {
    (HELD_ROWS / players.max(1) as u64).max(4096)
}

/// A lockstep window for a run of `players`: the fastest player may run that far ahead of the
/// slowest, and the coordinator holds the rows between. At most half the ticks held, so that
/// rows of honest players are never released before the slowest one's came.
pub fn window(players: usize, window: u64) -> Result<u64, String> {
    let most = held_ticks(players) / 2;
    if window <= most {
        Ok(window)
    } else {
        Err(format!(
            "--window {window} is more than a run of {players} players allows ({most}: half the {} ticks the coordinator holds rows of); the faster players' rows would be released before the slowest one's came",
            held_ticks(players)
        ))
    }
}

/// Columns of a figure, and points of each of its series: two a column (see
/// [`crate::record::envelope`]).
pub const PLOT_COLUMNS: usize = 600;

/// What a process costs whatever the scenario: a player measured 11-12 MiB of peak RSS at 300
/// players (`qnash bench net`), most of it the runtime, its threads' stacks and the binary.
pub const BASE_BYTES: u64 = 12 << 20;

/// Where a run's processes are, for its memory estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Footprint {
    /// `qnash sim` (and what any command loads): every player in one process.
    Sim,
    /// `qnash run`: N player processes and the coordinator on this machine.
    Local,
    /// `qnash coordinator`: the coordinator alone; each player's process is on its own host.
    Coordinator,
}

/// The memory estimate of a run of `players` players with these degrees, dimension `n` and
/// `ticks` ticks, whose game and initial estimates hold `held` numbers, where `footprint`
/// puts its processes and players send their states every `every` ticks; every term
/// saturating.
pub fn memory(
    footprint: Footprint,
    players: usize,
    degrees: impl Iterator<Item = usize>,
    n: usize,
    ticks: u64,
    held: u64,
    every: u64,
) -> Memory {
    let (big_n, n) = (players as u64, n as u64);
    let processes = if footprint == Footprint::Local { big_n.saturating_add(1) } else { 1 };
    let copies: u64 = match footprint {
        Footprint::Coordinator => 0,
        _ => degrees.map(|d| (d as u64).saturating_add(8).saturating_mul(n).saturating_mul(8)).fold(0, u64::saturating_add),
    };
    // The figures' series (at most 400 estimates, a bit rate per player, the error), and every
    // final state twice (the record and the summary).
    let plots = big_n.saturating_add(401).saturating_mul(PLOT_COLUMNS as u64 * 2 * 48);
    let finals = big_n.saturating_mul(n).saturating_mul(16);
    // The coordinator's held ticks: every player's errors, and its state where the tick keeps
    // one (at most one tick in `every`, and the first).
    let held_rows = ticks.min(held_ticks(players));
    let with_states = held_rows.div_ceil(every.max(1)).saturating_add(1).min(held_rows);
    let kept = held_rows
        .saturating_mul(big_n)
        .saturating_mul(96)
        .saturating_add(with_states.saturating_mul(big_n).saturating_mul(n.saturating_mul(8)));
    // The coordinator also keeps every player's t = 0 state for the audit, and a snapshot of
    // its record serialises what it holds into one buffer.
    let rows = match footprint {
        Footprint::Sim => 0,
        _ => kept.saturating_mul(2).saturating_add(big_n.saturating_mul(n).saturating_mul(8)),
    };
    Memory {
        game: processes.saturating_mul(held.saturating_mul(8)),
        copies,
        telemetry: rows.saturating_add(plots).saturating_add(finals),
        base: processes.saturating_mul(BASE_BYTES),
    }
}

/// The largest control messages of a networked run against the 16 MiB any message may be
/// ([`crate::net::proto::MAX_MESSAGE`]), checked before it starts: a restarted player of the
/// largest degree is welcomed back with the scenario text, x* and its own and each neighbour's
/// stream (n values each), and a telemetry batch of `batch` rows carries a state every `every`
/// ticks.
pub fn messages(max_degree: usize, n: usize, text_bytes: usize, batch: u64, every: u64) -> Result<(), String> {
    let cap = crate::net::proto::MAX_MESSAGE as u64;
    let stream = (n as u64).saturating_mul(8).saturating_add(64);
    let welcome = (max_degree as u64 + 2).saturating_mul(stream).saturating_add(text_bytes as u64).saturating_add(4096);
    if welcome > cap {
        return Err(format!(
            "a restarted player of degree {max_degree} would be welcomed back with {} streams of n = {n} values, {}, more than the {} a message may be: a sparser graph or fewer actions",
            max_degree + 1,
            mib(welcome),
            mib(cap)
        ));
    }
    let states = batch.div_ceil(every.max(1)).saturating_add(1).min(batch.max(1));
    let rows = batch.saturating_mul(128).saturating_add(states.saturating_mul(stream));
    if rows > cap {
        return Err(format!(
            "--batch {batch} rows with a state every {every} ticks (--telemetry-every) would be {}, more than the {} a message may be: a smaller --batch or a larger --telemetry-every",
            mib(rows),
            mib(cap)
        ));
    }
    Ok(())
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// Bytes in a human unit, for refusals.
pub fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_run_is_far_inside_the_limits_and_the_review_s_are_not() {
        let local =
            |players, d: usize, n, ticks, held| memory(Footprint::Local, players, std::iter::repeat_n(d, players), n, ticks, held, 1);
        let paper = local(5, 2, 15, 400, 50);
        assert!(paper.total() < 200 << 20, "{paper:?}");
        // duration = 1e7 at T = 0.1: 1e8 ticks, streamed; what is held does not grow with them.
        assert_eq!(local(5, 2, 15, 100_000_000, 50), local(5, 2, 15, 1_000_000, 50));
        // 1,000 Cournot players on a complete graph: each holds 999 copies of 1,000 values.
        assert!(local(1000, 999, 1000, 400, 3000).total() > MAX_MEMORY);
        // On a ring their game is 3,000 numbers a process, not a 1,000 x 1,000 matrix.
        let ring = local(1000, 2, 1000, 50, 3000);
        assert!(ring.game < 32 << 20 && ring.total() < 20 << 30, "{ring:?}");
        // 10,000 on a ring: one process holds them (8 GiB of copies), 10,001 processes do not.
        let sim = memory(Footprint::Sim, 10_000, std::iter::repeat_n(2, 10_000), 10_000, 50, 30_000, 1);
        assert!(sim.total() < MAX_MEMORY && sim.copies > 7 << 30, "{sim:?}");
        assert!(local(10_000, 2, 10_000, 50, 30_000).total() > MAX_MEMORY);
        // Its coordinator alone, states sent at the first and last tick of 50 (1.6 GB of them,
        // twice with the snapshot), the t = 0 and the final states: about 6 GB.
        let coord = |every| memory(Footprint::Coordinator, 10_000, std::iter::repeat_n(2, 10_000), 10_000, 50, 30_000, every);
        assert!(coord(50).copies == 0 && coord(50).base == BASE_BYTES && coord(50).total() < 7 << 30, "{:?}", coord(50));
        assert!(coord(1).total() > MAX_MEMORY, "states every tick: {:?}", coord(1));
        let huge = memory(Footprint::Local, usize::MAX, std::iter::repeat_n(usize::MAX, 3), usize::MAX, u64::MAX, u64::MAX, 0);
        assert!(huge.total() == u64::MAX);
        // A hub of 999 neighbours of 2,000 values each is welcomed back in 15.3 MiB; 1,100 do not fit.
        assert!(messages(999, 2000, 10_000, 64, 50).is_ok());
        assert!(messages(1100, 2000, 10_000, 64, 50).unwrap_err().contains("degree 1100"));
        assert!(messages(2, 20_000, 10_000, 64, 1).is_ok() && messages(2, 20_000, 10_000, 200, 1).unwrap_err().contains("--batch 200"));
        assert!(time_scale("t", 1e-300).is_err() && time_scale("t", f64::NAN).is_err() && time_scale("t", 10.0).is_ok());
    }
}
