//! What the reports need of a run's samples, kept in memory bounded by the figures' width and
//! the game's size, never by the number of ticks: the first and last error, the convergence fit,
//! when the error settled below each reported accuracy, and envelopes of the plotted series.
//! The full-resolution samples go to the trajectory file as they come.

use super::envelope::{Envelope, Point};
use super::total_error;

/// The accuracies summary.json reports, as relative errors error(t)/error(0).
pub const TARGETS: [f64; 3] = [1e-3, 1e-6, 1e-9];

/// One sample at t = kT: what every player reported for tick k (k = ticks for the end).
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    pub k: u64,
    pub t: f64,
    pub player_errors: &'a [f64],
    /// Every player's x^i (N n values), where this sample keeps them.
    pub estimates: Option<Estimates<'a>>,
}

/// Every player's x^i: concatenated, or one slice a player (which spares the simulator a copy of
/// N n values a tick).
#[derive(Debug, Clone, Copy)]
pub enum Estimates<'a> {
    Flat(&'a [f64]),
    /// Rows of equal length n.
    Rows(&'a [&'a [f64]]),
}

impl<'a> From<&'a [f64]> for Estimates<'a> {
    fn from(x: &'a [f64]) -> Self {
        Self::Flat(x)
    }
}

impl Estimates<'_> {
    pub fn len(&self) -> usize {
        match self {
            Self::Flat(x) => x.len(),
            Self::Rows(r) => r.iter().map(|x| x.len()).sum(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value `at` of the concatenation.
    pub fn get(&self, at: usize) -> Option<f64> {
        match self {
            Self::Flat(x) => x.get(at).copied(),
            Self::Rows(r) => {
                let n = r.first()?.len().max(1);
                r.get(at / n).and_then(|x| x.get(at % n)).copied()
            }
        }
    }

    /// Each player's estimate of its own action alone, concatenated into `out` (cleared
    /// first): player i's block `blocks[i]` at offset `offsets[i]` of its row.
    pub fn own_into(&self, blocks: &[usize], offsets: &[usize], out: &mut Vec<f64>) {
        out.clear();
        let n: usize = blocks.iter().sum();
        for (i, (&b, &off)) in blocks.iter().zip(offsets).enumerate() {
            match self {
                Self::Flat(x) => out.extend_from_slice(&x[i * n + off..i * n + off + b]),
                Self::Rows(r) => out.extend_from_slice(&r[i][off..off + b]),
            }
        }
    }

    /// The concatenation, into `out` (cleared first).
    pub fn flatten_into(&self, out: &mut Vec<f64>) {
        out.clear();
        match self {
            Self::Flat(x) => out.extend_from_slice(x),
            Self::Rows(r) => r.iter().for_each(|x| out.extend_from_slice(x)),
        }
    }
}

/// What a [`Series`] keeps: the figures' columns, the fit window and the estimates to plot.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    pub t_end: f64,
    pub columns: usize,
    /// ln(error) is fitted on t in [from, to], leaving out errors at or under `floor`.
    pub fit: (f64, f64, f64),
    /// The estimates plotted: (holder i, owner j, dimension r, index in the estimates).
    pub estimates: Vec<(usize, usize, usize, usize)>,
}

/// Least squares of ln(error) on t, one point at a time (t shifted by the window's start, so the
/// sums stay well conditioned at any length).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Fit {
    n: u64,
    st: f64,
    sy: f64,
    stt: f64,
    sty: f64,
}

impl Fit {
    fn push(&mut self, t: f64, y: f64) {
        self.n += 1;
        self.st += t;
        self.sy += y;
        self.stt += t * t;
        self.sty += t * y;
    }

    /// The rate (negated slope) and the points used; at least three.
    fn rate(&self) -> Option<(f64, usize)> {
        if self.n < 3 {
            return None;
        }
        let n = self.n as f64;
        let sxx = self.stt - self.st * self.st / n;
        let sxy = self.sty - self.st * self.sy / n;
        (sxx > 0.0).then(|| (-sxy / sxx, self.n as usize))
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Series {
    plan: Plan,
    samples: u64,
    estimate_samples: u64,
    first: Option<Point>,
    last: Option<Point>,
    fit: Fit,
    /// Per target: when the current stretch of samples at or under it began (None while the
    /// latest sample is above it).
    settled_since: [Option<f64>; 3],
    total: Envelope,
    estimates: Vec<Envelope>,
}

impl Series {
    pub fn new(plan: Plan) -> Self {
        let total = Envelope::new(plan.t_end, plan.columns);
        let estimates = plan.estimates.iter().map(|_| Envelope::new(plan.t_end, plan.columns)).collect();
        Self {
            plan,
            samples: 0,
            estimate_samples: 0,
            first: None,
            last: None,
            fit: Fit::default(),
            settled_since: [None; 3],
            total,
            estimates,
        }
    }

    pub fn push(&mut self, s: &Sample) {
        let e = total_error(s.player_errors);
        self.samples += 1;
        let e0 = self.first.get_or_insert((s.t, e)).1;
        self.last = Some((s.t, e));
        let (from, to, floor) = self.plan.fit;
        if s.t >= from && s.t <= to && e > floor && e.is_finite() {
            self.fit.push(s.t - from, e.ln());
        }
        for (since, target) in self.settled_since.iter_mut().zip(TARGETS) {
            let settled = e0.is_finite() && e0 > 0.0 && (e / e0).is_finite() && e / e0 <= target;
            *since = if settled { since.or(Some(s.t)) } else { None };
        }
        self.total.push(s.t, e);
        if let Some(x) = s.estimates {
            self.estimate_samples += 1;
            for (env, &(_, _, _, at)) in self.estimates.iter_mut().zip(&self.plan.estimates) {
                if let Some(v) = x.get(at) {
                    env.push(s.t, v);
                }
            }
        }
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Samples that kept every estimate.
    pub fn estimate_samples(&self) -> u64 {
        self.estimate_samples
    }

    pub fn initial_error(&self) -> Option<f64> {
        self.first.map(|p| p.1)
    }

    pub fn final_error(&self) -> Option<f64> {
        self.last.map(|p| p.1)
    }

    /// The convergence rate fitted on the plan's window, with the points it used.
    pub fn rate(&self) -> Option<(f64, usize)> {
        self.fit.rate()
    }

    pub fn fit_window(&self) -> [f64; 2] {
        [self.plan.fit.0, self.plan.fit.1]
    }

    /// When error/error(0) fell to `TARGETS[i]` and stayed there to the end.
    pub fn settled_at(&self, i: usize) -> Option<f64> {
        self.settled_since.get(i).copied().flatten()
    }

    /// The total error, reduced for a figure.
    pub fn total(&self) -> Vec<Point> {
        self.total.points()
    }

    /// The plotted estimates: (holder i, owner j, dimension r) and their points.
    pub fn estimates(&self) -> impl Iterator<Item = ((usize, usize, usize), Vec<Point>)> + '_ {
        self.plan.estimates.iter().zip(&self.estimates).map(|(&(i, j, r, _), e)| ((i, j, r), e.points()))
    }

    pub fn t_end(&self) -> f64 {
        self.plan.t_end
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(t_end: f64) -> Plan {
        Plan { t_end, columns: 50, fit: (0.2 * t_end, t_end, 1e-12), estimates: vec![(0, 0, 0, 0)] }
    }

    #[test]
    fn the_streamed_fit_is_the_two_pass_fit() {
        let times: Vec<f64> = (0..=100_000).map(|k| k as f64 * 0.01).collect();
        let errors: Vec<f64> = times.iter().map(|t| 3.0 * (-0.02 * t).exp() * (1.0 + 0.1 * (7.0 * t).sin())).collect();
        let mut s = Series::new(plan(1000.0));
        for (t, e) in times.iter().zip(&errors) {
            s.push(&Sample { k: 0, t: *t, player_errors: &[*e], estimates: Some((&[*e][..]).into()) });
        }
        let (a, n) = s.rate().unwrap();
        let (b, m) = super::super::fit_rate(&times, &errors, 200.0, 1000.0, 1e-12).unwrap();
        assert_eq!(n, m);
        assert!((a - b).abs() < 1e-9 * b.abs(), "{a} {b}");
        assert!(s.total().len() <= 100 && s.estimates().next().unwrap().1.len() <= 100);
    }

    #[test]
    fn settling_is_the_last_stretch_under_the_target_to_the_end() {
        let mut s = Series::new(plan(10.0));
        for (k, e) in [1.0, 1e-4, 1e-2, 1e-4, 1e-7, 1e-10].iter().enumerate() {
            s.push(&Sample { k: k as u64, t: k as f64, player_errors: &[*e], estimates: None });
        }
        assert_eq!((s.settled_at(0), s.settled_at(1), s.settled_at(2)), (Some(3.0), Some(4.0), Some(5.0)));
        s.push(&Sample { k: 6, t: 6.0, player_errors: &[f64::NAN], estimates: None });
        assert_eq!(s.settled_at(0), None, "a non-finite error is above every target");
        assert_eq!((s.initial_error(), s.samples(), s.estimate_samples()), (Some(1.0), 7, 0));
    }
}
