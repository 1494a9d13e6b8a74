//! The run's samples, assembled from the players' rows as they come. A tick is released, in
//! order, once every player reported it, or once every player reported a later one (its row
//! will never come: the process that would have sent it was killed). Only the ticks between the
//! slowest and the fastest player are held, and at most [`crate::scenario::limits::held_ticks`]
//! of them: memory does not grow with the run. What the reports need of the rows is kept per
//! player as they go.

use std::collections::VecDeque;

use crate::core::sampling::Sampling;
use crate::net::proto::Row;
use crate::record::envelope::Envelope;
use crate::record::{total_error, Sample, Series};

/// A sample the shell writes to the trajectory file.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedSample {
    pub k: u64,
    pub t: f64,
    pub player_errors: Vec<f64>,
    pub estimates: Option<Vec<f64>>,
}

impl OwnedSample {
    pub fn sample(&self) -> Sample<'_> {
        Sample { k: self.k, t: self.t, player_errors: &self.player_errors, estimates: self.estimates.as_deref().map(Into::into) }
    }
}

/// The ticks the wire bit rate of the figure is averaged over.
pub fn bitrate_window(ticks: u64) -> u64 {
    (ticks / 2).clamp(1, 10)
}

/// Ticks a flag marked, as runs of consecutive ticks (a missing row ends a run).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Runs {
    runs: Vec<(u64, u64)>,
    pub count: u64,
}

impl Runs {
    fn mark(&mut self, k: u64) {
        self.count += 1;
        match self.runs.last_mut() {
            Some((_, end)) if *end + 1 == k => *end = k,
            _ => self.runs.push((k, k)),
        }
    }

    /// The marked ticks a fault explains: from the first tick of a run inside one of `windows`
    /// to the run's end (the catch-up streak after the fault).
    pub fn explained(&self, windows: &[(u64, u64)]) -> u64 {
        self.runs
            .iter()
            .filter_map(|&(a, b)| {
                windows.iter().filter(|&&(wa, wb)| wa <= b && a <= wb).map(|&(wa, _)| wa.max(a)).min().map(|k0| b - k0 + 1)
            })
            .sum()
    }
}

/// What one player's rows said, over every process it ran as.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlayerRows {
    pub rows: u64,
    /// The earliest tick it sent a row for.
    pub first_k: Option<u64>,
    /// Its t = 0 row's state.
    pub initial_state: Option<Vec<f64>>,
    pub overran: Runs,
    pub late_frames: Runs,
    /// The most saturations a row counted (cumulative in each process).
    pub saturations: u64,
    /// Wire bit rate over the last `window` ticks, reduced for the figure.
    pub bitrate: Envelope,
    recent: VecDeque<(u64, u64)>,
}

impl PlayerRows {
    fn new(t_end: f64, columns: usize) -> Self {
        Self {
            rows: 0,
            first_k: None,
            initial_state: None,
            overran: Runs::default(),
            late_frames: Runs::default(),
            saturations: 0,
            bitrate: Envelope::new(t_end, columns),
            recent: VecDeque::new(),
        }
    }

    fn take(&mut self, r: &Row, sampling: &Sampling, window: u64) {
        self.rows += 1;
        self.first_k.get_or_insert(r.k);
        if r.k == 0 {
            self.initial_state.clone_from(&r.state);
        }
        if r.overran {
            self.overran.mark(r.k);
        }
        if r.late_frames > 0 {
            self.late_frames.mark(r.k);
        }
        self.saturations = self.saturations.max(r.saturations);
        while self.recent.front().is_some_and(|&(k, _)| k + window < r.k) {
            self.recent.pop_front();
        }
        // A restarted player counts from zero again: the difference saturates rather than wrap.
        if let Some(&(_, before)) = self.recent.front().filter(|&&(k, _)| k + window == r.k) {
            let bits = 8.0 * r.frame_bytes.saturating_sub(before) as f64;
            self.bitrate.push(sampling.time(r.k), sampling.per_second(bits / window as f64));
        }
        self.recent.push_back((r.k, r.frame_bytes));
    }
}

/// Serialised whole into a snapshot, but for the samples the shell has not taken (a snapshot is
/// taken only once it took them).
#[derive(serde::Serialize, serde::Deserialize)]
pub(super) struct Assembler {
    sampling: Sampling,
    /// The next tick to release.
    next: u64,
    /// Rows of ticks next, next + 1, ..., per player.
    held: VecDeque<Vec<Option<Row>>>,
    /// Per player: one past the latest tick it sent a row for.
    reached: Vec<u64>,
    players: Vec<PlayerRows>,
    window: u64,
    pub(super) series: Series,
    /// Released samples the shell has not taken yet.
    #[serde(skip)]
    pub(super) out: Vec<OwnedSample>,
    /// Rows that never came: a tick released without them.
    pub(super) missing: u64,
    /// The latest released sample's total error and wire bit rate, for the progress bar.
    pub(super) latest: Option<(f64, f64)>,
}

impl Assembler {
    pub(super) fn new(sampling: Sampling, players: usize, series: Series) -> Self {
        let (t_end, columns) = (series.t_end(), crate::scenario::limits::PLOT_COLUMNS);
        Self {
            sampling,
            next: 0,
            held: VecDeque::new(),
            reached: vec![0; players],
            players: (0..players).map(|_| PlayerRows::new(t_end, columns)).collect(),
            window: bitrate_window(sampling.ticks),
            series,
            out: Vec::new(),
            missing: 0,
            latest: None,
        }
    }

    /// Whether it holds a table for each of `players` (a snapshot's, before it is taken back).
    pub(super) fn fits(&self, players: usize) -> bool {
        self.reached.len() == players && self.players.len() == players && self.held.iter().all(|t| t.len() == players)
    }

    pub(super) fn ticks(&self) -> u64 {
        self.sampling.ticks
    }

    /// The furthest stream position this run can reach.
    pub(super) fn max_position(&self) -> u64 {
        self.sampling.max_position()
    }

    /// The most ticks held at once: beyond, the oldest is released without the rows it lacks.
    pub(super) fn held_bound(&self) -> usize {
        crate::scenario::limits::held_ticks(self.reached.len()) as usize
    }

    /// Player `i`'s row (the caller checked its tick and dimension). A row for a tick past the
    /// bound makes room by releasing the oldest ticks without the rows they lack; a row for a
    /// tick released already is stale: false, and not taken.
    pub(super) fn row(&mut self, i: usize, r: Row) -> bool {
        let Some(mut at) = r.k.checked_sub(self.next).map(|a| a as usize) else {
            return false;
        };
        let bound = self.held_bound();
        while at >= bound {
            match self.held.pop_front() {
                Some(rows) => self.emit(rows),
                None => {
                    // Nothing held: the ticks up to this one had no row at all.
                    self.missing += (at - bound + 1) as u64 * self.reached.len() as u64;
                    self.next += (at - bound + 1) as u64;
                }
            }
            at = (r.k - self.next) as usize;
        }
        while self.held.len() <= at {
            self.held.push_back(vec![None; self.reached.len()]);
        }
        self.reached[i] = self.reached[i].max(r.k + 1);
        self.held[at][i] = Some(r);
        self.release(false);
        true
    }

    /// Releases every tick that is complete or that nobody will complete; with `all`, every
    /// tick held (the run is over).
    pub(super) fn release(&mut self, all: bool) {
        while let Some(front) = self.held.front() {
            let complete = front.iter().all(Option::is_some);
            let passed = self.reached.iter().all(|&r| r > self.next);
            if !(complete || passed || all) {
                break;
            }
            let rows = self.held.pop_front().expect("a front");
            self.emit(rows);
        }
    }

    fn emit(&mut self, rows: Vec<Option<Row>>) {
        let k = self.next;
        self.next += 1;
        for (p, r) in self.players.iter_mut().zip(&rows) {
            if let Some(r) = r {
                p.take(r, &self.sampling, self.window);
            }
        }
        let absent = rows.iter().filter(|r| r.is_none()).count() as u64;
        let Some(rows) = rows.into_iter().collect::<Option<Vec<Row>>>() else {
            self.missing += absent;
            return;
        };
        let errors: Vec<f64> = rows.iter().map(|r| r.error).collect();
        let estimates = rows.iter().map(|r| r.state.clone()).collect::<Option<Vec<_>>>().map(|v| v.concat());
        let bytes: f64 = rows.iter().map(|r| r.frame_bytes as f64).sum();
        self.latest = Some((total_error(&errors), bytes * 8.0 / self.sampling.time(k + 1)));
        self.push(OwnedSample { k, t: self.sampling.time(k), player_errors: errors, estimates });
    }

    /// A sample into the series and out to the shell.
    pub(super) fn push(&mut self, s: OwnedSample) {
        self.series.push(&s.sample());
        self.out.push(s);
    }

    pub(super) fn players(&self) -> &[PlayerRows] {
        &self.players
    }

    /// Every tick below the run's end, released or held, with its missing rows counted.
    pub(super) fn missing_at_end(&self) -> u64 {
        let held: u64 = self.held.iter().map(|t| t.iter().filter(|r| r.is_none()).count() as u64).sum();
        let beyond = self.sampling.ticks.saturating_sub(self.next + self.held.len() as u64);
        self.missing + held + beyond * self.reached.len() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(k: u64) -> Row {
        Row { k, error: 1.0, state: None, saturations: 0, frame_bytes: 0, lateness_us: None, overran: false, late_frames: 0 }
    }

    #[test]
    fn a_silent_player_never_makes_the_others_rows_lost_or_the_held_ticks_grow_past_the_bound() {
        let players = 64;
        let sampling = Sampling { period: 0.1, ticks: 100_000, message_bits: 24.0 };
        let plan = crate::record::Plan { t_end: sampling.end(), columns: 10, fit: (0.0, 1.0, 0.0), estimates: vec![] };
        let mut a = Assembler::new(sampling, players, Series::new(plan));
        let bound = a.held_bound();
        // Player 63 says nothing; the others report every tick.
        for k in 0..20_000 {
            for i in 0..players - 1 {
                a.row(i, row(k));
            }
            assert!(a.held.len() <= bound);
        }
        let released = a.next;
        assert_eq!(released, 20_000 - bound as u64, "the oldest ticks went out without its row");
        assert_eq!(a.missing, released, "one row missing each");
        assert_eq!(a.players()[0].rows, released, "every row the others sent was taken");
        // Its row for a tick long released is stale; one for a held tick completes it.
        assert!(!a.row(players - 1, row(5)));
        assert!(a.row(players - 1, row(released)));
        assert_eq!(a.next, released + 1);
    }

    #[test]
    fn runs_explain_from_the_first_tick_in_a_window_to_the_end_of_the_streak() {
        let mut r = Runs::default();
        for (k, flagged) in [false, true, false, true, true, true, false, true].iter().enumerate() {
            if *flagged {
                r.mark(k as u64);
            }
        }
        // Fault over ticks 3-4: 3 and 4 in it, 5 the streak after it; 1 and 7 not explained.
        assert_eq!((r.explained(&[(3, 4)]), r.explained(&[]), r.count), (3, 0, 5));
        assert_eq!(r.explained(&[(4, 9)]), 2 + 1, "4 and 5 of the streak 3-5, and 7");
    }
}
